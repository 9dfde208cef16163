#!/usr/bin/env bash
# GPU job: the ablation report (baseline, the paper's four ablations, projection progress) at the
# reward_weights study's gpu_short budget, SEEDS seeds each, SLOTS runs at a time on the one GPU. The run
# store and the runs live in ~/abl, so a second call on the same warm machine reuses the finished runs and
# resumes the others. Brings back reports/examples-style ablations.html, the run list and job.log.
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && RACELAB_GIT_COMMIT=<sha> bash scripts/gpu/ablation_job.sh
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out" "$HOME/abl"
export RACELAB_WORKSPACE=$HOME/abl RACELAB_DB_URL=sqlite:///$HOME/abl/racelab.db
nvidia-smi --query-gpu=name --format=csv,noheader | tee -a "$out/job.log"
python3 -m racelab.cli report ablations --preset "${PRESET:-gpu_short}" --seeds "${SEEDS:-2}" --device cuda \
  --slots "${SLOTS:-6}" --out "$HOME/abl/ablations.html" 2>&1 | tee -a "$out/job.log" | grep -vE "^it " | tail -40
cp "$HOME/abl/ablations.html" "$out/" 2>/dev/null
python3 -m racelab.cli runs list --study ablations > "$out/runs.txt" 2>&1
cat "$out/runs.txt"
