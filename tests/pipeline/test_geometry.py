"""The closed-form geometry against the libraries' own: local surfaces against LAPACK's
eigendecomposition, pose interpolation against scipy's Slerp, quaternions against scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pipeline.geometry import interpolate_pose, local_surfaces, planar_from_pose, quat_wxyz_from_matrix, with_planar_state


def _patches(rng: np.random.Generator, count: int, spread: tuple[float, float, float]) -> np.ndarray:
    """``count`` neighbourhoods of 12 points with the given spreads, turned and moved at random."""
    points = rng.normal(size=(count, 12, 3)) * spread
    turns = np.linalg.qr(rng.normal(size=(count, 3, 3)))[0]
    return np.einsum("nij,nkj->nki", turns, points) + rng.uniform(-50, 50, size=(count, 1, 3))


def test_local_surfaces_equal_eigh_on_planes_and_blobs() -> None:
    rng = np.random.default_rng(3)
    for spread in ((1.0, 0.5, 0.01), (1.0, 1.0, 1.0), (2.0, 0.3, 0.0)):
        neighbourhoods = _patches(rng, 2000, spread)
        spreads, normals = local_surfaces(neighbourhoods)
        local = neighbourhoods - neighbourhoods.mean(axis=1, keepdims=True)
        values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
        np.testing.assert_allclose(spreads, values, atol=1e-9 * values.max())
        separated = values[:, 1] - values[:, 0] > 1e-3 * values[:, 2]  # else the normal is not defined
        alignment = np.abs(np.einsum("ni,ni->n", normals[separated], vectors[separated, :, 0]))
        assert alignment.min() > 1 - 1e-9
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)


def test_local_surfaces_of_identical_points_are_finite() -> None:
    spreads, normals = local_surfaces(np.ones((4, 6, 3)))
    assert np.all(spreads == 0) and np.all(np.isfinite(normals))


def test_interpolate_pose_follows_slerp_and_lerp() -> None:
    rng = np.random.default_rng(5)
    for angle in (1e-9, 0.3, 3.0):  # nearly none, a usual turn, nearly half a turn
        T0, T1 = np.eye(4), np.eye(4)
        T0[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        axis = rng.normal(size=3)
        T1[:3, :3] = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix() @ T0[:3, :3]
        T0[:3, 3], T1[:3, 3] = rng.normal(size=3), rng.normal(size=3)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack((T0[:3, :3], T1[:3, :3]))))
        for fraction in (0.0, 0.25, 0.5, 0.9, 1.0):
            T = interpolate_pose(T0, T1, fraction)
            np.testing.assert_allclose(T[:3, :3], slerp(fraction).as_matrix(), atol=1e-12)
            np.testing.assert_allclose(T[:3, 3], (1 - fraction) * T0[:3, 3] + fraction * T1[:3, 3], atol=1e-12)
            np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_a_planar_state_keeps_the_height_and_tilt() -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [0.4, 0.05, -0.03]).as_matrix()  # yaw, pitch, roll
    T[:3, 3] = [1.0, 2.0, 0.7]
    moved = with_planar_state(T, 5.0, -1.0, -2.0)
    np.testing.assert_allclose(planar_from_pose(moved), [5.0, -1.0, -2.0], atol=1e-12)
    assert moved[2, 3] == 0.7
    np.testing.assert_allclose(moved[2, :3], T[2, :3], atol=1e-12)  # the tilt: where the base's axes point up
    np.testing.assert_allclose(moved[:3, :3] @ moved[:3, :3].T, np.eye(3), atol=1e-12)


def test_a_quaternion_of_tiny_or_huge_entries_is_still_a_rotation() -> None:
    """Fuzz cases 2832 and 2928: a ground-truth quaternion of entries near 1e-200 became a zero matrix,
    which interpolating the truth refused (exit 70)."""
    from pipeline.errors import BadDataError
    from pipeline.geometry import pose_from_translation_quat

    for scale in (1e-200, 1.0, 1e200):
        T = pose_from_translation_quat(np.zeros(3), np.array([1.0, 0.0, 0.0, 1.0]) * scale)
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0) and np.isclose(T[0, 1], -1.0)  # 90 degrees about z
    assert np.array_equal(pose_from_translation_quat(np.ones(3), np.zeros(4))[:3, :3], np.eye(3))
    with pytest.raises(BadDataError, match="NaN or Inf"):
        pose_from_translation_quat(np.zeros(3), np.array([np.inf, 0.0, 0.0, 1.0]))


def test_orthonormalized_is_the_nearest_rotation_and_leaves_a_rotation_alone() -> None:
    from scipy.spatial.transform import Rotation

    from pipeline.geometry import orthonormalized

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(orthonormalized(T), T, atol=1e-12)
    skewed = T.copy()
    skewed[:3, :3] *= 1.05
    skewed[0, 1] += 0.01
    fixed = orthonormalized(skewed)
    assert np.allclose(fixed[:3, :3].T @ fixed[:3, :3], np.eye(3), atol=1e-12) and np.linalg.det(fixed[:3, :3]) > 0
    assert np.allclose(fixed[:3, :3], T[:3, :3], atol=0.01) and np.allclose(fixed[:3, 3], T[:3, 3])


def test_quaternions_from_matrices_are_scipys_even_near_half_turns() -> None:
    rng = np.random.default_rng(4)
    axes = rng.normal(size=(300, 3))
    angles = np.concatenate((rng.uniform(0, np.pi, 200), np.pi - np.logspace(-12, -3, 100)))  # half turns: w near 0
    turns = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None])
    ours = quat_wxyz_from_matrix(turns.as_matrix())
    theirs = turns.as_quat(scalar_first=True)
    theirs *= np.where(theirs[:, :1] < 0, -1.0, 1.0)
    same_sign = np.minimum(np.abs(ours - theirs).max(axis=1), np.abs(ours + theirs).max(axis=1))  # w = 0: q and -q
    assert same_sign.max() < 1e-12
    assert np.all(ours[:, 0] >= 0)
    np.testing.assert_allclose(quat_wxyz_from_matrix(turns.as_matrix()[7]), ours[7], atol=1e-15)


def test_a_rotation_raised_to_a_power_is_scipys_from_none_to_half_a_turn() -> None:
    from pipeline.geometry import pose_from_translation_quat, rotation_power, scale_motion

    rng = np.random.default_rng(11)
    for angle in (0.0, 1e-9, 1e-4, 0.3, 2.0, np.pi - 1e-6):
        axis = rng.normal(size=3)
        R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
        for s in (-1.5, 0.0, 0.3, 1.0, 2.7):
            expected = Rotation.from_rotvec(s * Rotation.from_matrix(R).as_rotvec()).as_matrix()
            np.testing.assert_allclose(rotation_power(R, s), expected, atol=1e-12)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        half = scale_motion(T, 0.5)
        np.testing.assert_allclose(half[:3, :3] @ half[:3, :3], R, atol=1e-12)  # two halves of the turn are the turn
        np.testing.assert_allclose(half[:3, 3], T[:3, 3] / 2, atol=1e-15)
    for q in rng.normal(size=(50, 4)):
        np.testing.assert_allclose(pose_from_translation_quat(np.zeros(3), q)[:3, :3],
                                   Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)


def test_rotation_vectors_and_matrices_are_scipys_from_none_to_half_a_turn() -> None:
    from pipeline.geometry import rotation_matrix, rotation_vector

    rng = np.random.default_rng(12)
    axes = rng.normal(size=(400, 3))
    angles = np.concatenate((np.zeros(1), np.logspace(-12, -1, 99), rng.uniform(0, np.pi, 200),
                             np.pi - np.logspace(-12, -3, 100)))
    vectors = axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None]
    matrices = Rotation.from_rotvec(vectors).as_matrix()
    np.testing.assert_allclose(rotation_matrix(vectors), matrices, atol=1e-14)
    ours = rotation_vector(matrices)
    np.testing.assert_allclose(rotation_matrix(ours), matrices, atol=1e-13)  # at a half turn v and -v are one turn
    below = angles < np.pi - 1e-3
    np.testing.assert_allclose(ours[below], vectors[below], atol=1e-12)
    np.testing.assert_allclose(rotation_vector(matrices[5]), vectors[5], atol=1e-15)  # one matrix, one vector


def test_the_odometrys_k_d_tree_answers_as_scipys_and_survives_a_checkpoint() -> None:
    import pickle

    from scipy.spatial import cKDTree

    from pipeline.odometry.neighbours import NeighbourTree

    rng = np.random.default_rng(13)
    points, queries = rng.uniform(0, 10, (2000, 3)), rng.uniform(-1, 11, (300, 3))
    tree = pickle.loads(pickle.dumps(NeighbourTree(points)))
    for k, bound in ((1, np.inf), (8, np.inf), (1, 0.3), (4, 0.5)):
        distances, indices = tree.query(queries, k=k, distance_upper_bound=bound)
        expected_d, expected_i = cKDTree(points).query(queries, k=k, distance_upper_bound=bound)
        np.testing.assert_allclose(distances, expected_d, atol=1e-12)
        assert np.array_equal(indices, expected_i) and indices.dtype == np.intp  # a missing neighbour at index N
    distances, indices = NeighbourTree(np.zeros((0, 3))).query(queries, k=3)
    assert distances.shape == (300, 3) and np.all(np.isinf(distances)) and np.all(indices == 0)
