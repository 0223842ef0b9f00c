"""models/loader.py: streamed batches from DataLoader workers, sharded over ranks and workers
(every clip exactly once), per-worker file handles, bounded prefetch, stlstm-loader-bench."""

from __future__ import annotations

import json
import multiprocessing
import os
import time

import pytest
import torch
from torch.utils.data import DistributedSampler, get_worker_info

from stlstm.models.clips import clip_refs
from stlstm.models.dataset import ClipDataset
from stlstm.models.loader import LoaderError, clip_loader, main, measure_loader
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.data import comma
from stlstm.runtime.data.comma import load_comma
from tests.fixtures_data import write_comma_fixture

GEOM = FrameGeometry(16, 32)


class Tagged(ClipDataset):
    """Each batch also says which process built it and which camera files that process has
    open (the per-worker handles)."""

    def __getitems__(self, indices):
        clips, targets, idx = super().__getitems__(indices)
        info = get_worker_info()
        opened = [str(p) for p in comma.OPEN_CAMERA_FILES.open_paths()]
        return clips, targets, idx, (info.id if info else -1, os.getpid(), opened)


@pytest.fixture()
def comma_drives(tmp_path):
    for name in ("a", "b"):  # two recordings, two files
        write_comma_fixture(tmp_path, n_frames=23, name=name)
    return load_comma(tmp_path)


def test_ranks_and_workers_cover_every_clip_exactly_once(comma_drives):
    refs = clip_refs(comma_drives, 3)
    assert len(refs) == 42
    streamed = Tagged(comma_drives, refs, GEOM, 3, cache=False)
    cached = ClipDataset(comma_drives, refs, GEOM, 3)
    seen: list[int] = []
    batches = []
    parent = os.getpid()
    for rank in (0, 1):
        sampler: DistributedSampler[int] = DistributedSampler(
            streamed, num_replicas=2, rank=rank, shuffle=True, seed=7
        )
        sampler.set_epoch(3)
        by_worker: dict[int, list[int]] = {}
        for clips, targets, idx, (worker, pid, opened) in clip_loader(
            streamed, 4, sampler, workers=2
        ):
            assert worker in (0, 1) and pid != parent  # built in a worker process
            assert opened  # ...with that worker's own camera file handles
            by_worker.setdefault(worker, []).extend(idx.tolist())
            batches.append((clips, targets, idx))
        assert sorted(by_worker) == [0, 1]  # both workers read
        shard = [i for w in by_worker.values() for i in w]
        assert sorted(shard) == sorted(iter(sampler))  # the workers split the rank's share
        seen.extend(shard)
    assert sorted(seen) == list(range(len(refs)))  # every clip once over ranks and workers
    assert comma.OPEN_CAMERA_FILES.open_paths() == []  # the main process opened no camera file
    for clips, targets, idx in batches:  # the clips and labels the indices name
        ref_clips, ref_targets = cached.batch(idx.numpy())
        assert torch.equal(clips, ref_clips) and torch.equal(targets, ref_targets)


def test_epochs_shuffle_differently_and_reproducibly(comma_drives):
    ds = ClipDataset(comma_drives, clip_refs(comma_drives, 3), GEOM, 3, cache=False)

    def order(epoch: int) -> list[int]:
        sampler: DistributedSampler[int] = DistributedSampler(
            ds, num_replicas=1, rank=0, shuffle=True, seed=7
        )
        sampler.set_epoch(epoch)
        return [i for _, _, idx in clip_loader(ds, 5, sampler, workers=1) for i in idx.tolist()]

    assert order(0) == order(0) and order(0) != order(1)
    assert sorted(order(1)) == list(range(len(ds)))


class Counting(ClipDataset):
    """Counts the batches built, across worker processes (a shared counter)."""

    built = multiprocessing.get_context("fork").Value("i", 0)

    def __getitems__(self, indices):
        with self.built.get_lock():
            self.built.value += 1
        return super().__getitems__(indices)


def test_prefetch_is_bounded(comma_drives):
    ds = Counting(comma_drives, clip_refs(comma_drives, 3), GEOM, 3, cache=False)
    Counting.built.value = 0
    it = iter(clip_loader(ds, 1, workers=2, prefetch_batches=2))  # 42 batches of 1 clip
    next(it)
    time.sleep(2.0)  # time to run ahead, if they could
    # 2 workers x 2 batches waiting, plus the one handed out (and one being replaced).
    assert Counting.built.value <= 2 * 2 + 2
    del it


def test_bad_settings():
    with pytest.raises(LoaderError, match="--workers: expected >= 0"):
        clip_loader(ClipDataset([], [], GEOM, 3, cache=False), 4, workers=-1)
    with pytest.raises(LoaderError, match="--prefetch: expected >= 1"):
        clip_loader(ClipDataset([], [], GEOM, 3, cache=False), 4, workers=1, prefetch_batches=0)
    with pytest.raises(LoaderError, match="cache=False"):
        clip_loader(ClipDataset([], [], GEOM, 3), 4, workers=1)


def test_measure_loader(comma_drives):
    ds = ClipDataset(comma_drives, clip_refs(comma_drives, 3), GEOM, 3, cache=False)
    rate = measure_loader(ds, batch_size=4, workers=1, batches=4)
    assert rate.clips == 12 and rate.batches == 4  # the first batch is start-up, not counted
    assert rate.clips_per_s > 0 and rate.clips_per_s_per_worker == rate.clips_per_s


def test_loader_bench_cli(tmp_path, capsys):
    out = tmp_path / "rates.json"
    assert (
        main(
            [
                "--data",
                "synthetic:60:1",
                "--preset",
                "tiny",
                "--workers",
                "0,1",
                "--batch-size",
                "4",
                "--batches",
                "3",
                "--step",
                "--device",
                "cpu",
                "--threads",
                "1",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "| workers | clips/s | clips/s per worker |" in text and "training step" in text
    figures = json.loads(out.read_text())
    assert [r["workers"] for r in figures["loader"]] == [0, 1]
    assert all(r["clips_per_s"] > 0 for r in figures["loader"])
    assert figures["step"]["seconds_per_clip"] > 0 and figures["step"]["precision"] == "fp32"
    assert main(["--data", "synthetic:60:1", "--workers", "x"]) == 2
    assert "stlstm-loader-bench: error: --workers" in capsys.readouterr().err


FORK_AFTER_OPENCV_THREADS = """
import sys
import cv2, numpy as np
from stlstm.models.clips import clip_refs
from stlstm.models.dataset import ClipDataset
from stlstm.models.loader import clip_loader
from stlstm.runtime.core.preprocess import FrameGeometry
from stlstm.runtime.data.comma import load_comma

cv2.setNumThreads(2)
big = np.zeros((2000, 2000, 3), np.uint8)
for _ in range(5):  # OpenCV's thread pool now runs in this process
    cv2.resize(big, (1000, 1000))
drives = load_comma(sys.argv[1])
data = ClipDataset(drives, clip_refs(drives, 3), FrameGeometry(16, 32), 3, cache=False)
print(sum(len(idx) for _, _, idx in clip_loader(data, 4, workers=2)))
"""


def test_workers_start_after_opencv_ran_threads_in_the_parent(comma_drives, tmp_path):
    # a forked worker hung in cv2.setNumThreads when the parent had used OpenCV's thread pool
    import subprocess
    import sys

    folder = tmp_path  # comma_drives wrote its files here
    out = subprocess.run(
        [sys.executable, "-c", FORK_AFTER_OPENCV_THREADS, str(folder)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.strip().splitlines()[-1]) == 42
