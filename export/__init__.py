"""stlstm.export: checkpoint -> ONNX (torch and onnx; the runtime never imports it).

Modules: ``onnx_graph`` / ``onnx_export`` (the graphs, op by op), ``folding`` (BatchNorm folded),
``streaming`` (the head/tail split), ``metadata`` (the contract in ``metadata_props``),
``parity`` (torch vs onnxruntime), ``quantize`` (INT8), ``verify`` (the acceptance check),
``ortutil`` (sessions, latency) and ``cli`` (``stlstm-export``).
"""
