"""The one reader: any protobuf schema a file carries is decoded (mcap_protobuf's factory),
not only the ones the recorder writes."""

from __future__ import annotations

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import Writer
from mcap_protobuf.schema import build_file_descriptor_set

from stlstm.runtime.log.reader import read_log
from tests.log_fixtures import write_run_log


def test_a_protobuf_schema_the_recorder_never_writes_is_decoded(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        for topic, msg in (
            ("/tf", FrameTransform(parent_frame_id="map", child_frame_id="car")),
            ("/stamp", Timestamp(seconds=12, nanos=34)),
        ):
            fds = build_file_descriptor_set(type(msg)).SerializeToString()
            sid = writer.register_schema(msg.DESCRIPTOR.full_name, "protobuf", fds)
            cid = writer.register_channel(topic, "protobuf", sid)
            writer.add_message(cid, log_time=1, data=msg.SerializeToString(), publish_time=1)
        writer.finish()
    log = read_log(path)
    (tf,) = log.topic("/tf")
    assert tf.parent_frame_id == "map" and tf.child_frame_id == "car"
    assert tf.DESCRIPTOR.full_name == "foxglove.FrameTransform"
    (stamp,) = log.topic("/stamp")
    assert (stamp.seconds, stamp.nanos) == (12, 34)


def test_the_run_logs_protobuf_topics_decode_from_their_own_schemas(tmp_path):
    log = read_log(write_run_log(tmp_path, frames=4))
    image = log.topic("/camera/image")[0]
    assert image.DESCRIPTOR.full_name == "foxglove.CompressedImage" and image.format == "jpeg"
    assert log.topic("/model/input")[0].encoding in ("rgb8", "bgr8")
