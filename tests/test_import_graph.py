"""Dependencies point one way (ARCHITECTURE.md): the import graph of runtime/, export/ and models/,
read from their source (no import, so it runs without torch).

- ``stlstm.runtime`` (the edge loop) imports neither ``stlstm.models`` nor ``stlstm.export``, nor
  its own bench or HIL harness; it imports no torch and no onnx at module level.
- the one exception: the bench's torch-eager way (``runtime/bench/torch_eager.py``) imports
  ``stlstm.models`` and torch inside its functions, lazily.
- ``stlstm.models`` uses the runtime's contract, preprocessing, data and errors only, never
  ``stlstm.export``; ``stlstm.export`` uses the models and the edge runtime (not its bench/HIL).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_EAGER = "runtime/bench/torch_eager.py"  # the one documented exception
HEAVY = ("torch", "onnx", "onnxscript", "matplotlib", "tqdm")  # training / export side only
# cliargs and config: every command's one-line flag errors and the one list of numeric ranges
MODELS_MAY_USE = ("stlstm.runtime.core.contract", "stlstm.runtime.core.preprocess", "stlstm.runtime.data",
                  "stlstm.runtime.core.errors", "stlstm.runtime.core.angle", "stlstm.runtime.core.cliargs",
                  "stlstm.runtime.core.config")


@dataclass(frozen=True)
class Import:
    file: str  # repository path
    module: str  # the imported module, absolute
    lazy: bool  # inside a function (runs only when called)
    typing_only: bool  # under ``if TYPE_CHECKING:`` (never runs)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(path: Path) -> list[Import]:
    rel = str(path.relative_to(ROOT))
    out: list[Import] = []

    def visit(node: ast.AST, lazy: bool, typing_only: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend(Import(rel, a.name, lazy, typing_only) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                out.append(Import(rel, child.module, lazy, typing_only))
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
    bad = [i for i in _all_imports("runtime") if not i.typing_only
           and _under(i.module, "stlstm.models", "stlstm.export")
           and not (i.file == TORCH_EAGER and i.lazy)]
    assert not bad, bad
    used = [i for i in _all_imports("runtime") if _under(i.module, "stlstm.models")]
    assert {i.file for i in used} == {TORCH_EAGER}, "the exception moved: update ARCHITECTURE.md"


def test_the_runtime_imports_no_training_side_library_at_module_level():
    bad = [i for i in _all_imports("runtime")
           if _under(i.module, *HEAVY) and not i.lazy and not i.typing_only]
    assert not bad, bad


def test_the_edge_loop_does_not_import_its_bench_or_hil_harness():
    core = [i for i in _all_imports("runtime")
            if not i.file.startswith(("runtime/bench/", "runtime/hil/"))]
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
    bad = [i for i in _all_imports("export")
           if _under(i.module, "stlstm.runtime.bench", "stlstm.runtime.hil")]
    assert not bad, bad
