#!/usr/bin/env bash
# Pack what comes back of one run directory into one tar (results come back as at most 8 files):
# the policies, config, metrics, logs, evaluations (JSON and flown trajectories) and the last checkpoint.
#   bash scripts/gpu/pack_run.sh RUN_DIR OUT.tar
set -uo pipefail
run=$1
files=()
for f in policy.pt policy_best.pt best.json config.yaml metrics.csv train.json train.log \
         eval.json eval-best.json eval-flying.npz eval-race.npz eval-best-flying.npz eval.err fork.json; do
  [ -f "$run/$f" ] && files+=("$f")
done
# The highest iteration by number, on the file names alone (a run name may hold "_" too).
last=$(cd "$run" && ls model_*.pt 2>/dev/null | sort -t_ -k2 -n | tail -1)
[ -n "$last" ] && files+=("$last")
[ ${#files[@]} -gt 0 ] && tar -C "$run" -cf "$2" "${files[@]}"
