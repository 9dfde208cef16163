#!/usr/bin/env bash
# CPU job: the explore-then-settle recipe of docs/RESULTS.md on this machine, each part resumable.
#   bash scripts/cpu/chain.sh RUN EXPLORE_ITERS SETTLE_ITERS [platform train options of the explore...]
# RUN (a directory) is trained with `desired_kl` 0.03 to EXPLORE_ITERS, forked into RUN-settle at 8192
# envs with `desired_kl` 0.01 to SETTLE_ITERS, and both final policies are evaluated (flying and robust,
# JSON next to each run). Rerun the same command after a stop: each part goes on from its last checkpoint,
# and finished parts (train.json present) are skipped. PRECISION=bfloat16 trains the critic in bfloat16
# (only where `torch.ops.mkldnn._is_mkldnn_bf16_supported()` is True: docs/PERFORMANCE.md). A relative RUN
# is taken from the current directory; the config is the repository's experiments/racing.yaml.
set -euo pipefail
[ $# -ge 3 ] || { echo "usage: $0 RUN EXPLORE_ITERS SETTLE_ITERS [platform train options...]" >&2; exit 2; }
run=$1 explore=$2 settle=$3
shift 3
config="$(cd "$(dirname "$0")/../.." && pwd)/experiments/racing.yaml"
prec=()
[ -n "${PRECISION:-}" ] && prec=(--set "ppo.critic_precision=$PRECISION")
if [ ! -f "$run/train.json" ]; then
  if ls "$run"/model_*.pt >/dev/null 2>&1; then
    platform train --device cpu --resume "$run"
  else
    platform train --config "$config" --device cpu --run-dir "$run" --iterations "$explore" \
      --set ppo.desired_kl=0.03 --set train.save_interval=50 "${prec[@]}" "$@"
  fi
fi
# evaluate PART PROTOCOL: its policy.pt by that protocol, into PART/eval-PROTOCOL.json once
evaluate() {
  [ -f "$1/eval-$2.json" ] && return 0
  platform eval "$1/policy.pt" --protocol "$2" --device cpu --json > "$1/eval-$2.json.part"
  mv "$1/eval-$2.json.part" "$1/eval-$2.json"
}
evaluate "$run" flying
if [ ! -f "$run-settle/train.json" ]; then
  if [ -f "$run-settle/fork.json" ] && ls "$run-settle"/model_*.pt >/dev/null 2>&1; then
    platform train --device cpu --resume "$run-settle"
  else
    rm -rf "$run-settle"
    platform train --device cpu --fork "$run" --run-dir "$run-settle" --envs 8192 --iterations "$settle" \
      --set ppo.desired_kl=0.01 --set train.save_interval=25
  fi
fi
for part in "$run" "$run-settle"; do
  for protocol in flying robust; do
    evaluate "$part" "$protocol"
  done
done
