"""Dependencies point one way (docs/design.md): the import graph of runtime/, export/ and models/,
read from their source (no import, so it runs without torch); relative imports are resolved to
the modules they name, the way a path-based tool follows them.

- ``stlstm.runtime.core`` (errors, angle, config, contract, preprocess, cliargs) is the shared
  base: it imports nothing else of the project, and it is what training and export may import.
- ``stlstm.runtime`` (the edge loop) imports neither ``stlstm.models`` nor ``stlstm.export``, nor
  its own bench or HIL harness; it imports no torch and no onnx at module level.
- the one exception: the bench's torch-eager way (``runtime/bench/torch_eager.py``) imports
  ``stlstm.models`` and torch inside its functions, lazily.
- ``stlstm.models`` uses the runtime's shared base and its data readers only, never
  ``stlstm.export``; ``stlstm.export`` uses the models and the edge runtime (not its bench/HIL).
- no import circles, and ``runtime/`` holds the edge loop alone (at most 18 modules directly).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_EAGER = "runtime/bench/torch_eager.py"  # the one documented exception
HEAVY = ("torch", "onnx", "onnxscript", "matplotlib", "tqdm")  # training / export side only
# the shared base (contract, preprocessing, angle, errors, flags and ranges) and the data readers
MODELS_MAY_USE = ("stlstm.runtime.core", "stlstm.runtime.data")
PACKAGES = ("runtime", "export", "models")
MAX_EDGE_LOOP_MODULES = 18


@dataclass(frozen=True)
class Import:
    file: str  # repository path
    module: str  # the imported module, absolute
    lazy: bool  # inside a function (runs only when called)
    typing_only: bool  # under ``if TYPE_CHECKING:`` (never runs)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _module_name(path: Path) -> str:
    """``runtime/log/writer.py`` -> ``stlstm.runtime.log.writer`` (a package: its ``__init__``)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["stlstm", *parts])


def _source_file(module: str) -> Path | None:
    """The repository file of ``stlstm.x.y`` (module or package), None outside the project."""
    if not module.startswith("stlstm."):
        return None
    base = ROOT.joinpath(*module.split(".")[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _absolute(node: ast.ImportFrom, path: Path) -> str:
    """The module a ``from ... import`` names, relative levels resolved from ``path``."""
    if node.level == 0:
        return node.module or ""
    package = _module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _imports(path: Path) -> list[Import]:
    rel = str(path.relative_to(ROOT))
    out: list[Import] = []

    def visit(node: ast.AST, lazy: bool, typing_only: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend(Import(rel, a.name, lazy, typing_only) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                module = _absolute(child, path)
                # ``from pkg import mod`` imports the module pkg.mod where there is one
                names = [
                    f"{module}.{a.name}"
                    for a in child.names
                    if _source_file(f"{module}.{a.name}") is not None
                ]
                out.extend(Import(rel, m, lazy, typing_only) for m in names or [module])
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, True, typing_only)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    visit(ast.Module(body=[stmt], type_ignores=[]), lazy, True)
                for stmt in child.orelse:
                    visit(ast.Module(body=[stmt], type_ignores=[]), lazy, typing_only)
            else:
                visit(child, lazy, typing_only)

    visit(ast.parse(path.read_text(), rel), False, False)
    return out


def _all_imports(folder: str) -> list[Import]:
    return [i for p in sorted((ROOT / folder).rglob("*.py")) for i in _imports(p)]


def _under(module: str, *packages: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def test_the_parser_sees_lazy_and_typing_only_imports():
    eager = {(i.module, i.lazy, i.typing_only) for i in _imports(ROOT / TORCH_EAGER)}
    assert ("stlstm.models.checkpoint", True, False) in eager
    assert ("torch", True, False) in eager
    assert ("torch", False, True) in eager  # ``if TYPE_CHECKING: from torch import nn``


def test_the_runtime_never_imports_models_or_export_but_in_the_torch_eager_way():
    bad = [
        i
        for i in _all_imports("runtime")
        if not i.typing_only
        and _under(i.module, "stlstm.models", "stlstm.export")
        and not (i.file == TORCH_EAGER and i.lazy)
    ]
    assert not bad, bad
    used = [i for i in _all_imports("runtime") if _under(i.module, "stlstm.models")]
    assert {i.file for i in used} == {TORCH_EAGER}, "the exception moved: update ARCHITECTURE.md"


def test_the_runtime_imports_no_training_side_library_at_module_level():
    bad = [
        i
        for i in _all_imports("runtime")
        if _under(i.module, *HEAVY) and not i.lazy and not i.typing_only
    ]
    assert not bad, bad


def test_the_edge_loop_does_not_import_its_bench_or_hil_harness():
    core = [
        i
        for i in _all_imports("runtime")
        if not i.file.startswith(("runtime/bench/", "runtime/hil/"))
    ]
    bad = [i for i in core if _under(i.module, "stlstm.runtime.bench", "stlstm.runtime.hil")]
    assert not bad, bad


def test_models_use_only_the_runtime_contract_preprocessing_data_and_errors():
    imports = _all_imports("models")
    assert not [i for i in imports if _under(i.module, "stlstm.export")]
    runtime = [i for i in imports if _under(i.module, "stlstm.runtime")]
    assert runtime, "models/ should share the runtime's contract and preprocessing"
    bad = [i for i in runtime if not _under(i.module, *MODELS_MAY_USE)]
    assert not bad, bad


def test_export_uses_the_edge_runtime_not_its_bench_or_hil():
    bad = [
        i
        for i in _all_imports("export")
        if _under(i.module, "stlstm.runtime.bench", "stlstm.runtime.hil")
    ]
    assert not bad, bad


def test_relative_imports_resolve_to_the_modules_they_name():
    writer = {i.module for i in _imports(ROOT / "runtime/log/writer.py")}
    assert "stlstm.runtime.core.errors" in writer and "stlstm.runtime.log.schema" in writer
    assert all(_source_file(m) for m in writer if m.startswith("stlstm."))


def test_the_shared_base_imports_nothing_else_of_the_project():
    bad = [
        i
        for i in _all_imports("runtime/core")
        if _under(i.module, "stlstm") and not _under(i.module, "stlstm.runtime.core")
    ]
    assert not bad, bad


def test_the_data_readers_use_only_the_shared_base():
    bad = [
        i
        for i in _all_imports("runtime/data")
        if _under(i.module, "stlstm")
        and not _under(i.module, "stlstm.runtime.core", "stlstm.runtime.data")
    ]
    assert not bad, bad


def test_every_project_import_names_a_file_that_exists():
    missing = [
        i
        for p in PACKAGES
        for i in _all_imports(p)
        if _under(i.module, "stlstm") and _source_file(i.module) is None
    ]
    assert not missing, missing


def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports when it runs (typing-only imports excluded)."""
    graph: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            graph[_module_name(path)] = {
                i.module
                for i in _imports(path)
                if not i.typing_only
                and _under(i.module, "stlstm")
                and i.module != _module_name(path)
            }
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import circle (a list of modules, first = last), or [] when there is none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        path.pop()
        return []

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return []


def test_the_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) == []


def test_there_are_no_import_circles():
    # a package's __init__ importing its own modules is not a circle of the modules
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in _graph().items()}
    assert _cycle(graph) == []


def test_runtime_holds_the_edge_loop_alone():
    direct = sorted(p.name for p in (ROOT / "runtime").glob("*.py") if p.name != "__init__.py")
    assert len(direct) <= MAX_EDGE_LOOP_MODULES, direct
