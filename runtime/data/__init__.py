"""Dataset readers (numpy only), shared by training and the edge runtime.

Modules: ``base`` (Drive, ClipRef, DataError), ``synthetic`` (the procedural drive, the embedded
default), ``udacity`` (simulator driving_log.csv), ``udacity_ch2`` (Udacity challenge 2, the real
car), ``comma`` (comma.ai research HDF5, streamed),
``clips`` (clip index, train/val split in time, read_clip), ``spec`` (data spec strings, e.g.
``synthetic:6000:0``, ``udacity:PATH``, ``udacity-ch2:PATH``, ``comma:PATH``, and load_drives),
``describe`` (``stlstm-data``: what a loader made of a data set). Labels are in degrees,
positive = left; each Drive states its quantity (``stlstm.runtime.angle``).

Only the light, shared names are re-exported here; the readers import OpenCV / h5py and are
imported on use (``load_drives`` does it for you).
"""

from stlstm.runtime.data.base import ClipRef, DataError, Drive, label_convention
from stlstm.runtime.data.clips import clip_refs, clip_targets, read_clip, split_train_val
from stlstm.runtime.data.spec import DataSpec, load_drives, parse_data_spec

__all__ = [
    "ClipRef",
    "DataError",
    "DataSpec",
    "Drive",
    "clip_refs",
    "clip_targets",
    "label_convention",
    "load_drives",
    "parse_data_spec",
    "read_clip",
    "split_train_val",
]
