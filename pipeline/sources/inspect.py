"""What is in a log: duration, topics with type, count, rate and role (``slamkit info``)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from pipeline.sources.bag_records import BagMessageStream, bag_kind
from pipeline.sources.config import SourceConfig
from pipeline.sources.mcap_records import McapMessageStream, check_mcap_path, read_summary
from pipeline.sources.mcap_source import McapSource, discover_topics, topics_from_records
from pipeline.sources.roles import Role
from pipeline.sources import folder_layout
from pipeline.sources.scan_folder import ScanFolderSource
from pipeline.stages import Source
from pipeline.types import LaserScan, PointCloud, SensorFrame


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    type: str
    message_count: int
    rate_hz: float  # mean rate over the log's duration
    role: str


@dataclass
class LogInfo:
    """The answer of ``slamkit info``; ``indexed`` says whether the summary section was used."""

    path: str
    size_bytes: int
    profile: str
    library: str
    indexed: bool
    start_ns: int
    end_ns: int
    message_count: int
    topics: list[TopicSummary]
    warnings: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def to_dict(self) -> dict:
        out = asdict(self)
        out["duration_s"] = self.duration_s
        return out


def _header(path: Path) -> tuple[str, str]:
    try:
        with open(path, "rb") as f:
            header = make_reader(f).get_header()
        return header.profile, header.library
    except Exception:  # a damaged header is reported by the scan, not here
        return "", ""


def inspect_log(path: str | Path, config: SourceConfig | None = None) -> LogInfo:
    """Summarise a log from its summary section, or by reading it whole when it has none."""
    path = Path(path)
    config = config or SourceConfig()
    bag = bag_kind(path)
    if bag is not None:
        return _inspect_bag(path, bag, config)
    text = _inspect_text_log(path, config)
    if text is not None:
        return text
    layout = folder_layout(path, config)
    if layout in ("tum", "kitti_stereo"):
        return _inspect_image_folder(path, layout, config)
    if layout is not None:
        return _inspect_scan_folder(path, layout)
    check_mcap_path(path)
    profile, library = _header(path)
    summary = read_summary(path)
    warnings: list[str] = []
    if summary is not None and summary.statistics is not None and summary.channels:
        stats = summary.statistics
        start, end, total = stats.message_start_time, stats.message_end_time, stats.message_count
        topic_infos = discover_topics(path, config)
        indexed = True
    else:
        stream = McapMessageStream(path, skip_corrupt=config.skip_corrupt, validate_crcs=config.validate_crcs, warn=False)
        start, end, total = None, 0, 0
        counts: dict[int, int] = {}
        for message in stream:
            start = message.log_time if start is None else min(start, message.log_time)
            end = max(end, message.log_time)
            counts[message.channel.id] = counts.get(message.channel.id, 0) + 1
            total += 1
        topic_infos = topics_from_records(stream.channels, stream.schemas, counts, config.ground_truth_topic)
        indexed = False
        report = stream.report
        if report.truncated_at is not None:
            warnings.append(
                f"truncated log: read {report.messages} complete messages up to byte {report.truncated_at} "
                f"({report.truncation_reason})"
            )
        for offset, why in report.skipped_chunks:
            warnings.append(f"skipped corrupt chunk at byte offset {offset}: {why}")
    start = start or 0
    duration_s = max(end - start, 0) / 1e9
    topics = [
        TopicSummary(t.topic, t.schema_name, t.message_count, t.message_count / duration_s if duration_s > 0 else 0.0,
                     t.role.value)
        for t in topic_infos.values()
    ]
    return LogInfo(str(path), path.stat().st_size, profile, library, indexed, start, end, total, topics, warnings)


def _inspect_bag(path: Path, kind: str, config: SourceConfig) -> LogInfo:
    """A bag's summary from its index (rosbags reads it without the messages)."""
    stream = BagMessageStream(path, kind)
    infos = topics_from_records(stream.channels, stream.schemas, stream.counts, config.ground_truth_topic)
    duration_s = max(stream.end_ns - stream.start_ns, 0) / 1e9
    topics = [TopicSummary(t.topic, t.schema_name, t.message_count, t.message_count / duration_s if duration_s > 0 else 0.0,
                           t.role.value) for t in infos.values()]
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else path.stat().st_size
    return LogInfo(str(path), size, f"{kind} bag", "rosbags", True, stream.start_ns, stream.end_ns,
                   sum(stream.counts.values()), topics)


def _inspect_text_log(path: Path, config: SourceConfig) -> LogInfo | None:
    """A CARMEN or landmark log, read whole (they have no index): its records as topics; None for other logs."""
    from pipeline.sources.carmen import CarmenSource, is_carmen
    from pipeline.sources.landmark_log import LandmarkLogSource, is_landmark_log

    if is_carmen(path):
        source = CarmenSource(path, config.carmen_stamp)
        stamps, odometry = [], 0
        for frame in source:
            stamps.append(frame.stamp_ns)
            odometry += len(frame.wheel_odometry)
        kinds = [("FLASER", "laser scans", len(stamps), Role.SCAN), ("ODOM", "wheel odometry", odometry, Role.ODOMETRY)]
        profile = "CARMEN log"
    elif is_landmark_log(path):
        stamps, sightings, ids = [], 0, set[int | None]()
        for record in LandmarkLogSource(path, config.landmark_noise):  # streamed: a simulated world can be large
            stamps.append(record.stamp_ns)
            sightings += len(record.observations)
            ids.update(o.landmark_id for o in record.observations)
        kinds = [("ODOMETRY", "planar controls with covariance", len(stamps) - 1, Role.ODOMETRY),
                 ("LANDMARK", f"point sightings of {len(ids)} landmark ids (noise read as {config.landmark_noise})",
                  sightings, Role.LANDMARKS)]
        profile = "landmark log (GTSAM load2D format; frame k stamped k s)"
    else:
        return None
    start, end = (min(stamps), max(stamps)) if stamps else (0, 0)
    duration_s = max(end - start, 0) / 1e9
    topics = [TopicSummary(name, kind, count, count / duration_s if duration_s > 0 else 0.0, role.value)
              for name, kind, count, role in kinds if count]
    return LogInfo(str(path), path.stat().st_size, profile, "slamkit", False, start, end,
                   sum(t.message_count for t in topics), topics)


def _inspect_scan_folder(path: Path, layout: str) -> LogInfo:
    """A folder of scans: its scans as one topic (and its poses as another), from the file list."""
    source = ScanFolderSource(path, layout)
    start, end = (source.stamps[0], source.stamps[-1]) if source.stamps else (0, 0)
    duration_s = max(end - start, 0) / 1e9
    count = len(source.files)
    rate = count / duration_s if duration_s > 0 else 0.0
    scans = "velodyne .bin scans" if layout == "kitti" else "point-cloud files"
    topics = [TopicSummary(source.primary_topic, scans, count, rate, Role.LIDAR.value)]
    if source.truth is not None:
        topics.append(TopicSummary("poses.txt", "poses (KITTI rows)", count, rate, Role.GROUND_TRUTH.value))
    size = sum(f.stat().st_size for f in source.files)
    return LogInfo(str(path), size, f"{layout} folder", "slamkit", True, start, end, count, topics)


def _inspect_image_folder(path: Path, layout: str, config: SourceConfig) -> LogInfo:
    """A TUM RGB-D or KITTI stereo folder: its images (and poses) as topics, from its lists."""
    from pipeline.sources.image_folders import KittiStereoSource, TumRgbdSource

    source: TumRgbdSource | KittiStereoSource
    if layout == "tum":
        source = TumRgbdSource(path, config)
        stamps = [stamp for stamp, _, _ in source.pairs]
        files = [f for _, colour, depth in source.pairs for f in (colour, depth)]
        names = [(source.primary_topic, "colour images (rgb.txt)", Role.CAMERA), (f"{path.name}/depth",
                  "depth images (depth.txt, paired)", Role.DEPTH)]
        truth = source.truth is not None
    else:
        source = KittiStereoSource(path, config)
        stamps, files = source.stamps, [*source.left, *source.right.values()]
        names = [(source.primary_topic, "left grey images", Role.CAMERA), (f"{path.name}/image_1", "right grey images",
                  Role.CAMERA)]
        truth = source.truth is not None
    start, end = (stamps[0], stamps[-1]) if stamps else (0, 0)
    duration_s = max(end - start, 0) / 1e9
    rate = len(stamps) / duration_s if duration_s > 0 else 0.0
    topics = [TopicSummary(topic, what, len(stamps), rate, role.value) for topic, what, role in names]
    if truth:
        topics.append(TopicSummary("ground truth", "poses", len(stamps), rate, Role.GROUND_TRUTH.value))
    size = sum(f.stat().st_size for f in files if f.is_file())
    return LogInfo(str(path), size, f"{layout} folder", "slamkit", True, start, end, len(stamps) * len(names), topics)


@dataclass
class FrameSummary:
    """What the SensorFrames of a log look like: counts and per-frame ranges (``info --frames``)."""

    primary_topic: str
    kind: str
    frames: int = 0
    first_stamp_ns: int = 0
    last_stamp_ns: int = 0
    points_min: int = 0
    points_max: int = 0
    points_mean: float = 0.0
    frames_with_point_times: int = 0
    imu_samples: int = 0
    odometry_samples: int = 0
    frames_with_extrinsics: int = 0
    frames_with_ground_truth: int = 0
    source_stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _size_of(frame: SensorFrame) -> int:
    data = frame.data
    if isinstance(data, PointCloud):
        return len(data)
    if isinstance(data, LaserScan):
        return int(np.count_nonzero(data.valid))
    return int(data.pixels.shape[0] * data.pixels.shape[1])


def summarize_frames(source: Source, frames: Iterable[SensorFrame]) -> FrameSummary:
    """Count what ``frames`` (the iteration of ``source``, perhaps wrapped in a progress bar) carry."""
    summary = FrameSummary(source.primary_topic, source.kind.value)
    sizes: list[int] = []
    for frame in frames:
        if not sizes:
            summary.first_stamp_ns = frame.stamp_ns
        summary.last_stamp_ns = frame.stamp_ns
        sizes.append(_size_of(frame))
        if isinstance(frame.data, PointCloud) and frame.data.times is not None:
            summary.frames_with_point_times += 1
        summary.imu_samples += len(frame.imu)
        summary.odometry_samples += len(frame.wheel_odometry)
        summary.frames_with_extrinsics += frame.T_base_sensor is not None
        summary.frames_with_ground_truth += frame.ground_truth is not None
    summary.frames = len(sizes)
    if sizes:
        summary.points_min, summary.points_max, summary.points_mean = min(sizes), max(sizes), float(np.mean(sizes))
    summary.source_stats = asdict(source.stats) if isinstance(source, McapSource) else {}
    return summary
