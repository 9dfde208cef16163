#!/usr/bin/env bash
# GPU job for issue 3's throughput goal, in one call:
#   (1) the CUDA tests (simulator CPU-vs-CUDA agreement, task kernels CPU-vs-CUDA, sync-free PPO vs
#       rsl-rl's loop, the CUDA-graph update vs the sync-free one, on the GPU);
#   (2) benchmarks/train_throughput.py: the cuda_graph, sync-free and rsl-rl update loops (and with
#       BASELINE=1 the torch task layer too), 25 iterations each, in one process;
#   (3) benchmarks/profile_iteration.py: launches, syncs and GPU time per phase, the three update loops;
#   (4) the seed's configuration trained alone for the full 1500 iterations (seed $SEED, default 2, no
#       evaluations during training so that train.json's wall time is the training alone), then evaluated
#       by the flying, race and robust protocols. Resumes ~/runs/timed-s$SEED on a warm machine.
# SKIP_TESTS=1, SKIP_PROFILE=1 and SKIP_FULL=1 leave parts out. TRAIN_ARGS adds `platform train` options
# to a fresh full run (e.g. "--set env.reward.w_time=-0.15"; a resumed one keeps its config.yaml).
# TIME_LIMIT (seconds from this script's start, default 480: staging before it and the evaluation after
# the deadline need the rest of the call's 600 s) stops the full run in time for its evaluation and tar;
# the next call on a warm machine resumes it. Its wall time is then in two parts: train.json has the last
# call's; metrics.csv's wall_s is cumulative (the iterations after the last checkpoint are trained again
# and counted once).
# Brings back job.log, tests.log, throughput.json, profile.json and timed-s$SEED.tar.
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && RACELAB_GIT_COMMIT=<sha> bash scripts/gpu/throughput_job.sh
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out" "$HOME/runs"
log=$out/job.log
seed=${SEED:-2}
deadline=$(($(date +%s) + ${TIME_LIMIT:-480}))
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$log"
if [ "${SKIP_TESTS:-0}" != 1 ]; then
  python3 -m pytest -q -k cuda tests/sim/test_agreement.py tests/train/test_cuda.py 2>&1 > "$out/tests.log"
  tail -3 "$out/tests.log" | tee -a "$log"
fi
if [ ! -f "$HOME/runs/throughput.json" ]; then
  python3 benchmarks/train_throughput.py --device cuda --envs 4096 --iterations 25 \
    $([ "${BASELINE:-0}" = 1 ] && echo --baseline) \
    --json "$HOME/runs/throughput.json" 2>&1 | grep -E "iteration |Error|error" | tee -a "$log"
fi
cp "$HOME/runs/throughput.json" "$out/" 2>/dev/null
if [ "${SKIP_PROFILE:-0}" != 1 ] && [ ! -f "$HOME/runs/profile.json" ]; then
  python3 benchmarks/profile_iteration.py --device cuda --envs 4096 --json "$HOME/runs/profile.json" 2>&1 \
    | grep -vE "USDT|Warp" | tee -a "$log"
fi
cp "$HOME/runs/profile.json" "$out/" 2>/dev/null
run=$HOME/runs/timed-s$seed
if [ "${SKIP_FULL:-0}" != 1 ] && [ ! -f "$run/train.json" ]; then
  read -ra extra <<< "${TRAIN_ARGS:-}"
  left=$((deadline - $(date +%s) - 45))  # 45 s are kept for the evaluation and the tar
  if [ $left -gt 30 ]; then
    timeout -k 15 $left bash scripts/gpu/train_run.sh "$run" --config "${CONFIG:-experiments/racing.yaml}" \
      --seed "$seed" --eval-interval 0 "${extra[@]}" >> "$run.log" 2>&1 \
      || echo "full run stopped at TIME_LIMIT (or failed): see timed-s$seed.tar's train.log" | tee -a "$log"
  else
    echo "full run not started: TIME_LIMIT leaves ${left} s" | tee -a "$log"
  fi
  { grep -E "^it .*(000|500)/|^note:|resuming|done:|Error|error" "$run.log" | tail -5; grep "^it " "$run.log" | tail -1; } \
    | tee -a "$log"
  cp "$run.log" "$run/train.log" 2>/dev/null
fi
if [ -f "$run/train.json" ] && [ ! -f "$run/eval.json" ]; then
  bash scripts/gpu/eval_run.sh "$run" policy.pt | tee -a "$log"
fi
[ -d "$run" ] && bash scripts/gpu/pack_run.sh "$run" "$out/timed-s$seed.tar"
