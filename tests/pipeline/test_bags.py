"""ROS 1 and ROS 2 bags read directly: the real bags of ../shared/data, and the sample log written
as a ROS 1 bag (Noetic types, headers with seq) and a ROS 2 bag (folder and .db3), which must run to
the trajectory the MCAP gives."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pipeline.sources.inspect import inspect_log
from tests.conftest import ROOT, run_cli, shared_file

SAMPLE = ROOT / "data" / "sample.mcap"
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
NOETIC = get_typestore(Stores.ROS1_NOETIC)
NOETIC.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))


def _as_noetic(message: object) -> object:
    """A ROS 2 message as the Noetic message of the same name (a header gains seq = 0)."""
    name = getattr(message, "__msgtype__", None)
    if name is None:
        return [_as_noetic(m) for m in message] if isinstance(message, list) else message
    cls = NOETIC.types[name]
    return cls(**{f.name: _as_noetic(getattr(message, f.name)) if hasattr(message, f.name) else 0
                  for f in dataclasses.fields(cls)})


def sample_as_bag(target: Path, ros_version: int, damage_message: int | None = None, source: Path = SAMPLE,
                  storage: StoragePlugin = StoragePlugin.SQLITE3) -> Path:
    """An MCAP log (data/sample.mcap) rewritten as a bag (a ROS 2 one in ``storage``);
    ``damage_message`` is written cut in half."""
    with open(source, "rb") as f:
        messages = [(c.topic, s.name, m.log_time, m.data) for s, c, m in make_reader(f).iter_messages()]
    writer = Ros2Writer(target, version=8, storage_plugin=storage) if ros_version == 2 else Ros1Writer(target)
    connections: dict[str, object] = {}
    with writer:
        for index, (topic, name, stamp, data) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, name, typestore=ROS2 if ros_version == 2 else NOETIC)
            raw = data if ros_version == 2 else bytes(NOETIC.serialize_ros1(_as_noetic(ROS2.deserialize_cdr(data, name)),
                                                                            name))
            writer.write(connections[topic], stamp, raw[:len(raw) // 2] if index == damage_message else raw)
    return target


def _trajectory(out: Path, log: Path) -> np.ndarray:
    result = run_cli("run", str(log), "--topic", "/lidar/points", "--backend", "ekf", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return np.loadtxt(out / "latest" / "trajectory.tum")


@pytest.mark.timeout(300)
def test_bags_run_to_the_trajectory_of_the_mcap(tmp_path: Path) -> None:
    reference = _trajectory(tmp_path / "mcap", SAMPLE)
    folder = sample_as_bag(tmp_path / "sample-ros2", 2)
    mcap_folder = sample_as_bag(tmp_path / "sample-ros2-mcap", 2, storage=StoragePlugin.MCAP)
    for log in (sample_as_bag(tmp_path / "sample.bag", 1), folder, next(folder.glob("*.db3")), mcap_folder):
        assert np.array_equal(_trajectory(tmp_path / f"runs-{log.name}", log), reference), log
    info = inspect_log(tmp_path / "sample.bag")
    assert info.profile == "ros1 bag" and {t.topic: t.message_count for t in info.topics}["/lidar/points"] == 20


def test_a_message_rosbags_cannot_read_is_skipped_and_counted(tmp_path: Path) -> None:
    """An odometry message cut in half: rosbags' deserializer fails, the message is skipped. A cloud
    cut in half (parsed by slamkit itself) is the clear error an MCAP's would be, or skipped with
    --skip-corrupt."""
    with open(SAMPLE, "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    odometry = [i for i, t in enumerate(topics) if t == "/odom"]
    clouds = [i for i, t in enumerate(topics) if t == "/lidar/points"]
    bag = sample_as_bag(tmp_path / "damaged.bag", 1, damage_message=odometry[10])
    result = run_cli("run", str(bag), "--topic", "/lidar/points", "--out", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stderr
    assert "rosbags cannot read a message" in result.stderr and "messages rosbags could not read" in result.stderr
    assert json.loads((tmp_path / "runs" / "latest" / "metrics.json").read_text())["frames"] == 20
    bag = sample_as_bag(tmp_path / "cut-cloud.bag", 1, damage_message=clouds[4])
    result = run_cli("run", str(bag), "--topic", "/lidar/points", "--out", str(tmp_path / "runs"))
    assert result.returncode == 3 and "cannot decode" in result.stderr and "--skip-corrupt" in result.stderr
    result = run_cli("run", str(bag), "--topic", "/lidar/points", "--skip-corrupt", "--out", str(tmp_path / "runs"))
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "runs" / "latest" / "metrics.json").read_text())["frames"] == 19


@pytest.mark.parametrize("name,topics", [("trajectories/tf_example.bag", {"/tf": 517, "/tf_static": 1}),
                                         ("trajectories/tf_example", {"/tf": 517, "/tf_static": 1}),
                                         ("trajectories/tf_example/tf_example.db3", {"/tf": 517, "/tf_static": 1}),
                                         ("trajectories/ROS_example.bag",
                                          {"groundtruth": 12765, "ORB-SLAM": 8362, "S-PTAM": 5439})])
def test_real_bags_are_read(name: str, topics: dict[str, int]) -> None:
    info = inspect_log(shared_file(name))
    assert {t.topic: t.message_count for t in info.topics} == topics
    assert info.duration_s > 50 and info.library == "rosbags"
    result = run_cli("run", str(shared_file(name)))  # no sensor topic to run on: the log, not the arguments
    assert result.returncode == 3 and "no primary sensor topic" in result.stderr, result.stderr


@pytest.mark.realdata
def test_a_ros1_laser_bag_of_the_intel_log_gives_the_frames_of_its_mcap(tmp_path: Path) -> None:
    """The raw Intel log's first 300 scans (with their wheel odometry) as an MCAP, and that MCAP
    written as a ROS 1 bag (sensor_msgs/LaserScan, nav_msgs/Odometry): the same frames."""
    from itertools import islice

    from pipeline.ros2.writer import Ros2LogWriter
    from pipeline.sources.carmen import CarmenSource
    from pipeline.sources.config import SourceConfig
    from pipeline.sources.mcap_source import McapSource

    mcap = tmp_path / "intel.mcap"
    with Ros2LogWriter(mcap) as writer:
        for frame in islice(CarmenSource(shared_file("laser-2d/intel.clf.bz2")), 300):
            for odometry in frame.wheel_odometry:
                writer.write_odometry("/odom", odometry)
            writer.write_scan("/scan", frame.data)
    bag = sample_as_bag(tmp_path / "intel.bag", 1, source=mcap)
    ours, theirs = (list(McapSource(log, SourceConfig())) for log in (bag, mcap))
    assert len(ours) == len(theirs) == 300
    for a, b in zip(ours, theirs):
        assert a.stamp_ns == b.stamp_ns and np.array_equal(a.data.ranges, b.data.ranges)
        assert a.data.angle_increment == b.data.angle_increment and len(a.wheel_odometry) == len(b.wheel_odometry)
