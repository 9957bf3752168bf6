"""Simulated worlds: triangle meshes built from primitives along a route, with exact landmarks.

Structures are laid along the route the robot drives, so any route (a world's own loop, or a real
trajectory such as KITTI 00) gets streets with facades and gaps, poles, trees and parked cars on
gently uneven ground. Every pole, trunk and building corner is recorded as a landmark.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree

GroundHeight = Callable[[np.ndarray, np.ndarray], np.ndarray]


class Material(IntEnum):
    """Surface kinds: they set the LiDAR reflectivity and the camera's colour and texture."""

    GROUND = 0
    FACADE = 1
    POLE = 2
    TRUNK = 3
    CROWN = 4
    CAR = 5
    WALL = 6
    CEILING = 7


@dataclass(frozen=True)
class Landmark:
    """A point landmark of the world: a pole or trunk (base centre, radius) or a corner."""

    id: int
    kind: str  # "pole", "trunk" or "corner"
    position_xyz: tuple[float, float, float]
    radius_m: float = 0.0


@dataclass
class World:
    """The mesh (float32 vertices, uint32 triangles, a material per triangle), landmarks and route."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray
    landmarks: list[Landmark]
    route_xy: np.ndarray  # (N, 2) polyline the robot follows, closed when first == last
    ground_height: GroundHeight
    indoor: bool = False

    @property
    def bounds_xy(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices[:, :2].min(axis=0), self.vertices[:, :2].max(axis=0)


@dataclass
class _MeshBuilder:
    vertices: list[np.ndarray] = field(default_factory=list)
    triangles: list[np.ndarray] = field(default_factory=list)
    materials: list[np.ndarray] = field(default_factory=list)
    count: int = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, material: Material) -> None:
        self.vertices.append(vertices)
        self.triangles.append(triangles + self.count)
        self.materials.append(np.full(len(triangles), material, np.uint8))
        self.count += len(vertices)

    def box(self, center_xy: np.ndarray, yaw: float, size: tuple[float, float, float], z0: float,
            material: Material) -> np.ndarray:
        """A box standing on z0, ``size`` = (length along yaw, width, height); returns its footprint."""
        length, width, height = size
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * (length / 2, width / 2)
        corners = center_xy + local @ np.array([[c, s], [-s, c]])
        vertices = np.vstack([np.column_stack((corners, np.full(4, z))) for z in (z0, z0 + height)])
        faces = np.array([
            [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7],  # bottom, top
            [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
        ])
        self.add(vertices, faces, material)
        return corners

    def cylinder(self, center_xy: np.ndarray, radius: float, z0: float, z1: float, material: Material,
                 segments: int = 16) -> None:
        a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = center_xy + radius * np.column_stack((np.cos(a), np.sin(a)))
        vertices = np.vstack((np.column_stack((ring, np.full(segments, z0))), np.column_stack((ring, np.full(segments, z1))),
                              [[center_xy[0], center_xy[1], z1]]))
        i = np.arange(segments)
        j = (i + 1) % segments
        sides = np.vstack((np.column_stack((i, j, j + segments)), np.column_stack((i, j + segments, i + segments))))
        top = np.column_stack((i + segments, j + segments, np.full(segments, 2 * segments)))
        self.add(vertices, np.vstack((sides, top)), material)

    def ellipsoid(self, center: np.ndarray, radii: tuple[float, float, float], material: Material,
                  rings: int = 6, segments: int = 10) -> None:
        polar = np.linspace(0, np.pi, rings + 1)
        azimuth = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        p, a = np.meshgrid(polar, azimuth, indexing="ij")
        unit = np.stack((np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)), axis=-1).reshape(-1, 3)
        vertices = center + unit * radii
        r, s = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
        v00 = r * segments + s
        v01 = r * segments + (s + 1) % segments
        v10 = v00 + segments
        v11 = v01 + segments
        faces = np.vstack((np.column_stack((v00.ravel(), v10.ravel(), v11.ravel())),
                           np.column_stack((v00.ravel(), v11.ravel(), v01.ravel()))))
        self.add(vertices, faces, material)

    def ground(self, lo: np.ndarray, hi: np.ndarray, height: GroundHeight, step: float, material: Material,
               z_offset: float = 0.0) -> None:
        xs = np.arange(lo[0], hi[0] + step, step)
        ys = np.arange(lo[1], hi[1] + step, step)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        vertices = np.column_stack((gx.ravel(), gy.ravel(), height(gx.ravel(), gy.ravel()) + z_offset))
        nx, ny = len(xs), len(ys)
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
        v00 = (i * ny + j).ravel()
        v10, v01, v11 = v00 + ny, v00 + 1, v00 + ny + 1
        faces = np.vstack((np.column_stack((v00, v10, v11)), np.column_stack((v00, v11, v01))))
        if z_offset > 0:  # a ceiling faces down
            faces = faces[:, ::-1]
        self.add(vertices, faces, material)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.vstack(self.vertices).astype(np.float32), np.vstack(self.triangles).astype(np.uint32),
                np.concatenate(self.materials))


def gentle_terrain(seed: int) -> GroundHeight:
    """Ground rolling by a few decimetres over tens of metres (slopes under about 5%)."""
    rng = np.random.default_rng([seed, 1])
    waves = [(rng.uniform(0.1, 0.25), rng.uniform(30, 90), rng.uniform(0, 2 * np.pi), rng.uniform(0, np.pi))
             for _ in range(3)]

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.zeros(np.broadcast(x, y).shape)
        for amplitude, wavelength, phase, direction in waves:
            z += amplitude * np.sin(2 * np.pi * (x * np.cos(direction) + y * np.sin(direction)) / wavelength + phase)
        return z

    return height


def flat_ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.zeros(np.broadcast(x, y).shape)


def ground_following(track_xyz: np.ndarray, base_height: float = 0.0) -> GroundHeight:
    """Ground at the height of the nearest trajectory sample (for a trajectory read from a file)."""
    tree = cKDTree(track_xyz[:, :2])
    z = track_xyz[:, 2] - base_height

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        shape = np.broadcast(x, y).shape
        xy = np.column_stack((np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()))
        _, index = tree.query(xy)
        return z[index].reshape(shape)

    return height


def rounded_rectangle(width: float, height: float, radius: float, spacing: float = 0.5) -> np.ndarray:
    """A closed loop (first point repeated last), counter-clockwise from the bottom-left straight."""
    corners = [(width - radius, radius, -np.pi / 2), (width - radius, height - radius, 0.0),
               (radius, height - radius, np.pi / 2), (radius, radius, np.pi)]
    points = []
    for cx, cy, start in corners:
        arc = np.linspace(start, start + np.pi / 2, max(int(radius * np.pi / 2 / spacing), 2))
        points.append(np.column_stack((cx + radius * np.cos(arc), cy + radius * np.sin(arc))))
    loop = np.vstack(points)
    return resample(np.vstack((loop, loop[:1])), spacing)


def resample(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres along a polyline."""
    steps = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(steps)))
    keep = np.concatenate(([True], steps > 1e-9))
    s, polyline = s[keep], polyline[keep]
    samples = np.arange(0.0, s[-1], spacing)
    return np.column_stack((np.interp(samples, s, polyline[:, 0]), np.interp(samples, s, polyline[:, 1])))


class _Clearance:
    """Distance from points to the route, to keep structures off the road."""

    def __init__(self, route_xy: np.ndarray) -> None:
        self._tree = cKDTree(resample(route_xy, 0.5))

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        return self._tree.query(np.atleast_2d(xy))[0]


@dataclass(frozen=True)
class _Street:
    """How structures line the route: offsets from the centreline and how often things appear."""

    half_width: float = 5.0
    building_setback: float = 9.0
    building_length: tuple[float, float] = (10.0, 30.0)
    building_gap: tuple[float, float] = (3.0, 12.0)
    building_depth: tuple[float, float] = (8.0, 16.0)
    building_height: tuple[float, float] = (6.0, 25.0)
    building_probability: float = 0.9
    pole_spacing: float = 25.0
    pole_offset: float = 6.5
    tree_spacing: float = 30.0
    tree_offset: float = 7.5
    car_probability: float = 0.25
    car_offset: float = 3.8


def _frames_along(route: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, unit tangent and left normal at each route point."""
    tangent = np.gradient(route, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0]))
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))))
    return s, tangent, normal


class _Landmarks:
    def __init__(self) -> None:
        self.items: list[Landmark] = []

    def add(self, kind: str, xyz: tuple[float, float, float], radius: float = 0.0) -> None:
        x, y, z = (float(v) for v in xyz)
        self.items.append(Landmark(len(self.items), kind, (x, y, z), float(radius)))


def _tree(mesh: _MeshBuilder, landmarks: _Landmarks, xy: np.ndarray, ground: GroundHeight,
          rng: np.random.Generator) -> None:
    radius = rng.uniform(0.15, 0.4)
    z0 = float(ground(xy[0], xy[1]))
    trunk_top = z0 + rng.uniform(2.5, 4.0)
    mesh.cylinder(xy, radius, z0 - 0.3, trunk_top + 0.5, Material.TRUNK)
    crown = rng.uniform(1.5, 3.0)
    mesh.ellipsoid(np.array([xy[0], xy[1], trunk_top + crown * 0.8]), (crown, crown, crown * 0.8), Material.CROWN)
    landmarks.add("trunk", (xy[0], xy[1], z0), radius)


def _pole(mesh: _MeshBuilder, landmarks: _Landmarks, xy: np.ndarray, ground: GroundHeight,
          rng: np.random.Generator) -> None:
    radius = rng.uniform(0.08, 0.15)
    z0 = float(ground(xy[0], xy[1]))
    mesh.cylinder(xy, radius, z0 - 0.3, z0 + rng.uniform(4.0, 7.0), Material.POLE, segments=12)
    landmarks.add("pole", (xy[0], xy[1], z0), radius)


def _line_the_street(mesh: _MeshBuilder, landmarks: _Landmarks, route: np.ndarray, street: _Street,
                     ground: GroundHeight, rng: np.random.Generator) -> None:
    """Buildings with gaps, poles, trees and parked cars on both sides of the route."""
    s, tangent, normal = _frames_along(route)
    clearance = _Clearance(route)
    at = lambda arc: min(int(np.searchsorted(s, arc)), len(s) - 1)  # noqa: E731
    for side in (-1.0, 1.0):
        arc = rng.uniform(0, street.building_gap[1])
        while arc < s[-1] - street.building_length[0]:
            length = rng.uniform(*street.building_length)
            depth = rng.uniform(*street.building_depth)
            i = at(arc + length / 2)
            if rng.uniform() < street.building_probability:
                center = route[i] + side * normal[i] * (street.building_setback + depth / 2)
                yaw = float(np.arctan2(tangent[i, 1], tangent[i, 0]))
                c, sn = np.cos(yaw), np.sin(yaw)
                local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * (length / 2, depth / 2)
                footprint = center + local @ np.array([[c, sn], [-sn, c]])
                probe = np.vstack((footprint, center, (footprint + np.roll(footprint, 1, axis=0)) / 2))
                if clearance(probe).min() > street.building_setback - 0.5:
                    z0 = float(ground(footprint[:, 0], footprint[:, 1]).min()) - 0.5
                    mesh.box(center, yaw, (length, depth, rng.uniform(*street.building_height)), z0, Material.FACADE)
                    for corner in footprint:
                        landmarks.add("corner", (corner[0], corner[1], float(ground(corner[0], corner[1]))))
            arc += length + rng.uniform(*street.building_gap)
        for spacing, offset, place in ((street.pole_spacing, street.pole_offset, _pole),
                                       (street.tree_spacing, street.tree_offset, _tree)):
            arc = rng.uniform(0, spacing)
            while arc < s[-1]:
                i = at(arc)
                xy = route[i] + side * normal[i] * offset
                if clearance(xy)[0] > offset - 0.5:
                    place(mesh, landmarks, xy, ground, rng)
                arc += spacing * rng.uniform(0.7, 1.3)
        arc = rng.uniform(5, 15)
        while arc < s[-1]:
            i = at(arc)
            if rng.uniform() < street.car_probability:
                xy = route[i] + side * normal[i] * street.car_offset
                if clearance(xy)[0] > street.car_offset - 0.5:
                    yaw = float(np.arctan2(tangent[i, 1], tangent[i, 0]))
                    z0 = float(ground(xy[0], xy[1]))
                    mesh.box(xy, yaw, (4.5, 1.8, 1.0), z0 + 0.3, Material.CAR)  # body on wheels' height
                    mesh.box(xy, yaw, (2.4, 1.6, 0.5), z0 + 1.3, Material.CAR)  # cabin
            arc += rng.uniform(6, 12)


def _scatter_trees(mesh: _MeshBuilder, landmarks: _Landmarks, route: np.ndarray, count: int, margin: float,
                   min_spacing: float, keep_off_route: float, ground: GroundHeight, rng: np.random.Generator) -> None:
    """Trees spread over the route's surroundings, no two closer than ``min_spacing``."""
    lo, hi = route.min(axis=0) - margin, route.max(axis=0) + margin
    clearance = _Clearance(route)
    placed: list[np.ndarray] = []
    for _ in range(count * 30):
        if len(placed) >= count:
            break
        xy = rng.uniform(lo, hi)
        if clearance(xy)[0] < keep_off_route or any(np.hypot(*(xy - p)) < min_spacing for p in placed):
            continue
        placed.append(xy)
        _tree(mesh, landmarks, xy, ground, rng)


def _ground_for(mesh: _MeshBuilder, route: np.ndarray, ground: GroundHeight, margin: float) -> None:
    mesh.ground(route.min(axis=0) - margin, route.max(axis=0) + margin, ground, 2.0, Material.GROUND)


def _finish(name: str, mesh: _MeshBuilder, landmarks: _Landmarks, route: np.ndarray, ground: GroundHeight,
            indoor: bool = False) -> World:
    vertices, triangles, materials = mesh.build()
    return World(name, vertices, triangles, materials, landmarks.items, route, ground, indoor)


def build_city(seed: int, route: np.ndarray | None = None, ground: GroundHeight | None = None) -> World:
    """Blocks of buildings along a loop of streets (two blocks by one), poles, trees, parked cars."""
    rng = np.random.default_rng([seed, 2])
    route = rounded_rectangle(220.0, 110.0, 10.0) if route is None else route
    ground = ground or gentle_terrain(seed)
    mesh, landmarks = _MeshBuilder(), _Landmarks()
    _ground_for(mesh, route, ground, 60.0)
    _line_the_street(mesh, landmarks, route, _Street(), ground, rng)
    return _finish("city", mesh, landmarks, route, ground)


def build_campus(seed: int, route: np.ndarray | None = None, ground: GroundHeight | None = None) -> World:
    """Low, widely spaced buildings, lamp posts and many trees along a loop of paths."""
    rng = np.random.default_rng([seed, 3])
    route = rounded_rectangle(120.0, 80.0, 15.0) if route is None else route
    ground = ground or gentle_terrain(seed)
    mesh, landmarks = _MeshBuilder(), _Landmarks()
    _ground_for(mesh, route, ground, 50.0)
    street = _Street(half_width=3.0, building_setback=14.0, building_length=(15.0, 40.0), building_gap=(10.0, 30.0),
                     building_height=(6.0, 14.0), building_probability=0.7, pole_spacing=20.0, pole_offset=3.5,
                     tree_spacing=12.0, tree_offset=6.0, car_probability=0.0)
    _line_the_street(mesh, landmarks, route, street, ground, rng)
    _scatter_trees(mesh, landmarks, route, 40, 30.0, 6.0, 10.0, ground, rng)
    return _finish("campus", mesh, landmarks, route, ground)


def build_park(seed: int, route: np.ndarray | None = None, ground: GroundHeight | None = None) -> World:
    """Many tree trunks around a loop of paths, as in Victoria Park."""
    rng = np.random.default_rng([seed, 4])
    route = rounded_rectangle(90.0, 60.0, 12.0) if route is None else route
    ground = ground or gentle_terrain(seed)
    mesh, landmarks = _MeshBuilder(), _Landmarks()
    _ground_for(mesh, route, ground, 40.0)
    _scatter_trees(mesh, landmarks, route, 150, 30.0, 5.0, 2.5, ground, rng)
    return _finish("park", mesh, landmarks, route, ground)


def build_corridor(seed: int, route: np.ndarray | None = None, ground: GroundHeight | None = None) -> World:
    """An indoor ring corridor (40 m x 20 m centreline, 2.4 m wide, 3 m high) with pillars and cabinets."""
    rng = np.random.default_rng([seed, 5])
    length, width, corridor, height = 40.0, 20.0, 2.4, 3.0
    route = rounded_rectangle(length, width, 1.0, spacing=0.25) if route is None else route
    ground = ground or flat_ground
    mesh, landmarks = _MeshBuilder(), _Landmarks()
    lo, hi = np.array([-corridor, -corridor]), np.array([length + corridor, width + corridor])
    mesh.ground(lo, hi, ground, 2.0, Material.GROUND)
    mesh.ground(lo, hi, ground, 2.0, Material.CEILING, z_offset=height)
    half = corridor / 2
    inner = mesh.box(np.array([length / 2, width / 2]), 0.0, (length - corridor, width - corridor, height + 0.2), -0.1,
                     Material.WALL)
    for corner in inner:
        landmarks.add("corner", (corner[0], corner[1], 0.0))
    outer = [(np.array([length / 2, -half - 0.1]), (length + corridor + 0.4, 0.2)),
             (np.array([length / 2, width + half + 0.1]), (length + corridor + 0.4, 0.2)),
             (np.array([-half - 0.1, width / 2]), (0.2, width + corridor + 0.4)),
             (np.array([length + half + 0.1, width / 2]), (0.2, width + corridor + 0.4))]
    for center, (sx, sy) in outer:
        mesh.box(center, 0.0, (sx, sy, height + 0.2), -0.1, Material.WALL)
    for x, y in ((-half, -half), (length + half, -half), (length + half, width + half), (-half, width + half)):
        landmarks.add("corner", (x, y, 0.0))
    # Cabinets against the outer walls every few metres give the walls structure along their length.
    for center, (sx, sy) in outer:
        along_x = sx > sy
        span = sx if along_x else sy
        for offset in np.arange(-span / 2 + 3.0, span / 2 - 3.0, rng.uniform(5.0, 8.0)):
            depth, size = rng.uniform(0.3, 0.5), rng.uniform(0.8, 1.6)
            inward = -np.sign(center - np.array([length / 2, width / 2]))
            shift = np.array([offset, inward[1] * (0.1 + depth / 2)]) if along_x else np.array(
                [inward[0] * (0.1 + depth / 2), offset])
            footprint = mesh.box(center + shift, 0.0, (size, depth, 2.0) if along_x else (depth, size, 2.0), 0.0,
                                 Material.WALL)
            for corner in footprint:
                landmarks.add("corner", (corner[0], corner[1], 0.0))
    return _finish("corridor", mesh, landmarks, route, ground, indoor=True)


def build_hallway(seed: int, route: np.ndarray | None = None, ground: GroundHeight | None = None) -> World:
    """A straight 400 m hallway (2.4 m wide, 3 m high) with bare walls: nothing fixes the position along
    it, the degenerate case of scan matching. The route starts 150 m in, so neither end is within range."""
    length, corridor, height = 400.0, 2.4, 3.0
    if route is None:
        along = np.arange(150.0, length - 10.0, 0.25)
        route = np.column_stack((along, np.zeros_like(along)))
    ground = ground or flat_ground
    mesh, landmarks = _MeshBuilder(), _Landmarks()
    lo, hi = np.array([0.0, -corridor]), np.array([length, corridor])
    mesh.ground(lo, hi, ground, 2.0, Material.GROUND)
    mesh.ground(lo, hi, ground, 2.0, Material.CEILING, z_offset=height)
    for y in (-corridor / 2 - 0.1, corridor / 2 + 0.1):
        mesh.box(np.array([length / 2, y]), 0.0, (length + 0.4, 0.2, height + 0.2), -0.1, Material.WALL)
    for x in (-0.1, length + 0.1):
        mesh.box(np.array([x, 0.0]), 0.0, (0.2, corridor + 0.4, height + 0.2), -0.1, Material.WALL)
    return _finish("hallway", mesh, landmarks, route, ground, indoor=True)


BUILDERS: dict[str, Callable[..., World]] = {
    "city": build_city, "campus": build_campus, "park": build_park, "corridor": build_corridor, "hallway": build_hallway,
}
DEFAULT_SPEED_MPS = {"city": 6.0, "campus": 3.0, "park": 3.0, "corridor": 1.2, "hallway": 1.2}
DEFAULT_LOOKAHEAD_M = {"city": 6.0, "campus": 6.0, "park": 6.0, "corridor": 1.5, "hallway": 1.5}
