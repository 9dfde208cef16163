#!/usr/bin/env bash
# Stage the carried wheels on the GPU machine and install them into ~/site.
# Run ON the GPU machine, from the repo root:  bash scripts/gpu/stage.sh
# Idempotent: each call copies whatever carried pieces are present into ~/stage/;
# once everything is there it joins warp, checks sha256, installs, and checks imports.
# Prints exactly one final line:  STAGE READY | STAGE NEED <parts...> | STAGE FAILED <why>
# Exit status: 0 READY, 2 NEED, 1 FAILED.
#
# Env overrides (for local tests only): STAGE_PYTHON (default python3),
# STAGE_IMPORTS (space-separated modules for the check), STAGE_PIP_EXTRA (extra pip args).
set -uo pipefail

PY=${STAGE_PYTHON:-python3}
IMPORTS=${STAGE_IMPORTS:-"warp rsl_rl rsl_rl.runners tensordict optuna pydantic sqlalchemy fastapi uvicorn httpx"}
SRC=.gpu-wheels
STAGE=$HOME/stage
SITE=$HOME/site
WARP_WHL=warp_lang-1.19.0-py3-none-manylinux_2_28_x86_64.whl
# which small-wheel group travels with which warp piece (see download_wheels.sh)
declare -A GROUP=([part00]=small [part01]=small01)

check() {  # import check with the image's python + ~/site
    local code="import importlib"
    for m in $IMPORTS; do code+="; importlib.import_module('$m')"; done
    PYTHONPATH="$SITE" WARP_CACHE_PATH="${WARP_CACHE_PATH:-$HOME/.warp-cache}" "$PY" -c "$code" "$@"
}
fail() { echo "STAGE FAILED $*"; exit 1; }

# Fast path: already installed on this (warm) machine.
if [ -f "$SITE/.stage-complete" ] && check 2>/dev/null; then echo "STAGE READY"; exit 0; fi

mkdir -p "$STAGE"
if [ -f "$SRC/warp.sha256" ]; then
    # Pieces staged for another wheel build (another warp.sha256) are stale: start over.
    cmp -s "$SRC/warp.sha256" "$STAGE/warp.sha256" || rm -f "$STAGE"/warp.part?? "$STAGE"/.have-*
    cp -f "$SRC/warp.sha256" "$STAGE/warp.sha256"
fi
[ -f "$STAGE/warp.sha256" ] || fail "no warp.sha256 (carry .gpu-wheels/warp.sha256 with every call)"

# The pieces are the ones warp.sha256 lists (download_wheels.sh splits the wheel in three).
mapfile -t PARTS < <(grep -o 'warp\.part[0-9][0-9]$' "$STAGE/warp.sha256" | sed 's/^warp\.//')
[ ${#PARTS[@]} -gt 0 ] || fail "warp.sha256 lists no warp.partNN pieces"
need=()
for p in "${PARTS[@]}"; do
    # 1. the warp piece
    if [ -f "$SRC/warp.$p" ] && ! [ -f "$STAGE/.have-$p" ]; then
        cp -f "$SRC/warp.$p" "$STAGE/warp.$p.tmp" && mv -f "$STAGE/warp.$p.tmp" "$STAGE/warp.$p"
        if (cd "$STAGE" && grep " warp.$p\$" warp.sha256 | sha256sum -c --quiet -); then
            touch "$STAGE/.have-$p"
        else
            rm -f "$STAGE/warp.$p"; echo "stage: warp.$p has a bad sha256, dropped" >&2
        fi
    fi
    # 2. the small-wheel group that travels with it
    g=${GROUP[$p]:-}
    if [ -n "$g" ] && [ -f "$SRC/$g/SHA256SUMS" ] && ! [ -f "$STAGE/.have-$g" ]; then
        if (cd "$SRC/$g" && sha256sum -c --quiet SHA256SUMS); then
            cp -f "$SRC/$g"/*.whl "$STAGE/" && touch "$STAGE/.have-$g"
        else
            echo "stage: group $g has a bad sha256, not copied" >&2
        fi
    fi
    if ! [ -f "$STAGE/.have-$p" ] || { [ -n "$g" ] && ! [ -f "$STAGE/.have-$g" ]; }; then need+=("$p"); fi
done
if [ ${#need[@]} -gt 0 ]; then echo "STAGE NEED ${need[*]}"; exit 2; fi

# All pieces are here: join and verify warp.
if ! { [ -f "$STAGE/$WARP_WHL" ] && (cd "$STAGE" && grep " $WARP_WHL\$" warp.sha256 | sha256sum -c --quiet - >/dev/null 2>&1); }; then
    (cd "$STAGE" && cat "${PARTS[@]/#/warp.}") > "$STAGE/$WARP_WHL"
    (cd "$STAGE" && grep " $WARP_WHL\$" warp.sha256 | sha256sum -c --quiet -) || {
        rm -f "$STAGE/$WARP_WHL" "$STAGE"/warp.part?? "$STAGE"/.have-part??
        fail "joined warp wheel has a bad sha256 (pieces dropped; carry them again)"
    }
fi

# Install into a fresh folder, then swap it in, so ~/site is either complete or absent.
rm -rf "$SITE.new"
PIP_ROOT_USER_ACTION=ignore "$PY" -m pip install -q --no-index --no-deps --no-compile --disable-pip-version-check \
    ${STAGE_PIP_EXTRA:-} --target "$SITE.new" "$STAGE"/*.whl || fail "pip install"

# Drop from ~/site what the image already has at the same or a newer version: everything
# on PYTHONPATH shadows the image's site-packages, and e.g. click/typing_extensions must not.
env -u PYTHONPATH "$PY" - "$SITE.new" <<'PYEOF' || fail "dedupe"
import sys, os, re, pathlib, importlib.metadata as md
try:
    from packaging.version import Version
except ImportError:
    from pip._vendor.packaging.version import Version
site = pathlib.Path(sys.argv[1])
sys.path[:] = [p for p in sys.path if not p.startswith(str(site))]
kept, dropped = [], []
for di in sorted(site.glob("*.dist-info")):
    meta = md.PathDistribution(di)
    name, ver = meta.metadata["Name"], meta.version
    try:
        have = md.version(name)
    except md.PackageNotFoundError:
        have = None
    try:
        newer_or_same = have is not None and Version(have) >= Version(ver)
    except Exception:
        newer_or_same = False
    if not newer_or_same:
        kept.append(f"{name}=={ver}" + (f" (image {have})" if have else ""))
        continue
    dropped.append(f"{name}=={ver} (image {have})")
    root, dirs = site.resolve(), set()
    for line in (di / "RECORD").read_text().splitlines():
        f = (site / line.split(",")[0]).resolve()
        if str(f).startswith(str(root) + os.sep) and f.is_file():
            f.unlink()
            dirs.update(q for q in f.parents if str(q).startswith(str(root) + os.sep))
    for d in sorted(dirs, key=lambda q: -len(q.parts)):  # prune only what became empty
        try:
            d.rmdir()
        except OSError:
            pass
print("stage: kept in ~/site:", ", ".join(kept))
print("stage: image already has (not installed):", ", ".join(dropped) or "-")
PYEOF

rm -rf "$SITE" && mv "$SITE.new" "$SITE"
if check; then
    touch "$SITE/.stage-complete"; echo "STAGE READY"; exit 0
fi
fail "import check ($IMPORTS)"
