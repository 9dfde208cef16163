#!/usr/bin/env bash
# Rebuild .gpu-wheels/ from scratch, on a machine with network access, for a GPU node's Python (3.12,
# manylinux x86_64) that has none. See scripts/gpu/README.md.
#
# Layout produced (ignored by git through .git/info/exclude):
#   .gpu-wheels/small/       the small wheels, carried with warp.part00
#   .gpu-wheels/small01/     the two biggest small wheels, carried with warp.part01
#   .gpu-wheels/warp.part00 … warp.part02   the warp-lang wheel in three pieces (split -b 48M)
#   .gpu-wheels/warp.sha256  sha256sum lines: the whole warp wheel and each piece (carry it every time)
#   .gpu-wheels/warp/        the unsplit wheel (kept here, never carried)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"

grep -qx '/.gpu-wheels/' .git/info/exclude 2>/dev/null || echo /.gpu-wheels/ >> .git/info/exclude

W=.gpu-wheels
rm -rf "$W"
mkdir -p "$W/dl" "$W/small" "$W/small01" "$W/warp"

PLAT="--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any"
dl() { python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp $PLAT -d "$W/dl" "$@"; }

# Pinned by the project.
dl warp-lang==1.19.0 rsl-rl-lib==5.5.1 tensordict==0.15.3
# Dependency closure (Requires-Dist without extras) of
#   warp, rsl_rl, tensordict, optuna, pydantic, sqlalchemy, fastapi, uvicorn, httpx
# minus what the GPU image surely has (torch, numpy, onnx, onnxscript, tensorboard, PyYAML).
# Versions = what this CPU machine had installed; cloudpickle is 3.1.3 (local 2.1.0 predates py3.12).
dl pyvers==0.2.3 cloudpickle==3.1.3 \
   GitPython==3.2.1 gitdb==4.0.12 smmap==5.0.3 \
   optuna==5.1.0 alembic==1.20.1 Mako==1.4.3 MarkupSafe==3.0.3 colorlog==6.12.0 tqdm==4.70.1 packaging==26.2 \
   SQLAlchemy==2.1.10 \
   pydantic==2.13.4 pydantic_core==2.46.4 annotated-types==0.7.0 typing-inspection==0.4.2 typing_extensions==4.16.0 \
   fastapi==0.167.0 starlette==1.10.0 annotated-doc==0.0.7 opentelemetry-api==1.46.1 \
   uvicorn==0.56.0 click==8.4.0 h11==0.16.0 \
   anyio==4.16.0 sniffio==1.3.1 httpx==0.29.0 httpcore==1.0.9 certifi==2026.5.20 idna==3.13

# warp: three pieces of at most 48 MiB, each small enough to travel with one group and the repository.
WHL=$(cd "$W/dl" && ls warp_lang-*.whl)
mv "$W/dl/$WHL" "$W/warp/$WHL"
split -b 48M -d "$W/warp/$WHL" "$W/warp.part"
( cd "$W/warp" && sha256sum "$WHL" ) > "$W/warp.sha256"
( cd "$W" && sha256sum warp.part?? ) >> "$W/warp.sha256"
[ "$(ls "$W"/warp.part?? | wc -l)" -eq 3 ] || { echo "expected 3 warp pieces"; exit 1; }

# The two biggest (compiled) small wheels travel with part01.
mv "$W"/dl/sqlalchemy-*.whl "$W"/dl/pydantic_core-*.whl "$W/small01/"
mv "$W"/dl/*.whl "$W/small/"
rmdir "$W/dl"
for g in small small01; do ( cd "$W/$g" && sha256sum *.whl > SHA256SUMS ); done

echo "carry groups (MiB, excluding the repository):"
mib() { du -cb "$@" | tail -1 | awk '{printf "%.1f", $1/1048576}'; }
echo "  1: .gpu-wheels/small .gpu-wheels/warp.part00 .gpu-wheels/warp.sha256   $(mib $W/small $W/warp.part00 $W/warp.sha256)"
echo "  2: .gpu-wheels/small01 .gpu-wheels/warp.part01 .gpu-wheels/warp.sha256 $(mib $W/small01 $W/warp.part01 $W/warp.sha256)"
echo "  3: .gpu-wheels/warp.part02 .gpu-wheels/warp.sha256                     $(mib $W/warp.part02 $W/warp.sha256)"
