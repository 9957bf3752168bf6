"""ROS 1 bags (v2.0) and ROS 2 bags (a ``.db3`` file, or a bag folder with ``metadata.yaml``) read
directly through the rosbags library, as the same stream of messages an MCAP log gives.

Every message comes out as ROS 2 CDR with a ROS 2 (Humble) schema, so the MCAP source's decoders
and frame assembly read a bag unchanged: a ROS 2 bag's messages are CDR already; a ROS 1 message is
deserialized by rosbags and serialized again as CDR of the ROS 2 type of the same name (ROS 1's
header ``seq`` has no ROS 2 field and is dropped), except a ROS 1 PointCloud2, the bulk of a LiDAR
bag, which keeps its bytes (channel encoding ``ros1``) for the source's own parser of its layout.
A message rosbags cannot read (it fails on some real ROS 1 bags, e.g. ``assert size == count *
12``) is skipped and counted, not the whole log.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.records import Channel, Schema

from pipeline.errors import BadLogError
from pipeline.sources.mcap_records import LogMessage, ReadReport

log = logging.getLogger(__name__)
_ROS1_MAGIC, _SQLITE_MAGIC = b"#ROSBAG V2.0", b"SQLite format 3\x00"
_POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def bag_kind(path: Path) -> str | None:
    """"ros1" or "ros2" when ``path`` is a bag (by its content, not its name), else None."""
    if path.is_dir():
        return "ros2" if (path / "metadata.yaml").is_file() else None
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return None
    if head.startswith(_ROS1_MAGIC):
        return "ros1"
    if head.startswith(_SQLITE_MAGIC):
        return "ros2"
    if head.startswith(b"#ROSBAG"):
        raise BadLogError(f"{path}: a ROS 1 bag of version {head[9:12].decode(errors='replace')}, which rosbags "
                          "cannot read (it reads v2.0): rewrite it as v2.0 with ROS 1's rosbag tools (e.g. `rosbag fix`)")
    return None


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    target = path
    if path.suffix == ".db3" and (path.parent / "metadata.yaml").is_file():
        target = path.parent  # a bag folder's own file: rosbags opens the folder
    try:
        return AnyReader([target])
    except Exception as exc:  # rosbags' own errors: a bag it cannot index, a folder without its .db3
        raise BadLogError(f"{path}: rosbags cannot open this bag: {exc}") from exc


class BagMessageStream:
    """The messages of one bag in log-time order, as CDR; ``channels``, ``schemas``, ``counts``
    (per channel) and ``report`` as the MCAP stream has them."""

    def __init__(self, path: str | Path, kind: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path, self.kind = Path(path), kind
        self.report = ReadReport()
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.counts: dict[int, int] = {}
        self._ros2 = get_typestore(Stores.ROS2_HUMBLE)
        reader = _reader(self.path)
        try:
            reader.open()
        except Exception as exc:  # a damaged index or header: what rosbags says is the reason
            raise BadLogError(f"{self.path}: rosbags cannot read this bag: {exc}") from exc
        try:
            self.start_ns, self.end_ns = reader.start_time, reader.end_time
            for connection in reader.connections:
                known = connection.msgtype in self._ros2.fielddefs
                schema_id = len(self.schemas) + 1 if known else 0
                if known:
                    text, _ = self._ros2.generate_msgdef(connection.msgtype, ros_version=2)
                    self.schemas[schema_id] = Schema(id=schema_id, name=connection.msgtype, encoding="ros2msg",
                                                     data=text.encode())
                # A ROS 1 cloud stays as recorded: the source parses its layout without a copy (ros1_pointcloud2).
                encoding = "ros1" if kind == "ros1" and connection.msgtype == _POINTCLOUD2 else "cdr"
                self.channels[connection.id] = Channel(id=connection.id, schema_id=schema_id, topic=connection.topic,
                                                       message_encoding=encoding, metadata={})
                self.counts[connection.id] = connection.msgcount
        finally:
            reader.close()

    def __iter__(self) -> Iterator[LogMessage]:
        reader = _reader(self.path)
        with reader:
            for connection, stamp, raw in reader.messages():
                channel = self.channels[connection.id]
                schema = self.schemas.get(channel.schema_id)
                data = raw
                if self.kind == "ros1" and schema is not None and channel.message_encoding == "cdr":
                    try:
                        message = reader.deserialize(raw, connection.msgtype)
                        data = self._ros2.serialize_cdr(message, connection.msgtype)
                    except Exception as exc:  # rosbags' deserializer on a malformed message: skip it, count it
                        self.report.skipped_messages += 1
                        if self.report.skipped_messages == 1:
                            log.warning("%s: topic %s: rosbags cannot read a message at %d ns (%s: %s); such "
                                        "messages are skipped and counted", self.path, connection.topic, stamp,
                                        type(exc).__name__, exc)
                        continue
                self.report.messages += 1
                yield LogMessage(channel, schema, stamp, stamp, memoryview(data))
        if self.report.skipped_messages:
            log.warning("%s: %d messages rosbags could not read were skipped", self.path, self.report.skipped_messages)
