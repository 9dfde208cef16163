#!/usr/bin/env bash
# Evaluate one policy of a finished run by the flying, race and robust protocols (REFERENCE §6) on the
# GPU; writes <run>/eval.json (or eval-best.json for policy_best.pt) and prints one line per protocol.
#   bash scripts/gpu/eval_run.sh RUN_DIR [policy.pt|policy_best.pt]
set -uo pipefail
run=$1
policy=${2:-policy.pt}
tag=$([ "$policy" = policy.pt ] && echo eval || echo eval-best)
for p in flying race robust; do
  python3 -m racelab.cli eval "$run/$policy" --protocol $p --device "${DEVICE:-cuda}" --json \
    --trajectories "$run/$tag-$p.npz" > "$run/$tag-$p.json" 2>>"$run/eval.err"
done
python3 - "$run" "$tag" <<'PY'
import json, pathlib, sys
run, tag = pathlib.Path(sys.argv[1]), sys.argv[2]
ev = {}
for p in ("flying", "race", "robust"):
    text = (run / f"{tag}-{p}.json").read_text()
    ev[p] = json.loads(text) if text.strip() else {"error": "see eval.err"}
    ev[p].pop("per_env_three_lap_s", None)
(run / f"{tag}.json").write_text(json.dumps(ev, indent=2))
for p, r in ev.items():
    print(run.name, tag, p, {k: r.get(k) for k in ("three_lap_time_s", "race_time_s", "success_rate",
                                                  "gates_passed_mean", "num_envs", "error")})
PY
