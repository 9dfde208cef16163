#!/usr/bin/env bash
# Here (CPU machine), after a variants_job.sh call: unpack each returned <name>.tar of FILES_AT into
# gpu-runs/<name>/ (git-ignored), so that the next call can carry `gpu-runs/<name>` and resume the run on a
# fresh GPU machine (variants_job.sh starts ~/runs/<name> from it). A newer tar replaces the folder; a run
# that finished (train.json) is kept for its policies but says so, since it needs no carrying.
#   bash scripts/gpu/unpack_runs.sh FILES_AT
set -euo pipefail
src=${1:?usage: unpack_runs.sh FILES_AT (the folder a device call returned its files in)}
shopt -s nullglob
tars=("$src"/*.tar)
[ ${#tars[@]} -gt 0 ] || { echo "no .tar in $src" >&2; exit 1; }
mkdir -p gpu-runs
for t in "${tars[@]}"; do
  name=$(basename "$t" .tar)
  dest=gpu-runs/$name
  tmp=$(mktemp -d gpu-runs/.unpack.XXXX)
  tar -C "$tmp" -xf "$t"
  last=$(cd "$tmp" && ls model_*.pt 2>/dev/null || true)  # pack_run.sh packs the last checkpoint only
  chmod 755 "$tmp" && rm -rf "$dest" && mv "$tmp" "$dest"
  if [ -f "$dest/train.json" ]; then
    echo "$name: finished (train.json); no need to carry it"
  elif [ -n "$last" ]; then
    echo "$name: resumable from $last; carry \"gpu-runs/$name\" ($(du -sh "$dest" | cut -f1))"
  else
    echo "$name: no checkpoint in the tar (stopped before its first save)"
  fi
done
