"""Dataset readers (numpy only), shared by training and the edge runtime.

Modules: ``base`` (Drive, ClipRef, DataError), ``synthetic`` (the procedural drive, the embedded
default), ``udacity`` (simulator driving_log.csv), ``udacity_ch2`` (Udacity challenge 2, the real
car), ``comma`` (comma.ai research HDF5, streamed),
``spec`` (data spec strings, e.g.
``synthetic:6000:0``, ``udacity:PATH``, ``udacity-ch2:PATH``, ``comma:PATH``, and load_drives),
Labels are in degrees,
positive = left; each Drive states its quantity (``stlstm.runtime.core.angle``).

Only the light, shared names are re-exported here; the readers import OpenCV / h5py and are
imported on use (``load_drives`` does it for you).
"""

from .base import ClipRef, DataError, Drive, label_convention
from .spec import DataSpec, load_drives, parse_data_spec

__all__ = [
    "ClipRef",
    "DataError",
    "DataSpec",
    "Drive",
    "label_convention",
    "load_drives",
    "parse_data_spec",
]
