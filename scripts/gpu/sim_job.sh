#!/usr/bin/env bash
# GPU job for the simulator: CPU-vs-CUDA agreement tests and the throughput benchmark.
# Run on the GPU machine from the repo root after scripts/gpu/stage.sh said STAGE READY:
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && bash scripts/gpu/sim_job.sh
# Writes full logs and one JSON line per benchmark to $OUT (or ./gpu-out), prints a short table last.
set -uo pipefail
out=${OUT:-gpu-out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
git rev-parse --short HEAD 2>/dev/null | tee "$out/commit.txt" || true
python3 -m pytest -q tests/sim/test_agreement.py tests/sim/test_physics.py 2>&1 | tee "$out/tests.log" | tail -3
bench() { python3 -m racelab.cli bench sim "$@" --json 2>>"$out/bench.err" | tee -a "$out/bench.jsonl"; }
bench --device cuda --envs 4096 --steps 2000 --baseline-steps 200
bench --device cuda --envs 65536 --steps 1000 --baseline-steps 50
bench --device cuda --envs 1048576 --steps 300 --baseline-steps 10
bench --device cuda --envs 4194304 --steps 100 --baseline-steps 0
bench --device cuda --envs 4096 --steps 2000 --baseline-steps 0 --no-cuda-graph
bench --device cpu --envs 4096 --steps 100 --baseline-steps 5
python3 - "$out/bench.jsonl" <<'PY'
import json, sys
print(f"{'device':6} {'envs':>9} {'graph':>5} {'substeps/s':>12} {'baseline':>12} {'speedup':>8}")
for line in open(sys.argv[1]):
    r = json.loads(line)
    b = r["baseline_substeps_per_s"]
    print(f"{r['device']:6} {r['num_envs']:9d} {str(r['cuda_graph']):>5} {r['substeps_per_s']:12.4g} "
          f"{(b or float('nan')):12.4g} {(r['speedup'] or float('nan')):8.1f}")
PY
