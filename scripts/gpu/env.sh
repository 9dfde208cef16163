# Source on the GPU machine, from the repo root, after scripts/gpu/stage.sh said STAGE READY:
#   source scripts/gpu/env.sh
export PYTHONPATH=$HOME/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
export WARP_CACHE_PATH=$HOME/.warp-cache
export PYTHONUNBUFFERED=1
