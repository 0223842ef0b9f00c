"""stlstm.runtime.core: the shared base that training and export import too.

``errors`` (the one exception base and exit statuses), ``angle`` (the bus's one meaning of the
steering angle), ``config`` (typed, frozen run configuration and its ranges), ``contract`` (what
a model file promises), ``preprocess`` (frames exactly as the car sees them) and ``cliargs`` (the
commands' shared flags). Nothing here imports the edge loop, torch or onnx.
"""
