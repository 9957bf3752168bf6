"""Landmark logs in GTSAM's ``load2D`` text format (Victoria Park) as LandmarkFrames.

``ODOMETRY i j dx dy dtheta c11 c12 c13 c22 c23 c33`` is the motion from pose i to pose j in the
frame of pose i with the upper triangle of its covariance; ``LANDMARK i l x y c11 c12 c22`` is
landmark l seen from pose i at (x, y) in the robot frame with a covariance. Poses and landmarks
share one id space. The format is GTSAM's, and GTSAM's reader decides what a LANDMARK covariance
means (``landmark_noise``): ``load2d``, the default, reads an isotropic one (c11 = c22, c12 = 0, as
every line of Victoria Park) as load2D does, a bearing variance of c11 / 10 rad^2 and a range variance
of c11 m^2, so a run optimizes the same model as GTSAM's own solution of the file; any other covariance
(where load2D gives up and uses unit noise) is the x-y covariance it says it is. ``cartesian`` reads
every one as x-y. The backends take the observation as a point with a Cartesian covariance; a
bearing-range noise is given to them as its exact image at the point, which maps back to the same
bearing-range factor (except within the range noise of the sensor, where a bearing means nothing:
see ``observation_covariance``). The file has no times: frame k is stamped k seconds. A ``<log>.truth.tum``
beside it (as ``slamkit simulate --landmarks`` writes) gives each frame its true pose. It has no scan marker
either, so a pose counts as scanned when something was seen from it (negative information is only
applied there). Read line by line; a malformed line is an error naming the file and the line.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.errors import BadDataError, BadLogError
from pipeline.geometry import planar_covariance, planar_pose
from pipeline.types import LandmarkFrame, LandmarkObservation, OdometryStep, SensorKind

_KEYWORDS = ("ODOMETRY", "LANDMARK")
_FIELDS = {"ODOMETRY": 11, "LANDMARK": 7}
_FLAT_VARIANCE = 1e-12  # z, roll and pitch of a planar control: known, but kept positive definite
_LARGEST_VALUE = 1e12  # beyond any pose, motion or variance in metres and radians: a corrupt number
_LOAD2D_ISOTROPIC = 1e-4  # load2D's test of c11 = c22 (gtsam/slam/dataset.cpp)
_LOAD2D_RANGE_PER_BEARING = 10.0  # load2D: bearing variance = c11 / 10 ("the uncertainty at a range of 10 m")
LandmarkNoise = Literal["load2d", "cartesian"]


def is_landmark_log(path: Path) -> bool:
    """Whether ``path`` is a text file whose first record is an ODOMETRY or LANDMARK line."""
    if path.suffix.lower() not in (".txt", ".graph") or not path.is_file():
        return False
    with open(path, errors="replace") as handle:
        for line in handle:
            if line.strip():
                return line.split()[0] in _KEYWORDS
    return False


def planar_control_covariance(c11: float, c12: float, c13: float, c22: float, c23: float, c33: float) -> np.ndarray:
    """The 6x6 (x, y, z, roll, pitch, yaw) covariance of a planar control's upper-triangle (x, y, theta) entries."""
    f = _FLAT_VARIANCE
    return np.array([[c11, c12, 0, 0, 0, c13], [c12, c22, 0, 0, 0, c23], [0, 0, f, 0, 0, 0],
                     [0, 0, 0, f, 0, 0], [0, 0, 0, 0, f, 0], [c13, c23, 0, 0, 0, c33]])


def observation_covariance(z: np.ndarray, c11: float, c12: float, c22: float, reading: LandmarkNoise) -> np.ndarray:
    """The robot-frame x-y covariance of a LANDMARK line's point ``z`` under ``reading`` (see the module)."""
    cartesian = np.array([[c11, c12], [c12, c22]])
    if reading == "cartesian" or c12 != 0 or abs(c11 - c22) >= _LOAD2D_ISOTROPIC:
        return cartesian
    r, b = float(np.hypot(*z)), float(np.arctan2(z[1], z[0]))
    if r == 0:
        return cartesian
    along, across = np.array([np.cos(b), np.sin(b)]), np.array([-np.sin(b), np.cos(b)])
    # The bearing-range Gaussian pushed through z = r (cos b, sin b): bearing noise moves the point across the ray.
    # Within its own range noise of the sensor (r < sigma_r) a point's bearing is not defined, and that image would
    # claim a spread across the ray of r sigma_b, nothing at r -> 0: a sighting 10 um off gave the SEIF 1e12 of
    # information and broke it. There the spread is held at its value at r = sigma_r, the floor of the second moment
    # (r^2 + sigma_r^2) sigma_b^2; nothing changes beyond (Victoria Park's nearest tree: 4.6 m, sigma_r 0.63 m).
    spread = max(r * r, c11) * c11 / _LOAD2D_RANGE_PER_BEARING
    return c11 * np.outer(along, along) + spread * np.outer(across, across)


def read_truth_beside(path: Path) -> np.ndarray | None:
    """The true planar pose of every frame from ``<log>.truth.tum`` beside the log (``slamkit
    simulate --landmarks`` writes one; row k is frame k), or None where there is none."""
    truth_path = path.with_suffix(".truth.tum")
    if not truth_path.is_file():
        return None
    try:
        rows = np.loadtxt(truth_path, ndmin=2)
    except ValueError as exc:
        raise BadLogError(f"{truth_path}: not a TUM trajectory ({exc}); remove it or write 8 numbers a line") from exc
    if rows.shape[1] != 8:
        raise BadLogError(f"{truth_path}: {rows.shape[1]} numbers a line; a TUM trajectory has 8 (t x y z qx qy qz qw)")
    yaw = 2 * np.arctan2(rows[:, 6], rows[:, 7])  # planar: the rotation about z
    return np.column_stack((rows[:, 1:3], np.arctan2(np.sin(yaw), np.cos(yaw))))


class LandmarkLogSource:
    """LandmarkFrames of a ``load2D`` file: frame 0 is the first pose, then one per ODOMETRY line."""

    def __init__(self, path: str | Path, landmark_noise: LandmarkNoise = "load2d") -> None:
        self.path = Path(path)
        self.landmark_noise: LandmarkNoise = landmark_noise
        if not self.path.is_file():
            raise BadLogError(f"{self.path}: no such file")
        self.primary_topic = "ODOMETRY+LANDMARK"
        self.kind = SensorKind.LANDMARKS
        self.frame_count: int | None = None
        self.pose_ids: list[int] = []  # the file's pose id of each frame
        self.truth = read_truth_beside(self.path)  # (K, 3) planar poses, or None

    def __iter__(self) -> Iterator[LandmarkFrame]:
        self.pose_ids = []
        index, pose_id = 0, None
        control = OdometryStep(0, 0, np.eye(4), np.eye(4), np.zeros((6, 6)))
        observations: list[LandmarkObservation] = []
        with open(self.path, errors="replace") as handle:
            for number, line in enumerate(handle, start=1):
                parts = line.split()
                if not parts:
                    continue
                values = self._values(parts, number)
                if parts[0] == "ODOMETRY":
                    i, j = int(values[0]), int(values[1])
                    if pose_id is None:
                        pose_id = i
                    elif i != pose_id:
                        raise BadLogError(f"{self.path}:{number}: ODOMETRY starts at pose {i}, but the chain is at "
                                          f"pose {pose_id}; only a single odometry chain is supported")
                    yield self._frame(index, pose_id, control, observations)
                    index, pose_id = index + 1, j
                    T = planar_pose(*values[2:5])
                    covariance = planar_control_covariance(*values[5:11])
                    if np.linalg.eigvalsh(planar_covariance(covariance)).min() < 0:
                        raise BadLogError(f"{self.path}:{number}: ODOMETRY's covariance (the upper triangle of x, y, "
                                          "theta) is not positive semi-definite; check its six numbers")
                    control = OdometryStep(index, index * 1_000_000_000, np.eye(4), T, covariance)
                    observations = []
                else:
                    i, landmark = int(values[0]), int(values[1])
                    if pose_id is None:
                        pose_id = i
                    if i != pose_id:
                        raise BadLogError(f"{self.path}:{number}: LANDMARK seen from pose {i}, but the last ODOMETRY "
                                          f"reached pose {pose_id}; observations must follow the motion to their pose")
                    z = np.array(values[2:4])
                    c11, c12, c22 = values[4:7]
                    R = observation_covariance(z, c11, c12, c22, self.landmark_noise)
                    try:
                        observations.append(LandmarkObservation(z, R, landmark_id=landmark))
                    except BadDataError as exc:
                        raise BadLogError(f"{self.path}:{number}: {exc}") from exc
        if pose_id is None:
            raise BadLogError(f"{self.path}: no ODOMETRY or LANDMARK lines")
        yield self._frame(index, pose_id, control, observations)
        self.frame_count = index + 1

    def _values(self, parts: list[str], number: int) -> list[float]:
        keyword = parts[0]
        if keyword not in _FIELDS:
            raise BadLogError(f"{self.path}:{number}: unknown record '{keyword}'; this reader knows "
                              f"{', '.join(_KEYWORDS)} (GTSAM load2D landmark format)")
        if len(parts) - 1 != _FIELDS[keyword]:
            raise BadLogError(f"{self.path}:{number}: {keyword} needs {_FIELDS[keyword]} numbers, got {len(parts) - 1}")
        try:
            values = [float(p) for p in parts[1:]]
        except ValueError as exc:
            raise BadLogError(f"{self.path}:{number}: {keyword}: {exc}") from exc
        if not all(map(math.isfinite, values)):
            raise BadLogError(f"{self.path}:{number}: {keyword} has NaN or Inf values")
        if any(abs(v) > _LARGEST_VALUE for v in values):
            raise BadLogError(f"{self.path}:{number}: {keyword} has a value beyond ±{_LARGEST_VALUE:g}, which no pose, "
                              "motion or variance in metres and radians reaches; check the line")
        return values

    def _frame(self, index: int, pose_id: int, control: OdometryStep,
               observations: list[LandmarkObservation]) -> LandmarkFrame:
        self.pose_ids.append(pose_id)
        truth = self.truth[index] if self.truth is not None and index < len(self.truth) else None
        return LandmarkFrame(index, index * 1_000_000_000, control, tuple(observations), scanned=bool(observations),
                             ground_truth=truth)
