"""The torch side's commands as installed: ``stlstm-train``, ``-eval``, ``-models``,
``-loader-bench`` (and, through ``stlstm.export.launch``, ``stlstm-export``).

An edge install (``pip install .``, no ``train`` extra) installs these commands too: one
distribution cannot make a console script depend on an extra. Each entry point imports its
command only when called, so that a missing training-side library (torch, onnx, ...) is one line
naming it and the install that brings it, not a ``ModuleNotFoundError`` traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from ..runtime.core.errors import EXIT_FAILURE

Main = Callable[[list[str] | None], int]
# The top-level modules the ``train`` extra brings (pyproject.toml) and the torch side imports.
TRAIN_EXTRA_MODULES = frozenset({"torch", "onnx", "onnxscript", "matplotlib", "tqdm"})
TRAIN_INSTALL = "pip install 'stlstm[train]' (torch==2.13.0, onnx, matplotlib, tqdm)"


def launch(prog: str, load: Callable[[], Main], argv: list[str] | None = None) -> int:
    """Import the command (``load``) and run it; a training-side library missing is one line
    (exit status 1). The command's ``main`` is itself run by ``cliargs.entry_point``."""
    try:
        main = load()
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if top not in TRAIN_EXTRA_MODULES:
            raise
        print(
            f"{prog}: error: needs {top}, which this install lacks (the edge runtime installs "
            f"without the train extra); install it: {TRAIN_INSTALL}",
            file=sys.stderr,
        )
        return EXIT_FAILURE  # it cannot start: the policy's 1 (stlstm.runtime.core.errors)
    return main(argv)


def train(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .train import main as train_main

        return train_main

    return launch("stlstm-train", load, argv)


def evaluate(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .evaluate import main as evaluate_main

        return evaluate_main

    return launch("stlstm-eval", load, argv)


def summary(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .summary import main as summary_main

        return summary_main

    return launch("stlstm-models", load, argv)


def loader_bench(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .loader import main as loader_main

        return loader_main

    return launch("stlstm-loader-bench", load, argv)


def data(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .describe import main as describe_main

        return describe_main

    return launch("stlstm-data", load, argv)
