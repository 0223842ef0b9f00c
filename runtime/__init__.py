"""stlstm.runtime: the edge runtime (onnxruntime, OpenCV, python-can, cantools, mcap; no torch).

Kept light on purpose: importing the package imports nothing heavy. Import the stages by their
full names, e.g. ``from stlstm.runtime.loop import run_loop``; ``stlstm-run`` is
``stlstm.runtime.cli:main`` and ``stlstm-replay`` is ``stlstm.runtime.replay:main``.
"""
