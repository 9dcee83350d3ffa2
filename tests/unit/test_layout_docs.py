"""The one-page map (docs/architecture.md) and the README's layout table match the code (issue
10 item 6): every module of the four Python packages and the launch file is named in the map (a
file name two packages share, as often as it is there), and every module the map or the
README's layout table names exists; every command of scripts/ is in the table."""
from __future__ import annotations

import collections
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("flexarm_msgs_cfg", "flexarm_plant", "flexarm_controller", "flexarm_tools")
HELPERS = {"env.sh", "first_use.sh"}          # sourced by the commands, not commands


def modules() -> collections.Counter:
    files = [f for pkg in PACKAGES for f in (REPO / pkg / pkg).rglob("*.py")
             if f.name != "__init__.py"]
    files += list((REPO / "flexarm_tools" / "launch").glob("*.py"))
    return collections.Counter(f.name for f in files)


def named(text: str) -> collections.Counter:
    """File names ``x.py`` (or ``x.launch.py``) in ``text``, with how often each appears."""
    return collections.Counter(re.findall(r"(?<![\w.])([a-z_][a-z0-9_]*(?:\.launch)?\.py)\b",
                                          text))


def readme_layout() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return text.split("## Layout", 1)[1].split("\n## ", 1)[0]


def test_the_map_names_every_module():
    in_map = named((REPO / "docs" / "architecture.md").read_text(encoding="utf-8"))
    missing = {m: n for m, n in modules().items() if in_map[m] < n}
    assert not missing, f"docs/architecture.md does not name {sorted(missing)}"


def test_the_map_and_the_layout_table_name_only_modules_that_exist():
    have = set(modules()) | {f.name for f in (REPO / "tests").rglob("*.py")}   # tests named too
    for doc, text in (("docs/architecture.md",
                       (REPO / "docs" / "architecture.md").read_text(encoding="utf-8")),
                      ("README.md, Layout", readme_layout())):
        gone = sorted(set(named(text)) - have)
        assert not gone, f"{doc} names modules that do not exist: {gone}"


def test_the_layout_table_lists_every_command():
    commands = {f.name for f in (REPO / "scripts").iterdir() if f.is_file()} - HELPERS
    row = next(ln for ln in readme_layout().splitlines() if ln.startswith("| `scripts/` |"))
    listed = set(re.search(r"`([a-z_ 0-9]+)`\s*\|\s*$", row).group(1).split())
    assert listed == commands, (sorted(commands - listed), sorted(listed - commands))
