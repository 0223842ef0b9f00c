"""stlstm.runtime.hil: the hardware-in-the-loop harness (``stlstm-hil``), not on the car's path.

``harness`` starts the real ``stlstm-run`` as a separate process on a real SocketCAN ``vcan0``,
listens with python-can, drives faults; ``checks`` judges the bus traffic and the run's log.
"""
