"""The log's times mean something: each CAN frame at its own send time, the images at their
capture time, the command at its decision's bus time, the status at its frame's send time --
all on one monotonic-to-epoch offset, so their spacing is exact."""

from __future__ import annotations

import json
from collections import defaultdict

from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from tests.log_fixtures import write_run_log


def test_publish_times(tmp_path):
    path = write_run_log(tmp_path, frames=12)
    by_topic: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            by_topic[channel.topic].append(message)
    raw = [(m, json.loads(m.data)) for m in by_topic["/can/tx"]]
    sent_at = {body["t_mono_ns"]: m.log_time for m, body in raw}  # monotonic -> epoch
    offsets = {m.log_time - body["t_mono_ns"] for m, body in raw}
    assert len(offsets) == 1  # one offset for the whole file
    (offset,) = offsets
    assert all(m.publish_time == m.log_time for m, _ in raw)
    commands = [(m, json.loads(m.data)) for m in by_topic["/control/command"]]
    assert len(commands) >= 12
    for m, body in commands:
        assert m.publish_time == body["t_mono_ns"] + offset  # the decision's bus time
        assert m.publish_time <= sent_at[body["sent_mono_ns"]] <= m.log_time  # then sent, logged
    status_sends = {
        m.log_time
        for m, body in raw
        if body["name"] == "STEERING_STATUS" and body["origin"] == "command"
    }  # a step's status (not the owner's own)
    assert {m.publish_time for m in by_topic["/status"]} == status_sends
    for m in by_topic["/model/input"]:
        image = RawImage.FromString(m.data)
        assert m.publish_time == image.timestamp.ToNanoseconds() < m.log_time  # capture time
    frames = [body for _, body in commands if body["kind"] == "frame"]
    stamps = sorted(
        RawImage.FromString(m.data).timestamp.ToNanoseconds() for m in by_topic["/model/input"]
    )
    captures = sorted(body["capture_ns"] + offset for body in frames)
    assert stamps == captures  # the images' times are the frames' capture times
