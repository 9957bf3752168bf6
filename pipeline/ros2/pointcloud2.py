"""``sensor_msgs/PointCloud2`` to and from numpy, for any field layout, without per-point loops.

Decoding builds a structured dtype holding only the fields slamkit uses (x, y, z, intensity, ring,
per-point time) at their offsets, views the message bytes through it (organized or not, padded,
either endianness) and copies each field out once. Per-point time is found under its common names
and its unit (s, ms, us, ns; offsets or absolute) is inferred from its span over the scan.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from pipeline.errors import BadDataError
from pipeline.types import PointCloud

log = logging.getLogger(__name__)

# sensor_msgs/PointField datatypes; 9 and 10 (64-bit integers) exist in newer ROS 2 releases.
_DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8", 9: "i8", 10: "u8"}
_DATATYPE_OF: dict[str, int] = {code: number for number, code in _DATATYPES.items()}

# Names drivers give the per-point time (Ouster ``t``, Velodyne ``time``, Hesai/Robosense
# ``timestamp``, Livox ``offset_time``, ...), in order of preference.
TIME_FIELD_NAMES = ("t", "time", "timestamp", "offset_time", "time_offset", "time_stamp", "ts", "stamp")
INTENSITY_FIELD_NAMES = ("intensity", "reflectivity", "i")
RING_FIELD_NAMES = ("ring", "channel", "line", "laser_id")

# A plausible sweep lasts between these many seconds; used to infer the time unit.
_MIN_SWEEP_S = 1e-3
_MAX_SWEEP_S = 2.0
_ABSOLUTE_EPOCH_S = 1e6  # values past this many seconds are absolute times, not offsets


@dataclass(frozen=True)
class PointTimeUnit:
    """How a cloud's raw time field maps to seconds."""

    field: str
    scale_to_s: float
    absolute: bool


def infer_time_unit(field: str, raw: np.ndarray, is_integer: bool) -> PointTimeUnit | None:
    """The unit of a per-point time field, from its span; None when constant or implausible."""
    lo, hi = float(raw.min()), float(raw.max())
    span = hi - lo
    if span <= 0.0:
        return None
    scales = (1e-9, 1e-6, 1e-3, 1.0) if is_integer else (1.0, 1e-9, 1e-6, 1e-3)
    for scale in scales:
        if _MIN_SWEEP_S <= span * scale <= _MAX_SWEEP_S:
            return PointTimeUnit(field, scale, absolute=abs(hi * scale) > _ABSOLUTE_EPOCH_S)
    return None


def parse_pointcloud2_cdr(data: bytes | memoryview) -> SimpleNamespace | None:
    """The fields of a little-endian CDR PointCloud2 with ``data`` as a zero-copy memoryview.

    mcap-ros2-support's generic decoder copies the point blob, the bulk of a LiDAR log, out of the
    message; parsing this one fixed layout here keeps it a view. Returns None for big-endian CDR,
    which the generic decoder then handles.
    """
    view = memoryview(data)
    if len(view) < 4 or view[1] & 1 == 0:
        return None
    return _parse_pointcloud2(view, 4, aligned=True)


def parse_pointcloud2_ros1(data: bytes | memoryview) -> SimpleNamespace:
    """The same from a ROS 1 PointCloud2 (a bag's raw message: no alignment, a header with ``seq``,
    strings without their terminating zero), so a ROS 1 bag's clouds are read without a copy too."""
    return _parse_pointcloud2(memoryview(data), 0, aligned=False)


def _parse_pointcloud2(view: memoryview, start: int, aligned: bool) -> SimpleNamespace:
    """PointCloud2's fixed layout from ``start``: CDR aligns each number to its size (from the end of
    the encapsulation header) and ends strings with a zero; ROS 1 packs them and has a ``seq``."""
    pos = start

    def u32() -> int:
        nonlocal pos
        if aligned:
            pos += (-(pos - start)) % 4
        (value,) = struct.unpack_from("<I", view, pos)
        pos += 4
        return value

    def u8() -> int:
        nonlocal pos
        value = view[pos]
        pos += 1
        return value

    def string() -> str:
        nonlocal pos
        length = u32()
        text = bytes(view[pos : pos + (max(length - 1, 0) if aligned else length)]).decode("utf-8")
        pos += length
        return text

    if not aligned:
        u32()  # ROS 1's header.seq
    sec, nanosec = u32(), u32()
    frame_id = string()
    height, width = u32(), u32()
    fields = []
    for _ in range(u32()):
        name = string()
        offset = u32()
        datatype = u8()
        fields.append(SimpleNamespace(name=name, offset=offset, datatype=datatype, count=u32()))
    is_bigendian = bool(u8())
    point_step, row_step = u32(), u32()
    size = u32()
    if pos + size > len(view):
        raise ValueError(f"PointCloud2 data of {size} bytes runs past the message end ({len(view)} bytes)")
    header = SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame_id)
    return SimpleNamespace(header=header, height=height, width=width, fields=fields, is_bigendian=is_bigendian,
                           point_step=point_step, row_step=row_step, data=view[pos : pos + size])


def _first_present(names: tuple[str, ...], fields: dict[str, Any]) -> str | None:
    return next((n for n in names if n in fields), None)


def decode_pointcloud2(msg: Any, stamp_ns: int, topic: str = "") -> PointCloud:
    """A PointCloud from a decoded PointCloud2 message; NaN/Inf points are dropped and counted.

    ``times`` in the result are seconds from the first point of the sweep; ``times`` is None when
    the cloud has no time field or its values are constant or of no plausible unit (warned).
    """
    where = f"PointCloud2 on {topic or '?'} at {stamp_ns} ns"
    fields = {f.name: f for f in msg.fields}
    for axis in "xyz":
        if axis not in fields:
            raise BadDataError(f"{where}: no '{axis}' field (fields: {sorted(fields)})")
    intensity_name = _first_present(INTENSITY_FIELD_NAMES, fields)
    ring_name = _first_present(RING_FIELD_NAMES, fields)
    time_name = _first_present(TIME_FIELD_NAMES, fields)
    wanted = ["x", "y", "z"] + [n for n in (intensity_name, ring_name, time_name) if n is not None]
    height, width, point_step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    dtype = _point_dtype(wanted, fields, ">" if msg.is_bigendian else "<", point_step, where)
    data = msg.data
    if height * width == 0:
        return PointCloud(stamp_ns, msg.header.frame_id, np.zeros((0, 3)))
    row_step = row_step or width * point_step
    needed = (height - 1) * row_step + width * point_step
    if len(data) < needed or row_step < width * point_step:
        raise BadDataError(
            f"{where}: data holds {len(data)} bytes, but {height}x{width} points of {point_step} bytes "
            f"with row_step {row_step} need {needed}"
        )
    points = np.ndarray(shape=(height, width), dtype=dtype, buffer=data, strides=(row_step, point_step)).reshape(-1)
    raw_xyz = _raw_xyz(points, fields, points.dtype["x"].str, data, row_step == width * point_step or height == 1)
    # NaN and Inf survive the sum (in float64: no finite float32 overflows it), cheaper than isfinite().all(1).
    finite = np.isfinite(raw_xyz @ np.ones(3))
    dropped = int(len(finite) - np.count_nonzero(finite))
    keep: slice | np.ndarray = slice(None) if dropped == 0 else finite
    # Selected before the cast: an organized sweep's no-returns (a sixth of the city's) cost nothing, and
    # selecting in the log's float32 moves half the bytes (0.9 against 1.9 ms for 64 x 1024 points).
    xyz = (raw_xyz[keep] if dropped else raw_xyz).astype(np.float64)

    times, start_ns = (None, stamp_ns) if time_name is None else \
        _point_times(points[time_name][keep], time_name, stamp_ns, where)
    # Copies, so that the cloud does not hold the log's decompressed chunk alive.
    intensity = np.ascontiguousarray(points[intensity_name][keep]) if intensity_name else None
    ring = np.ascontiguousarray(points[ring_name][keep]) if ring_name else None
    return PointCloud(
        stamp_ns=stamp_ns,
        frame_id=msg.header.frame_id,
        points_xyz=xyz,
        times=times,
        intensity=intensity,
        ring=ring,
        dropped_invalid=dropped,
        start_ns=start_ns,
    )


def _point_dtype(names: list[str], fields: dict[str, Any], order: str, point_step: int, where: str) -> np.dtype:
    """The structured dtype of one point's wanted fields, checked to fit in ``point_step``."""
    formats, offsets = [], []
    for name in names:
        f = fields[name]
        if f.datatype not in _DATATYPES:
            raise BadDataError(f"{where}: field '{name}' has unknown datatype {f.datatype}")
        formats.append(order + _DATATYPES[f.datatype])
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    if point_step <= 0 or max(o + dtype[n].itemsize for n, o in zip(names, offsets)) > point_step:
        raise BadDataError(f"{where}: fields do not fit in point_step {point_step}")
    return dtype


def _point_times(raw: np.ndarray, name: str, stamp_ns: int, where: str) -> tuple[np.ndarray | None, int]:
    """Seconds of each point from the sweep's first, and that first point's absolute time (ns);
    (None, the stamp) when the field is empty, constant or of no plausible unit."""
    if not len(raw):
        return None, stamp_ns
    unit = infer_time_unit(name, raw, np.issubdtype(raw.dtype, np.integer))
    if unit is None:
        log.warning("%s: time field '%s' is constant or of no plausible unit; ignoring it", where, name)
        return None, stamp_ns
    # Subtract in the raw integer type first so absolute nanoseconds keep their precision.
    first = raw.min()
    offset_ns = int(round(float(first) * unit.scale_to_s * 1e9))
    return (raw - first).astype(np.float64) * unit.scale_to_s, offset_ns if unit.absolute else stamp_ns + offset_ns


def _raw_xyz(points: np.ndarray, fields: dict[str, Any], x_format: str, data: Any, unpadded: bool) -> np.ndarray:
    """The (N, 3) coordinates: a strided view of the message in its own type when x, y, z lie side by
    side (the usual layout), else three field copies into float64."""
    x, y, z = fields["x"], fields["y"], fields["z"]
    size = np.dtype(x_format).itemsize
    if unpadded and x.datatype == y.datatype == z.datatype and y.offset == x.offset + size and z.offset == y.offset + size:
        return np.ndarray(shape=(len(points), 3), dtype=x_format, buffer=data, offset=x.offset,
                          strides=(points.strides[0], size))
    xyz = np.empty((len(points), 3), dtype=np.float64)
    for i, axis in enumerate("xyz"):
        xyz[:, i] = points[axis]
    return xyz


def encode_pointcloud2(
    points: np.ndarray, stamp_ns: int, frame_id: str, height: int = 1, big_endian: bool = False,
    row_padding: int = 0,
) -> dict[str, Any]:
    """A PointCloud2 message dict (for mcap-ros2-support's writer) from a structured array.

    The structured dtype's fields, offsets and itemsize become the PointFields and point_step, so
    any layout (padding, float64, odd time fields) can be written; ``row_padding`` adds bytes at
    the end of each row to exercise readers that must honour ``row_step``.
    """
    if points.dtype.names is None:
        raise BadDataError("encode_pointcloud2: points must be a structured array")
    if len(points) % height:
        raise BadDataError(f"encode_pointcloud2: {len(points)} points do not fill {height} rows")
    dtype = points.dtype.newbyteorder(">" if big_endian else "<")
    fields = []
    for name in points.dtype.names:
        field_dtype, offset = points.dtype[name], points.dtype.fields[name][1]  # type: ignore[index]  # names: fields
        code = field_dtype.base.str[1:]
        if code not in _DATATYPE_OF:
            raise BadDataError(f"encode_pointcloud2: field '{name}' of type {field_dtype} has no PointField datatype")
        count = int(np.prod(field_dtype.shape)) if field_dtype.shape else 1
        fields.append({"name": name, "offset": int(offset), "datatype": _DATATYPE_OF[code], "count": count})
    width = len(points) // height
    packed = np.zeros(len(points), dtype=dtype)  # zeroed, so padding bytes are deterministic
    for name in points.dtype.names:
        packed[name] = points[name]
    body = packed.view(np.uint8).reshape(height, width * dtype.itemsize)
    if row_padding:
        body = np.hstack((body, np.zeros((height, row_padding), np.uint8)))
    return {
        "header": {"stamp": stamp_dict(stamp_ns), "frame_id": frame_id},
        "height": height,
        "width": width,
        "fields": fields,
        "is_bigendian": big_endian,
        "point_step": dtype.itemsize,
        "row_step": width * dtype.itemsize + row_padding,
        "data": body.tobytes(),
        "is_dense": False,
    }


def stamp_dict(stamp_ns: int) -> dict[str, int]:
    """A ``builtin_interfaces/Time`` dict from nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}
