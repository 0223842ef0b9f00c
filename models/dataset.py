"""A torch Dataset of clips: ClipRefs read through ``read_clip``, preprocessed to a model's size.

Every frame goes through ``stlstm.runtime.core.preprocess.preprocess_frame``, the function the edge
runtime uses, so training and inference see the same pixels. Two ways to hold frames:

- ``cache=True`` (small sets, no loader workers): preprocessed frames are cached in memory per
  drive (a lazily filled ``(n_frames, h, w, 3)`` uint8 array), each native frame is read and
  preprocessed once, and epochs after the first cost no decoding or rendering.
  ``cache_bytes`` says what that costs before anything is read.
- ``cache=False`` (sets larger than memory): nothing is kept; every clip is read from its files
  when asked for, which is what DataLoader workers do (``stlstm.models.loader``): each worker
  holds its own file handles (the readers reopen after a fork) and reads only the frames of the
  clips it is given.

Items are ``(clip, target)``: clip ``(clip_len, h, w, 3)`` uint8 (the model's NTHWC layout
without N), target ``(1,)`` float32 degrees. ``batch(indices)`` builds a whole batch at once;
``__getitems__`` (what a DataLoader calls for a batch of indices) returns ``(clips, targets,
indices)``, the indices as an int64 tensor, so a sharded evaluation can put predictions back in
dataset order.

A dataset's ``clip_len`` may be shorter than the one the refs were built with: a 1-frame model
evaluated on 3-frame refs sees each clip's last frame, so every model has the same targets.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..runtime.core.preprocess import FrameError, FrameGeometry, preprocess_frame
from ..runtime.data.base import ClipRef, DataError, Drive
from .clips import read_clip

# Every model trains and is evaluated on the targets of clips of this many frames (the ST-LSTM's
# window), so the models' validation sets, and stlstm-eval's rows, are the same clips.
TARGET_CLIP_LEN = 3
CACHE_MEMORY_SHARE = 0.5  # the in-memory frame caches may take this share of the free memory


class ClipDataset(Dataset):
    """Clips ``refs`` of ``drives`` at ``geometry``'s size, ``clip_len`` frames each.

    Raises DataError for a ref outside its drive or a non-finite label (naming drive and row);
    reading a frame raises DataError for a missing, corrupt or wrongly sized image.
    """

    def __init__(
        self,
        drives: Sequence[Drive],
        refs: Sequence[ClipRef],
        geometry: FrameGeometry,
        clip_len: int,
        cache: bool = True,
    ):
        if clip_len < 1:
            raise DataError(f"clip_len: expected an integer >= 1, found {clip_len}")
        self.drives = list(drives)
        self.refs = list(refs)
        self.geometry = geometry
        self.clip_len = clip_len
        self.cache = cache
        for ref in self.refs:
            self._check_ref(ref)
        self.targets_deg = np.array(
            [self.drives[r.drive].steering_deg[r.end] for r in self.refs], dtype=np.float32
        )
        self._frames: list[np.ndarray | None] = [None] * len(self.drives)
        self._cached: list[np.ndarray | None] = [None] * len(self.drives)

    def _check_ref(self, ref: ClipRef) -> None:
        if not 0 <= ref.drive < len(self.drives):
            raise DataError(f"clip {ref}: drive {ref.drive} not in [0, {len(self.drives)})")
        drive = self.drives[ref.drive]
        if ref.end - self.clip_len + 1 < 0 or ref.end >= len(drive):
            raise DataError(
                f"{drive.source or drive.name}: clip ending at row {ref.end} "
                f"(len {self.clip_len}) outside [0, {len(drive)})"
            )
        label = float(drive.steering_deg[ref.end])
        if not np.isfinite(label):
            raise DataError(
                f"{drive.source or drive.name}: row {ref.end}: steering label is {label}, "
                "expected a finite angle in degrees"
            )

    def __len__(self) -> int:
        return len(self.refs)

    def _read(self, drive: int, index: int, out: np.ndarray) -> None:
        native = read_clip(self.drives, ClipRef(drive, index), 1)[0]
        try:
            preprocess_frame(native, self.geometry, out=out)
        except FrameError as e:
            d = self.drives[drive]
            raise DataError(f"{d.source or d.name}: frame {index}: {e}") from None

    def frame(self, drive: int, index: int) -> np.ndarray:
        """Preprocessed frame ``index`` of drive ``drive``: (h, w, 3) uint8 (cached with
        ``cache``)."""
        if not self.cache:
            g = self.geometry
            out = np.empty((g.height_px, g.width_px, 3), np.uint8)
            self._read(drive, index, out)
            return out
        cached = self._cached[drive]
        if cached is None:
            n = len(self.drives[drive])
            g = self.geometry
            # np.zeros is allocated lazily by the OS: untouched frames cost no memory.
            self._frames[drive] = np.zeros((n, g.height_px, g.width_px, 3), np.uint8)
            self._cached[drive] = cached = np.zeros(n, bool)
        frames = self._frames[drive]
        assert frames is not None
        if not cached[index]:
            self._read(drive, index, frames[index])
            cached[index] = True
        return frames[index]

    def clip(self, k: int) -> np.ndarray:
        """Clip ``k``: (clip_len, h, w, 3) uint8, oldest frame first."""
        ref = self.refs[k]
        start = ref.end - self.clip_len + 1
        if not self.cache:
            return np.stack([self.frame(ref.drive, i) for i in range(start, ref.end + 1)])
        for i in range(start, ref.end + 1):
            self.frame(ref.drive, i)
        frames = self._frames[ref.drive]
        assert frames is not None
        return frames[start : ref.end + 1]

    def __getitem__(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        clip = torch.from_numpy(np.ascontiguousarray(self.clip(k)))
        return clip, torch.tensor([self.targets_deg[k]], dtype=torch.float32)

    def batch(self, indices: Sequence[int] | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Clips and targets of ``indices``: (B, clip_len, h, w, 3) uint8, (B, 1) float32 deg."""
        idx = np.asarray(indices, dtype=np.int64)
        clips = np.stack([self.clip(int(k)) for k in idx])
        targets = self.targets_deg[idx].reshape(-1, 1)
        return torch.from_numpy(clips), torch.from_numpy(np.ascontiguousarray(targets))

    def __getitems__(
        self, indices: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A DataLoader batch: ``batch(indices)`` and the indices (int64)."""
        clips, targets = self.batch(indices)
        return clips, targets, torch.as_tensor(np.asarray(indices, dtype=np.int64))

    def warm(
        self, progress: Callable[[int], object] | None = None, indices: Sequence[int] | None = None
    ) -> None:
        """Read and preprocess every frame the clips (``indices``, default all) need, each once,
        in time order. ``progress(n)`` is called after each clip (for a progress bar). A no-op
        without ``cache``."""
        if not self.cache:
            return
        for k in range(len(self.refs)) if indices is None else indices:
            self.clip(int(k))
            if progress is not None:
                progress(1)

    def frames_needed(self) -> int:
        """How many distinct native frames the clips cover."""
        used = [np.zeros(len(d), bool) for d in self.drives]
        for r in self.refs:
            used[r.drive][r.end - self.clip_len + 1 : r.end + 1] = True
        return int(sum(u.sum() for u in used))

    def cache_bytes(self) -> int:
        """Memory the cache holds once every clip was read (0 without ``cache``)."""
        g = self.geometry
        return self.frames_needed() * g.height_px * g.width_px * 3 if self.cache else 0

    def cached_frames(self) -> int:
        return int(sum(c.sum() for c in self._cached if c is not None))


def available_memory_bytes() -> int:
    """MemAvailable of /proc/meminfo (the free pages where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_cache_fits(datasets: Sequence[ClipDataset], processes: int, available_bytes: int) -> None:
    """Raises DataError when the frame caches of ``datasets``, held by each of ``processes``
    processes on this machine, would take more than CACHE_MEMORY_SHARE of ``available_bytes``
    (then the frames must be streamed: loader workers)."""
    need = sum(d.cache_bytes() for d in datasets) * processes
    if need > CACHE_MEMORY_SHARE * available_bytes:
        raise DataError(
            f"caching the preprocessed frames in memory would take {need / 1e9:.1f} GB on this "
            f"machine ({processes} process(es)), more than {CACHE_MEMORY_SHARE:.0%} of the "
            f"{available_bytes / 1e9:.1f} GB available: pass --workers N to stream them from "
            "the files"
        )
