# Shared by variants_job.sh and settle_job.sh (sourced, not run).

# fork_or_resume SOURCE RUN [platform train options...]: settle SOURCE into RUN (`platform train --fork`),
# or resume RUN when an earlier call's TIME_LIMIT stopped it after its fork.json was written.
fork_or_resume() {
  local src=$1 run=$2
  shift 2
  if [ -f "$run/fork.json" ]; then
    bash scripts/gpu/train_run.sh "$run"
  else
    rm -rf "$run"  # a fork killed before it wrote fork.json left at most a copied checkpoint
    python3 -m racelab.cli train --fork "$src" --run-dir "$run" --device "${DEVICE:-cuda}" "$@"
  fi
}

# wait_or_stop DEADLINE LOG WHAT PID...: wait for the job subshells PID... until DEADLINE (epoch seconds);
# those still running then are stopped, each keeping its last checkpoint for the next call to resume.
wait_or_stop() {
  local deadline=$1 log=$2 what=$3
  shift 3
  local pids=("$@") alive p kids
  while [ ${#pids[@]} -gt 0 ] && [ "$(date +%s)" -lt "$deadline" ]; do
    alive=(); for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && alive+=("$p"); done
    pids=("${alive[@]}")
    [ ${#pids[@]} -gt 0 ] && sleep 5
  done
  [ ${#pids[@]} -eq 0 ] && return 0
  echo "TIME_LIMIT reached: stopping ${#pids[@]} $what; the next call resumes them" | tee -a "$log"
  # Each is a subshell running a training (in variants_job.sh then a settling) as a child: stop the
  # subshell first so that it cannot start the next part, then end its child and the subshell itself.
  for p in "${pids[@]}"; do
    kill -STOP "$p" 2>/dev/null
    kids=$(grep -l "^PPid:[[:space:]]*$p\$" /proc/[0-9]*/status 2>/dev/null | cut -d/ -f3)  # its children
    # shellcheck disable=SC2086
    [ -n "$kids" ] && kill -TERM $kids 2>/dev/null
    kill -TERM "$p" 2>/dev/null; kill -CONT "$p" 2>/dev/null
  done
  wait
}
