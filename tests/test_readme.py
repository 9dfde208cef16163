"""The README's layout section names every module of the package, and only modules that exist."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def layout_block() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split("## Layout\n", 1)[1].split("```", 2)[1]


def test_the_layout_names_every_module_of_each_subpackage():
    block = layout_block()
    lines = block.splitlines()
    for package in sorted(p for p in (ROOT / "racelab").iterdir() if (p / "__init__.py").is_file()):
        start = next(i for i, line in enumerate(lines) if line.startswith(f"racelab/{package.name}/"))
        entry = " ".join([lines[start], *_continuation(lines, start)])
        modules = {p.stem for p in package.glob("*.py") if p.stem != "__init__"}
        modules |= {p.name for p in package.iterdir() if (p / "__init__.py").is_file()}
        named = set(re.findall(r"[a-z_]+", entry))
        assert modules <= named, f"racelab/{package.name}/: {sorted(modules - named)} not in the README's layout"


def test_the_layout_names_the_top_level_modules_and_folders_that_exist():
    block = layout_block()
    for path in re.findall(r"^(\S+)", block, re.M):
        assert (ROOT / path).exists(), f"the README's layout names {path}, which does not exist"
    for module in (ROOT / "racelab").glob("*.py"):
        if module.stem != "__init__":
            assert f"racelab/{module.name}" in block, module.name


def _continuation(lines: list[str], start: int) -> list[str]:
    out = []
    for line in lines[start + 1:]:
        if not line.startswith(" "):
            break
        out.append(line)
    return out
