#!/usr/bin/env bash
# GPU job: train the seed's configuration (experiments/racing.yaml: 4096 envs, 1500 iterations) on CUDA,
# evaluate it (flying, race, robust) and bring back the policy, its config, metrics and evaluations in $OUT.
# Resumes ~/runs/<name> when an earlier call on the same warm machine was cut off.
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && bash scripts/gpu/train_job.sh [config] [name]
set -uo pipefail
out=${OUT:-gpu-out}
config=${1:-experiments/racing.yaml}
name=${2:-powerloop}
run=$HOME/runs/$name
mkdir -p "$out" "$HOME/runs"
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/train.log"
if ls "$run"/model_*.pt >/dev/null 2>&1; then
  python3 -m racelab.cli train --resume "$run" --device cuda 2>&1 | tee -a "$out/train.log" | grep -E "^it .*(00|50)/|done|error|Error"
else
  python3 -m racelab.cli train --config "$config" --device cuda --run-dir "$run" 2>&1 | tee -a "$out/train.log" | grep -E "^it .*(00|50)/|done|error|Error"
fi
for p in flying race; do
  python3 -m racelab.cli eval "$run" --protocol $p --json > "$run/eval-$p.json" 2>>"$out/train.log"
done
python3 -m racelab.cli eval "$run" --protocol robust --device cuda --json > "$run/eval-robust.json" 2>>"$out/train.log"
cp "$run/policy.pt" "$run/config.yaml" "$run/metrics.csv" "$run/train.json" "$out/" 2>/dev/null
# The latest checkpoint too, so that a fresh machine can resume (carry it back into the run dir).
last=$(ls "$run"/model_*.pt 2>/dev/null | sort -t_ -k2 -n | tail -1); [ -n "$last" ] && cp "$last" "$out/"
python3 - "$run" "$out" <<'PY'
import json, sys, pathlib
run, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
ev = {p: json.loads((run / f"eval-{p}.json").read_text() or "{}") for p in ("flying", "race", "robust")}
for r in ev.values():
    r.pop("per_env_three_lap_s", None)
(out / "eval.json").write_text(json.dumps(ev, indent=2))
t = json.loads((run / "train.json").read_text())
print(f"train: {t['iterations']} it, {t['wall_s']:.0f} s, {t['steps_per_s']:.0f} steps/s on {t['device_name']}")
for p, r in ev.items():
    print(p, {k: r.get(k) for k in ("three_lap_time_s", "race_time_s", "success_rate", "gates_passed_mean", "num_envs")})
PY
