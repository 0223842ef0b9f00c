"""stlstm.runtime.log: the MCAP run log, the way python-can's ``can/io`` is one package.

``writer`` (the recorder thread), ``reader`` (the one reader), ``recover`` (a log cut by a kill or
a full disk), ``schema`` (message schemas), ``can_topics`` (raw and decoded CAN channels),
``candump`` (export for can-utils), ``layout`` (the Foxglove/Lichtblick layout) and ``cli``
(``stlstm-log``).
"""
