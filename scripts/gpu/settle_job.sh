#!/usr/bin/env bash
# GPU job: several settlings (`platform train --fork`) of finished runs at the same time on one GPU, e.g.
# other settling seeds or batch sizes for the best explore run of scripts/gpu/variants_job.sh. SETTLES holds
# one settling per line: a new name, the source run's name (a directory under ~/runs, or a carried
# gpu-runs/<source>, or a path with a slash such as experiments/policies/powerloop-kl03ft8k: a committed
# policy folder, forked with a new critic), then `platform train` options for the fork:
#   SETTLES=$'a-s1 a --seed 1 --envs 8192 --iterations 1650 --set ppo.desired_kl=0.01
#   a-e16k a --envs 16384 --iterations 1650 --set ppo.desired_kl=0.01'
# Each settling lives in ~/runs/<name>; one stopped by TIME_LIMIT (seconds, default 480) resumes from its last
# checkpoint on the next call to the same warm machine. EVAL=1 (default) evaluates each finished one on the
# GPU (flying, race, robust: scripts/gpu/eval_run.sh); EVAL=0 leaves that to `platform eval` off the GPU.
# Each comes back as $OUT/<name>.tar (scripts/gpu/pack_run.sh; at most 7) plus settle.log.
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && SETTLES=... bash scripts/gpu/settle_job.sh
set -uo pipefail
source scripts/gpu/job_lib.sh
out=${OUT:-gpu-out}
mkdir -p "$out" "$HOME/runs"
log=$out/settle.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee -a "$log"
names=()
pids=()
started=$(date +%s)
while read -r name source opts; do
  [ -z "$name" ] && continue
  [ -z "$source" ] && { echo "$name: no source run named (line: name source options...)" | tee -a "$log"; continue; }
  src=$HOME/runs/$source
  case $source in */*) src=$source ;; esac  # a path: e.g. a committed experiments/policies/<name> folder
  if [ ! -e "$src" ] && [ -d "gpu-runs/$source" ]; then
    cp -r "gpu-runs/$source" "$src" && echo "$source: copied from the carried gpu-runs/$source" | tee -a "$log"
  fi
  # A policy folder (policy.pt, no checkpoint) is forked with a new critic (platform train --critic-warmup).
  if ! ls "$src"/model_*.pt >/dev/null 2>&1 && [ ! -f "$src/policy.pt" ]; then
    echo "$name: source $src has neither a checkpoint (model_*.pt) nor a policy.pt; skipped" | tee -a "$log"
    continue
  fi
  names+=("$name")
  run=$HOME/runs/$name
  [ -f "$run/train.json" ] && continue
  (
    # shellcheck disable=SC2086
    fork_or_resume "$src" "$run" $opts >> "$run.log" 2>&1
  ) &
  pids+=($!)
done <<< "${SETTLES:?set SETTLES (see the header)}"
wait_or_stop $((started + ${TIME_LIMIT:-480})) "$log" "settling(s)" "${pids[@]}"
finish_parts "$HOME/runs" "$log" "$out" "^it .*(00|50)/|^note:|resuming|done:|Error|error" 3 "${names[@]}"
echo "settle job done in $(($(date +%s) - started)) s" | tee -a "$log"
