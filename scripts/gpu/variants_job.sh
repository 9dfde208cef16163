#!/usr/bin/env bash
# GPU job: several configurations of the seed's experiment trained at the full budget at the same time on
# one GPU (each run is launch-bound, so they share it), then evaluated (final and best policy) by the
# flying, race and robust protocols. VARIANTS holds one variant per line: a name, then `platform train`
# options, e.g.
#   VARIANTS=$'time015 --seed 0 --set env.reward.w_time=-0.15\ntime025 --seed 0 --set env.reward.w_time=-0.25'
# Runs live in ~/runs/<name> and resume from their last checkpoint when the next call comes on the same
# warm machine. On a fresh machine they resume from a carried copy instead: `bash scripts/gpu/unpack_runs.sh
# FILES_AT` here puts each returned unfinished run's tar into gpu-runs/<name>/ (config, metrics, last
# checkpoint: ~3 MiB), and a call that carries gpu-runs/<name> starts ~/runs/<name> from it, so a machine
# taken back loses one call's training, not the run. TIME_LIMIT (seconds, default 480) stops the
# trainings still running by then (each keeps its last checkpoint, every train.save_interval iterations)
# so that the evaluations and the tars still come back inside the call's 600 s. EVAL_INTERVAL (default 100) keeps policy_best.pt. At most 7 tars
# (one per variant, two with SETTLE: 7 variants, or 3 with SETTLE) plus job.log come back. SETTLE holds `platform train` options for a second part of each
# variant: when its training is done it is forked (`platform train --fork`) into ~/runs/<name>-settle with
# those changes and trained on, e.g. SETTLE="--iterations 1650 --set ppo.desired_kl=0.01" (docs/RESULTS.md:
# explore with desired_kl 0.03, then settle with 0.01); <name>-settle comes back as its own tar. POLISH (with
# SETTLE) holds the options of a third part, <name>-polish, forked from <name>-settle when that is done, e.g.
# POLISH="--iterations 1750 --fork-lr 5e-5 --set ppo.schedule=fixed --fork-std-scale 0.5" (docs/RESULTS.md,
# sixteenth and eighteenth sessions); with it 2 variants fit the 7 tars (3 if the caller deletes, say, the
# explore tars before the call ends). EVAL=0 skips the GPU evaluations (the tars still carry the
# policies: evaluate them off the GPU with `platform eval`, which saves device time when it is scarce).
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && VARIANTS=... bash scripts/gpu/variants_job.sh
set -uo pipefail
source scripts/gpu/job_lib.sh
out=${OUT:-gpu-out}
mkdir -p "$out" "$HOME/runs"
log=$out/job.log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$log"
names=()
pids=()
started=$(date +%s)
while read -r name opts; do
  [ -z "$name" ] && continue
  names+=("$name")
  run=$HOME/runs/$name
  take_carried "$HOME/runs" "$log" "$name" "$name-settle" "$name-polish"
  settle=$run-settle
  polish=$run-polish
  [ -n "${SETTLE:-}" ] && names+=("$name-settle")
  [ -n "${SETTLE:-}" ] && [ -n "${POLISH:-}" ] && names+=("$name-polish")
  [ -f "$run/train.json" ] && { [ -z "${SETTLE:-}" ] || [ -f "$settle/train.json" ]; } \
    && { [ -z "${POLISH:-}" ] || [ -f "$polish/train.json" ]; } && continue
  (
    if [ ! -f "$run/train.json" ]; then
      # shellcheck disable=SC2086
      bash scripts/gpu/train_run.sh "$run" --config "${CONFIG:-experiments/racing.yaml}" \
        --eval-interval "${EVAL_INTERVAL:-100}" $opts >> "$run.log" 2>&1
    fi
    if [ -n "${SETTLE:-}" ] && [ -f "$run/train.json" ]; then
      # shellcheck disable=SC2086
      fork_or_resume "$run" "$settle" $SETTLE >> "$settle.log" 2>&1
    fi
    if [ -n "${SETTLE:-}" ] && [ -n "${POLISH:-}" ] && [ -f "$settle/train.json" ]; then
      # shellcheck disable=SC2086
      fork_or_resume "$settle" "$polish" $POLISH >> "$polish.log" 2>&1
    fi
  ) &
  pids+=($!)
done <<< "${VARIANTS:?set VARIANTS (see the header)}"
wait_or_stop $((started + ${TIME_LIMIT:-480})) "$log" "training(s)" "${pids[@]}"
EVAL_BEST=1 finish_parts "$HOME/runs" "$log" "$out" "^it .*(000|500)/|^note:|resuming|done:|Error|error" 4 "${names[@]}"
