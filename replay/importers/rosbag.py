"""ROS 1 (``.bag``) and ROS 2 (folder with ``metadata.yaml``, .db3 or .mcap storage) bags via the
``rosbags`` library — no ROS install.

- ``sensor_msgs/PointCloud2`` on ``--lidar-topic`` -> ``lidar/scan`` LidarScan. The point layout
  is read from the message's own ``fields`` (name, offset, datatype, count), ``point_step``,
  ``row_step`` and ``is_bigendian``; x, y, z, intensity, time and ring are picked by name (see
  :mod:`replay.importers.pcd`), the rest derived (:mod:`replay.importers.scan`). ``stamp_ns`` is
  the header stamp (or the earliest point time when points carry absolute times).
- ``sensor_msgs/Image`` on ``--camera-topic`` -> by encoding: colour (``rgb8``, ``bgr8``, ``rgba8``,
  ``bgra8``) -> ``camera/rgb`` RgbImage (RGB order); single-channel raw (``mono8``, ``mono16``,
  ``8UC1``, ``16UC1``, ``bayer_*``) -> ``camera/raw`` CameraRaw (a mosaic, digital numbers).
  RgbImage needs K and distortion: from ``sensor_msgs/CameraInfo`` on ``--camera-info-topic``
  (the latest one before each image), else K = identity with a warning. ``T_cam_lidar`` is the
  identity unless ``extrinsics`` (4×4) is given.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from common.frames import CameraRaw, RgbImage
from replay.importers.output import ImportSink, progress_bar
from replay.importers.pcd import INTENSITY_NAMES, RING_NAMES, TIME_NAMES, pick_field
from replay.importers.scan import SpinningSensor, build_scan

log = logging.getLogger("tta.import")

#: sensor_msgs/PointField datatype -> numpy type
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
IMAGE = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
CAMERA_INFO = ("sensor_msgs/msg/CameraInfo", "sensor_msgs/CameraInfo")
COLOUR = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0))}
RAW8 = ("mono8", "8uc1", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8")
RAW16 = ("mono16", "16uc1", "bayer_rggb16", "bayer_bggr16", "bayer_gbrg16", "bayer_grbg16")


def stamp_ns(header) -> int:
    s = header.stamp
    return int(s.sec) * 1_000_000_000 + int(getattr(s, "nanosec", getattr(s, "nsec", 0)))


def pointcloud2_fields(msg) -> dict[str, np.ndarray]:
    """A PointCloud2 -> ``{"xyz": (N, 3) float64, <field>: (N,)}`` using its own field layout."""
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        if f.datatype not in POINTFIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {f.name!r}: unknown datatype {f.datatype}")
        if f.name in names or not f.name:
            continue
        names.append(f.name)
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        formats.append(base if f.count <= 1 else (base, (int(f.count),)))
        offsets.append(int(f.offset))
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"PointCloud2 has no x, y, z fields (fields: {', '.join(names)})")
    step = int(msg.point_step)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    data = np.asarray(msg.data, dtype=np.uint8)
    h, w, row = int(msg.height), int(msg.width), int(msg.row_step)
    if row < w * step or data.size < h * row:
        raise ValueError(f"PointCloud2: {data.size} data bytes for {h}×{w} points of {step} bytes (row_step {row})")
    rows = data[: h * row].reshape(h, row)[:, : w * step]
    pts = np.ascontiguousarray(rows).reshape(-1).view(dt)
    out = {n: (pts[n][:, 0] if pts[n].ndim > 1 else pts[n]) for n in names if n not in ("x", "y", "z")}
    out["xyz"] = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    return out


def image_frame(msg, robot: str, seq: int, info: tuple[np.ndarray, np.ndarray] | None, T_cam_lidar: np.ndarray,
                exposure_s: float, gain: float) -> tuple[str, RgbImage | CameraRaw]:
    """A sensor_msgs/Image -> (topic name, frame) by its encoding."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < h * step:
        raise ValueError(f"Image: {data.size} bytes for {h} rows of {step} bytes")
    rows = data[: h * step].reshape(h, step)
    stamp = stamp_ns(msg.header)
    if enc in COLOUR:
        ch, idx = COLOUR[enc]
        img = rows[:, : w * ch].reshape(h, w, ch)[:, :, list(idx)]
        K, D = info if info is not None else (np.eye(3), np.zeros(0))
        return "camera_rgb", RgbImage(robot=robot, seq=seq, stamp_ns=stamp, frame_id="camera",
                                      image=np.ascontiguousarray(img), K=K, distortion=D, T_cam_lidar=T_cam_lidar)
    if enc in RAW8 or enc in RAW16:
        bits = 8 if enc in RAW8 else 16
        if bits == 8:
            mosaic = rows[:, :w].astype(np.uint16)
        else:
            mosaic = rows[:, : w * 2].copy().view(">u2" if msg.is_bigendian else "<u2").astype(np.uint16)
        return "camera_raw", CameraRaw(robot=robot, seq=seq, stamp_ns=stamp, frame_id="camera", mosaic=mosaic,
                                       exposure_s=exposure_s, gain=gain, bit_depth=bits)
    raise ValueError(f"Image encoding {msg.encoding!r} is not supported (colour: {', '.join(COLOUR)}; "
                     f"raw: {', '.join(RAW8 + RAW16)})")


def open_reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        path = path.parent  # a ROS 2 storage file: the bag is its folder
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:
        raise ValueError(f"{path}: not a readable ROS 1 or ROS 2 bag ({type(e).__name__}: {e})") from None
    return reader


def import_rosbag(bag: str | Path, out: str | Path, robot: str, lidar_topic: str | None = None,
                  camera_topic: str | None = None, camera_info_topic: str | None = None,
                  sensor: SpinningSensor | None = None, T_cam_lidar: np.ndarray | None = None,
                  exposure_s: float = 0.01, gain: float = 1.0, limit: int | None = None,
                  progress: bool = True) -> ImportSink:
    """Write the chosen topics of ``bag`` as a recording ``out``; returns the (closed) sink."""
    if not lidar_topic and not camera_topic:
        raise ValueError("give --lidar-topic and/or --camera-topic")
    sensor = sensor or SpinningSensor()
    T = np.eye(4) if T_cam_lidar is None else np.asarray(T_cam_lidar, np.float64)
    reader = open_reader(Path(bag))
    try:
        by_topic = {c.topic: c for c in reader.connections}
        available = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
        wanted = {}
        for topic, types in ((lidar_topic, POINTCLOUD2), (camera_topic, IMAGE), (camera_info_topic, CAMERA_INFO)):
            if not topic:
                continue
            c = by_topic.get(topic)
            if c is None:
                raise ValueError(f"{bag}: no topic {topic!r}; topics in the bag: {available}")
            if c.msgtype not in types:
                raise ValueError(f"{bag}: topic {topic!r} holds {c.msgtype}, expected {types[0]}")
            wanted[topic] = c
        if camera_topic and not camera_info_topic:
            log.warning("no --camera-info-topic: colour images get K = identity and no distortion")
        conns = [c for t, c in wanted.items() if t in (lidar_topic, camera_topic, camera_info_topic)]
        total = sum(c.msgcount for c in conns if c.topic != camera_info_topic)
        bar = progress_bar(progress, total, "rosbag")
        info = None
        n = 0
        with ImportSink(out, robot, importer="rosbag", source=str(bag)) as sink:
            for conn, t_ns, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:  # a damaged message: skip it, keep the rest
                    sink.skip(f"{conn.topic}@{t_ns}", ValueError(f"cannot deserialize {conn.msgtype}: {e}"))
                    continue
                if conn.topic == camera_info_topic:
                    k, d = (msg.k, msg.d) if hasattr(msg, "k") else (msg.K, msg.D)  # ROS 2 / ROS 1 names
                    info = (np.asarray(k, np.float64).reshape(3, 3), np.asarray(d, np.float64).reshape(-1))
                    continue
                if limit is not None and n >= limit:
                    break
                n += 1
                bar.update(1)
                try:
                    if conn.topic == lidar_topic:
                        f = pointcloud2_fields(msg)
                        topic = "lidar_scan"
                        frame = build_scan(robot, sink.next_seq(topic), stamp_ns(msg.header), f["xyz"], sensor,
                                           intensity=pick_field(f, INTENSITY_NAMES), times=pick_field(f, TIME_NAMES),
                                           ring=pick_field(f, RING_NAMES), counts=sink.scan_counts)
                    else:
                        colour = str(msg.encoding).lower() in COLOUR
                        seq = sink.next_seq("camera_rgb" if colour else "camera_raw")
                        topic, frame = image_frame(msg, robot, seq, info, T, exposure_s, gain)
                except ValueError as e:
                    sink.skip(f"{conn.topic}@{t_ns}", e)
                    continue
                sink.write(topic, frame)
            sink.require_some()
        bar.close()
    finally:
        reader.close()
    return sink
