#!/usr/bin/env bash
# GPU job: a study at a GPU budget, SLOTS runs at a time on the one GPU, e.g.
#   STUDY=reward_code PRESET=gpu_short SLOTS=6 RACELAB_GIT_COMMIT=<sha> bash scripts/gpu/search_job.sh
#   STUDY=reward_weights PRESET=gpu_short TRIALS=12 SLOTS=6 ... bash scripts/gpu/search_job.sh
# The run store lives in ~/search, so a second call on the same warm machine resumes the study (finished
# runs stay). Brings back the study report, the best configuration and job.log.
set -uo pipefail
out=${OUT:-gpu-out}
study=${STUDY:-reward_code}
mkdir -p "$out" "$HOME/search"
export RACELAB_WORKSPACE=$HOME/search RACELAB_DB_URL=sqlite:///$HOME/search/racelab.db
nvidia-smi --query-gpu=name --format=csv,noheader | tee -a "$out/job.log"
extra=()
[ -n "${TRIALS:-}" ] && extra+=(--trials "$TRIALS")
[ -n "${ROUNDS:-}" ] && extra+=(--rounds "$ROUNDS")
[ -n "${SAMPLES:-}" ] && extra+=(--samples "$SAMPLES")
(cd "$HOME/search" && python3 -m racelab.cli search --study "$study" \
  --preset "${PRESET:-gpu_short}" --device cuda --slots "${SLOTS:-6}" "${extra[@]}") 2>&1 \
  | tee -a "$out/job.log" | grep -vE "^\[worker|^it " | tail -60
(cd "$HOME/search" && python3 -m racelab.cli report study "$study" --out "$HOME/search/study-$study.html") \
  2>&1 | tee -a "$out/job.log"
cp "$HOME/search/study-$study.html" "$out/" 2>/dev/null
cp "$HOME/search/experiments/generated/${study}_best."* "$out/" 2>/dev/null
