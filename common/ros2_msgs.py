"""ROS 2 messages <-> tta frames: pure conversions (numpy + rosbags' CDR), no Zenoh.

Used by the ``ros2_bridge`` service (live) and by ``tta export ros2`` / ``tta import rosbag``
(offline), so each conversion exists once. CDR (de)serialisation is rosbags' (no ROS install);
types missing from its store (grid_map_msgs) are registered from their ``.msg`` text. Two hot
paths are hand-written CDR, tested byte for byte against rosbags: :func:`gridmap_cdr` (out) and
:func:`pointcloud2_from_cdr` (in, the points as a view).

Frames (REP-103: x forward, y left, z up, metres, radians; REP-105): the pipeline's ``world`` frame
is the LiDAR odometry's continuous (locally accurate, slowly drifting) frame: REP-105's ``odom``; ``robot`` is
``base_link``; ``lidar`` / ``camera`` keep the frame id the driver used (remembered from input).
Stamps are sensor time (``stamp_ns``) -> ``builtin_interfaces/Time``.

Key layouts of the two Zenoh styles, liveliness tokens and the rmw_zenoh attachment: :mod:`common.ros2_keys`.

Cost of a cell for Nav2 (:func:`cost_from_density`): a monotone map from the expected mass density
d (kg/m²) to 0..100: ``round(100 * log1p(d / COST_REF_KG_M2) / log1p(COST_LETHAL_KG_M2 / COST_REF_KG_M2))``
clipped to 0..100, −1 where the cell is unknown. With the paper's classes grass (20 kg/m²) costs 39
and anything at or above 2400 kg/m² (not plants) is lethal (100).
"""
from __future__ import annotations

import functools
import struct
from typing import Any

import numpy as np

from common.frames import CameraRaw, DensityCloud, Grid, LidarScan, PathScores, RgbImage
from common.plants import plants_probability

#: ROS 2 distribution whose message definitions (and RIHS01 type hashes) are used
STORE = "ROS2_JAZZY"

#: grid_map_msgs (ROS 2 branch of ANYbotics/grid_map) as .msg text: not in rosbags' store
GRID_MAP_MSGS = {
    "grid_map_msgs/msg/GridMapInfo": "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n",
    "grid_map_msgs/msg/GridMap": ("std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\n"
                                  "string[] basic_layers\nstd_msgs/Float32MultiArray[] data\n"
                                  "uint16 outer_start_index\nuint16 inner_start_index\n"),
}

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
TWIST = "geometry_msgs/msg/Twist"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
GRID_MAP = "grid_map_msgs/msg/GridMap"
PATH = "nav_msgs/msg/Path"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"

#: default ROS 2 topics (the ros2_bridge option defaults; ``tta export ros2`` writes these)
DEFAULT_TOPICS = {
    "lidar_topic": "/points", "raw_topic": "/cms/image_raw", "rgb_topic": "/camera/color/image_raw",
    "camera_info_topic": "/camera/color/camera_info", "tf_static_topic": "/tf_static", "odometry_topic": "",
    "imu_topic": "", "cmd_vel_topic": "", "occupancy_topic": "/tta/occupancy", "gridmap_topic": "/tta/grid_map", "path_topic": "/tta/path",
    "cloud_topic": "/tta/cloud",
}
#: suffix of the candidates' MarkerArray topic after ``path_topic``
CANDIDATES_SUFFIX = "/candidates"

#: REP-105 frame ids of the pipeline's frames
WORLD_FRAME = "odom"
ROBOT_FRAME = "base_link"

#: the cost map (module docstring): reference and lethal mass densities, kg/m²
COST_REF_KG_M2 = 1.0
COST_LETHAL_KG_M2 = 2400.0


@functools.lru_cache(maxsize=1)
def typestore():
    """rosbags' ROS 2 typestore with grid_map_msgs registered (built once per process)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(getattr(Stores, STORE))
    types: dict = {}
    for name, text in GRID_MAP_MSGS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def serialize(msg: Any, typename: str) -> bytes | bytearray:
    """A message -> CDR bytes (little-endian, with the 4-byte encapsulation header, as DDS sends it).

    rosbags returns a memoryview of the bytearray it wrote: that bytearray itself is returned (no
    copy; a 4.5 MB GridMap copy costs as much as its serialisation)."""
    mv = typestore().serialize_cdr(msg, typename)
    base = getattr(mv, "obj", None)
    if isinstance(base, bytes | bytearray) and len(base) == mv.nbytes:
        return base
    return bytes(mv)


def deserialize(data: bytes | memoryview, typename: str) -> Any:
    """CDR bytes -> message; raises :class:`RosInputError` ``cdr`` on anything undecodable."""
    try:
        return typestore().deserialize_cdr(bytes(data), typename)
    except Exception as e:
        raise RosInputError("cdr", f"cannot deserialize {typename}: {type(e).__name__}: {e}") from None


def msg(typename: str, **fields: Any) -> Any:
    """Build a message of ``typename`` from keyword fields."""
    return typestore().types[typename](**fields)


def type_hash(typename: str) -> str:
    """The RIHS01 type hash ROS 2 (Iron and later) computes for ``typename`` (``RIHS01_<sha256 hex>``)."""
    return typestore().hash_rihs01(typename)


def dds_type_name(typename: str) -> str:
    """``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs::msg::dds_::PointCloud2_`` (the DDS/rmw_zenoh name)."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


class RosInputError(ValueError):
    """A ROS message the bridge cannot convert: ``reason`` is a short counter name, ``detail`` says why."""

    def __init__(self, reason: str, detail: str):
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}")


# --- time and transforms ------------------------------------------------------------------------


def stamp_ns(header: Any) -> int:
    s = header.stamp
    return int(s.sec) * 1_000_000_000 + int(getattr(s, "nanosec", getattr(s, "nsec", 0)))


def ros_time(ns: int) -> Any:
    ns = max(0, int(ns))
    return msg("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ns: int, frame_id: str) -> Any:
    return msg("std_msgs/msg/Header", stamp=ros_time(ns), frame_id=frame_id)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (x, y, z, w), w ≥ 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    return -q if q[3] < 0 else q


def matrix_from_quat(x: float, y: float, z: float, w: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = np.array([x, y, z, w], np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise RosInputError("bad_quaternion", f"quaternion ({x}, {y}, {z}, {w}) has no direction")
    return Rotation.from_quat(q / n).as_matrix()


def pose_msg(T: np.ndarray) -> Any:
    q = quat_from_matrix(T[:3, :3])
    return msg("geometry_msgs/msg/Pose", position=msg("geometry_msgs/msg/Point", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
               orientation=msg("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def planar_pose_msg(x: float, y: float, yaw: float, z: float = 0.0) -> Any:
    return msg("geometry_msgs/msg/Pose", position=msg("geometry_msgs/msg/Point", x=float(x), y=float(y), z=float(z)),
               orientation=msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2))))


def transform_matrix(t: Any) -> np.ndarray:
    """geometry_msgs/Transform -> 4×4 ``T_parent_child``."""
    v, r = t.translation, t.rotation
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(r.x, r.y, r.z, r.w)
    T[:3, 3] = (v.x, v.y, v.z)
    if not np.isfinite(T).all():
        raise RosInputError("non_finite", "transform holds NaN or inf")
    return T


def tf_transforms(m: Any) -> list[tuple[str, str, np.ndarray]]:
    """tf2_msgs/TFMessage -> ``[(parent, child, T_parent_child)]`` (frame ids without a leading '/')."""
    out = []
    for ts in m.transforms:
        parent, child = ts.header.frame_id.lstrip("/"), ts.child_frame_id.lstrip("/")
        if not parent or not child:
            raise RosInputError("missing_frame_id", "a transform without frame_id or child_frame_id")
        out.append((parent, child, transform_matrix(ts.transform)))
    return out


class TfTree:
    """Static transforms (``/tf_static``) by child frame; :meth:`lookup` chains them (``T_target_source``)."""

    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        self.parent[child] = (parent, np.asarray(T_parent_child, np.float64))

    def _to_root(self, frame: str) -> tuple[str, np.ndarray]:
        T, seen = np.eye(4), set()
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            p, T_pc = self.parent[frame]
            T = T_pc @ T
            frame = p
        return frame, T

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_source`` (maps points in ``source`` to ``target``), or None when not connected."""
        rt, T_rt = self._to_root(target)
        rs, T_rs = self._to_root(source)
        if rt != rs:
            return None
        return np.linalg.inv(T_rt) @ T_rs


# --- PointCloud2 -> LidarScan ---------------------------------------------------------------------

#: sensor_msgs/PointField datatype -> numpy type
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
#: field names per quantity, first match wins. Hesai ROS 2 driver: intensity f4, ring u2,
#: timestamp f8 (absolute s); Ouster ouster-ros: intensity f4, t u4 (ns after header stamp), ring u2;
#: Velodyne: intensity f4, time f4 (s after stamp), ring u2.
INTENSITY_NAMES = ("intensity", "reflectivity", "i")
TIME_NAMES = ("timestamp", "t", "time", "time_stamp", "offset_time")
RING_NAMES = ("ring", "channel", "laser_id", "line")
#: a time above this (s) is absolute (epoch), not relative to the sweep start
ABSOLUTE_TIME_S = 1e6


def pointcloud2_fields(m: Any) -> dict[str, np.ndarray]:
    """A PointCloud2 -> ``{name: (N,) array}`` read through its own layout (fields, point_step,
    row_step, height × width, endianness); padding anywhere is skipped. Raises
    :class:`RosInputError` (``bad_field``, ``point_step``, ``row_step``, ``truncated``)."""
    order = ">" if m.is_bigendian else "<"
    h, w, step, row = int(m.height), int(m.width), int(m.point_step), int(m.row_step)
    names, formats, offsets = [], [], []
    for f in m.fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise RosInputError("bad_field", f"field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        count = max(1, int(f.count))
        if int(f.offset) + base.itemsize * count > step:
            raise RosInputError("point_step", f"field {f.name!r} at offset {f.offset} does not fit point_step {step}")
        if not f.name or f.name in names:
            continue
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    if step <= 0:
        raise RosInputError("point_step", f"point_step {step}")
    if row < w * step:
        raise RosInputError("row_step", f"row_step {row} < width {w} × point_step {step}")
    data = np.asarray(m.data, dtype=np.uint8).reshape(-1)
    if data.size < h * row:
        raise RosInputError("truncated", f"{data.size} data bytes for {h} rows of {row} bytes")
    if h * w == 0:
        return {n: np.zeros(0) for n in names}
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if row == w * step:
        pts = data[: h * row].view(dt)
    else:  # row padding: drop each row's tail
        pts = np.ascontiguousarray(data[: h * row].reshape(h, row)[:, : w * step]).reshape(-1).view(dt)
    return {n: (pts[n][:, 0] if pts[n].ndim > 1 else pts[n]) for n in names}


def _pick(fields: dict[str, np.ndarray], names: tuple[str, ...], what: str) -> np.ndarray:
    for n in names:
        if n in fields:
            return fields[n]
    raise RosInputError("missing_field", f"no {what} field (one of {', '.join(names)}; has {', '.join(fields) or 'none'})")


def pointcloud2_to_scan(m: Any, robot: str, seq: int, sensor: str = "lidar") -> tuple[LidarScan, int]:
    """A PointCloud2 (Hesai, Ouster, Velodyne layouts) -> (LidarScan in the sensor frame, points removed).

    x, y, z, intensity, per-point time and ring must be there (``missing_field``). Points with a
    non-finite or all-zero position (no return in an organised cloud) are removed and counted.
    Per-point times: integer = ns, float = s; absolute (epoch) times make ``stamp_ns`` the earliest
    point's time, relative ones are taken after the header stamp.
    """
    f = pointcloud2_fields(m)
    for c in ("x", "y", "z"):
        if c not in f:
            raise RosInputError("missing_field", f"no {c} field (has {', '.join(f) or 'none'})")
    inten = _pick(f, INTENSITY_NAMES, "intensity")
    times = _pick(f, TIME_NAMES, "per-point time")
    ring = _pick(f, RING_NAMES, "ring")
    x, y, z = (np.asarray(f[c], np.float32) for c in ("x", "y", "z"))
    # one contiguous pass decides validity: r2 is NaN/inf when any coordinate is (or beyond 1e19 m,
    # garbage), 0 at no return
    with np.errstate(over="ignore", invalid="ignore"):
        r2 = x * x + y * y + z * z
        t_s = times * 1e-9 if times.dtype.kind in "iu" else times.astype(np.float64)
        inten32 = inten.astype(np.float32)
    keep = (r2 > 0) & np.isfinite(r2)
    if inten.dtype.kind == "f":
        keep &= np.isfinite(inten32)
    if times.dtype.kind == "f":
        keep &= np.isfinite(t_s)
    n_keep = int(np.count_nonzero(keep))
    removed = keep.size - n_keep
    if n_keep == 0:
        raise RosInputError("empty", f"no valid point in {int(m.height) * int(m.width)}")
    if removed:
        x, y, z, t_s, inten32, ring = x[keep], y[keep], z[keep], t_s[keep], inten32[keep], ring[keep]
    xyz = np.empty((n_keep, 3), np.float32)
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = x, y, z
    if ring.dtype != np.uint16 and (int(ring.min()) < 0 or int(ring.max()) > 65535):
        raise RosInputError("bad_field", "ring values do not fit uint16")
    stamp = stamp_ns(m.header)
    t0 = float(t_s.min())
    if t0 > ABSOLUTE_TIME_S:  # absolute epoch seconds (Hesai)
        stamp = int(round(t0 * 1e9))
        rel = t_s - t0
    elif t0 < 0:
        stamp += int(round(t0 * 1e9))
        rel = t_s - t0
    else:
        rel = t_s
    scan = LidarScan(robot=robot, seq=seq, stamp_ns=max(0, stamp), frame_id="lidar", points=xyz, intensity=inten32,
                     point_time_s=rel.astype(np.float32), ring=ring.astype(np.uint16), sensor=sensor)
    return scan, removed


def scan_to_pointcloud2(scan: LidarScan, frame_id: str, organised: bool = False) -> Any:
    """LidarScan -> PointCloud2 in the Ouster layout (x y z intensity f4, t u4 ns, ring u2, 2 bytes
    padding: point_step 24). The inverse of :func:`pointcloud2_to_scan` for tests and export."""
    n = len(scan.points)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"], "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = scan.points[:, 0], scan.points[:, 1], scan.points[:, 2]
    a["intensity"], a["ring"] = scan.intensity, scan.ring
    a["t"] = np.round(scan.point_time_s.astype(np.float64) * 1e9).astype(np.uint32)
    return _cloud(a, frame_id, scan.stamp_ns, [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("t", 6), ("ring", 4)])


def _cloud(a: np.ndarray, frame_id: str, ns: int, fields: list[tuple[str, int]], height: int = 1) -> Any:
    pf = [msg("sensor_msgs/msg/PointField", name=name, offset=int(a.dtype.fields[name][1]), datatype=dt, count=1)
          for name, dt in fields]
    width = len(a) // height if height else 0
    return msg(POINTCLOUD2, header=header(ns, frame_id), height=height, width=width, fields=pf, is_bigendian=False,
               point_step=a.dtype.itemsize, row_step=a.dtype.itemsize * width,
               data=np.frombuffer(a.tobytes(), np.uint8), is_dense=True)


# --- images ---------------------------------------------------------------------------------------

COLOUR = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0))}
RAW8 = ("mono8", "8uc1", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")
RAW16 = ("mono16", "16uc1", "bayer_rggb16", "bayer_bggr16", "bayer_gbrg16", "bayer_grbg16")


def image_kind(encoding: str) -> str:
    """``rgb`` (colour -> RgbImage), ``raw`` (single channel -> CameraRaw) or raise ``encoding``."""
    enc = str(encoding).lower()
    if enc in COLOUR:
        return "rgb"
    if enc in RAW8 or enc in RAW16:
        return "raw"
    raise RosInputError("encoding", f"image encoding {encoding!r} is not supported (colour: {', '.join(COLOUR)}; "
                                    f"raw: {', '.join(RAW8 + RAW16)})")


def image_pixels(m: Any) -> np.ndarray:
    """sensor_msgs/Image -> H×W×3 uint8 RGB (colour) or H×W uint16 (raw mosaic, digital numbers)."""
    enc = str(m.encoding).lower()
    kind = image_kind(enc)
    h, w, step = int(m.height), int(m.width), int(m.step)
    bpp = COLOUR[enc][0] if kind == "rgb" else (1 if enc in RAW8 else 2)
    if h <= 0 or w <= 0:
        raise RosInputError("empty", f"image of {h}×{w} pixels")
    if step < w * bpp:
        raise RosInputError("row_step", f"step {step} < width {w} × {bpp} bytes")
    data = np.asarray(m.data, dtype=np.uint8).reshape(-1)
    if data.size < h * step:
        raise RosInputError("truncated", f"{data.size} bytes for {h} rows of {step} bytes")
    rows = data[: h * step].reshape(h, step)[:, : w * bpp]
    if kind == "rgb":
        ch, idx = COLOUR[enc]
        return np.ascontiguousarray(rows.reshape(h, w, ch)[:, :, list(idx)])
    if bpp == 1:
        return rows.astype(np.uint16)
    return np.ascontiguousarray(rows).view(">u2" if m.is_bigendian else "<u2").astype(np.uint16)


def compressed_pixels(m: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg/png) -> H×W×3 uint8 RGB, or H×W uint16 for a mono16 PNG."""
    import cv2

    buf = np.asarray(m.data, dtype=np.uint8).reshape(-1)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise RosInputError("encoding", f"CompressedImage format {m.format!r}: cannot decode {buf.size} bytes")
    if img.ndim == 2:
        return img.astype(np.uint16)
    return np.ascontiguousarray(img[:, :, [2, 1, 0]] if img.shape[2] >= 3 else img[:, :, 0])


def image_to_frame(pixels: np.ndarray, robot: str, seq: int, ns: int, bits: int,
                   intrinsics: tuple[np.ndarray, np.ndarray] | None, T_cam_lidar: np.ndarray,
                   exposure_s: float = 0.01, gain: float = 1.0) -> RgbImage | CameraRaw:
    """Pixels from :func:`image_pixels` -> RgbImage (K, distortion, T_cam_lidar) or CameraRaw."""
    if pixels.ndim == 3:
        K, D = intrinsics if intrinsics is not None else (np.eye(3), np.zeros(0))
        return RgbImage(robot=robot, seq=seq, stamp_ns=ns, frame_id="camera", image=pixels, K=K, distortion=D,
                        T_cam_lidar=T_cam_lidar)
    return CameraRaw(robot=robot, seq=seq, stamp_ns=ns, frame_id="camera", mosaic=pixels, exposure_s=exposure_s,
                     gain=gain, bit_depth=bits)


def image_bits(encoding: str) -> int:
    return 8 if str(encoding).lower() in RAW8 or str(encoding).lower() in COLOUR else 16


def camera_info_intrinsics(m: Any) -> tuple[np.ndarray, np.ndarray]:
    """sensor_msgs/CameraInfo (ROS 2 ``k``/``d`` or ROS 1 ``K``/``D``) -> (K 3×3, distortion), pixels."""
    k, d = (m.k, m.d) if hasattr(m, "k") else (m.K, m.D)
    K = np.asarray(k, np.float64).reshape(-1)
    D = np.asarray(d, np.float64).reshape(-1)
    if K.size != 9 or not np.isfinite(K).all() or not np.isfinite(D).all():
        raise RosInputError("bad_camera_info", f"K has {K.size} values or holds NaN")
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RosInputError("bad_camera_info", "K has no positive focal lengths (uncalibrated camera)")
    return K, D


# --- odometry and IMU (passed on) -----------------------------------------------------------------


def odometry_arrays(m: Any) -> dict[str, Any]:
    """nav_msgs/Odometry -> ``T_parent_child`` 4×4, twist (6,) in child frame, covariances, frame ids."""
    p = m.pose.pose
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
    T[:3, 3] = (p.position.x, p.position.y, p.position.z)
    tw = m.twist.twist
    twist = np.array([tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z])
    if not (np.isfinite(T).all() and np.isfinite(twist).all()):
        raise RosInputError("non_finite", "odometry holds NaN or inf")
    return {"T": T, "twist": twist, "pose_cov": np.asarray(m.pose.covariance, np.float64).reshape(6, 6),
            "twist_cov": np.asarray(m.twist.covariance, np.float64).reshape(6, 6),
            "frame_id": m.header.frame_id, "child_frame_id": m.child_frame_id, "stamp_ns": stamp_ns(m.header)}


def twist_arrays(m: Any) -> dict[str, np.ndarray]:
    """geometry_msgs/Twist (``cmd_vel``, body frame) -> linear (3,) m/s and angular (3,) rad/s."""
    lin = np.array([m.linear.x, m.linear.y, m.linear.z], np.float64)
    ang = np.array([m.angular.x, m.angular.y, m.angular.z], np.float64)
    if not (np.isfinite(lin).all() and np.isfinite(ang).all()):
        raise RosInputError("non_finite", "twist holds NaN or inf")
    return {"linear": lin, "angular": ang}


def imu_arrays(m: Any) -> dict[str, Any]:
    """sensor_msgs/Imu -> orientation (x, y, z, w), angular velocity rad/s, linear acceleration m/s².

    A field whose covariance starts with −1 is one the IMU does not provide (sensor_msgs/Imu's
    convention): it comes out all zero, which is what tta's ``ImuSample`` means by "not measured"
    (a zero quaternion is no orientation, a zero rate vector no gyro, a zero acceleration no gravity
    cue), whatever the driver left in the message (often the identity quaternion, which would
    otherwise read as "level"). With none of the three provided the message says nothing."""
    o, g, a = m.orientation, m.angular_velocity, m.linear_acceleration
    out = {"orientation_xyzw": np.array([o.x, o.y, o.z, o.w], np.float64),
           "gyro_rad_s": np.array([g.x, g.y, g.z], np.float64),
           "accel_m_s2": np.array([a.x, a.y, a.z], np.float64),
           "frame_id": m.header.frame_id, "stamp_ns": stamp_ns(m.header)}
    absent = [name for name, cov in (("orientation_xyzw", m.orientation_covariance),
                                     ("gyro_rad_s", m.angular_velocity_covariance),
                                     ("accel_m_s2", m.linear_acceleration_covariance))
              if len(cov) and float(cov[0]) == -1.0]
    if len(absent) == 3:
        raise RosInputError("empty", "IMU message provides no orientation, rate or acceleration (covariances −1)")
    for name in absent:
        out[name] = np.zeros_like(out[name])
    if not (np.isfinite(out["gyro_rad_s"]).all() and np.isfinite(out["accel_m_s2"]).all()):
        raise RosInputError("non_finite", "IMU rates hold NaN or inf")
    return out


# --- outputs: grid -> OccupancyGrid / GridMap ------------------------------------------------------


def cost_from_density(density_kg_m2: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """Expected mass density (kg/m²) -> Nav2 occupancy cost int8 0..100, −1 where unknown
    (``known`` false, or density NaN). Monotone non-decreasing in the density (module docstring)."""
    d = np.asarray(density_kg_m2, np.float32)
    scale = np.float32(100.0 / np.log1p(COST_LETHAL_KG_M2 / COST_REF_KG_M2))
    # in place, one array: log(max(d/ref, 0) + 1) * scale, capped at 100 (log, not log1p: 7× faster
    # in float32 and the same to 1e-7 here); NaN stays NaN through every step and marks unknown
    c = np.multiply(d, np.float32(1.0 / COST_REF_KG_M2), dtype=np.float32)
    np.maximum(c, np.float32(0), out=c)
    c += np.float32(1)
    np.log(c, out=c)
    c *= scale
    np.minimum(c, np.float32(100), out=c)
    np.rint(c, out=c)
    unknown = np.isnan(c)
    if known is not None:
        unknown |= ~(np.asarray(known) > 0.5)
    with np.errstate(invalid="ignore"):
        out = c.astype(np.int8)
    np.putmask(out, unknown, np.int8(-1))  # 2× faster than out[unknown] = -1
    return out


def _known(grid: Grid) -> np.ndarray | None:
    return grid.layers.get("known")


def grid_cost(grid: Grid) -> np.ndarray:
    """The grid's cost layer (int8 0..100, −1 unknown) from its ``density_kg_m2`` and ``known`` layers."""
    if "density_kg_m2" not in grid.layers:
        raise RosInputError("missing_layer", f"grid has no density_kg_m2 layer (layers: {', '.join(grid.layers)})")
    return cost_from_density(grid.layers["density_kg_m2"], _known(grid))


def grid_to_occupancy(grid: Grid, frame_id: str = WORLD_FRAME, cost: np.ndarray | None = None) -> Any:
    """Grid (``density_kg_m2`` layer, row = y, col = x) -> nav_msgs/OccupancyGrid of the cost.

    ``info.origin`` is the corner of cell (0, 0) (``grid.origin_xy``), data row-major from it: the
    same layout as the grid, so no flip."""
    rows, cols = grid.shape
    cost = grid_cost(grid) if cost is None else cost
    info = msg("nav_msgs/msg/MapMetaData", map_load_time=ros_time(grid.stamp_ns), resolution=float(grid.resolution_m),
               width=int(cols), height=int(rows),
               origin=planar_pose_msg(float(grid.origin_xy[0]), float(grid.origin_xy[1]), 0.0))
    return msg(OCCUPANCY_GRID, header=header(grid.stamp_ns, frame_id), info=info,
               data=np.ascontiguousarray(cost).reshape(-1))


def occupancy_arrays(m: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """OccupancyGrid -> (cost int8 rows×cols, origin_xy, resolution): for tests and tools."""
    i = m.info
    return (np.asarray(m.data, np.int8).reshape(int(i.height), int(i.width)),
            np.array([i.origin.position.x, i.origin.position.y]), float(i.resolution))


#: grid layers that hold a number (not NaN) in unknown cells (the grid publisher's density is the
#: robot mass there, max_height 0): set to NaN in the GridMap, grid_map's "no data". The other layers
#: keep their own marks (ground_z, p_plants NaN; class −1).
UNKNOWN_AS_NUMBER = ("density_kg_m2", "max_height")


def grid_to_gridmap(grid: Grid, frame_id: str = WORLD_FRAME, cost: np.ndarray | None = None) -> Any:
    """Grid -> grid_map_msgs/GridMap with every layer (float32; NaN where unknown, see
    :data:`UNKNOWN_AS_NUMBER`) plus ``cost`` (0..100, NaN unknown).

    grid_map stores each layer as an Eigen column-major matrix whose index (0, 0) is the cell at
    the map's +x, +y corner, the first index running towards −x and the second towards −y; its
    message layout is ``dim[0] = column_index`` (size = cells along y), ``dim[1] = row_index``
    (cells along x). In our layout (row = y, col = x from the −x, −y corner) that is the layer
    flipped in both axes, flattened row-major. ``info.pose`` is the map's centre."""
    rows, cols = grid.shape
    res = float(grid.resolution_m)
    known = _known(grid)
    unknown = None if known is None else np.ascontiguousarray(~(np.asarray(known) > 0.5)[::-1, ::-1])
    names, data = [], []
    for name, layer in grid.layers.items():
        flipped = np.asarray(layer, np.float32)[::-1, ::-1]  # grid_map's index order (docstring)
        if unknown is not None and name in UNKNOWN_AS_NUMBER:
            a = np.where(unknown, np.float32(np.nan), flipped)
        else:
            a = np.ascontiguousarray(flipped)
        names.append(name)
        data.append(a)
    if "density_kg_m2" in grid.layers:
        names.append("cost")
        c = (grid_cost(grid) if cost is None else cost)[::-1, ::-1].astype(np.float32)
        np.putmask(c, c < 0, np.float32(np.nan))
        data.append(c)
    dims = [msg("std_msgs/msg/MultiArrayDimension", label="column_index", size=int(rows), stride=int(rows * cols)),
            msg("std_msgs/msg/MultiArrayDimension", label="row_index", size=int(cols), stride=int(cols))]
    layout = msg("std_msgs/msg/MultiArrayLayout", dim=dims, data_offset=0)
    arrays = [msg("std_msgs/msg/Float32MultiArray", layout=layout, data=a.reshape(-1)) for a in data]
    cx = float(grid.origin_xy[0]) + cols * res / 2
    cy = float(grid.origin_xy[1]) + rows * res / 2
    info = msg("grid_map_msgs/msg/GridMapInfo", resolution=res, length_x=cols * res, length_y=rows * res,
               pose=planar_pose_msg(cx, cy, 0.0))
    return msg(GRID_MAP, header=header(grid.stamp_ns, frame_id), info=info, layers=names,
               basic_layers=["density_kg_m2"] if "density_kg_m2" in grid.layers else [], data=arrays,
               outer_start_index=0, inner_start_index=0)


def gridmap_layers(m: Any) -> tuple[dict[str, np.ndarray], np.ndarray, float]:
    """GridMap -> ({layer: rows×cols in our layout}, origin_xy of cell (0, 0)'s corner, resolution):
    the inverse of :func:`grid_to_gridmap` (tests, import)."""
    res = float(m.info.resolution)
    out = {}
    for name, arr in zip(m.layers, m.data, strict=True):
        ny, nx = int(arr.layout.dim[0].size), int(arr.layout.dim[1].size)
        out[name] = np.asarray(arr.data, np.float32).reshape(ny, nx)[::-1, ::-1]
    p = m.info.pose.position
    return out, np.array([p.x - m.info.length_x / 2, p.y - m.info.length_y / 2]), res


# --- outputs: paths, markers, fused cloud ---------------------------------------------------------


def _path_poses(path: np.ndarray, n: int) -> np.ndarray:
    p = np.asarray(path, np.float64)[:n]
    if p.shape[1] >= 3:
        return p[:, :3]
    d = np.diff(p[:, :2], axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0]) if len(d) else np.zeros(0)
    yaw = np.concatenate([yaw, yaw[-1:] if len(yaw) else [0.0]])
    return np.column_stack([p[:, :2], yaw])


def scores_to_path(scores: PathScores, frame_id: str = WORLD_FRAME, n_poses: np.ndarray | None = None) -> Any | None:
    """PathScores -> nav_msgs/Path of the chosen candidate (None when none is chosen or no paths)."""
    if scores.chosen < 0 or scores.paths is None or scores.chosen >= len(scores.paths):
        return None
    n = int(n_poses[scores.chosen]) if n_poses is not None else scores.paths.shape[1]
    hdr = header(scores.stamp_ns, frame_id)
    poses = [msg("geometry_msgs/msg/PoseStamped", header=hdr, pose=planar_pose_msg(x, y, yaw))
             for x, y, yaw in _path_poses(scores.paths[scores.chosen], n)]
    return msg(PATH, header=hdr, poses=poses)


def alpha_colour(alpha: float) -> tuple[float, float, float]:
    """Velocity ratio alpha (0..1) -> RGB: red (alpha 0, blocked) through yellow to green (1, free)."""
    a = float(np.clip(alpha, 0.0, 1.0))
    return (min(1.0, 2 * (1 - a)), min(1.0, 2 * a), 0.0)


def scores_to_markers(scores: PathScores, frame_id: str = WORLD_FRAME, width_m: float = 0.05) -> Any:
    """PathScores -> visualization_msgs/MarkerArray: a DELETEALL, then one LINE_STRIP per candidate
    coloured by alpha (:func:`alpha_colour`), the chosen one twice as wide."""
    hdr = header(scores.stamp_ns, frame_id)
    empty = msg("sensor_msgs/msg/CompressedImage", header=header(0, ""), format="", data=np.zeros(0, np.uint8))
    mesh = msg("visualization_msgs/msg/MeshFile", filename="", data=np.zeros(0, np.uint8))
    dur = msg("builtin_interfaces/msg/Duration", sec=0, nanosec=0)

    def marker(i: int, mtype: int, action: int, pts: list, colour: tuple, scale: float, ns: str) -> Any:
        return msg("visualization_msgs/msg/Marker", header=hdr, ns=ns, id=i, type=mtype, action=action,
                   pose=planar_pose_msg(0, 0, 0), scale=msg("geometry_msgs/msg/Vector3", x=scale, y=0.0, z=0.0),
                   color=msg("std_msgs/msg/ColorRGBA", r=colour[0], g=colour[1], b=colour[2], a=1.0), lifetime=dur,
                   frame_locked=False, points=pts, colors=[], texture_resource="", texture=empty, uv_coordinates=[],
                   text="", mesh_resource="", mesh_file=mesh, mesh_use_embedded_materials=False)

    markers = [marker(0, 4, 3, [], (0, 0, 0), 0.0, "tta_candidates")]  # LINE_STRIP, DELETEALL
    if scores.paths is not None:
        for k, (path, a) in enumerate(zip(scores.paths, scores.alpha, strict=False)):
            pts = [msg("geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=0.0) for p in path]
            w = width_m * (2 if k == scores.chosen else 1)
            markers.append(marker(k, 4, 0, pts, alpha_colour(a), w, "tta_candidates"))
    return msg(MARKER_ARRAY, markers=markers)


def density_cloud_to_pointcloud2(cloud: DensityCloud, frame_id: str) -> Any:
    """DensityCloud -> PointCloud2: x y z (f4, in ``frame_id``), density (f4, kg/m²), p_plants
    (f4, the sum of the plant classes' probabilities), class (u1, most probable class index into
    ``cloud.class_names``), index (f4, NaN without spectrum); point_step 24 (3 bytes padding)."""
    n = len(cloud.points)
    dt = np.dtype({"names": ["x", "y", "z", "density", "p_plants", "index", "class"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "<f4", "u1"],
                   "offsets": [0, 4, 8, 12, 16, 20, 24], "itemsize": 28})
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    a["density"] = cloud.density_kg_m2
    a["p_plants"] = plants_probability(cloud.class_prob, cloud.class_names)
    a["class"] = cloud.class_prob.argmax(axis=1) if cloud.class_prob.shape[1] else 0
    a["index"] = cloud.index
    return _cloud(a, frame_id, cloud.stamp_ns, [("x", 7), ("y", 7), ("z", 7), ("density", 7), ("p_plants", 7),
                                                ("index", 7), ("class", 2)])


# --- tta sensor frames -> ROS (export, tests) -----------------------------------------------------


def rgb_to_image(frame: RgbImage, frame_id: str) -> Any:
    """RgbImage -> sensor_msgs/Image rgb8."""
    h, w, _ = frame.image.shape
    return msg(IMAGE, header=header(frame.stamp_ns, frame_id), height=h, width=w, encoding="rgb8", is_bigendian=0,
               step=w * 3, data=np.frombuffer(np.ascontiguousarray(frame.image).tobytes(), np.uint8))


def raw_to_image(frame: CameraRaw, frame_id: str) -> Any:
    """CameraRaw -> sensor_msgs/Image mono8 (bit_depth 8) or mono16 (little-endian)."""
    h, w = frame.mosaic.shape
    if frame.bit_depth <= 8:
        return msg(IMAGE, header=header(frame.stamp_ns, frame_id), height=h, width=w, encoding="mono8", is_bigendian=0,
                   step=w, data=frame.mosaic.astype(np.uint8).reshape(-1))
    return msg(IMAGE, header=header(frame.stamp_ns, frame_id), height=h, width=w, encoding="mono16", is_bigendian=0,
               step=w * 2, data=np.frombuffer(frame.mosaic.astype("<u2").tobytes(), np.uint8))


def camera_info_msg(K: np.ndarray, D: np.ndarray, width: int, height: int, frame_id: str, ns: int) -> Any:
    """K (3×3) and distortion (plumb_bob when 5 values, else rational_polynomial) -> sensor_msgs/CameraInfo."""
    K = np.asarray(K, np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    D = np.asarray(D, np.float64).reshape(-1)
    model = "plumb_bob" if D.size in (0, 5) else "rational_polynomial"
    return msg(CAMERA_INFO, header=header(ns, frame_id), height=int(height), width=int(width), distortion_model=model,
               d=D, k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0,
               roi=msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def transform_stamped(T_parent_child: np.ndarray, parent: str, child: str, ns: int) -> Any:
    q = quat_from_matrix(T_parent_child[:3, :3])
    t = T_parent_child[:3, 3]
    return msg("geometry_msgs/msg/TransformStamped", header=header(ns, parent), child_frame_id=child,
               transform=msg("geometry_msgs/msg/Transform",
                             translation=msg("geometry_msgs/msg/Vector3", x=float(t[0]), y=float(t[1]), z=float(t[2])),
                             rotation=msg("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                          w=float(q[3]))))


def tf_message(items: list[tuple[np.ndarray, str, str, int]]) -> Any:
    """``[(T_parent_child, parent, child, stamp_ns)]`` -> tf2_msgs/TFMessage."""
    return msg(TF_MESSAGE, transforms=[transform_stamped(T, p, c, ns) for T, p, c, ns in items])


def pose_to_odometry(T_world_child: np.ndarray, ns: int, child_frame: str, parent_frame: str = WORLD_FRAME) -> Any:
    """A pose (``T_world_lidar``) -> nav_msgs/Odometry (no twist, covariances zero = unknown)."""
    zero6 = msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    return msg(ODOMETRY, header=header(ns, parent_frame), child_frame_id=child_frame,
               pose=msg("geometry_msgs/msg/PoseWithCovariance", pose=pose_msg(T_world_child), covariance=np.zeros(36)),
               twist=msg("geometry_msgs/msg/TwistWithCovariance",
                         twist=msg("geometry_msgs/msg/Twist", linear=zero6, angular=zero6), covariance=np.zeros(36)))


# --- GridMap straight to CDR ----------------------------------------------------------------------


class _Cdr:
    """Little-endian CDR (XCDR1, what ROS 2 sends) of fixed parts; arrays are left as holes that
    the caller fills in the final buffer. Alignment counts from after the encapsulation header."""

    def __init__(self) -> None:
        self.parts: list[bytes | int] = [b"\x00\x01\x00\x00"]  # bytes, or a hole of n bytes
        self.pos = 0
        self.holes: list[int] = []  # payload offsets of the holes

    def _align(self, n: int) -> None:
        pad = -self.pos % n
        if pad:
            self.parts.append(b"\x00" * pad)
            self.pos += pad

    def put(self, fmt: str, *values) -> None:
        size = struct.calcsize("<" + fmt[0])
        self._align(size)
        b = struct.pack("<" + fmt, *values)
        self.parts.append(b)
        self.pos += len(b)

    def string(self, s: str) -> None:
        b = s.encode() + b"\x00"
        self.put("I", len(b))
        self.parts.append(b)
        self.pos += len(b)

    def hole(self, nbytes: int, align: int) -> None:
        self._align(align)
        self.holes.append(self.pos)
        self.parts.append(nbytes)
        self.pos += nbytes

    def buffer(self) -> bytearray:
        out = bytearray(4 + self.pos)
        at = 0
        for p in self.parts:
            if isinstance(p, int):
                at += p
            else:
                out[at:at + len(p)] = p
                at += len(p)
        return out


def gridmap_cdr(grid: Grid, frame_id: str = WORLD_FRAME, cost: np.ndarray | None = None) -> bytearray:
    """:func:`grid_to_gridmap` serialised straight to CDR: the same bytes as rosbags' serializer
    gives for that message (tested), with each layer flipped and masked once, into the payload
    (no intermediate message arrays, no second copy: a 400×400 six-layer grid is 4.5 MB)."""
    rows, cols = grid.shape
    res = float(grid.resolution_m)
    known = _known(grid)
    names = list(grid.layers)
    has_cost = "density_kg_m2" in grid.layers
    if has_cost:
        names.append("cost")
        cost = grid_cost(grid) if cost is None else cost
    w = _Cdr()
    w.put("iI", int(grid.stamp_ns) // 1_000_000_000, int(grid.stamp_ns) % 1_000_000_000)
    w.string(frame_id)
    cx, cy = float(grid.origin_xy[0]) + cols * res / 2, float(grid.origin_xy[1]) + rows * res / 2
    w.put("ddd", res, cols * res, rows * res)
    w.put("ddddddd", cx, cy, 0.0, 0.0, 0.0, 0.0, 1.0)  # pose: centre, identity orientation
    for seq in (names, ["density_kg_m2"] if has_cost else []):
        w.put("I", len(seq))
        for s in seq:
            w.string(s)
    w.put("I", len(names))
    n = rows * cols
    for _ in names:
        w.put("I", 2)
        w.string("column_index")
        w.put("II", rows, n)
        w.string("row_index")
        w.put("II", cols, cols)
        w.put("II", 0, n)  # data_offset, then the float count
        w.hole(4 * n, 4)
    w.put("HH", 0, 0)
    buf = w.buffer()
    # one pass per layer into the payload: × 1 where known, × NaN where not; the cost through a
    # 256-entry table (int8 −1 -> NaN)
    one_or_nan = None
    if known is not None:
        one_or_nan = (np.asarray(known)[::-1, ::-1] > 0.5).astype(np.float32)
        with np.errstate(invalid="ignore"):
            one_or_nan /= one_or_nan  # 1/1 = 1 where known, 0/0 = NaN where not (4× faster than np.where)
        np.abs(one_or_nan, out=one_or_nan)  # 0/0 is a negative NaN: the canonical one, as np.nan
    for name, at in zip(names, w.holes, strict=True):
        view = np.frombuffer(buf, np.float32, n, 4 + at).reshape(rows, cols)
        if name == "cost":
            np.take(_COST_TO_FLOAT, cost.view(np.uint8)[::-1, ::-1], out=view)
        elif one_or_nan is not None and name in UNKNOWN_AS_NUMBER:
            np.multiply(np.asarray(grid.layers[name], np.float32)[::-1, ::-1], one_or_nan, out=view)
        else:
            np.copyto(view, np.asarray(grid.layers[name])[::-1, ::-1], casting="same_kind")
    return buf


#: int8 cost viewed as uint8 -> float32 (0..100 as they are, −1 = 255 -> NaN)
_COST_TO_FLOAT = np.array([i if i <= 100 else np.nan for i in range(256)], np.float32)


# --- PointCloud2 from CDR without copying its data ------------------------------------------------


class _CdrReader:
    """Little-endian CDR reader over a payload (alignment from after the 4-byte encapsulation)."""

    def __init__(self, data: bytes | memoryview):
        self.b = memoryview(data)
        self.pos = 4

    def _align(self, n: int) -> None:
        self.pos += -(self.pos - 4) % n

    def get(self, fmt: str):
        st = struct.Struct("<" + fmt)
        self._align(struct.calcsize("<" + fmt[0]))
        if self.pos + st.size > len(self.b):
            raise RosInputError("cdr", f"message ends at byte {len(self.b)}, field needs {self.pos + st.size}")
        v = st.unpack_from(self.b, self.pos)
        self.pos += st.size
        return v if len(v) > 1 else v[0]

    def string(self) -> str:
        n = self.get("I")
        if n == 0 or self.pos + n > len(self.b):
            raise RosInputError("cdr", f"string of {n} bytes at {self.pos} in {len(self.b)}")
        s = bytes(self.b[self.pos:self.pos + n - 1])
        self.pos += n
        try:
            return s.decode()
        except UnicodeDecodeError:
            raise RosInputError("cdr", "string is not UTF-8") from None


def pointcloud2_from_cdr(data: bytes | memoryview) -> Any:
    """CDR bytes -> sensor_msgs/PointCloud2 whose ``data`` is a read-only view into ``data`` (no
    copy of the points; rosbags' deserializer copies them, 2 MB for a 64 k-point XT-32 scan, which
    cost up to 3 ms on a loaded VM). Big-endian CDR falls back to :func:`deserialize`."""
    if len(data) < 4 or bytes(data[:2]) != b"\x00\x01":
        return deserialize(data, POINTCLOUD2)
    r = _CdrReader(data)
    sec, nanosec = r.get("iI")
    frame_id = r.string()
    height, width = r.get("II")
    n_fields = r.get("I")
    if n_fields > 1024:
        raise RosInputError("cdr", f"{n_fields} fields")
    fields = []
    for _ in range(n_fields):
        name = r.string()
        offset = r.get("I")
        datatype = r.get("B")
        count = r.get("I")
        fields.append(msg("sensor_msgs/msg/PointField", name=name, offset=offset, datatype=datatype, count=count))
    is_bigendian = bool(r.get("B"))
    point_step, row_step = r.get("II")
    n = r.get("I")
    if r.pos + n > len(r.b):
        raise RosInputError("cdr", f"data of {n} bytes at {r.pos} in a {len(r.b)}-byte message")
    points = np.frombuffer(r.b, np.uint8, n, r.pos)
    r.pos += n
    is_dense = bool(r.get("B"))
    hdr = msg("std_msgs/msg/Header", stamp=msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec), frame_id=frame_id)
    return msg(POINTCLOUD2, header=hdr, height=height, width=width, fields=fields, is_bigendian=is_bigendian,
               point_step=point_step, row_step=row_step, data=points, is_dense=is_dense)


def decode_ros(data: bytes | memoryview, typename: str) -> Any:
    """CDR -> message, the fast path where there is one (PointCloud2: no copy of the points)."""
    return pointcloud2_from_cdr(data) if typename == POINTCLOUD2 else deserialize(data, typename)
