"""Broken recordings: clear errors that say where and what to do, and every readable message kept."""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.data_stream import ReadDataStream
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from pipeline.ros2.pointcloud2 import encode_pointcloud2
from pipeline.ros2.schemas import msgdef

from pipeline.errors import BadLogError
from pipeline.sources import open_source
from pipeline.sources.config import SourceConfig
from pipeline.sources.inspect import inspect_log
from pipeline.sources.mcap_records import McapMessageStream
from pipeline.sources.mcap_source import McapSource
from pipeline.sources.roles import Role
from tests.conftest import T0, cloud_points


def chunk_layout(path: Path) -> list[tuple[int, int, int]]:
    """(start offset, end offset, message count) of every chunk, read with the mcap library."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        layout = []
        for index in summary.chunk_indexes:
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            layout.append((index.chunk_start_offset, index.chunk_start_offset + index.chunk_length, count))
    return layout


def cut(path: Path, size: int) -> Path:
    out = path.with_name(f"cut-{size}.mcap")
    out.write_bytes(path.read_bytes()[:size])
    return out


def test_missing_file_directory_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(BadLogError, match="no such file; check the path"):
        McapMessageStream(tmp_path / "nope.mcap")
    with pytest.raises(BadLogError, match="is a directory; give the .mcap file inside it"):
        McapMessageStream(tmp_path)
    empty = tmp_path / "empty.mcap"
    empty.touch()
    with pytest.raises(BadLogError, match=r"the file is empty \(0 bytes\)"):
        McapMessageStream(empty)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("these are not the bytes you are looking for\n")
    with pytest.raises(BadLogError, match=r"notes.mcap: not a log slamkit reads .*ROS 1 bag"):
        McapMessageStream(text)
    bag = tmp_path / "old.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(BadLogError, match="old.bag: rosbags cannot read this bag"):
        open_source(bag, SourceConfig())
    bag.write_bytes(b"#ROSBAG V1.2\n" + bytes(100))
    with pytest.raises(BadLogError, match="a ROS 1 bag of version 1.2"):
        open_source(bag, SourceConfig())


@pytest.mark.parametrize("fraction", [0.3, 0.77, 0.999])
def test_truncated_log_yields_every_complete_message(
    make_log: Callable[..., Path], fraction: float, caplog: pytest.LogCaptureFixture
) -> None:
    full = make_log(frames=10, points=2000, chunk_size=16 * 1024)
    layout = chunk_layout(full)
    assert len(layout) > 5
    size = int(full.stat().st_size * fraction)
    expected = sum(count for _, end, count in layout if end <= size)
    truncated = cut(full, size)
    caplog.set_level(logging.WARNING)
    stream = McapMessageStream(truncated)
    messages = list(stream)
    assert len(messages) == expected
    assert stream.report.truncated_at is not None and stream.report.truncated_at <= size
    assert f"read {expected} complete messages; stopped at byte {stream.report.truncated_at}" in caplog.text
    assert all(a.log_time <= b.log_time for a, b in zip(messages, messages[1:]))


def test_truncated_log_still_gives_frames_and_info(make_log: Callable[..., Path]) -> None:
    full = make_log(frames=10, points=2000, chunk_size=16 * 1024)
    truncated = cut(full, full.stat().st_size // 2)
    info = inspect_log(truncated)
    assert not info.indexed
    assert info.warnings and info.warnings[0].startswith("truncated log: read ")
    assert {t.topic for t in info.topics} >= {"/lidar/points", "/imu"}
    frames = list(McapSource(truncated, SourceConfig()))
    assert 0 < len(frames) < 10


def test_log_cut_in_an_unchunked_message(tmp_path: Path) -> None:
    path = tmp_path / "unchunked.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, use_chunking=False)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", msgdef("sensor_msgs/PointCloud2").encode())
        channel = writer.register_channel("/points", "cdr", schema)
        name = "sensor_msgs/msg/PointCloud2"
        encode = serialize_dynamic(name, msgdef("sensor_msgs/PointCloud2"))[name]
        for k in range(5):
            stamp = T0 + k * 100_000_000
            message = encode_pointcloud2(cloud_points(500, seed=k), stamp, "lidar")
            writer.add_message(channel, log_time=stamp, publish_time=stamp, data=encode(message))
        writer.finish()
    size = path.stat().st_size - 12_000  # inside the last message record (500 points of 24 bytes)
    stream = McapMessageStream(cut(path, size))
    messages = list(stream)
    assert len(messages) == 4 and stream.report.truncated_at is not None
    assert "needs" in stream.report.truncation_reason


def corrupt_second_chunk(path: Path) -> tuple[Path, int]:
    """Flip bytes in the middle of the second chunk's records; return the file and the chunk offset."""
    start, end, _ = chunk_layout(path)[1]
    data = bytearray(path.read_bytes())
    middle = (start + end) // 2
    data[middle : middle + 8] = bytes(b ^ 0xFF for b in data[middle : middle + 8])
    out = path.with_name("corrupt.mcap")
    out.write_bytes(bytes(data))
    return out, start


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4])
def test_corrupt_chunk_names_its_byte_offset(make_log: Callable[..., Path], compression: CompressionType) -> None:
    full = make_log(frames=6, points=1500, chunk_size=16 * 1024, compression=compression)
    corrupt, offset = corrupt_second_chunk(full)
    with pytest.raises(BadLogError, match=rf"corrupt chunk at byte offset {offset}: .*pass --skip-corrupt"):
        list(McapMessageStream(corrupt))


def test_crc_mismatch_is_reported_as_such(make_log: Callable[..., Path]) -> None:
    full = make_log(frames=6, points=1500, chunk_size=16 * 1024, compression=CompressionType.NONE)
    corrupt, offset = corrupt_second_chunk(full)
    with pytest.raises(BadLogError, match=rf"byte offset {offset}: CRC mismatch \(stored 0x[0-9a-f]{{8}}, computed"):
        list(McapMessageStream(corrupt))


def test_skip_corrupt_skips_and_counts_the_chunk(make_log: Callable[..., Path]) -> None:
    full = make_log(frames=6, points=1500, chunk_size=16 * 1024)
    layout = chunk_layout(full)
    corrupt, offset = corrupt_second_chunk(full)
    stream = McapMessageStream(corrupt, skip_corrupt=True)
    messages = list(stream)
    assert len(messages) == sum(c for _, _, c in layout) - layout[1][2]
    assert [o for o, _ in stream.report.skipped_chunks] == [offset]
    frames = list(McapSource(corrupt, SourceConfig(skip_corrupt=True)))
    assert 0 < len(frames) <= 6


def test_garbage_record_header_in_a_complete_file(make_log: Callable[..., Path]) -> None:
    full = make_log(frames=3, points=500, chunk_size=16 * 1024)
    start = chunk_layout(full)[1][0]
    data = bytearray(full.read_bytes())
    data[start + 1 : start + 9] = (2**62).to_bytes(8, "little")  # an impossible record length
    bad = full.with_name("garbage.mcap")
    bad.write_bytes(bytes(data))
    with pytest.raises(BadLogError, match=rf"corrupt record header at byte offset {start}"):
        list(McapMessageStream(bad))


def test_unknown_message_types_are_listed_and_skipped(
    make_log: Callable[..., Path], caplog: pytest.LogCaptureFixture
) -> None:
    def add_unknown(w) -> None:
        schema = w._writer.register_msgdef("my_robot/msg/Gizmo", "float64 spin\n")
        w._writer.write_message("/gizmo", schema, {"spin": 1.0}, log_time=T0, publish_time=T0)

    path = make_log(extra=add_unknown)
    info = inspect_log(path)
    assert {t.topic: t.role for t in info.topics}["/gizmo"] == Role.UNSUPPORTED.value
    caplog.set_level(logging.WARNING)
    source = McapSource(path, SourceConfig())
    assert source.stats.unsupported_topics == ["/gizmo"]
    assert len(list(source)) == 5
    assert "skipping topics of unsupported types: /gizmo" in caplog.text


def test_undecodable_message_names_topic_and_index(tmp_path: Path, make_log: Callable[..., Path]) -> None:
    def add_broken(w) -> None:
        schema = w._writer.register_msgdef("sensor_msgs/msg/PointCloud2", "uint32 height\n")
        channel = w._writer._writer.register_channel("/lidar/points", "cdr", schema.id)
        w._writer._writer.add_message(channel, log_time=T0 + 1, publish_time=T0 + 1, sequence=0, data=b"\x00\x01")

    path = make_log(extra=add_broken)
    with pytest.raises(BadLogError, match=r"topic /lidar/points, message \d+ \(log time \d+ ns\): cannot decode"):
        list(McapSource(path, SourceConfig()))
    source = McapSource(path, SourceConfig(skip_corrupt=True))
    assert len(list(source)) == 5 and source.stats.undecodable_messages == 1


def test_copy_of_a_good_log_reads_cleanly(make_log: Callable[..., Path], tmp_path: Path) -> None:
    full = make_log()
    copy = tmp_path / "copy.mcap"
    shutil.copy(full, copy)
    stream = McapMessageStream(copy)
    assert len(list(stream)) > 0 and stream.report.truncated_at is None and not stream.report.skipped_chunks


def test_a_record_cut_short_inside_a_chunk_is_a_corrupt_chunk(make_log: Callable[..., Path]) -> None:
    """Fuzz case 4224 of 10,000: a channel record whose length leaves its fields unread made the
    mcap library raise EndOfFile, a bare internal error (exit 70)."""
    import struct

    full = make_log(compression=CompressionType.NONE)
    data = bytearray(full.read_bytes())
    start = chunk_layout(full)[0][0]
    pos = start + 9 + 8 + 8 + 8 + 4 + 4 + 8  # the chunk's record header, times, sizes, CRC, no compression name
    while data[pos] != 0x04:  # the first channel record
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    struct.pack_into("<Q", data, pos + 1, 10)  # its ids and the topic's length, not the topic
    cut_short = full.with_name("cut-short.mcap")
    cut_short.write_bytes(bytes(data))
    with pytest.raises(BadLogError, match=rf"corrupt chunk at byte offset {start}: a record in it ends early"):
        list(McapMessageStream(cut_short, validate_crcs=False))
