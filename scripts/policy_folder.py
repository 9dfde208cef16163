"""Make a committed policy folder (experiments/policies/<name>/) from a chain of runs, each forked from the
one before it (an explore, its continuation, a settling, a fine-tuning...): the last part's policy and
config, its evaluation (`scripts/gpu/eval_run.sh`'s eval.json with the paths moved into the folder), its
flown trajectories, the whole curve (metrics-summary.csv.gz: the last part's rows, each earlier part's
before them; a fork of a copied checkpoint, as scripts/gpu/extend_job.sh settles, starts its metrics.csv at
its own first iteration), every part's log in one train.log.gz, and a fork.json whose `chain` says what
each part was.

Usage:
    python scripts/policy_folder.py OUT_DIR --note "what the parts were" PART=RUN_DIR [PART=RUN_DIR ...]

A part's log is RUN_DIR/train.log, else RUN_DIR.out or RUN_DIR.log beside it (how `nohup platform train
... > RUN.out` leaves it). A part stopped before its end (no train.json) is recorded with "train": null and
the checkpoint the next part forked from.
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
from pathlib import Path

from metrics_summary import read_rows, write_summary  # scripts/ is on sys.path when this file runs as a script

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("policy.pt", "config.yaml", "train.json", "eval-flying.npz", "eval-race.npz")


def part_log(run: Path) -> Path | None:
    """The log a part left: its train.log, else RUN.out or RUN.log beside it."""
    for path in (run / "train.log", run.with_name(run.name + ".out"), run.with_name(run.name + ".log")):
        if path.is_file():
            return path
    return None


def read_json(path: Path) -> dict | None:
    """The JSON file's content, None where there is none."""
    return json.loads(path.read_text()) if path.is_file() else None


def chain_rows(parts: list[tuple[str, Path]]) -> list[dict[str, str]]:
    """The whole curve of PARTS: the last part's metrics rows, preceded by each earlier part's rows before
    the first iteration the curve holds so far (a part's file may or may not repeat its source's rows).
    """
    rows: list[dict[str, str]] = []
    for name, run in reversed(parts):
        metrics = run / "metrics.csv"
        if not metrics.is_file():
            print(f"part {name}: no metrics.csv in {run}; its iterations are missing from the curve")
            continue
        first = int(rows[0]["iteration"]) if rows else None
        rows = [r for r in read_rows(metrics) if first is None or int(r["iteration"]) < first] + rows
    return rows


def build(out: Path, parts: list[tuple[str, Path]], note: str) -> None:
    """Write the folder OUT from PARTS (name, run directory; the last one's policy) and NOTE."""
    last = parts[-1][1]
    missing = [name for name in (*COPIED, "eval.json", "metrics.csv") if not (last / name).is_file()]
    if missing:
        raise SystemExit(f"{last}: missing {', '.join(missing)} (evaluate it first: DEVICE=cpu bash "
                         f"scripts/gpu/eval_run.sh {last})")
    for name, run in parts:
        if not run.is_dir():
            raise SystemExit(f"part {name}: {run} is not a run directory")
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"{out} is not empty: a policy folder is made whole in a new (or emptied) directory, "
                         "so that no file of another policy stays in it")
    out.mkdir(parents=True, exist_ok=True)
    for name in COPIED:
        shutil.copy2(last / name, out / name)
    shown = out.resolve().relative_to(ROOT) if out.resolve().is_relative_to(ROOT) else out
    evaluation = json.loads((last / "eval.json").read_text())
    for protocol in evaluation.values():
        protocol["policy"] = f"{shown}/policy.pt"
        if "trajectories" in protocol:
            protocol["trajectories"] = f"{shown}/eval-{protocol['protocol']}.npz"
    (out / "eval.json").write_text(json.dumps(evaluation, indent=2) + "\n")
    write_summary(chain_rows(parts), out / "metrics-summary.csv.gz")
    with gzip.open(out / "train.log.gz", "wt") as log:
        for name, run in parts:
            path = part_log(run)
            log.write(f"=== {name} ({path if path else 'no log kept'})\n")
            if path:
                log.write(path.read_text())
    chain = []
    for name, run in parts:
        chain.append({"part": name, "forked_from": read_json(run / "fork.json"),
                      "train": read_json(run / "train.json")})
    record = dict(read_json(last / "fork.json") or {})
    record.update(note=note, chain=chain)
    (out / "fork.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"{out}: {sum(f.stat().st_size for f in out.iterdir()) / 1024:.0f} KiB from {len(parts)} part(s)")


def main() -> None:
    """Parse PART=RUN_DIR arguments and build the folder."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--note", required=True)
    parser.add_argument("parts", nargs="+", metavar="PART=RUN_DIR")
    args = parser.parse_args()
    parts = []
    for item in args.parts:
        name, sep, run = item.partition("=")
        if not sep or not name or not run:
            parser.error(f"{item!r}: expected PART=RUN_DIR")
        parts.append((name, Path(run)))
    build(args.out, parts, args.note)


if __name__ == "__main__":
    main()
