"""The bus owner: a process of its own that alone holds the CAN bus (openpilot's panda).

``safety``: the pure state machine (freshness, continuity, rate, heartbeat, stop);
``wire``: the commands and reports on the local channel; ``process``: the owner itself
(``python -m stlstm.runtime.owner.process``: python-can, the DBC codec and ``safety``, nothing
else); ``link``: the model process's side, a drop-in for ``CanSender`` in ``run_loop``.
"""
