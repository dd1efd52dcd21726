"""Every frame tta's processes exchange: one pydantic model per schema, one schema id per model.

Conventions (docs/design.md §3.3): positions in metres, densities in kg/m², times in ns (``stamp_ns`` is
sensor time), transforms are 4×4 float64 ``T_<to>_<from>``. Every frame carries its schema id,
robot, seq, stamp_ns and frame_id. Changing a model's fields means bumping its schema version.

Array fields use named dimensions (``"N"``): all fields of one frame that name the same dimension
must agree (``LidarScan.intensity`` has as many values as ``points`` has rows).
"""
from __future__ import annotations

import types
import typing
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from common.arrays import ArraySpec, array

#: schema id -> model, filled as models are defined
SCHEMAS: dict[str, type[Frame]] = {}

FrameId = Literal["lidar", "camera", "world", "robot", "base_link"]


class Frame(BaseModel):
    """Header shared by every frame."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="forbid", frozen=False, validate_assignment=False)
    schema_id: ClassVar[str]

    robot: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=0)
    stamp_ns: int = Field(ge=0)
    frame_id: FrameId

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        sid = cls.__dict__.get("schema_id")
        if sid:
            if sid in SCHEMAS:
                raise TypeError(f"schema id {sid} defined twice")
            SCHEMAS[sid] = cls

    @classmethod
    def array_specs(cls) -> dict[str, ArraySpec]:
        """Field name -> ArraySpec for the array fields (optional ones included); cached per model."""
        cached = cls.__dict__.get("_array_specs_cache")
        if cached is not None:
            return cached
        out = {}
        for name, info in cls.model_fields.items():
            for m in info.metadata:
                if isinstance(m, ArraySpec):
                    out[name] = m
            ann = info.annotation
            if typing.get_origin(ann) not in (typing.Union, types.UnionType):
                continue
            for arg in typing.get_args(ann):  # Optional[array(...)]
                for m in getattr(arg, "__metadata__", ()):
                    if isinstance(m, ArraySpec):
                        out[name] = m
        type.__setattr__(cls, "_array_specs_cache", out)
        return out

    @model_validator(mode="after")
    def _named_dims_agree(self) -> Frame:
        seen: dict[str, tuple[str, int]] = {}
        for name, spec in type(self).array_specs().items():
            arr = getattr(self, name)
            if arr is None:
                continue
            for d, n in zip(spec.shape, arr.shape, strict=False):
                if isinstance(d, str):
                    if d in seen and seen[d][1] != n:
                        raise PydanticCustomError(
                            "dims", "{field} has {d}={n} but {other} has {d}={m}", {"field": name, "d": d, "n": n, "m": seen[d][1], "other": seen[d][0]}
                        )
                    seen.setdefault(d, (name, n))
        return self


#: a rigid T_a_b (4×4, metres): checked at decode (common.arrays.check_rigid), so no core checks it again
Transform = array("float64", (4, 4), finite=True, rigid=True)


# --- sensors --------------------------------------------------------------------------------------


class LidarScan(Frame):
    """One LiDAR sweep in the sensor frame (``frame_id='lidar'``), metres.

    ``point_time_s`` is each point's time after ``stamp_ns`` (sweep start), seconds, for deskewing.
    """

    schema_id: ClassVar[str] = "tta.LidarScan/1"
    points: array("float32", ("N", 3), finite=True)
    intensity: array("float32", ("N",), finite=True)
    point_time_s: array("float32", ("N",), finite=True)
    ring: array("uint16", ("N",))
    sensor: str = "lidar"


class CameraRaw(Frame):
    """A raw snapshot-mosaic frame (CMS-V-like, 3×3 filter mosaic), digital numbers."""

    schema_id: ClassVar[str] = "tta.CameraRaw/1"
    mosaic: array("uint16", ("H", "W"))
    exposure_s: float = Field(gt=0)
    gain: float = Field(gt=0)
    bit_depth: int = Field(ge=8, le=16)
    camera: str = "cms"

    @model_validator(mode="after")
    def _within_bit_depth(self) -> CameraRaw:
        if self.mosaic.size and int(self.mosaic.max()) >= (1 << self.bit_depth):
            raise PydanticCustomError(
                "bit_depth", "mosaic holds {v} which does not fit bit_depth {b}", {"v": int(self.mosaic.max()), "b": self.bit_depth}
            )
        return self


class RgbImage(Frame):
    """An RGB image (e.g. a RealSense D415) with its calibration; uint8 H×W×3, RGB order."""

    schema_id: ClassVar[str] = "tta.RgbImage/1"
    image: array("uint8", ("H", "W", 3))
    K: array("float64", (3, 3), finite=True)
    distortion: array("float64", (None,), finite=True)
    T_cam_lidar: Transform
    camera: str = "rgb"


class SpectralCube(Frame):
    """Calibrated reflectance cube (h×w×B, 0..1) on the undistorted image grid of the camera.

    ``K`` is the intrinsic matrix of the cube grid (pixels), ``distortion`` what is left (zeros once
    undistorted), ``T_cam_lidar`` the LiDAR→camera extrinsics. ``valid`` marks pixels with a usable
    spectrum (not saturated, not dark).
    """

    schema_id: ClassVar[str] = "tta.SpectralCube/1"
    reflectance: array("float32", ("h", "w", "B"))
    wavelengths_nm: array("float32", ("B",), finite=True)
    fwhm_nm: array("float32", ("B",), finite=True)
    valid: array("bool", ("h", "w"))
    K: array("float64", (3, 3), finite=True)
    distortion: array("float64", (None,), finite=True)
    T_cam_lidar: Transform
    camera: str = "cms"
    raw_seq: int = -1


# --- odometry -------------------------------------------------------------------------------------


class Pose(Frame):
    """Pose of the LiDAR in the world (``frame_id='world'``): ``T_world_lidar``, and of the body,
    ``T_world_base`` (from the robot profile's ``lidar_xyz_m``).

    ``degenerate`` is set when the registration was poorly constrained (open field);
    ``condition`` is the conditioning figure behind that decision (larger = worse).
    """

    schema_id: ClassVar[str] = "tta.Pose/1"
    T_world_lidar: Transform
    degenerate: bool = False
    condition: float = 0.0
    status: str = "ok"
    #: the body (REP-105 base_link) in the world: T_world_lidar · T_base_lidar⁻¹ (None: not known)
    T_world_base: Transform | None = None


class DeskewedScan(Frame):
    """A scan after odometry: deskewed points in the LiDAR frame at ``stamp_ns`` plus its pose."""

    schema_id: ClassVar[str] = "tta.DeskewedScan/1"
    points: array("float32", ("N", 3), finite=True)
    intensity: array("float32", ("N",), finite=True)
    T_world_lidar: Transform
    degenerate: bool = False
    scan_seq: int = -1


# --- fusion ---------------------------------------------------------------------------------------


class DensityCloud(Frame):
    """Points with expected mass density (docs/design.md Eq. 4), class probabilities and the index.

    ``points`` are in ``frame_id`` (``lidar`` or ``world``); ``T_world_lidar`` places them.
    ``density_kg_m2`` is E[d_m]; ``class_prob`` is p(c|s) per class in ``class_names``;
    ``index`` is the vegetation index/metric value (NaN where no spectrum); ``in_fov`` marks
    points that got a spectrum (in front of the camera, inside the image, not occluded).
    """

    schema_id: ClassVar[str] = "tta.DensityCloud/1"
    points: array("float32", ("N", 3), finite=True)
    density_kg_m2: array("float32", ("N",), finite=True)
    class_prob: array("float32", ("N", "C"), finite=True)
    class_names: list[str]
    index: array("float32", ("N",))
    in_fov: array("bool", ("N",))
    T_world_lidar: Transform
    metric: str = "ndvi"
    scan_seq: int = -1

    @model_validator(mode="after")
    def _classes(self) -> DensityCloud:
        if len(self.class_names) != self.class_prob.shape[1]:
            raise PydanticCustomError("dims", "class_names has {a} names for {b} probability columns",
                                      {"a": len(self.class_names), "b": self.class_prob.shape[1]})
        if self.frame_id not in ("lidar", "world"):
            raise PydanticCustomError("frame", "points must be in the lidar or world frame, not {f}", {"f": self.frame_id})
        return self


# --- map ------------------------------------------------------------------------------------------


class MapUpdate(Frame):
    """Voxels changed since the last update (``full`` = the whole map), world frame.

    Voxel ``ijk`` covers ``[ijk*voxel_size_m, (ijk+1)*voxel_size_m)`` in world metres. The map
    keeper sends ``ijk`` unique and in key order (i, then j, then k ascending: the order of
    :func:`common.voxel_index.pack_ijk` keys, its index's), and ``evicted_ijk`` likewise; the grid
    publisher takes them as sent (one pass checks the order; only an update built otherwise, by
    hand, is sorted there, the last occurrence of a voxel winning).
    ``density_kg_m2`` is the voxel's expected mass density from its spectral evidence (kg/m², Eq. 4
    over its summed class probabilities; NaN where no point with a spectrum reached it:
    *unclassified*), ``density_raised_kg_m2`` the same without the ground-surface classes
    (``ClassSpec.surface``): what the voxel is made of if it lies above the ground (NaN where only
    surface evidence reached it), ``spectral_points`` how many points with a spectrum reached it
    (the weight of that evidence: its summed class probabilities); ``density_max_kg_m2`` /
    ``density_mean_kg_m2`` are the max / mean of its points' own densities, the prior of points
    without a spectrum included. ``class_id`` 255 = unclassified. ``beam_through`` /
    ``beam_stopped`` (optional): how many scans' beams aimed at the voxel went through it / returned
    in it (free-space clearing's test): its beam permeability, high in porous vegetation, ~0 on a
    solid surface; absent (None) from a keeper that does not count them.
    """

    schema_id: ClassVar[str] = "tta.MapUpdate/2"
    voxel_size_m: float = Field(gt=0)
    ijk: array("int32", ("M", 3))
    hits: array("uint32", ("M",))
    density_kg_m2: array("float32", ("M",))
    density_raised_kg_m2: array("float32", ("M",))
    spectral_points: array("float32", ("M",), finite=True)
    density_max_kg_m2: array("float32", ("M",), finite=True)
    density_mean_kg_m2: array("float32", ("M",), finite=True)
    p_plants: array("float32", ("M",), finite=True)
    class_id: array("uint8", ("M",))
    last_seen_ns: array("int64", ("M",))
    beam_through: array("uint32", ("M",)) | None = None
    beam_stopped: array("uint32", ("M",)) | None = None
    evicted_ijk: array("int32", (None, 3))
    class_names: list[str] = []
    T_world_lidar: Transform | None = None
    full: bool = False
    #: in a reply to a ``map`` query: the seq of the last ``map/update`` this map includes (−1: none
    #: yet), so a replica that loads it knows which of the updates it receives it already has
    as_of_seq: int = -1


# --- grid -----------------------------------------------------------------------------------------

GridLayer = array("float32", ("rows", "cols"))


class Grid(Frame):
    """A robot-centred multi-layer grid (grid_map style): named float32 layers, one geometry.

    Cell (r, c) covers world x in ``origin_xy[0] + c*resolution_m`` … +resolution_m and y in
    ``origin_xy[1] + r*resolution_m`` … (row = y, col = x). Layers such as ``density_kg_m2``,
    ``known``, ``ground_z``, ``max_height``, ``p_plants``, ``class``. ``stamp_ns`` is the time of
    the newest map data in it; ``robot_xy_yaw`` the (possibly newer) pose it is centred on.
    """

    schema_id: ClassVar[str] = "tta.Grid/1"
    origin_xy: array("float64", (2,), finite=True)
    resolution_m: float = Field(gt=0)
    layers: dict[str, GridLayer]
    robot_xy_yaw: array("float64", (3,), finite=True)

    @model_validator(mode="after")
    def _one_geometry(self) -> Grid:
        shapes = {k: v.shape for k, v in self.layers.items()}
        if len(set(shapes.values())) > 1:
            raise PydanticCustomError("dims", "layers differ in shape: {s}", {"s": str(shapes)})
        return self

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.layers.values())).shape if self.layers else (0, 0)


# --- paths ----------------------------------------------------------------------------------------


class RobotProfile(BaseModel):
    """The robot as the path scorer sees it: mass (kg), rectangular footprint and height (m)."""

    model_config = ConfigDict(extra="forbid")
    mass_kg: float = Field(default=250.0, gt=0, description="robot mass m_R, kg")
    width_m: float = Field(default=0.8, gt=0, description="footprint width, m")
    length_m: float = Field(default=1.2, gt=0, description="footprint length, m")
    height_m: float = Field(default=1.0, gt=0, description="robot height, m")
    max_speed_m_s: float = Field(default=1.5, gt=0, description="top speed, m/s")
    lidar_xyz_m: tuple[float, float, float] = Field(
        default=(0.3, 0.0, 1.2), description="T_base_lidar: the LiDAR in base_link (REP-105: the body centre on the "
        "ground, x forward, y left, z up), m; mounted level")

    def T_base_lidar(self) -> np.ndarray:
        """4×4 T_base_lidar (translation only: the LiDAR is mounted level)."""
        T = np.eye(4)
        T[:3, 3] = self.lidar_xyz_m
        return T


class PathCandidates(Frame):
    """K candidate paths of P poses each, world frame: (x, y) or (x, y, yaw) in metres/radians.

    ``n_poses`` gives each path's used length (≤ P) when paths differ in length.
    """

    schema_id: ClassVar[str] = "tta.PathCandidates/1"
    paths: array("float64", ("K", "P", None), finite=True, last_dims=(2, 3))
    n_poses: array("int32", ("K",)) | None = None
    robot_profile: RobotProfile = RobotProfile()


class PathScores(Frame):
    """Velocity ratio alpha = exp(−(1/m_R) Σ d_m a_c) per candidate (docs/design.md §1.7) and the
    choice: the largest alpha among the candidates the obstacle veto does not block (−1: none)."""

    schema_id: ClassVar[str] = "tta.PathScores/1"
    alpha: array("float64", ("K",), finite=True)
    swept_mass_kg: array("float64", ("K",), finite=True)
    length_m: array("float64", ("K",), finite=True)
    chosen: int = Field(ge=-1)
    paths: array("float64", ("K", "P", None), finite=True, last_dims=(2, 3)) | None = None
    #: per candidate, the cells at or above the scorer's ``veto_kg_m2`` its footprint sweeps beyond
    #: those under the robot (None: the veto is off); > 0 is *blocked*: never ``chosen``, whatever
    #: its alpha (−1 when every candidate is blocked: no safe path)
    obstacle_cells: array("int32", ("K",)) | None = None
    candidates_seq: int = -1
    grid_seq: int = -1
    #: True when the grid these scores were computed on was older than the scorer's ``stale_after_ms``
    #: (its sensor data's age when scored, ``grid_age_ms``): a planner should not steer on them
    stale: bool = False
    grid_age_ms: float = Field(0.0, ge=0)


# --- ground truth (scenario) ---------------------------------------------------------------------


class PointLabels(Frame):
    """Ground-truth class of every point of the scan ``scan_seq`` (index into ``class_names``)."""

    schema_id: ClassVar[str] = "tta.PointLabels/1"
    labels: array("uint8", ("N",))
    class_names: list[str]
    scan_seq: int = Field(ge=0)


class SceneDescription(Frame):
    """The scenario's description as JSON text (objects, classes, materials, sensor profiles)."""

    schema_id: ClassVar[str] = "tta.SceneDescription/1"
    json_text: str


# --- from a ROS 2 robot (ros2_bridge) ------------------------------------------------------------


class Extrinsics(Frame):
    """Sensor mounting from the robot's static transforms (``/tf_static``), ``frame_id='robot'``.

    ``T_robot_child[k]`` maps points of the sensor frame ``child_frames[k]`` (the ROS frame id) to
    the robot's base frame ``base_frame`` (REP-105 ``base_link``), metres."""

    schema_id: ClassVar[str] = "tta.Extrinsics/1"
    base_frame: str = "base_link"
    child_frames: list[str]
    T_robot_child: array("float64", ("K", 4, 4), finite=True, rigid=True)

    @model_validator(mode="after")
    def _names_match(self) -> Extrinsics:
        if len(self.child_frames) != len(self.T_robot_child):
            raise PydanticCustomError("dims", "{a} child frames for {b} transforms",
                                      {"a": len(self.child_frames), "b": len(self.T_robot_child)})
        return self


class ExternalOdometry(Frame):
    """A robot's own odometry (``nav_msgs/Odometry``), passed on: ``T_parent_child`` (``parent_frame``
    usually ``odom``, ``child_frame`` ``base_link``), twist (vx, vy, vz m/s, wx, wy, wz rad/s) in the
    child frame, 6×6 covariances (ROS order x y z roll pitch yaw)."""

    schema_id: ClassVar[str] = "tta.ExternalOdometry/1"
    T_parent_child: Transform
    twist: array("float64", (6,), finite=True)
    pose_covariance: array("float64", (6, 6))
    twist_covariance: array("float64", (6, 6))
    parent_frame: str = "odom"
    child_frame: str = "base_link"


class ImuSample(Frame):
    """One IMU sample (``sensor_msgs/Imu``) in the IMU's own frame ``imu_frame``: orientation
    quaternion (x, y, z, w), angular velocity rad/s, linear acceleration m/s² (gravity included)."""

    schema_id: ClassVar[str] = "tta.ImuSample/1"
    orientation_xyzw: array("float64", (4,))
    gyro_rad_s: array("float64", (3,), finite=True)
    accel_m_s2: array("float64", (3,), finite=True)
    imu_frame: str = "imu_link"


# --- motion and self-calibration -------------------------------------------------------------------


class Twist(Frame):
    """A commanded velocity (``geometry_msgs/Twist`` as on ``cmd_vel``), body frame (``frame_id='base_link'``):
    linear (vx, vy, vz) m/s and angular (wx, wy, wz) rad/s; it holds from ``stamp_ns`` until the next one."""

    schema_id: ClassVar[str] = "tta.Twist/1"
    linear_m_s: array("float64", (3,), finite=True)
    angular_rad_s: array("float64", (3,), finite=True)


class DensitySegment(Frame):
    """One drive segment the density estimator measured (``frame_id='world'``), from ``t0_ns`` to ``stamp_ns``.

    ``alpha`` = measured speed / commanded speed; ``area_m2`` (C,) the time-mean footprint area of each
    class of ``class_names`` over the segment (m²), ``other_area_m2`` the area of cells that are neither
    bare ground nor an adapting class (¬Plants above the ground, unclassified, unknown). ``used``: it
    updated the estimate; else ``reason`` says why not (``heldout``: kept aside to test predictions)."""

    schema_id: ClassVar[str] = "tta.DensitySegment/1"
    t0_ns: int = Field(ge=0)
    class_names: list[str]
    area_m2: array("float64", ("C",), finite=True)
    other_area_m2: float = Field(ge=0)
    unknown_area_m2: float = Field(default=0.0, ge=0)  # of other_area_m2: cells without map data (unknown, or known only from the robot's trail)
    #: diagnostics: area (m²) of raised known cells per class (adapting or not), mean p_plants over them
    raised_m2: array("float64", ("C",), finite=True) | None = None
    p_plants_raised: float | None = None
    alpha: float = Field(ge=0)
    v_cmd_m_s: float
    v_meas_m_s: float
    length_m: float = Field(ge=0)
    used: bool = False
    reason: str = ""


class DensityEstimate(Frame):
    """The learned class densities (``frame_id='world'``): per class of ``class_names`` the estimate and
    its standard deviation (kg/m²), the configured table value, the area driven through (m²) and whether it
    is ``confident`` (1) enough to replace the table; non-adapting classes carry their table value, sd 0."""

    schema_id: ClassVar[str] = "tta.DensityEstimate/1"
    class_names: list[str]
    density_kg_m2: array("float64", ("C",), finite=True)
    sd_kg_m2: array("float64", ("C",), finite=True)
    table_kg_m2: array("float64", ("C",), finite=True)
    area_m2: array("float64", ("C",), finite=True)
    confident: array("uint8", ("C",))
    segments_used: int = Field(default=0, ge=0)
    segments_rejected: int = Field(default=0, ge=0)
    frozen: bool = False


# --- service status -------------------------------------------------------------------------------


class Status(Frame):
    """Counters of one service, as its ``status/<service>`` queryable answers them (JSON)."""

    schema_id: ClassVar[str] = "tta.Status/1"
    service: str
    received: int = 0
    processed: int = 0
    rejected: int = 0
    dropped: int = 0
    published: int = 0
    latency_ms_last: float = 0.0
    latency_ms_p95: float = 0.0
    uptime_s: float = 0.0
    extra: dict[str, Any] = {}
