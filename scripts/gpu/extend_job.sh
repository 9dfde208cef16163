#!/usr/bin/env bash
# GPU job: explore one run on to TO iterations and, at each iteration of AT along the way, settle and then
# fine-tune a copy of its checkpoint there while the explore goes on (docs/RESULTS.md, twenty-eighth and
# twenty-ninth sessions: the longer the explore, the faster the settled policy; this measures by how much
# in one call). SOURCE is the run to go on from (e.g. a carried gpu-runs/x0: config.yaml, a checkpoint,
# metrics.csv), NAME the new explore, forked from SOURCE's last checkpoint with train.iterations TO:
#   SOURCE=gpu-runs/x0 NAME=x1 TO=5000 AT="3000 4000 5000" bash scripts/gpu/extend_job.sh
# For each k of AT, once the explore has saved model_<k>.pt (k a multiple of its train.save_interval; at k =
# TO its last checkpoint), NAME-s<k> settles it for SETTLE_ITERATIONS (default 150) with the `platform
# train` options SETTLE (default: 8192 envs, desired_kl 0.01), then NAME-f<k> fine-tunes that for
# FINE_ITERATIONS (default 100) with FINE (default: 4096 envs, a fixed learning rate 5e-5, half the action
# std): the recipe of experiments/policies/powerloop-long. TIME_LIMIT (seconds, default 480) stops what is
# still training by then (each keeps its last checkpoint); a later call on the same warm machine goes on
# with it, and on a fresh machine a carried gpu-runs/NAME* (scripts/gpu/unpack_runs.sh of the tars) does.
# Every part comes back as $OUT/<part>.tar (scripts/gpu/pack_run.sh; at most 7: AT of 3 values) plus
# extend.log; the policies are evaluated off the GPU (`platform eval`), which saves device time.
#   bash scripts/gpu/stage.sh && source scripts/gpu/env.sh && SOURCE=... NAME=... TO=... AT=... bash scripts/gpu/extend_job.sh
set -uo pipefail
source scripts/gpu/job_lib.sh
out=${OUT:-gpu-out}
runs=$HOME/runs
mkdir -p "$out" "$runs"
log=$out/extend.log
name=${NAME:?set NAME (see the header)}
to=${TO:?set TO (see the header)}
src=${SOURCE:?set SOURCE (see the header)}
settle_n=${SETTLE_ITERATIONS:-150}
fine_n=${FINE_ITERATIONS:-100}
settle_opts=${SETTLE:-"--envs 8192 --set ppo.desired_kl=0.01"}
fine_opts=${FINE:-"--envs 4096 --fork-lr 5e-5 --set ppo.schedule=fixed --fork-std-scale 0.5"}
for k in ${AT:?set AT (see the header)}; do
  [[ $k =~ ^[0-9]+$ ]] && [ "$k" -le "$to" ] || { echo "AT: $k is not an iteration up to TO ($to)" | tee -a "$log"; exit 1; }
done
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee -a "$log"
run=$runs/$name
# The parts an earlier call sent back, carried again after the machine was taken back.
names=("$name")
for k in $AT; do names+=("$name-s$k" "$name-f$k"); done
take_carried "$runs" "$log" "${names[@]}"
started=$(date +%s)
( [ -f "$run/train.json" ] || fork_or_resume "$src" "$run" --iterations "$to" >> "$run.log" 2>&1 ) &
explore=$!
pids=("$explore")
for k in $AT; do
  (
    settle=$runs/$name-s$k fine=$runs/$name-f$k
    [ -f "$fine/train.json" ] && exit 0
    if [ ! -f "$settle/fork.json" ]; then
      # The explore's checkpoint at k: model_<k>.pt, or at k = TO the last one (train.json marks the end).
      want=$run/model_$k.pt
      while :; do
        if [ "$k" -lt "$to" ] && [ -f "$want" ]; then sleep 5; break; fi  # 5 s: let the write finish
        if [ -f "$run/train.json" ]; then
          [ "$k" -ge "$to" ] && want=$run/$(cd "$run" && ls model_*.pt | sort -t_ -k2 -n | tail -1)
          break
        fi
        kill -0 "$explore" 2>/dev/null || break
        sleep 5
      done
      if [ ! -f "$want" ]; then
        echo "$name-s$k: the explore ended without $(basename "$want"); skipped" | tee -a "$log"
        exit 1
      fi
      at=$runs/$name-at$k  # the checkpoint alone, so that the fork takes it and not a later one
      rm -rf "$at" && mkdir -p "$at" && cp "$run/config.yaml" "$want" "$at/"
      echo "$name-s$k: settling $(basename "$want") ($(date -u +%T))" | tee -a "$log"
    fi
    # shellcheck disable=SC2086
    fork_or_resume "$runs/$name-at$k" "$settle" --iterations $((k + settle_n)) $settle_opts >> "$settle.log" 2>&1
    [ -f "$settle/train.json" ] || exit 1
    echo "$name-f$k: fine-tuning ($(date -u +%T))" | tee -a "$log"
    # shellcheck disable=SC2086
    fork_or_resume "$settle" "$fine" --iterations $((k + settle_n + fine_n)) $fine_opts >> "$fine.log" 2>&1
  ) &
  pids+=($!)
done
wait_or_stop $((started + ${TIME_LIMIT:-480})) "$log" "training(s)" "${pids[@]}"
EVAL=0 finish_parts "$runs" "$log" "$out" "^it .*(000|500)/|^note:|resuming|forked|done:|Error|error" 3 "${names[@]}"
echo "extend job: $(( $(date +%s) - started )) s" | tee -a "$log"
