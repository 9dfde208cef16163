# Shared by variants_job.sh, settle_job.sh and extend_job.sh (sourced, not run).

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

# take_carried RUNS LOG PART...: start each PART not yet in RUNS from a carried gpu-runs/PART (what
# unpack_runs.sh made of an earlier call's tar) that holds a checkpoint, its log going on where it stopped.
take_carried() {
  local runs=$1 log=$2 part
  shift 2
  for part in "$@"; do
    if [ ! -e "$runs/$part" ] && ls "gpu-runs/$part"/model_*.pt >/dev/null 2>&1; then
      cp -r "gpu-runs/$part" "$runs/$part" && echo "$part: starting from the carried gpu-runs/$part" | tee -a "$log"
      [ -f "$runs/$part/train.log" ] && cp "$runs/$part/train.log" "$runs/$part.log"
    fi
  done
}

# finish_parts RUNS LOG OUT PATTERN LINES PART...: for each run RUNS/PART that has a RUNS/PART.log, its
# last LINES lines matching PATTERN into LOG and the log kept as its train.log; then, unless EVAL=0, a
# finished run's policy.pt evaluated (scripts/gpu/eval_run.sh) when it has no eval.json yet, and with
# EVAL_BEST=1 its policy_best.pt too; then it is packed into OUT/PART.tar. The runs' evaluations and tars
# go at the same time (an evaluation, like a training, is launch-bound: one after the other took most of
# a call).
finish_parts() {
  local runs=$1 log=$2 out=$3 pattern=$4 lines=$5 name run
  shift 5
  for name in "$@"; do
    run=$runs/$name
    [ -f "$run.log" ] || continue  # a part that never started (e.g. its source did not finish in time)
    grep -E "$pattern" "$run.log" | tail -"$lines" | sed "s/^/$name: /" | tee -a "$log"
    cp "$run.log" "$run/train.log" 2>/dev/null
    (
      if [ "${EVAL:-1}" != 0 ] && [ -f "$run/train.json" ]; then
        [ -f "$run/eval.json" ] || bash scripts/gpu/eval_run.sh "$run" policy.pt | tee -a "$log"
        [ "${EVAL_BEST:-0}" = 1 ] && [ -f "$run/policy_best.pt" ] && [ ! -f "$run/eval-best.json" ] && \
          bash scripts/gpu/eval_run.sh "$run" policy_best.pt | tee -a "$log"
      fi
      bash scripts/gpu/pack_run.sh "$run" "$out/$name.tar"
    ) &
  done
  wait
}
