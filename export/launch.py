"""``stlstm-export`` as installed: imported only when called, so that an edge install (no
``train`` extra) says in one line what it lacks (``stlstm.models.launch``)."""

from __future__ import annotations

from ..models.launch import Main, launch


def main(argv: list[str] | None = None) -> int:
    def load() -> Main:
        from .cli import main as export_main

        return export_main

    return launch("stlstm-export", load, argv)
