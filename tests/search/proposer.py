"""A local stand-in for an LLM proposer (`--proposer "python tests/search/proposer.py LOG_DIR"`).

Reads the search's JSON on stdin, keeps it in LOG_DIR/r<round>-c<sample>.json for the test to inspect, and
answers by (round, sample): rescale the best program's first weight by 1.5 (a working proposal), a hostile
module (must be rejected), a failure exit, empty output, or a hang (the search's timeout must stop it).
"""

import json
import re
import sys
import time
from pathlib import Path

payload = json.load(sys.stdin)
log = Path(sys.argv[1])
log.mkdir(parents=True, exist_ok=True)
(log / f"r{payload['round']}-c{payload['sample']}.json").write_text(json.dumps(payload, indent=1))
mode = {(1, 1): "rescale", (1, 2): "hostile", (2, 0): "exit", (2, 1): "empty", (2, 2): "hang"}.get(
    (payload["round"], payload["sample"]), "rescale")
if mode == "rescale":
    code = payload["best"]["code"]
    match = re.search(r'"(\w+)": (-?[0-9.e+-]+) \*', code)
    weight = float(match.group(2)) * 1.5
    print("```python")
    print(code[: match.start(2)] + repr(weight) + code[match.end(2):])
    print("```")
elif mode == "hostile":
    print("import os\n\ndef reward_terms(s):\n    os.system('echo pwned')\n    return {'x': s.speed}\n")
elif mode == "exit":
    print("model quota exceeded", file=sys.stderr)
    sys.exit(3)
elif mode == "hang":
    time.sleep(30)
