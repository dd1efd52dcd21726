"""tta frames -> Foxglove messages (``foxglove.messages``, Foxglove's own schemas), pure functions.

No Zenoh, no server: ``tta view`` (live) and ``tta export foxglove`` (MCAP) both call these, and
the tests encode their output and decode it with Foxglove's protobuf classes.

Frames (Foxglove ``frame_id``): ``world`` (map), ``base`` (robot base), ``lidar`` (LiDAR),
``camera_<name>`` (each camera's optical frame, from its frame's ``T_cam_lidar``). Transforms are
the tta 4x4 ``T_<to>_<from>``; a ``FrameTransform`` with parent P and child C carries ``T_P_C``
(the child's pose in the parent). Positions in metres, densities in kg/m², times in ns.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

# imported with the module, before `tta view` serves, not at the first transform: that import (the
# view's largest CPU cost in its first seconds, docs/foxglove.md) stalled the camera frame that
# made it, and landed inside the window `tta bench pipeline --viewer` measures
from scipy.spatial.transform import Rotation

from common.frames import DensityCloud, PathCandidates, PathScores, SpectralCube
from common.frames import Grid as TtaGrid
from common.geometry import inv_T
from common.plants import PLANT_NAMES, plants_probability

WORLD, BASE, LIDAR = "world", "base", "lidar"

#: default plant classes (``p_plants`` = the sum of their probabilities: common.plants)
PLANT_CLASSES = PLANT_NAMES

#: the cloud's packed point: x, y, z, density, p_plants (float32), class (uint8), 3 bytes padding
CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "density", "p_plants", "class"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<f4", "u1"],
                        "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})

_NUMERIC = {np.dtype("<f4"): PackedElementFieldNumericType.Float32, np.dtype("u1"): PackedElementFieldNumericType.Uint8}


def camera_frame(camera: str) -> str:
    """Foxglove frame id of a camera's optical frame (``camera_cms``, ``camera_rgb``)."""
    return f"camera_{camera}"


def timestamp(stamp_ns: int) -> Timestamp:
    s, ns = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(sec=s, nsec=ns)


def pose_of(T: np.ndarray) -> tuple[Vector3, Quaternion]:
    """(translation, rotation) of a rigid 4x4 transform."""
    x, y, z, w = Rotation.from_matrix(np.asarray(T, np.float64)[:3, :3]).as_quat()
    t = np.asarray(T, np.float64)[:3, 3]
    return Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])), Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def frame_transform(T_parent_child: np.ndarray, parent: str, child: str, stamp_ns: int) -> FrameTransform:
    t, q = pose_of(T_parent_child)
    return FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=t, rotation=q)


def transforms(stamp_ns: int, T_world_lidar: np.ndarray | None = None, T_base_lidar: np.ndarray | None = None,
               T_cam_lidar: dict[str, np.ndarray] | None = None) -> FrameTransforms:
    """world -> base -> lidar -> camera_<name>: ``T_world_base = T_world_lidar · T_base_lidar⁻¹``
    (``T_base_lidar``: the LiDAR's mounting on the base, identity if not given), ``T_lidar_cam =
    T_cam_lidar⁻¹`` per camera. Parts whose transform is not given are left out."""
    T_base_lidar = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, np.float64)
    out = []
    if T_world_lidar is not None:
        out.append(frame_transform(np.asarray(T_world_lidar, np.float64) @ inv_T(T_base_lidar), WORLD, BASE, stamp_ns))
        out.append(frame_transform(T_base_lidar, BASE, LIDAR, stamp_ns))
    for cam, T in (T_cam_lidar or {}).items():
        out.append(frame_transform(inv_T(np.asarray(T, np.float64)), LIDAR, camera_frame(cam), stamp_ns))
    return FrameTransforms(transforms=out)


def _fields(dtype: np.dtype) -> list[PackedElementField]:
    return [PackedElementField(name=n, offset=int(dtype.fields[n][1]), type=_NUMERIC[dtype.fields[n][0]])
            for n in dtype.names]


def p_plants(cloud: DensityCloud, plants: Iterable[str] = PLANT_CLASSES) -> np.ndarray:
    """Probability that each point is a plant: the sum of the plant classes' columns (N,) float32."""
    return plants_probability(cloud.class_prob, cloud.class_names, plants)


def cloud_to_pointcloud(cloud: DensityCloud, plants: Iterable[str] = PLANT_CLASSES) -> PointCloud:
    """The fused cloud as ``foxglove.PointCloud`` in its own frame (``lidar`` or ``world``): fields
    x, y, z (m), density (kg/m², E[d_m]), p_plants (0..1) and class (uint8: the most probable
    class's index into ``class_names``), so Foxglove colours by any of them."""
    n = len(cloud.points)
    buf = np.zeros(n, CLOUD_DTYPE)
    pts = np.asarray(cloud.points, np.float32)
    buf["x"], buf["y"], buf["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    buf["density"] = cloud.density_kg_m2
    buf["p_plants"] = p_plants(cloud, plants)
    if cloud.class_prob.shape[1]:
        buf["class"] = np.argmax(cloud.class_prob, axis=1)
    return PointCloud(timestamp=timestamp(cloud.stamp_ns), frame_id=cloud.frame_id, point_stride=CLOUD_DTYPE.itemsize,
                      fields=_fields(CLOUD_DTYPE), data=buf.tobytes())


def grid_to_foxglove(grid: TtaGrid) -> Grid:
    """The grid as ``foxglove.Grid`` in ``world``: every layer a float32 field (layers in the
    frame's order), cell (r, c) at ``origin_xy + (c, r) · resolution_m`` (columns along +x, rows
    along +y, as Foxglove's Grid lays them out)."""
    names = list(grid.layers)
    rows, cols = grid.shape
    stack = np.empty((rows, cols, len(names)), "<f4")
    for i, n in enumerate(names):
        stack[:, :, i] = grid.layers[n]
    ox, oy = (float(v) for v in grid.origin_xy)
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
              for i, n in enumerate(names)]
    return Grid(timestamp=timestamp(grid.stamp_ns), frame_id=WORLD,
                pose=Pose(position=Vector3(x=ox, y=oy, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                column_count=cols, cell_size=Vector2(x=grid.resolution_m, y=grid.resolution_m),
                row_stride=cols * 4 * len(names), cell_stride=4 * len(names), fields=fields, data=stack.tobytes())


def rgb_to_rawimage(image: np.ndarray, stamp_ns: int, camera: str) -> RawImage:
    """An RGB uint8 H×W×3 image as ``foxglove.RawImage`` (encoding ``rgb8``) in ``camera_<camera>``."""
    img = np.ascontiguousarray(image, np.uint8)
    h, w = img.shape[:2]
    return RawImage(timestamp=timestamp(stamp_ns), frame_id=camera_frame(camera), width=w, height=h,
                    encoding="rgb8", step=3 * w, data=img.tobytes())


#: false-colour composite (colour infrared, as in remote sensing): NIR -> red, red -> green, green -> blue
FALSE_COLOUR_NM = (800.0, 670.0, 550.0)


def false_colour_bands(wavelengths_nm: Sequence[float], targets_nm: Sequence[float] = FALSE_COLOUR_NM) -> list[int]:
    """Indices of the bands nearest to ``targets_nm`` (one per output channel)."""
    wl = np.asarray(wavelengths_nm, np.float64)
    return [int(np.argmin(np.abs(wl - t))) for t in targets_nm]


def false_colour(cube: SpectralCube, targets_nm: Sequence[float] = FALSE_COLOUR_NM) -> np.ndarray:
    """A uint8 h×w×3 picture of the reflectance cube: the bands nearest ``targets_nm`` as R, G, B,
    each scaled so its 99th percentile over (a sample of) the valid pixels is white (vegetation shows red: high NIR);
    invalid pixels (``valid`` False, NaN) are black."""
    refl = np.asarray(cube.reflectance)
    h, w = refl.shape[:2]
    if refl.ndim != 3 or refl.shape[2] == 0:
        return np.zeros((h, w, 3), np.uint8)
    sel = refl[:, :, false_colour_bands(cube.wavelengths_nm, targets_nm)].astype(np.float32)  # (h, w, 3)
    ok = np.asarray(cube.valid, bool)[:, :, None] & np.isfinite(sel)
    step = max(1, int(np.sqrt(h * w / 5000)))  # the percentile of ~5000 pixels is plenty for a picture
    sub, sub_ok = sel[::step, ::step].reshape(-1, 3), ok[::step, ::step].reshape(-1, 3)
    scale = np.zeros(3, np.float32)
    for ch in range(3):
        v = sub[sub_ok[:, ch], ch]
        top = float(np.percentile(v, 99)) if v.size else 0.0
        scale[ch] = 255.0 / top if top > 1e-6 else 0.0
    sel *= scale
    np.clip(sel, 0.0, 255.0, out=sel)
    sel[~ok] = 0.0
    return sel.astype(np.uint8)


def cube_to_rawimage(cube: SpectralCube) -> RawImage:
    """The cube's false-colour view (:func:`false_colour`) as ``foxglove.RawImage``."""
    return rgb_to_rawimage(false_colour(cube), cube.stamp_ns, cube.camera)


def alpha_colour(alpha: float, a: float = 1.0) -> Color:
    """Red (alpha 0: the robot stops) -> yellow (0.5) -> green (1: full speed)."""
    x = float(np.clip(alpha, 0.0, 1.0))
    return Color(r=min(1.0, 2.0 * (1.0 - x)), g=min(1.0, 2.0 * x), b=0.0, a=a)


CHOSEN_COLOUR = Color(r=0.0, g=0.8, b=1.0, a=1.0)


def paths_to_scene(scores: PathScores, candidates: PathCandidates | None = None, z: float = 0.0,
                   thickness_m: float = 0.06) -> SceneUpdate:
    """Candidate paths as a ``foxglove.SceneUpdate`` in ``world``: one entity ``path/<k>`` per path,
    a line strip at height ``z`` (m) coloured by its alpha (:func:`alpha_colour`) with its alpha as
    text at its end; the chosen one (``scores.chosen``) three times as thick with a cyan outline and
    its text marked ``chosen``; a path the obstacle veto blocked says so in its text. The paths come from ``scores.paths`` or else ``candidates``; all earlier
    entities are deleted first (the number of paths may change)."""
    paths = scores.paths if scores.paths is not None else (candidates.paths if candidates is not None else None)
    ts = timestamp(scores.stamp_ns)
    entities = []
    if paths is not None:
        paths = np.asarray(paths, np.float64)
        n_poses = candidates.n_poses if (candidates is not None and candidates.n_poses is not None
                                         and len(candidates.n_poses) == len(paths)) else None
        for k in range(min(len(paths), len(scores.alpha))):
            used = int(n_poses[k]) if n_poses is not None else paths.shape[1]
            xy = paths[k, : max(used, 1), :2]
            pts = [Point3(x=float(x), y=float(y), z=float(z)) for x, y in xy]
            alpha = float(scores.alpha[k])
            chosen = k == scores.chosen
            n_obst = int(scores.obstacle_cells[k]) if scores.obstacle_cells is not None else 0
            blocked = f" blocked ({n_obst} obstacle cells)" if n_obst > 0 else ""
            lines = []
            if chosen:  # outline under the coloured line
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness_m * 5,
                                           points=pts, color=CHOSEN_COLOUR))
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness_m * (3 if chosen else 1),
                                       points=pts, color=alpha_colour(alpha, 1.0 if chosen else 0.8)))
            end = xy[-1]
            text = TextPrimitive(pose=Pose(position=Vector3(x=float(end[0]), y=float(end[1]), z=float(z) + 0.2),
                                           orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                 billboard=True, font_size=14.0 if chosen else 11.0, scale_invariant=True,
                                 color=CHOSEN_COLOUR if chosen else Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                 text=f"{'chosen ' if chosen else ''}alpha={alpha:.2f}{blocked}")
            entities.append(SceneEntity(timestamp=ts, frame_id=WORLD, id=f"path/{k}", lines=lines, texts=[text]))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)], entities=entities)
