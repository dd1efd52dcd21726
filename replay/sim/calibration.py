"""The calibration scenario: checkerboard views (intrinsics), a board seen by the LiDAR and the
camera (extrinsics), a spectral reference target (patches of real MUUFL spectra and greys), with
the truth (K, distortion, T_cam_lidar, band responses, ideal M) written beside them.

``write_calibration(out, profile, seed, ...)`` writes ``out`` (MCAP), ``<stem>_truth.toml`` (the
true camera profile with the ideal M) and ``<stem>_target.json`` (the target's patches, their
known band reflectances and pixel ROIs). The recording holds ``camera/raw`` frames (intrinsic
views, then extrinsic views, then target views), ``lidar/scan`` for the extrinsic views (same seq
and stamp as their camera frame), and ``truth/scene`` (JSON of the truth); its MCAP metadata
``calibration`` lists which camera seqs belong to which step.

Scenes here are small Open3D meshes with the same interface as ``replay.sim.scene.Scene``
(``cast``, ``objects``, ``wavelengths_nm``, ``object_reflectance``), see :class:`MeshScene`.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from common.camera import CameraProfile, default_profile
from common.frames import LidarScan, SceneDescription
from common.geometry import inv_T, make_T, project_points, rot_rpy, transform_points
from common.keys import Keys
from common.spectra import load_muufl

WL_NM = np.arange(400.0, 1001.0, 2.0)  # scene wavelength grid of the calibration scenes
XT32_ELEVATIONS_DEG = np.arange(15.0, -16.5, -1.0)  # 32 channels, +15° … −16°
XT32_AZ_STEP_DEG = 0.18
LIDAR_RANGE_NOISE_M = 0.01  # XT-32 datasheet: ±1 cm typical accuracy
LIDAR_HEIGHT_M = 1.0

#: MUUFL materials of the spectral target (their mean spectra), then flat greys
TARGET_MATERIALS = ("GrassByBuilding", "LiveOakLeaves", "DriedLeaves", "DeadWees", "Dirt", "BeachSand",
                    "AsphaltByHardy", "SidewalkInSun", "Building", "Bark", "BeachStairWood", "BlackCloth",
                    "BlueCloth", "GreenCloth", "RedCloth", "GroundLitter", "YellowCurb")
TARGET_GREYS = (0.03, 0.08, 0.18, 0.35, 0.55, 0.75, 0.92)


@dataclass
class SceneObject:
    name: str
    class_name: str
    material: str
    transmission: float = 0.0
    bbox: list = field(default_factory=list)  # [[xmin, ymin, zmin], [xmax, ymax, zmax]] world m


class MeshScene:
    """Triangle meshes with one object per triangle group, ray-cast with Open3D.

    ``cast(origins, dirs)`` → ``dict(t_hit (N,) float32 inf = miss, object_id (N,) int32 −1 = miss,
    normal (N, 3))`` (the interface of ``replay.sim.scene.Scene``).
    """

    def __init__(self, wavelengths_nm: np.ndarray = WL_NM):
        self.wavelengths_nm = np.asarray(wavelengths_nm, np.float32)
        self.objects: list[SceneObject] = []
        self._refl: list[np.ndarray] = []
        self._rc = o3d.t.geometry.RaycastingScene()
        self._prim_obj: list[np.ndarray] = []  # per geometry: triangle -> object id

    @property
    def object_reflectance(self) -> np.ndarray:
        return np.stack(self._refl).astype(np.float32) if self._refl else np.zeros((0, len(self.wavelengths_nm)),
                                                                                   np.float32)

    def add_object(self, name: str, class_name: str, material: str, reflectance: np.ndarray) -> int:
        r = np.broadcast_to(np.asarray(reflectance, np.float64), self.wavelengths_nm.shape)
        self.objects.append(SceneObject(name, class_name, material))
        self._refl.append(np.array(r))
        return len(self.objects) - 1

    def add_mesh(self, vertices: np.ndarray, triangles: np.ndarray, tri_object: np.ndarray) -> None:
        """A mesh whose triangle t belongs to object ``tri_object[t]``."""
        v = np.ascontiguousarray(vertices, np.float32)
        self._rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)))
        self._prim_obj.append(np.asarray(tri_object, np.int32))
        for o in np.unique(tri_object):
            pts = v[np.unique(triangles[tri_object == o])]
            bb = [pts.min(0).tolist(), pts.max(0).tolist()]
            ob = self.objects[o]
            ob.bbox = bb if not ob.bbox else [np.minimum(ob.bbox[0], bb[0]).tolist(), np.maximum(ob.bbox[1], bb[1]).tolist()]

    def cast(self, origins: np.ndarray, dirs: np.ndarray, rng: np.random.Generator | None = None) -> dict:
        rays = np.concatenate([np.asarray(origins, np.float32), np.asarray(dirs, np.float32)], axis=1)
        ans = self._rc.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        pid = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        obj = np.full(len(t), -1, np.int32)
        for g, table in enumerate(self._prim_obj):
            m = hit & (gid == g)
            obj[m] = table[pid[m]]
        return {"t_hit": t.astype(np.float32), "object_id": obj, "normal": ans["primitive_normals"].numpy()}


def quad_grid(x_edges: np.ndarray, y_edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar rectangles (board frame, z = 0) between consecutive edges: vertices (4n, 3),
    triangles (2n, 3); rectangle k = row-major (y, x) index, triangles 2k and 2k+1."""
    x0, y0 = np.meshgrid(x_edges[:-1], y_edges[:-1])
    x1, y1 = np.meshgrid(x_edges[1:], y_edges[1:])
    x0, y0, x1, y1 = (a.ravel() for a in (x0, y0, x1, y1))
    z = np.zeros_like(x0)
    v = np.stack([np.stack([x0, y0, z], 1), np.stack([x1, y0, z], 1), np.stack([x1, y1, z], 1),
                  np.stack([x0, y1, z], 1)], axis=1).reshape(-1, 3)
    b = 4 * np.arange(len(x0))[:, None]
    tri = np.concatenate([b + [0, 1, 2], b + [0, 2, 3]], axis=1).reshape(-1, 3)
    return v, tri
