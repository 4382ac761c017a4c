"""Point clouds: numpy arrays and ROS 2 ``sensor_msgs/PointCloud2`` into
Locus's layout (float32 x, y, z at offsets 0, 4, 8, little-endian)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Union

import numpy as np
import numpy.typing as npt

from locus.v1 import types_pb2

#: A numpy (N, 3) or (H, W, 3) array of sensor-frame points in metres (NaN
#: marks no return), or a `locus.v1.PointCloud` passed on as it is.
PointsLike = Union[npt.ArrayLike, types_pb2.PointCloud]

# sensor_msgs/PointField datatypes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_DTYPES: dict[int, str] = {
    INT8: "i1",
    UINT8: "u1",
    INT16: "i2",
    UINT16: "u2",
    INT32: "i4",
    UINT32: "u4",
    FLOAT32: "f4",
    FLOAT64: "f8",
}
_NAMES: dict[int, str] = {
    INT8: "INT8",
    UINT8: "UINT8",
    INT16: "INT16",
    UINT16: "UINT16",
    INT32: "INT32",
    UINT32: "UINT32",
    FLOAT32: "FLOAT32",
    FLOAT64: "FLOAT64",
}


class CloudLayoutError(ValueError):
    """A PointCloud2 whose layout cannot be read (the message says what is wrong)."""


def to_proto(points: PointsLike, frame_id: str = "") -> types_pb2.PointCloud:
    """The wire cloud of a numpy (N, 3) or (H, W, 3) array (kept organised)."""
    if isinstance(points, types_pb2.PointCloud):
        return points
    a, height, width = _checked(points)
    data = np.ascontiguousarray(a, dtype="<f4").tobytes()
    return types_pb2.PointCloud(data=data, point_step=12, width=width, height=height, frame_id=frame_id)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        if n:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def encode_request(head: bytes, field_number: int, points: PointsLike, frame_id: str = "") -> bytes:
    """A serialized request: `head` (the request without its cloud, serialized)
    followed by the cloud as field `field_number`.

    Protobuf parses concatenated fields as one message, so the points are
    copied once, from the array into the request's bytes, instead of into a
    message, then into its serialization (4.7 ms more for a 640x480 cloud).
    """
    if isinstance(points, types_pb2.PointCloud):
        data: Union[bytes, memoryview] = points.data
        rest = types_pb2.PointCloud(
            point_step=points.point_step, width=points.width, height=points.height, frame_id=points.frame_id
        ).SerializeToString()
    else:
        a, height, width = _checked(points)
        data = np.ascontiguousarray(a, dtype="<f4").data.cast("B")
        rest = types_pb2.PointCloud(point_step=12, width=width, height=height, frame_id=frame_id).SerializeToString()
    data_field = b"\x0a" + _varint(len(data))  # PointCloud.data = 1, length-delimited
    cloud_len = len(data_field) + len(data) + len(rest)
    tag = _varint(field_number << 3 | 2)
    return b"".join([head, tag, _varint(cloud_len), data_field, data, rest])


def _checked(points: npt.ArrayLike) -> tuple[npt.NDArray[Any], int, int]:
    a = np.asarray(points)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"points: expected a numeric array, got dtype {a.dtype}")
    if a.ndim == 2 and a.shape[1] == 3:
        return a, 1, a.shape[0]
    if a.ndim == 3 and a.shape[2] == 3:
        return a, a.shape[0], a.shape[1]
    raise ValueError(f"points: expected shape (N, 3) or (H, W, 3), got {a.shape}")


def from_proto(cloud: types_pb2.PointCloud) -> npt.NDArray[np.float32]:
    """The (N, 3) float32 points of a wire cloud (e.g. a Segment region)."""
    step = cloud.point_step or 12
    if step < 12 or len(cloud.data) % step:
        raise CloudLayoutError(f"point_step {step} does not divide {len(cloud.data)} bytes")
    n = len(cloud.data) // step
    out = np.ndarray((n, 3), dtype="<f4", buffer=cloud.data, strides=(step, 4))
    return out.astype(np.float32)


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, Mapping):
        if name not in obj:
            raise CloudLayoutError(f"PointCloud2 has no {name!r}")
        return obj[name]
    if not hasattr(obj, name):
        raise CloudLayoutError(f"PointCloud2 has no {name!r}")
    return getattr(obj, name)


def cloud_from_pointcloud2(msg: Any) -> npt.NDArray[np.float32]:
    """The x, y, z of anything shaped like ROS 2 ``sensor_msgs/PointCloud2``.

    Reads `fields` (each with `name`, `offset`, `datatype`, `count`),
    `point_step`, `row_step` (rows may be padded), `is_bigendian`, `height`,
    `width` and `data` (bytes, bytearray, array.array, memoryview or a list
    of ints); attributes or mapping keys both work. x, y and z may be FLOAT32
    or FLOAT64 at any offsets, in either byte order; other fields (rgb,
    intensity, padding) are dropped.

    Returns float32 points of shape (height, width, 3) for an organised cloud
    (height > 1), else (width, 3). Raises `CloudLayoutError` for a layout it
    cannot read.
    """
    height = int(_get(msg, "height"))
    width = int(_get(msg, "width"))
    point_step = int(_get(msg, "point_step"))
    row_step = int(_get(msg, "row_step"))
    big = bool(_get(msg, "is_bigendian"))
    raw = _get(msg, "data")
    try:
        data = np.frombuffer(memoryview(raw).cast("B"), dtype=np.uint8)
    except TypeError:
        data = np.asarray(raw, dtype=np.uint8)
    if height < 0 or width < 0:
        raise CloudLayoutError(f"height {height} and width {width} must not be negative")
    fields: dict[str, tuple[int, int, int]] = {}
    for f in _get(msg, "fields"):
        name = str(_get(f, "name"))
        count = int(f["count"] if isinstance(f, Mapping) and "count" in f else getattr(f, "count", 1))
        fields[name] = (int(_get(f, "offset")), int(_get(f, "datatype")), count)
    order = ">" if big else "<"
    dtypes = []
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CloudLayoutError(f"PointCloud2 has no {axis!r} field (fields: {sorted(fields)})")
        offset, datatype, count = fields[axis]
        if datatype not in (FLOAT32, FLOAT64):
            raise CloudLayoutError(
                f"field {axis!r} is {_NAMES.get(datatype, f'datatype {datatype}')}; x, y and z must be FLOAT32 or FLOAT64"
            )
        if count != 1:
            raise CloudLayoutError(f"field {axis!r} has count {count}; expected 1")
        size = 4 if datatype == FLOAT32 else 8
        if offset < 0 or offset + size > point_step:
            raise CloudLayoutError(f"field {axis!r} at offset {offset} ({size} bytes) does not fit point_step {point_step}")
        dtypes.append(np.dtype(order + _DTYPES[datatype]))
    if width and row_step < width * point_step:
        raise CloudLayoutError(f"row_step {row_step} is less than width {width} x point_step {point_step}")
    if data.size < height * row_step:
        raise CloudLayoutError(f"data holds {data.size} bytes; height {height} x row_step {row_step} needs {height * row_step}")
    out = np.empty((height, width, 3), dtype=np.float32)
    if height and width:
        for i, axis in enumerate(("x", "y", "z")):
            offset = fields[axis][0]
            view = np.ndarray((height, width), dtype=dtypes[i], buffer=data, offset=offset, strides=(row_step, point_step))
            out[:, :, i] = view
    return out if height > 1 else out.reshape(width * height, 3)


def cloud_from_depth(image: Any, camera_info: Any) -> npt.NDArray[np.float32]:
    """Sensor-frame points (height, width, 3) of a depth image and its intrinsics.

    `image` is shaped like ROS ``sensor_msgs/Image``: `height`, `width`,
    `encoding` ("16UC1" in millimetres or "32FC1" in metres), `is_bigendian`,
    `step` (bytes a row, rows may be padded) and `data`. `camera_info` like
    ``sensor_msgs/CameraInfo``: `k` (or `K`), the row-major 3×3 with fx, fy,
    cx, cy, and `d` with `distortion_model`. The image must be rectified:
    non-zero distortion coefficients raise `CloudLayoutError` rather than
    being silently ignored. A depth of 0 (or NaN) is no return: NaN.

    The pinhole model, optical frame (x right, y down, z forward):
    x = (u − cx)·z / fx, y = (v − cy)·z / fy.
    """
    height, width = int(_get(image, "height")), int(_get(image, "width"))
    encoding = str(_get(image, "encoding")).upper()
    step = int(_get(image, "step"))
    big = bool(_get(image, "is_bigendian"))
    if encoding in ("16UC1", "MONO16"):
        dtype, scale = np.dtype((">" if big else "<") + "u2"), 1e-3
    elif encoding == "32FC1":
        dtype, scale = np.dtype((">" if big else "<") + "f4"), 1.0
    else:
        raise CloudLayoutError(f"depth encoding {encoding!r}: expected 16UC1 (mm) or 32FC1 (m)")
    if step < width * dtype.itemsize:
        raise CloudLayoutError(f"step {step} is less than width {width} x {dtype.itemsize} bytes")
    raw = _get(image, "data")
    try:
        data = np.frombuffer(memoryview(raw).cast("B"), dtype=np.uint8)
    except TypeError:
        data = np.asarray(raw, dtype=np.uint8)
    if data.size < height * step:
        raise CloudLayoutError(f"data holds {data.size} bytes; height {height} x step {step} needs {height * step}")
    k = camera_info["k"] if isinstance(camera_info, Mapping) and "k" in camera_info else getattr(camera_info, "k", None)
    if k is None:
        k = _get(camera_info, "K")
    k = np.asarray(k, dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise CloudLayoutError(f"camera_info.k has {k.size} values; expected the 9 of a 3x3")
    fx, cx, fy, cy = k[0], k[2], k[4], k[5]
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise CloudLayoutError(f"camera_info.k: fx {fx} and fy {fy} must be positive and finite")
    d = camera_info.get("d", ()) if isinstance(camera_info, Mapping) else getattr(camera_info, "d", getattr(camera_info, "D", ()))
    if np.any(np.asarray(d, dtype=np.float64) != 0):
        model = (
            camera_info.get("distortion_model", "")
            if isinstance(camera_info, Mapping)
            else getattr(camera_info, "distortion_model", "")
        )
        raise CloudLayoutError(
            f"camera_info has {model or 'a'} distortion {list(d)}, which is not applied: rectify the image first"
        )
    depth = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(step, dtype.itemsize)).astype(np.float32) * np.float32(
        scale
    )
    depth[depth <= 0] = np.nan
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    out = np.empty((height, width, 3), dtype=np.float32)
    out[..., 0] = (u - np.float32(cx)) * depth / np.float32(fx)
    out[..., 1] = (v - np.float32(cy)) * depth / np.float32(fy)
    out[..., 2] = depth
    return out
