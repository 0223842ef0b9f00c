"""stlstm.models: the training side (torch): the paper's ST-LSTM, the Hotz CNN and PilotNet.

Modules: ``stlstm`` / ``convlstm`` / ``hotz`` / ``pilotnet`` (the models), ``registry`` (model and
preset names), ``checkpoint`` (weights with a JSON header), ``dataset`` (clips as tensors),
``metrics`` and ``plots``, and the commands ``train`` (``stlstm-train``), ``evaluate``
(``stlstm-eval``) and ``summary`` (``stlstm-models``). Import them by their full names.
"""
