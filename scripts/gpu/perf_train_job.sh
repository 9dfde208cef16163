#!/usr/bin/env bash
# GPU job: (1) end-to-end training throughput, Warp task kernels vs the torch task layer (alone on the GPU);
# (2) the seed's configuration (experiments/racing.yaml: 4096 envs, 1500 iterations) trained for each seed
# in SEEDS, concurrently (each run is launch-bound, so they share the GPU well), then evaluated by the
# flying, race and robust protocols. Resumes ~/runs/powerloop-s<seed> when an earlier call on the same warm
# machine was cut off. Brings back: throughput.json, job.log and one powerloop-s<seed>.tar per seed
# (scripts/gpu/pack_run.sh: policy.pt, config.yaml, metrics.csv, train.json, eval.json with the flown
# trajectories, the last checkpoint; with EVAL_INTERVAL (default 100) also policy_best.pt and best.json, the
# best of the evaluations during training). Evaluations by scripts/gpu/eval_run.sh. DEVICE (default cuda).
# CONFIG=<experiment YAML> trains another experiment (default experiments/racing.yaml).
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && SEEDS="0 1" bash scripts/gpu/perf_train_job.sh
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out" "$HOME/runs"
log=$out/job.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$log"
if [ "${SKIP_BENCH:-0}" != 1 ] && [ ! -f "$HOME/runs/throughput.json" ]; then
  python3 benchmarks/train_throughput.py --device cuda --envs 4096 --iterations 25 --baseline \
    --json "$HOME/runs/throughput.json" 2>&1 | tee -a "$log" | grep -E "collect|Error|error"
fi
cp "$HOME/runs/throughput.json" "$out/" 2>/dev/null
for seed in ${SEEDS:-0}; do
  run=$HOME/runs/powerloop-s$seed
  if [ -f "$run/train.json" ]; then continue; fi
  bash scripts/gpu/train_run.sh "$run" --config "${CONFIG:-experiments/racing.yaml}" --seed "$seed" \
    --eval-interval "${EVAL_INTERVAL:-100}" > "$HOME/runs/train-s$seed.log" 2>&1 &
done
wait
for seed in ${SEEDS:-0}; do
  run=$HOME/runs/powerloop-s$seed
  grep -E "^it .*(000|500)/|^note:|resuming|Error|error" "$HOME/runs/train-s$seed.log" | tail -5 | sed "s/^/s$seed: /" | tee -a "$log"
  cp "$HOME/runs/train-s$seed.log" "$run/train.log" 2>/dev/null
  if [ -f "$run/train.json" ] && [ ! -f "$run/eval.json" ]; then
    bash scripts/gpu/eval_run.sh "$run" policy.pt >/dev/null
  fi
  bash scripts/gpu/pack_run.sh "$run" "$out/powerloop-s$seed.tar"
  python3 - "$run" "$seed" <<'PY' | tee -a "$log"
import json, sys, pathlib
run, seed = pathlib.Path(sys.argv[1]), sys.argv[2]
if (run / "train.json").exists():
    t = json.loads((run / "train.json").read_text())
    print(f"s{seed} train: {t['iterations']} it, {t['wall_s']:.0f} s, {t['steps_per_s']:.0f} steps/s on {t['device_name']}")
if (run / "eval.json").exists():
    for p, r in json.loads((run / "eval.json").read_text()).items():
        print(f"s{seed}", p, {k: r.get(k) for k in ("three_lap_time_s", "race_time_s", "success_rate", "gates_passed_mean", "num_envs")})
PY
done
