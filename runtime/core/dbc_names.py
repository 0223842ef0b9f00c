"""The names of the steering DBC's messages and signals (``runtime/steering.dbc``), written once.

Every module that encodes, decodes, checks or plots a steering frame names its signals through
these constants, so that a DBC with other names is changed in one place and a typo is an
``ImportError``, not a ``KeyError`` in the middle of a run. ``stlstm.runtime.can_tx`` checks a
DBC given with ``--dbc`` against them (``NEEDED_SIGNALS``).
"""

from __future__ import annotations

COMMAND_MESSAGE = "STEERING_CMD"
STATUS_MESSAGE = "STEERING_STATUS"

# STEERING_CMD
ANGLE_SIGNAL = "STEER_ANGLE_CMD"  # the commanded angle (the DBC states its quantity and sign)
ACTIVE_SIGNAL = "STEER_ACTIVE"  # 1: command the angle; 0: inactive
# both messages
COUNTER_SIGNAL = "COUNTER"
CHECKSUM_SIGNAL = "CHECKSUM"
# STEERING_STATUS
STATE_SIGNAL = "STATE"  # the safety envelope's state
FAULTS_SIGNAL = "FAULTS"  # fault bits 0..7
FAULTS_EXT_SIGNAL = "FAULTS_EXT"  # fault bits 8..15
LATENCY_SIGNAL = "LATENCY_MS"
DROPPED_SIGNAL = "DROPPED_FRAMES"
