"""Tests mirror modules: every module of runtime/, export/ and models/ has its own
``tests/<folder>/test_<module>.py``, or is listed in docs/design.md's "Tests" table with the test
modules that drive it, and the table lists no module that has its own (so it stays exact)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "export", "models")


def _modules() -> list[Path]:
    return sorted(
        p.relative_to(ROOT)
        for package in PACKAGES
        for p in (ROOT / package).rglob("*.py")
        if p.name != "__init__.py"
    )


def _mirror(module: Path) -> Path:
    return Path("tests") / module.parent / f"test_{module.name}"


def _listed() -> set[Path]:
    """The modules in the first column of the table of design.md's "## Tests" section: a name
    with a folder sets the folder for the bare names after it; ``folder/*`` is all of it."""
    text = (ROOT / "docs" / "design.md").read_text()
    section = text.split("\n## Tests\n", 1)[1].split("\n## ", 1)[0]
    out: set[Path] = set()
    for row in re.findall(r"^\| (`[^|]+) \|", section, re.M):
        folder = Path()
        for name in re.findall(r"`([^`]+)`", row):
            if "/" in name:
                folder = Path(name).parent
            if name.endswith("/*"):
                out |= {p for p in _modules() if p.parent == folder}
            elif name.endswith(".py"):
                out.add(folder / Path(name).name)
    return out


def test_the_table_is_read():
    listed = _listed()
    assert Path("runtime/control.py") in listed and Path("runtime/perception.py") in listed
    assert Path("runtime/bench/flops.py") in listed  # from `runtime/bench/*`
    assert Path("export/ortutil.py") in listed  # a bare name after `export/folding.py`


def test_every_module_has_its_test_module_or_is_listed():
    missing = [str(m) for m in _modules() if not (ROOT / _mirror(m)).is_file()]
    unlisted = sorted(set(missing) - {str(p) for p in _listed()})
    assert not unlisted, f"no tests/<folder>/test_<module>.py and not in docs/design.md: {unlisted}"


def test_the_table_lists_only_modules_without_their_own_test_module():
    stale = sorted(str(p) for p in _listed() if not (ROOT / p).is_file())
    assert not stale, f"docs/design.md lists modules that do not exist: {stale}"
    mirrored = sorted(str(p) for p in _listed() if (ROOT / _mirror(p)).is_file())
    assert not mirrored, f"docs/design.md lists modules that have their own test module: {mirrored}"
