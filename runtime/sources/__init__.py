"""stlstm.runtime.sources: where frames come from.

``base`` (Frame, FrameSource, SourceError), ``files`` (video, image folder, recorded drives, the
latest-frame mailbox, ``open_source``), ``camera`` (a V4L2 camera) and ``v4l2`` (its ioctls).
"""
