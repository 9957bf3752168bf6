"""The MCAP log source: streams SensorFrames, one per primary sensor message, in log-time order.

Each frame carries the IMU and wheel-odometry samples since the previous frame, the sensor's
extrinsics from TF, the ground-truth pose interpolated at its stamp, and for a camera the paired
depth image and intrinsics. Samples stamped up to a frame may be logged slightly after it, so a
frame is completed once the log has moved ``sync_window_s`` past its stamp.
"""

from __future__ import annotations

import bisect
import logging
import struct
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from pipeline.errors import BadConfigError, BadDataError, BadLogError
from pipeline.geometry import interpolate_pose
from pipeline.ros2.convert import CONVERTERS, POSE_CONVERTERS, normalize_schema_name, stamp_ns
from pipeline.ros2.pointcloud2 import decode_pointcloud2, parse_pointcloud2_cdr, parse_pointcloud2_ros1
from pipeline.sources.bag_records import BagMessageStream, bag_kind
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_records import LogMessage, McapMessageStream, ReadReport, read_summary
from pipeline.sources.rectify import StereoRectifier
from pipeline.sources.roles import PRIMARY_ROLES, Role, role_of
from pipeline.sources.tf_buffer import TransformBuffer
from pipeline.types import (
    CameraInfo,
    Image,
    ImuSample,
    LaserScan,
    PointCloud,
    PoseStamped,
    SensorFrame,
    SensorKind,
    WheelOdometry,
)

log = logging.getLogger(__name__)

_KIND_OF_ROLE = {Role.LIDAR: SensorKind.LIDAR, Role.SCAN: SensorKind.SCAN, Role.CAMERA: SensorKind.CAMERA}
_MAX_GT_GAP_NS = 1_000_000_000  # ground truth is interpolated only between samples this close
_FIRST_FRAME_HISTORY_NS = 1_000_000_000  # the first frame gets the samples of this last second


@dataclass(frozen=True)
class TopicInfo:
    """A topic of the log: its type, encoding, role and (when the summary says) message count."""

    topic: str
    schema_name: str
    message_encoding: str
    role: Role
    message_count: int = 0


@dataclass
class SourceStats:
    """What the source met while reading: counts of everything it dropped, and why."""

    messages: int = 0
    frames: int = 0
    dropped_invalid_points: int = 0
    empty_frames_skipped: int = 0
    out_of_order_frames_skipped: int = 0
    late_samples_dropped: int = 0
    implausible_imu_samples: int = 0
    undecodable_messages: int = 0
    frames_without_extrinsics: int = 0
    unsupported_topics: list[str] = field(default_factory=list)
    read: ReadReport = field(default_factory=ReadReport)


def discover_topics(path: Path, config: SourceConfig) -> dict[str, TopicInfo]:
    """Every topic of the log, from its summary, or by one pass over a log without one."""
    summary = read_summary(path)
    if summary is not None and summary.channels:
        indexed = dict(summary.statistics.channel_message_counts) if summary.statistics is not None else {}
        return topics_from_records(summary.channels, summary.schemas, indexed, config.ground_truth_topic)
    stream = McapMessageStream(path, skip_corrupt=True, validate_crcs=False, warn=False)
    counts: dict[int, int] = {}
    for message in stream:
        counts[message.channel.id] = counts.get(message.channel.id, 0) + 1
    return topics_from_records(stream.channels, stream.schemas, counts, config.ground_truth_topic)


def topics_from_records(
    channels: dict[int, Channel], schemas: dict[int, Schema], counts: dict[int, int], ground_truth_topic: str
) -> dict[str, TopicInfo]:
    """TopicInfo per topic from the channel and schema records and per-channel message counts."""
    topics: dict[str, TopicInfo] = {}
    for channel in sorted(channels.values(), key=lambda c: c.topic):
        schema = schemas.get(channel.schema_id)
        name = normalize_schema_name(schema.name) if schema is not None else "(no schema)"
        role = role_of(channel.topic, name, channel.message_encoding, ground_truth_topic)
        count = counts.get(channel.id, 0)
        if channel.topic in topics:  # one topic over several channels
            count += topics[channel.topic].message_count or 0
        topics[channel.topic] = TopicInfo(channel.topic, name, channel.message_encoding, role, count)
    return topics


def _pick(
    topics: dict[str, TopicInfo], roles: tuple[Role, ...], chosen: str | None, what: str, key: str, warn: bool = True,
    near: str | None = None,
) -> str | None:
    """The configured topic (checked) or the only topic of those roles (preferring those beside the
    topic ``near``); None when there is none."""
    fitting = sorted(t.topic for t in topics.values() if t.role in roles)
    if near is not None and len(fitting) > 1:  # prefer the ones in the primary topic's namespace
        namespace = near.rsplit("/", 1)[0] + "/"
        fitting = [t for t in fitting if t.startswith(namespace)] or fitting
    if chosen is not None:
        if not topics:  # the log, not the argument: empty, or cut or damaged before its first complete message
            raise BadLogError(f"topic '{chosen}' ({key}): the log has no readable topic at all; it is empty, or truncated "
                              "or damaged before its first complete message (see the warning above)")
        if chosen not in topics:
            raise BadConfigError(
                f"topic '{chosen}' ({key}) is not in the log; its topics are: {', '.join(sorted(topics)) or 'none'}"
            )
        if topics[chosen].role not in roles:
            raise BadConfigError(
                f"topic '{chosen}' is a {topics[chosen].schema_name}, not a {what} topic; "
                f"candidates: {', '.join(fitting) or 'none'}"
            )
        return chosen
    if len(fitting) == 1:
        return fitting[0]
    if len(fitting) > 1 and warn:
        log.warning("several %s topics (%s); none used: pick one with --set %s=TOPIC", what, ", ".join(fitting), key)
    return None


def choose_primary(topics: dict[str, TopicInfo], chosen: str | None) -> str:
    """The primary sensor topic, or an error listing the candidates and how to pick one."""
    picked = _pick(
        topics, PRIMARY_ROLES, chosen, "primary sensor (PointCloud2, LaserScan or Image)", "source.primary_topic", warn=False
    )
    if picked is not None:
        return picked
    candidates = sorted(t.topic for t in topics.values() if t.role in PRIMARY_ROLES)
    lefts = [t for t in candidates if "left" in t and t.replace("left", "right") in candidates]
    if len(lefts) == 1 and len(candidates) == 2:  # one stereo pair: its left image leads, the right is paired with it
        return lefts[0]
    if candidates:
        raise BadConfigError(
            f"the log has several primary sensor topics: {', '.join(candidates)}; pick one with --topic TOPIC "
            "(or --set source.primary_topic=TOPIC)"
        )
    raise BadLogError(  # nothing to choose: the log, not the arguments, is what cannot run
        "the log has no primary sensor topic (sensor_msgs PointCloud2, LaserScan or Image); its topics are: "
        + (", ".join(f"{t.topic} ({t.schema_name})" for t in topics.values()) or "none")
    )


# Beyond any IMU's range (MEMS gyroscopes reach 35-70 rad/s, accelerometers a few hundred g): a
# corrupt reading, which integrated into a rotation gives NaN.
_MAX_RATE_RAD_S, _MAX_ACCELERATION_M_S2 = 1e3, 1e5


def _plausible_imu(sample: ImuSample) -> bool:
    return bool(np.all(np.abs(sample.angular_velocity) < _MAX_RATE_RAD_S)
                and np.all(np.abs(sample.linear_acceleration) < _MAX_ACCELERATION_M_S2))


class _TimedSamples:
    """Samples ordered by stamp, handed out per frame as 'since the previous frame'."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.items: list[Any] = []
        self.handed_out_until: int | None = None

    def add(self, stamp_ns: int, item: Any) -> bool:
        """Insert; False (dropped) when it is stamped before samples already handed out."""
        if self.handed_out_until is not None and stamp_ns <= self.handed_out_until:
            return False
        i = bisect.bisect_right(self.stamps, stamp_ns)
        self.stamps.insert(i, stamp_ns)
        self.items.insert(i, item)
        return True

    def take_until(self, stamp_ns: int) -> list[Any]:
        i = bisect.bisect_right(self.stamps, stamp_ns)
        lo = 0
        if self.handed_out_until is None:
            lo = bisect.bisect_left(self.stamps, stamp_ns - _FIRST_FRAME_HISTORY_NS)
        taken = self.items[lo:i]
        del self.stamps[:i], self.items[:i]
        self.handed_out_until = stamp_ns
        return taken


def _last_instant(stamp: int, data: PointCloud | LaserScan | Image) -> int:
    """When the frame's last point was measured: a sweep's stamp is often its first point's."""
    if isinstance(data, PointCloud) and data.times is not None and len(data.times):
        return max(stamp, (data.start_ns if data.start_ns is not None else stamp) + int(float(data.times.max()) * 1e9))
    if isinstance(data, LaserScan) and data.time_increment > 0:
        return stamp + int(data.time_increment * (len(data.ranges) - 1) * 1e9)
    return stamp


@dataclass
class _AssemblyState:
    """What the source holds while streaming: frames waiting for their samples, and the samples."""

    imu: _TimedSamples = field(default_factory=_TimedSamples)
    odom: _TimedSamples = field(default_factory=_TimedSamples)
    truth: deque[PoseStamped] = field(default_factory=deque)
    depth: deque[Image] = field(default_factory=lambda: deque(maxlen=8))
    camera_info: CameraInfo | None = None
    right: deque[Image] = field(default_factory=lambda: deque(maxlen=8))
    right_info: CameraInfo | None = None
    pending: deque[tuple[int, int, PointCloud | LaserScan | Image]] = field(default_factory=deque)  # stamp, end, data
    last_stamp: int = -1


class McapSource:
    """SensorFrames of one MCAP log, or of a ROS 1 or ROS 2 bag read as one (``bag_records``);
    ``topics``, ``primary_topic`` and ``stats`` describe it."""

    def __init__(self, path: str | Path, config: SourceConfig | None = None) -> None:
        self.path = Path(path)
        self.config = config or SourceConfig()
        bag = bag_kind(self.path)
        self._stream: McapMessageStream | BagMessageStream
        if bag is None:
            self._stream = McapMessageStream(self.path, self.config.skip_corrupt, self.config.validate_crcs)
            self.topics = discover_topics(self.path, self.config)
        else:
            self._stream = BagMessageStream(self.path, bag)
            self.topics = topics_from_records(self._stream.channels, self._stream.schemas, self._stream.counts,
                                              self.config.ground_truth_topic)
        c = self.config
        self.primary_topic = choose_primary(self.topics, c.primary_topic)
        self.primary_role = self.topics[self.primary_topic].role
        self.imu_topic = _pick(self.topics, (Role.IMU,), c.imu_topic, "IMU", "source.imu_topic")
        self.odometry_topic = _pick(self.topics, (Role.ODOMETRY,), c.odometry_topic, "odometry", "source.odometry_topic")
        self.ground_truth_topic = c.ground_truth_topic if c.ground_truth_topic in self.topics else None
        if self.ground_truth_topic is None and c.ground_truth_topic != SourceConfig.model_fields["ground_truth_topic"].default:
            # a topic the user named (not the default, which a log need not have, nor a saved config.yaml's copy of it)
            raise BadConfigError(f"ground-truth topic '{c.ground_truth_topic}' (source.ground_truth_topic) is not in the "
                                 f"log; its topics are: {', '.join(sorted(self.topics)) or 'none'}")
        if self.ground_truth_topic and self.topics[self.ground_truth_topic].role is not Role.GROUND_TRUTH:
            raise BadConfigError(
                f"ground-truth topic '{c.ground_truth_topic}' is a {self.topics[c.ground_truth_topic].schema_name}; "
                "it must be a PoseStamped, PoseWithCovarianceStamped or Odometry"
            )
        self.depth_topic = self.camera_info_topic = self.right_topic = self.right_info_topic = None
        if self.primary_role is Role.CAMERA:
            self.right_topic = self._stereo_right()
            if self.right_topic is not None:
                self.right_info_topic = _pick(self.topics, (Role.CAMERA_INFO,), None, "right camera info",
                                              "source.stereo_right_topic", near=self.right_topic)
            self.depth_topic = _pick(self.topics, (Role.DEPTH,), c.depth_topic, "depth image", "source.depth_topic",
                                     near=self.primary_topic)
            self.camera_info_topic = _pick(
                self.topics, (Role.CAMERA_INFO,), c.camera_info_topic, "camera info", "source.camera_info_topic",
                near=self.primary_topic,
            )
        self.stats = SourceStats(read=self._stream.report)
        self.stats.unsupported_topics = sorted(t.topic for t in self.topics.values() if t.role is Role.UNSUPPORTED)
        self.tf = TransformBuffer(cache_s=c.tf_cache_s, extrapolation_s=max(c.sync_window_s, 0.1))
        self._decoders: dict[int, Any] = {}
        self._decoder_factory = DecoderFactory()
        self._rectify = StereoRectifier()

    def _stereo_right(self) -> str | None:
        """The right image of a stereo pair whose left image is the primary: configured, or the
        primary's topic with 'left' made 'right' when the log has it."""
        chosen = self.config.stereo_right_topic
        if chosen is not None:
            return _pick(self.topics, (Role.CAMERA,), chosen, "image", "source.stereo_right_topic")
        if "left" not in self.primary_topic:
            return None
        sibling = self.primary_topic.replace("left", "right")
        return sibling if sibling in self.topics and self.topics[sibling].role is Role.CAMERA else None

    @property
    def kind(self) -> SensorKind:
        """The kind of the primary sensor."""
        return _KIND_OF_ROLE[self.primary_role]

    @property
    def frame_count(self) -> int | None:
        """How many frames the log should give (its primary message count), when known."""
        return self.topics[self.primary_topic].message_count or None

    # -- decoding ------------------------------------------------------------------------------
    def _decode(self, message: LogMessage, index: int) -> Any | None:
        """The slamkit object of a message, or None when it is undecodable and skipping is on."""
        topic = message.channel.topic
        schema = message.schema
        try:
            name = normalize_schema_name(schema.name) if schema else ""
            if name == "sensor_msgs/msg/PointCloud2":
                fast = (parse_pointcloud2_ros1(message.data) if message.channel.message_encoding == "ros1"
                        else parse_pointcloud2_cdr(message.data))
                if fast is not None:
                    return decode_pointcloud2(fast, stamp_ns(fast.header), topic)
            decoder = self._decoders.get(message.channel.id)
            if decoder is None:
                decoder = self._decoder_factory.decoder_for(message.channel.message_encoding, schema)
                if decoder is None:
                    raise BadLogError(f"{self.path}: topic {topic}: no ROS 2 decoder for this channel")
                self._decoders[message.channel.id] = decoder
            decoded = decoder(bytes(message.data))
            if topic == self.ground_truth_topic:
                return POSE_CONVERTERS[name](decoded, topic)
            return CONVERTERS[name](decoded, topic)
        except (struct.error, IndexError, UnicodeDecodeError, ValueError, BadDataError, KeyError) as exc:
            where = f"{self.path}: topic {topic}, message {index} (log time {message.log_time} ns)"
            if not self.config.skip_corrupt:
                raise BadLogError(f"{where}: cannot decode: {exc}; pass --skip-corrupt to skip such messages") from exc
            self.stats.undecodable_messages += 1
            log.warning("%s: skipped undecodable message: %s", where, exc)
            return None

    # -- frames --------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[SensorFrame]:
        if self.stats.unsupported_topics:
            log.warning("skipping topics of unsupported types: %s", ", ".join(self.stats.unsupported_topics))
        wanted = {
            t for t in (self.primary_topic, self.imu_topic, self.odometry_topic, self.ground_truth_topic,
                        self.depth_topic, self.camera_info_topic, self.right_topic, self.right_info_topic) if t
        }
        wanted |= {t.topic for t in self.topics.values() if t.role is Role.TF}
        state = _AssemblyState()
        window_ns = int(self.config.sync_window_s * 1e9)
        for index, message in enumerate(self._stream):
            self.stats.messages += 1
            if message.channel.topic in wanted:
                item = self._decode(message, index)
                if item is not None:
                    self._ingest(message, item, state)
            # A frame is complete once the log has moved past its last instant by the sync window.
            while state.pending and message.log_time > state.pending[0][1] + window_ns:
                yield self._complete(*state.pending.popleft(), state)
        while state.pending:
            yield self._complete(*state.pending.popleft(), state)
        if self.stats.dropped_invalid_points:
            log.info("%s: dropped %d NaN/Inf points", self.primary_topic, self.stats.dropped_invalid_points)

    def _ingest(self, message: LogMessage, item: Any, state: _AssemblyState) -> None:
        """File one decoded message: a new pending frame, a transform, or a sample for later frames."""
        topic = message.channel.topic
        if topic == self.primary_topic:
            stamp = item.stamp_ns or message.log_time
            if stamp <= state.last_stamp:
                self.stats.out_of_order_frames_skipped += 1
                log.warning("%s: frame at %d ns is not after the previous one (%d ns); skipped", topic, stamp,
                            state.last_stamp)
            elif self._is_empty(item):
                self.stats.empty_frames_skipped += 1
                log.warning("%s: empty frame at %d ns (no valid points); skipped", topic, stamp)
            else:
                state.last_stamp = stamp
                state.pending.append((stamp, _last_instant(stamp, item), item))
        elif isinstance(item, list):
            for transform in item:
                self.tf.add(transform)
        elif topic == self.imu_topic:
            self._add_sample(state.imu, item)
        elif topic == self.odometry_topic:
            self._add_sample(state.odom, item)
        elif topic == self.ground_truth_topic:
            state.truth.append(item)
        elif topic == self.depth_topic:
            if self.config.depth_units_per_m is not None:
                item = replace(item, depth_units_per_m=self.config.depth_units_per_m)
            state.depth.append(item)
        elif topic == self.camera_info_topic:
            state.camera_info = self._with_intrinsics(item)
        elif topic == self.right_topic:
            state.right.append(item)
        elif topic == self.right_info_topic:
            state.right_info = item

    def _add_sample(self, samples: _TimedSamples, item: ImuSample | WheelOdometry) -> None:
        if isinstance(item, ImuSample) and not _plausible_imu(item):
            if not self.stats.implausible_imu_samples:
                log.warning("%s: IMU sample at %d ns reads %s rad/s and %s m/s^2, beyond any IMU's range; such "
                            "samples are dropped and counted", self.imu_topic, item.stamp_ns, item.angular_velocity,
                            item.linear_acceleration)
            self.stats.implausible_imu_samples += 1
            return
        if not samples.add(item.stamp_ns, item):
            self.stats.late_samples_dropped += 1

    @staticmethod
    def _is_empty(item: Any) -> bool:
        if isinstance(item, PointCloud):
            return len(item) == 0
        if isinstance(item, LaserScan):
            return not bool(np.any(item.valid))
        return item.pixels.size == 0

    def _complete(self, stamp: int, end: int, data: PointCloud | LaserScan | Image, state: _AssemblyState) -> SensorFrame:
        if isinstance(data, PointCloud):
            self.stats.dropped_invalid_points += data.dropped_invalid
        T_base_sensor = None
        if data.frame_id.lstrip("/") == self.config.base_frame:
            T_base_sensor = np.eye(4)
        else:
            T_base_sensor = self.tf.lookup(self.config.base_frame, data.frame_id, stamp)
            if T_base_sensor is None:
                if self.stats.frames_without_extrinsics == 0:
                    log.warning(
                        "no TF from '%s' to sensor frame '%s' at %d ns (known frames: %s): the sensor is taken as the "
                        "base (identity extrinsic), so the trajectory, and the ground truth it is scored against, are "
                        "the sensor's; set source.base_frame if the base has another name",
                        self.config.base_frame, data.frame_id, stamp, ", ".join(self.tf.frames) or "none",
                    )
                self.stats.frames_without_extrinsics += 1
        # The samples up to the sweep's last point: the odometry integrates the gyroscope over the sweep itself.
        imu = state.imu.take_until(end)
        T_base_imu = None
        if imu:
            imu_frame = imu[-1].frame_id.lstrip("/")
            T_base_imu = np.eye(4) if imu_frame == self.config.base_frame else self.tf.lookup(
                self.config.base_frame, imu_frame, stamp)
        start = data.start_ns if isinstance(data, PointCloud) and data.start_ns is not None else stamp
        truths = {t: self._truth_at(state.truth, t) for t in sorted({start, stamp, end})}  # in time: the queue drains
        frame = SensorFrame(
            index=self.stats.frames,
            stamp_ns=stamp,
            topic=self.primary_topic,
            kind=_KIND_OF_ROLE[self.primary_role],
            data=data,
            imu=imu,
            wheel_odometry=state.odom.take_until(end),
            T_base_sensor=T_base_sensor,
            ground_truth=truths[stamp],
            sweep_truth=tuple(truth for t, truth in truths.items() if t != stamp and truth is not None),
            camera_info=state.camera_info,
            depth=self._nearest_image(state.depth, stamp),
            T_base_imu=T_base_imu,
            stereo_right=self._nearest_image(state.right, stamp),
            stereo_right_info=state.right_info,
        )
        self.stats.frames += 1
        return self._rectify(frame)

    def _with_intrinsics(self, info: CameraInfo) -> CameraInfo:
        """The primary camera's CameraInfo, with the configured intrinsics in place of the log's where given."""
        given = self.config.camera_intrinsics
        if given is None:
            return info
        fx, fy, cx, cy = given
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        D = np.array(self.config.camera_distortion or (0.0,) * 5)
        P = np.hstack((K, np.zeros((3, 1))))
        return replace(info, K=K, D=D, P=P)

    def _truth_at(self, truth: deque[PoseStamped], stamp: int) -> PoseStamped | None:
        """Ground truth interpolated at ``stamp``, or the nearest sample within the sync window."""
        while len(truth) >= 2 and truth[1].stamp_ns <= stamp:
            truth.popleft()
        if not truth:
            return None
        before = truth[0]
        after = truth[1] if len(truth) > 1 else None
        if before.stamp_ns <= stamp and after is not None and after.stamp_ns - before.stamp_ns <= _MAX_GT_GAP_NS:
            fraction = (stamp - before.stamp_ns) / (after.stamp_ns - before.stamp_ns)
            return PoseStamped(stamp, before.frame_id, interpolate_pose(before.T, after.T, fraction), before.covariance)
        window_ns = int(self.config.sync_window_s * 1e9)
        nearest = min((p for p in (before, after) if p is not None), key=lambda p: abs(p.stamp_ns - stamp))
        if abs(nearest.stamp_ns - stamp) <= window_ns:
            return PoseStamped(stamp, nearest.frame_id, nearest.T, nearest.covariance)
        return None

    def _nearest_image(self, images: deque[Image], stamp: int) -> Image | None:
        """The image nearest ``stamp`` within the sync window (a depth image, a stereo right image)."""
        if not images:
            return None
        nearest = min(images, key=lambda d: abs(d.stamp_ns - stamp))
        return nearest if abs(nearest.stamp_ns - stamp) <= int(self.config.sync_window_s * 1e9) else None
