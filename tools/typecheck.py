"""``make lint``'s type check: mypy over the whole tree, configured in pyproject.toml.

    .venv/bin/python tools/typecheck.py            # every file [tool.mypy] lists
    .venv/bin/python tools/typecheck.py runtime/loop.py tests/runtime/test_loop.py

The repository's folders ``runtime/``, ``export/`` and ``models/`` are the packages
``stlstm.runtime``, ``stlstm.export`` and ``stlstm.models`` (pyproject's ``package-dir``), and the
editable install maps them with an import hook that mypy cannot follow. So this script links them
under ``build/typecheck/stlstm/`` (mypy's ``mypy_path``), checks them there under their real
names, and prints mypy's report with the paths of the repository (``runtime/loop.py:12``).
Exit status: mypy's (0 clean, 1 errors, 2 usage).

Why not a standard mechanism instead: setuptools' ``editable_mode=strict`` builds the same kind
of link tree (``build/__editable__.stlstm-*/``, a symlink per file), so mypy reports its paths,
and a new module is missing from it until the next install; ``editable_mode=compat`` puts the
repository root on ``sys.path``, where there is no ``stlstm`` to import; mypy has no option that
maps a package name to a folder of another name.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parent.parent
LINK_ROOT = ROOT / "build" / "typecheck" / "stlstm"  # pyproject [tool.mypy] mypy_path is its parent
PACKAGES = ("runtime", "export", "models")  # stlstm.<name> is the repository's <name>/


def link_packages() -> None:
    """build/typecheck/stlstm/<pkg> -> ../../../<pkg> for each package (idempotent)."""
    LINK_ROOT.mkdir(parents=True, exist_ok=True)
    for name in PACKAGES:
        link = LINK_ROOT / name
        target = Path("..", "..", "..", name)
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target, target_is_directory=True)


def to_linked(arg: str) -> str:
    """A repository path of a package file (runtime/x.py) -> its linked path; others unchanged."""
    path = Path(arg)
    if path.parts and path.parts[0] in PACKAGES and not path.is_absolute():
        return str(LINK_ROOT.relative_to(ROOT) / path)
    return arg


def to_repo(report: str) -> str:
    """mypy's report with the linked paths written as repository paths."""
    prefix = f"{LINK_ROOT.relative_to(ROOT)}{os.sep}"
    return "\n".join(line.removeprefix(prefix) for line in report.splitlines())


def main(argv: list[str] | None = None) -> int:
    os.chdir(ROOT)
    link_packages()
    args = [to_linked(a) for a in (sys.argv[1:] if argv is None else argv)]
    stdout, stderr, status = api.run(args)
    if stdout:
        print(to_repo(stdout))
    if stderr:
        print(to_repo(stderr), file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
