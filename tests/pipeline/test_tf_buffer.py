"""The transform buffer answers T_a_b at a time through the tree, interpolating dynamic edges."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import BadDataError
from pipeline.geometry import invert_pose
from pipeline.sources.tf_buffer import TransformBuffer
from pipeline.types import TransformStamped
from tests.conftest import T0, planar_pose

SECOND = 1_000_000_000


def buffer_with_tree() -> TransformBuffer:
    tf = TransformBuffer(cache_s=10.0, extrapolation_s=0.1)
    tf.add(TransformStamped(T0, "base_link", "lidar", planar_pose(0.5, 0.0, np.pi / 2, 1.0), static=True))
    tf.add(TransformStamped(T0, "base_link", "camera", planar_pose(0.2, 0.1, 0.0, 0.5), static=True))
    tf.add(TransformStamped(T0, "odom", "base_link", planar_pose(0.0, 0.0, 0.0)))
    tf.add(TransformStamped(T0 + SECOND, "odom", "base_link", planar_pose(2.0, 0.0, 0.4)))
    return tf


def test_static_and_interpolated_lookups() -> None:
    tf = buffer_with_tree()
    np.testing.assert_allclose(tf.lookup("base_link", "lidar", T0 + 5), planar_pose(0.5, 0.0, np.pi / 2, 1.0))
    np.testing.assert_allclose(tf.lookup("odom", "base_link", T0 + SECOND // 2), planar_pose(1.0, 0.0, 0.2), atol=1e-12)
    T_odom_lidar = tf.lookup("odom", "lidar", T0 + SECOND // 4)
    np.testing.assert_allclose(T_odom_lidar, planar_pose(0.5, 0.0, 0.1) @ planar_pose(0.5, 0.0, np.pi / 2, 1.0), atol=1e-12)


def test_lookup_up_and_across_the_tree_inverts_edges() -> None:
    tf = buffer_with_tree()
    T_lidar_camera = tf.lookup("lidar", "camera", T0)
    expected = invert_pose(planar_pose(0.5, 0.0, np.pi / 2, 1.0)) @ planar_pose(0.2, 0.1, 0.0, 0.5)
    np.testing.assert_allclose(T_lidar_camera, expected, atol=1e-12)
    np.testing.assert_allclose(tf.lookup("lidar", "lidar", T0), np.eye(4))
    assert tf.lookup("/base_link", "/lidar", T0) is not None  # leading slashes of ROS 1 style names


def test_unknown_frames_and_times_outside_the_history() -> None:
    tf = buffer_with_tree()
    assert tf.lookup("map", "lidar", T0) is None
    assert tf.lookup("odom", "base_link", T0 + 3 * SECOND) is None
    assert tf.lookup("odom", "base_link", T0 + SECOND + 50_000_000) is not None  # within the tolerance


def test_old_history_is_pruned() -> None:
    tf = TransformBuffer(cache_s=1.0)
    for k in range(100):
        tf.add(TransformStamped(T0 + k * SECOND // 10, "odom", "base_link", planar_pose(0.1 * k, 0.0, 0.0)))
    assert tf.lookup("odom", "base_link", T0) is None
    np.testing.assert_allclose(tf.lookup("odom", "base_link", T0 + 9 * SECOND)[0, 3], 9.0)
    assert len(tf._edges[("odom", "base_link")].stamps) < 30


def test_a_frame_with_two_parents_is_refused() -> None:
    tf = buffer_with_tree()
    with pytest.raises(BadDataError, match="frame 'lidar' has two parents"):
        tf.add(TransformStamped(T0, "odom", "lidar", np.eye(4)))
