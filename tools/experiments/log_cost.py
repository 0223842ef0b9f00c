"""What the log's building blocks cost, per frame, on this machine
(the measurements behind the log's design choices).

    .venv/bin/python tools/experiments/log_cost.py [--log RUN.mcap] [--json OUT.json]

1. The CHECKSUM's CRC-8/SAE-J1850: ``crccheck`` (what ``can_tx.crc8_j1850`` uses) against the
   bit loop it replaced, per 8-byte frame.
2. Writing the protobuf topics: our writer (channels registered once, ``Writer.add_message`` of
   pre-serialised bytes) against ``mcap-protobuf-support``'s ``Writer.write_message`` (schema and
   channel looked up per message); reading: our ``FromString`` per schema against its
   ``DecoderFactory``.
3. Chunk size: the messages of a real run log (``--log``, default: a fresh ``stlstm-run`` of 200
   synthetic frames) rewritten with chunks of 32 KiB .. 1 MiB: bytes, writer CPU per message and
   how many seconds of log a SIGKILL can take with it at the model's frame rate (one unfinished
   chunk, or the flush period if that comes first: ``LogConfig.flush_period_s``).

Timings are best-of-N medians on a shared machine: compare the ratios within one run; the
command prints the load (``os.getloadavg``) next to them.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from crccheck.crc import Crc8SaeJ1850
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_protobuf.writer import Writer as ProtobufWriter

from stlstm.runtime.core.config import LogConfig

FRAME = bytes([0x12, 0x34, 0x01, 0x05, 0x00, 0x00, 0x00, 0x00])


def crc8_bitloop(data: bytes) -> int:
    """The hand-written CRC-8/SAE-J1850 ``can_tx`` had before crccheck (the reference)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def per_call_us(fn: Callable[[], object], number: int, repeat: int = 7) -> float:
    """The median over ``repeat`` runs of ``number`` calls, in microseconds per call."""
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number)
    return statistics.median(runs) * 1e6


def crc_costs() -> dict[str, float]:
    assert Crc8SaeJ1850.calc(b"123456789") == crc8_bitloop(b"123456789") == 0x4B
    return {
        "crccheck_us": per_call_us(lambda: Crc8SaeJ1850.calc(FRAME), 20_000),
        "bitloop_us": per_call_us(lambda: crc8_bitloop(FRAME), 20_000),
    }


def writer_costs(n: int = 5000) -> dict[str, float]:
    msg = Log(level=Log.INFO, message="a frame-gap fault, the window restarted", name="stlstm")
    msg.timestamp.FromNanoseconds(1_700_000_000_000_000_000)

    def ours() -> None:
        w = Writer(io.BytesIO(), compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema(
            Log.DESCRIPTOR.full_name, "protobuf", build_file_descriptor_set(Log).SerializeToString()
        )
        cid = w.register_channel("/log", "protobuf", sid)
        for i in range(n):
            w.add_message(cid, log_time=i, data=msg.SerializeToString(), publish_time=i)
        w.finish()

    def helper() -> None:
        w = ProtobufWriter(io.BytesIO(), compression=CompressionType.ZSTD)
        for i in range(n):
            w.write_message("/log", msg, log_time=i, publish_time=i)
        w.finish()

    buf = io.BytesIO()
    w = ProtobufWriter(buf)
    for i in range(n):
        w.write_message("/log", msg, log_time=i, publish_time=i)
    w.finish()
    data = buf.getvalue()
    records = list(make_reader(io.BytesIO(data)).iter_messages())
    decode = DecoderFactory().decoder_for("protobuf", records[0][0])
    assert decode is not None

    def read_ours() -> None:
        for _, _, m in records:
            Log.FromString(m.data)

    def read_helper() -> None:
        for _, _, m in records:
            decode(m.data)

    return {
        "write_ours_us": per_call_us(ours, 1, 5) / n,
        "write_mcap_protobuf_us": per_call_us(helper, 1, 5) / n,
        "read_ours_us": per_call_us(read_ours, 1, 5) / n,
        "read_decoder_factory_us": per_call_us(read_helper, 1, 5) / n,
    }


def run_log(folder: Path) -> Path:
    from stlstm.runtime import cli

    path = folder / "run.mcap"
    rc = cli.main(
        [
            "--synthetic-frames",
            "200",
            "--fast",
            "--mcap",
            str(path),
            "--can-interface",
            "virtual",
            "--can-channel",
            "log-cost",
        ]
    )
    if rc != 0:
        raise SystemExit(f"log_cost: stlstm-run failed (exit {rc})")
    return path


def chunk_costs(log: Path, sizes: tuple[int, ...]) -> list[dict[str, float]]:
    with open(log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas, channels = summary.schemas, summary.channels
        messages = [m for _, _, m in reader.iter_messages(log_time_order=False)]
        model = {r.name: r.metadata for r in reader.iter_metadata()}.get("stlstm.model", {})
    rate_hz = float(model.get("stlstm.frame_rate_hz", "20"))
    command_id = next(c.id for c in channels.values() if c.topic == "/control/command")
    steps = sum(m.channel_id == command_id for m in messages)
    span_s = steps / rate_hz  # the log's length at the model's rate (a --fast run is shorter)
    flush_s = LogConfig().flush_period_s
    out = []
    for size in sizes:
        times, nbytes, chunks = [], 0, 0
        for _ in range(3):
            buf = io.BytesIO()
            t0 = time.process_time()
            w = Writer(buf, chunk_size=size, compression=CompressionType.ZSTD)
            w.start()
            for s in schemas.values():
                w.register_schema(s.name, s.encoding, s.data)
            for c in channels.values():
                w.register_channel(c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
            for m in messages:
                w.add_message(m.channel_id, m.log_time, m.data, m.publish_time, m.sequence)
            w.finish()
            times.append(time.process_time() - t0)
            nbytes = len(buf.getvalue())
            written = make_reader(io.BytesIO(buf.getvalue())).get_summary()
            assert written is not None
            chunks = len(written.chunk_indexes)
        per_chunk_s = span_s / max(chunks, 1)
        out.append(
            {
                "chunk_kib": size / 1024,
                "chunks": chunks,
                "mb": nbytes / 1e6,
                "rate_hz": rate_hz,
                "writer_us_per_message": statistics.median(times) / len(messages) * 1e6,
                "log_s_per_chunk": per_chunk_s,
                "kill_loses_s": min(per_chunk_s, flush_s),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="log_cost", description=__doc__.split("\n\n")[0])
    p.add_argument("--log", type=Path, help="a run log to rewrite (default: a fresh run)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)
    load = os.getloadavg()[0]
    report: dict[str, object] = {"load_1min": load}
    report["crc"] = crc = crc_costs()
    print(
        f"load {load:.1f}; CRC-8/SAE-J1850 per 8-byte frame: crccheck {crc['crccheck_us']:.1f} "
        f"us, the bit loop {crc['bitloop_us']:.1f} us "
        f"(x{crc['crccheck_us'] / crc['bitloop_us']:.2f})"
    )
    report["writer"] = wr = writer_costs()
    print(
        f"protobuf topic, per message: write ours {wr['write_ours_us']:.1f} us, "
        f"mcap-protobuf-support {wr['write_mcap_protobuf_us']:.1f} us "
        f"(x{wr['write_mcap_protobuf_us'] / wr['write_ours_us']:.2f}); read ours "
        f"{wr['read_ours_us']:.1f} us, DecoderFactory {wr['read_decoder_factory_us']:.1f} us "
        f"(x{wr['read_decoder_factory_us'] / wr['read_ours_us']:.2f})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or run_log(Path(tmp))
        report["chunks"] = rows = chunk_costs(
            log, (32 << 10, 64 << 10, 128 << 10, 256 << 10, 1 << 20)
        )
    print("| chunk | chunks | file MB | writer us/message | log s per chunk | a kill loses |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['chunk_kib']:.0f} KiB | {r['chunks']} | {r['mb']:.2f} | "
            f"{r['writer_us_per_message']:.1f} | {r['log_s_per_chunk']:.2f} | "
            f"<= {r['kill_loses_s']:.2f} s |"
        )
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
