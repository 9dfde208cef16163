#!/usr/bin/env bash
# CPU job: the explore-then-settle recipe of docs/RESULTS.md on this machine, each part resumable.
#   bash scripts/cpu/chain.sh RUN EXPLORE_ITERS SETTLE_ITERS [platform train options of the explore...]
# RUN (a directory) is trained with `desired_kl` 0.03 to EXPLORE_ITERS, forked into RUN-settle at 8192
# envs with `desired_kl` 0.01 to SETTLE_ITERS, and both final policies are evaluated by the flying, race
# and robust protocols (RUN/eval.json, RUN-settle/eval.json, as the GPU jobs write them). Rerun the same
# command after a stop: each part goes on from its last checkpoint, and finished parts (train.json,
# eval.json present) are skipped. PRECISION=bfloat16 trains the critic in bfloat16 (only where
# `torch.ops.mkldnn._is_mkldnn_bf16_supported()` is True: docs/PERFORMANCE.md). A relative RUN is taken
# from the current directory; the config is the repository's experiments/racing.yaml. The resume, fork and
# evaluation steps are the GPU jobs' own (scripts/gpu/), run with DEVICE=cpu.
set -euo pipefail
[ $# -ge 3 ] || { echo "usage: $0 RUN EXPLORE_ITERS SETTLE_ITERS [platform train options...]" >&2; exit 2; }
run=$(realpath -m "$1") explore=$2 settle=$3
shift 3
cd "$(dirname "$0")/../.."  # the GPU jobs' scripts and the config are named from the repository's root
export DEVICE=cpu
source scripts/gpu/job_lib.sh
prec=()
[ -n "${PRECISION:-}" ] && prec=(--set "ppo.critic_precision=$PRECISION")
# scripts/gpu/train_run.sh resumes RUN from its last checkpoint, or starts it with these options
[ -f "$run/train.json" ] || bash scripts/gpu/train_run.sh "$run" --config experiments/racing.yaml \
  --iterations "$explore" --set ppo.desired_kl=0.03 --set train.save_interval=50 "${prec[@]}" "$@"
# an early number for the explore, before the (longer) settling
[ -f "$run/eval.json" ] || bash scripts/gpu/eval_run.sh "$run"
[ -f "$run-settle/train.json" ] || fork_or_resume "$run" "$run-settle" --envs 8192 --iterations "$settle" \
  --set ppo.desired_kl=0.01 --set train.save_interval=25
[ -f "$run-settle/eval.json" ] || bash scripts/gpu/eval_run.sh "$run-settle"
