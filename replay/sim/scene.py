"""The simulated world: meshes with classes and real spectra, and the ray caster over them.

The API other parts build on (keep it stable):

``replay.sim.layouts.build_scene(name, seed) -> Scene`` (``name`` in :data:`replay.sim.layouts.LAYOUTS`,
e.g. ``"park"``), with

- ``scene.raycaster``: ``open3d.t.geometry.RaycastingScene`` in the world frame (metres);
  ``geometry_id == object_id`` for every geometry in it.
- ``scene.cast(origins (N, 3), dirs (N, 3), rng=None) -> dict(t_hit (N,) float32 (inf = miss),
  object_id (N,) int32 (-1 = miss), normal (N, 3) float32)``: world frame, ``t_hit`` in metres along
  the normalised ``dirs``. Transmissive objects (tall grass, crowns, crops) are closed volumes: with
  a seeded ``rng`` a ray entering one passes through with the object's ``transmission`` probability,
  otherwise it returns from inside the volume (a blade/leaf), at a uniform depth up to
  ``scatter_depth_m`` before the next surface. ``rng=None``: first surface, every object opaque.
- ``scene.objects: list[SceneObject]`` indexed by object_id (name, class_name, material,
  transmission, bbox (2, 3) [min; max] world metres, kind ``ground``/``object``, spectrum source).
- ``scene.wavelengths_nm`` (n_wl,) and ``scene.object_reflectance`` (n_objects, n_wl) float32:
  one real spectrum per object instance (a MUUFL sample or a PROSAIL variant), reflectance 0..1.
- ``scene.ground_z(x, y)``: terrain height (m) at world (x, y).
- ``scene.movers``: objects that move (:class:`Walk`; added with :meth:`Scene.add_mover`). They are
  in no static ray caster (not in the truth grid either): ``cast(..., t_s=…)`` with each ray's time
  (s since the recording's start) casts them where they are at that time, opaque; without ``t_s``
  they are left out.
- ``scene.truth_density_grid(resolution_m=0.1) -> (origin_xy (2,), class_grid (rows, cols) int16
  (index into common.config.CLASS_NAMES, -1 = ground only), density_kg_m2 (rows, cols) float32,
  max_height_m (rows, cols) float32)``; row = y, col = x like ``common.frames.Grid``.
- ``scene.path`` (the track, :class:`replay.sim.motion.TrackPath`), ``scene.layout`` (final pose,
  regions ahead of it), ``scene.extent_xy`` ([[xmin, ymin], [xmax, ymax]] m), ``scene.describe()``.

Mesh helpers (:func:`box_mesh`, :func:`cylinder_mesh`, :func:`ellipsoid_mesh`,
:func:`draped_patch_mesh`) and :class:`SceneBuilder` let other scenarios compose their own scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

from common.config import CLASS_NAMES, PAPER_CLASSES
from common.geometry import rot_z
from replay.sim.materials import MATERIALS, WAVELENGTHS_NM, band_mean, draw_spectrum
from replay.sim.raycast import Mesh, cast_first
from replay.sim.raycast import raycaster as _raycaster

#: a ray continuing after a pass-through starts this far beyond the surface, m
_EPS_M = 1e-3


# --- terrain ---------------------------------------------------------------------------------------


class Terrain:
    """Seeded smooth uneven ground: a plane with slope plus long swells and short bumps (metres)."""

    def __init__(self, rng: np.random.Generator, slope_max: float = 0.035):
        self.slope = rng.uniform(-slope_max, slope_max, 2)
        lam = np.r_[rng.uniform(15.0, 40.0, 4), rng.uniform(2.0, 5.0, 4)]
        amp = np.r_[rng.uniform(0.08, 0.3, 4), rng.uniform(0.01, 0.04, 4)]
        ang = rng.uniform(0.0, 2 * np.pi, len(lam))
        self.k = np.stack([np.cos(ang), np.sin(ang)], axis=1) * (2 * np.pi / lam)[:, None]
        self.amp, self.phase = amp, rng.uniform(0.0, 2 * np.pi, len(lam))

    def _arg(self, x, y):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase, x, y

    def z(self, x, y) -> np.ndarray:
        """Ground height (m) at world (x, y) m."""
        a, x, y = self._arg(x, y)
        return self.slope[0] * x + self.slope[1] * y + np.sum(self.amp * np.sin(a), axis=-1)

    def gradient(self, x, y) -> np.ndarray:
        """(dz/dx, dz/dy), (..., 2)."""
        a, _, _ = self._arg(x, y)
        c = self.amp * np.cos(a)
        return np.stack([self.slope[0] + c @ self.k[:, 0], self.slope[1] + c @ self.k[:, 1]], axis=-1)

    def normal(self, x, y) -> np.ndarray:
        """Unit ground normal (..., 3), pointing up."""
        g = self.gradient(x, y)
        n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def describe(self) -> dict:
        return {"slope": self.slope.tolist(), "k_rad_m": self.k.tolist(), "amp_m": self.amp.tolist(),
                "phase_rad": self.phase.tolist(), "formula": "z = slope·xy + Σ amp·sin(k·xy + phase)"}


# --- meshes ----------------------------------------------------------------------------------------


def _np_mesh(m: o3d.geometry.TriangleMesh) -> Mesh:
    return np.asarray(m.vertices, np.float64).copy(), np.asarray(m.triangles, np.int64).copy()


def signed_volume(mesh: Mesh) -> float:
    """Signed volume (m³) of a closed mesh: > 0 when the triangles wind outward."""
    V, F = mesh
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def outward(mesh: Mesh) -> Mesh:
    """The closed ``mesh`` with its triangles wound so normals point out."""
    V, F = mesh
    return (V, F[:, ::-1].copy()) if signed_volume(mesh) < 0 else (V, F)


def _place(V: np.ndarray, center, yaw: float = 0.0) -> np.ndarray:
    return V @ rot_z(yaw).T + np.asarray(center, np.float64)


def box_mesh(center, size, yaw: float = 0.0) -> Mesh:
    """Closed box, ``size`` (sx, sy, sz) m, centred at ``center`` (3,), rotated by ``yaw`` about z."""
    sx, sy, sz = size
    V, F = _np_mesh(o3d.geometry.TriangleMesh.create_box(sx, sy, sz))
    return outward((_place(V - np.array([sx, sy, sz]) / 2.0, center, yaw), F))


def cylinder_mesh(base, radius: float, height: float, resolution: int = 12) -> Mesh:
    """Closed vertical cylinder standing on ``base`` (3,) (centre of its bottom), m."""
    V, F = _np_mesh(o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=resolution, split=1))
    return outward((V + np.asarray(base, np.float64) + np.array([0.0, 0.0, height / 2.0]), F))


def ellipsoid_mesh(center, radii, yaw: float = 0.0, resolution: int = 8, rng: np.random.Generator | None = None,
                   roughness: float = 0.0) -> Mesh:
    """Closed ellipsoid with semi-axes ``radii`` (3,) m; ``roughness`` jitters radii (fraction) for crowns/rocks."""
    V, F = _np_mesh(o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=resolution))
    if rng is not None and roughness > 0:
        V *= 1.0 + roughness * rng.uniform(-1.0, 1.0, (len(V), 1))
    return outward((_place(V * np.asarray(radii, np.float64), center, yaw), F))


def draped_patch_mesh(terrain: Terrain, center_xy, half_xy, yaw: float, height_m: float,
                      rng: np.random.Generator, shape: str = "ellipse", cell_m: float = 0.25,
                      jitter: float = 0.25, below_m: float = 0.05) -> Mesh:
    """A closed slab following the ground: bottom ``below_m`` under the terrain, top ``height_m`` above
    it with per-vertex ``jitter`` (fraction, seeded) — tall grass, crop rows, litter. ``shape``:
    ``ellipse`` or ``rect`` footprint with half sizes ``half_xy`` (m), rotated by ``yaw``."""
    hx, hy = half_xy
    nu, nv = max(int(np.ceil(2 * hx / cell_m)), 2), max(int(np.ceil(2 * hy / cell_m)), 2)
    u, v = np.meshgrid(np.linspace(-1, 1, nu + 1), np.linspace(-1, 1, nv + 1))  # (nv+1, nu+1)
    if shape == "ellipse":  # square -> disc (elliptical grid mapping), keeps the grid topology
        u, v = u * np.sqrt(1 - v * v / 2), v * np.sqrt(1 - u * u / 2)
    elif shape != "rect":
        raise ValueError(f"draped_patch_mesh: shape must be ellipse or rect, got {shape!r}")
    xy = np.stack([u * hx, v * hy], axis=-1) @ rot_z(yaw)[:2, :2].T + np.asarray(center_xy, np.float64)
    g = terrain.z(xy[..., 0], xy[..., 1])
    h = height_m * (1.0 + jitter * rng.uniform(-1.0, 1.0, g.shape))
    top = np.dstack([xy, g + np.maximum(h, 0.02)]).reshape(-1, 3)
    bot = np.dstack([xy, g - below_m]).reshape(-1, 3)
    cols = nu + 1
    idx = np.arange((nv + 1) * cols).reshape(nv + 1, cols)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    top_f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    n = len(top)
    bot_f = top_f[:, ::-1] + n
    ring = np.r_[idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]]  # boundary loop
    r1 = np.roll(ring, -1)
    walls = np.r_[np.c_[ring + n, r1 + n, r1], np.c_[ring + n, r1, ring]]
    return outward((np.r_[top, bot], np.r_[top_f, bot_f, walls]))


def merge(parts: list[Mesh]) -> Mesh:
    """One mesh from several (indices shifted)."""
    Vs, Fs, off = [], [], 0
    for V, F in parts:
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)


def heightfield(terrain: Terrain, extent_xy: np.ndarray, cell_m: float) -> tuple[Mesh, np.ndarray]:
    """Ground heightfield over ``extent_xy``: (mesh with upward normals, triangle centroids (m, 2))."""
    (x0, y0), (x1, y1) = extent_xy
    xs = np.linspace(x0, x1, int(round((x1 - x0) / cell_m)) + 1)
    ys = np.linspace(y0, y1, int(round((y1 - y0) / cell_m)) + 1)
    X, Y = np.meshgrid(xs, ys)
    V = np.column_stack([X.ravel(), Y.ravel(), terrain.z(X, Y).ravel()])
    idx = np.arange(X.size).reshape(X.shape)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    F = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return (V, F), V[F, :2].mean(axis=1)


def submesh(mesh: Mesh, tri_mask: np.ndarray) -> Mesh:
    """Triangles ``tri_mask`` of ``mesh`` with only the vertices they use."""
    V, F = mesh
    F = F[tri_mask]
    used, inv = np.unique(F, return_inverse=True)
    return V[used], inv.reshape(F.shape)


# --- scene -----------------------------------------------------------------------------------------


@dataclass
class SceneObject:
    """One object instance; its id is its index in ``Scene.objects``."""

    name: str
    class_name: str
    material: str
    transmission: float
    bbox: np.ndarray                   # (2, 3) [min; max], world metres
    kind: str = "object"               # "ground" (terrain surface) or "object"
    scatter_depth_m: float = 0.0       # max depth of returns inside a transmissive volume
    spectrum_source: dict = field(default_factory=dict)

    @property
    def class_id(self) -> int:
        return CLASS_NAMES.index(self.class_name)

    def describe(self, object_id: int) -> dict:
        return {"id": object_id, "name": self.name, "class": self.class_name, "material": self.material,
                "kind": self.kind, "transmission": self.transmission, "scatter_depth_m": self.scatter_depth_m,
                "bbox_min": np.round(self.bbox[0], 4).tolist(), "bbox_max": np.round(self.bbox[1], 4).tolist(),
                "spectrum": self.spectrum_source}


@dataclass
class Walk:
    """A mover's motion: it stands at ``start_xy`` until ``t0_s``, walks at ``velocity_m_s`` (2,)
    until ``t1_s`` and stands there from then on, following the terrain. World metres, seconds since
    the recording's start. ``radius_m`` is its footprint (for the truth of where it has been)."""

    start_xy: np.ndarray
    velocity_m_s: np.ndarray
    t0_s: float
    t1_s: float
    radius_m: float = 0.35

    def xy(self, t_s) -> np.ndarray:
        """(N, 2) world position at times ``t_s`` (N,)."""
        dt = np.clip(np.asarray(t_s, np.float64) - self.t0_s, 0.0, self.t1_s - self.t0_s)
        return np.asarray(self.start_xy, np.float64) + dt[..., None] * np.asarray(self.velocity_m_s, np.float64)

    def describe(self) -> dict:
        return {"start_xy": np.asarray(self.start_xy).tolist(), "velocity_m_s": np.asarray(self.velocity_m_s).tolist(),
                "t0_s": self.t0_s, "t1_s": self.t1_s, "radius_m": self.radius_m}


class Scene:
    """A built scene (see the module docstring for the API)."""

    def __init__(self, name: str, seed: int, terrain: Terrain, extent_xy: np.ndarray, objects: list[SceneObject],
                 meshes: list[Mesh], reflectance: np.ndarray, path=None, layout: dict | None = None):
        self.name, self.seed, self.terrain = name, int(seed), terrain
        self.extent_xy = np.asarray(extent_xy, np.float64)
        self.objects, self.meshes = objects, meshes
        self.wavelengths_nm = WAVELENGTHS_NM.copy()
        self.object_reflectance = np.ascontiguousarray(reflectance, np.float32)
        self.path, self.layout = path, dict(layout or {})
        self.raycaster = _raycaster(meshes)
        self.class_ids = np.array([o.class_id for o in objects], np.uint8)
        self.transmission = np.array([o.transmission for o in objects], np.float32)
        self.scatter_depth_m = np.array([o.scatter_depth_m for o in objects], np.float32)
        self.is_ground = np.array([o.kind == "ground" for o in objects], bool)
        #: reflectance near 905 nm per object (LiDAR intensity)
        self.reflectance_905 = band_mean(self.object_reflectance).astype(np.float32)
        self._objects_rc = None
        #: (object id, Walk, its own ray caster in its t = 0 placement, terrain z at its start)
        self.movers: list[tuple[int, Walk, o3d.t.geometry.RaycastingScene, float]] = []
        self._static_count = len(objects)

    def add_mover(self, name: str, class_name: str, material: str, mesh: Mesh, walk: Walk, spectra_rng) -> int:
        """Add an opaque object that moves with ``walk`` (``mesh`` in world metres where it stands at
        t = 0); returns its object id. It is cast only by :meth:`cast` calls given ray times."""
        s = draw_spectrum(material, spectra_rng)
        V, F = mesh
        oid = len(self.objects)
        self.objects.append(SceneObject(name, class_name, material, 0.0, np.stack([V.min(0), V.max(0)]), "mover",
                                        0.0, s.source))
        self.meshes.append(mesh)
        self.object_reflectance = np.vstack([self.object_reflectance, s.reflectance[None].astype(np.float32)])
        self.reflectance_905 = band_mean(self.object_reflectance).astype(np.float32)
        self.class_ids = np.append(self.class_ids, np.uint8(CLASS_NAMES.index(class_name)))
        self.transmission = np.append(self.transmission, np.float32(0.0))
        self.scatter_depth_m = np.append(self.scatter_depth_m, np.float32(0.0))
        self.is_ground = np.append(self.is_ground, False)
        z0 = float(self.terrain.z(*np.asarray(walk.start_xy, np.float64)))
        self.movers.append((oid, walk, _raycaster([mesh]), z0))
        return oid

    def mover_offset(self, walk: Walk, z0: float, t_s: np.ndarray) -> np.ndarray:
        """(N, 3) world translation of a mover at times ``t_s`` from where it stood at t = 0."""
        xy = walk.xy(t_s)
        z = self.terrain.z(xy[:, 0], xy[:, 1]) - z0
        return np.column_stack([xy - np.asarray(walk.start_xy, np.float64), z]).astype(np.float32)

    def ground_z(self, x, y) -> np.ndarray:
        """Ground height (m) at world (x, y) (m); arrays broadcast."""
        return self.terrain.z(x, y)

    def object_id(self, name: str) -> int:
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(name)

    def objects_only_raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """A ray caster over the non-ground objects; geometry id -> object id via ``self.non_ground_ids``."""
        if self._objects_rc is None:
            self.non_ground_ids = np.flatnonzero(~self.is_ground[:self._static_count])
            self._objects_rc = _raycaster([self.meshes[i] for i in self.non_ground_ids])
        return self._objects_rc

    def cast(self, origins, dirs, rng: np.random.Generator | None = None, max_layers: int = 8,
             t_s: np.ndarray | float | None = None) -> dict[str, np.ndarray]:
        """Cast rays (world frame, metres) through the scene; see the module docstring. ``t_s``: each
        ray's time (s since the start, scalar or (N,)), to cast the movers too."""
        out = self._cast_static(origins, dirs, rng, max_layers)
        if t_s is None or not self.movers:
            return out
        o = np.asarray(origins, np.float32).reshape(-1, 3)
        d = np.asarray(dirs, np.float32).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        t_s = np.broadcast_to(np.asarray(t_s, np.float64), (len(o),))
        for oid, walk, rc, z0 in self.movers:  # each mover in its own frame: the rays move back instead
            t, gid, nrm = cast_first(rc, np.ascontiguousarray(o - self.mover_offset(walk, z0, t_s)), d)
            closer = (gid >= 0) & (t < out["t_hit"])
            out["t_hit"][closer], out["object_id"][closer], out["normal"][closer] = t[closer], oid, nrm[closer]
        return out

    def _cast_static(self, origins, dirs, rng: np.random.Generator | None, max_layers: int) -> dict[str, np.ndarray]:
        o = np.asarray(origins, np.float32).reshape(-1, 3)
        d = np.asarray(dirs, np.float32).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"cast: origins {o.shape} and dirs {d.shape} differ")
        norm2 = np.einsum("ij,ij->i", d, d)
        if np.abs(norm2 - 1.0).max(initial=0.0) > 1e-6:
            d = d / np.sqrt(norm2)[:, None]
        n = len(o)
        t_out = np.full(n, np.inf, np.float32)
        id_out = np.full(n, -1, np.int32)
        nrm_out = np.zeros((n, 3), np.float32)
        active = np.arange(n)
        t_acc = np.zeros(n, np.float32)
        cur = o
        da = d
        for _ in range(max_layers):
            if active.size == 0:
                break
            t, gid, nrm = cast_first(self.raycaster, cur, da)
            hit = gid >= 0
            trans = self.transmission[np.where(hit, gid, 0)] * hit
            maybe = trans > 0
            if not maybe.any():  # only opaque hits and misses left: done
                f = active[hit]
                t_out[f], id_out[f], nrm_out[f] = t_acc[f] + t[hit], gid[hit], nrm[hit]
                break
            inside = maybe & (np.einsum("ij,ij->i", nrm, da) > 0)  # leaving a volume: not a surface
            entering = maybe & ~inside
            if rng is not None:
                u = rng.random(active.size)
                through = inside | (entering & (u < trans))
                blade = entering & ~through
            else:
                through, blade = inside, np.zeros_like(hit)
            final = hit & ~through & ~blade
            f = active[final]
            t_out[f], id_out[f], nrm_out[f] = t_acc[f] + t[final], gid[final], nrm[final]
            if blade.any():  # a return from inside the volume, before whatever surface comes next
                b = active[blade]
                tb = t[blade] + _EPS_M
                t1, _, _ = cast_first(self.raycaster, cur[blade] + tb[:, None] * da[blade], da[blade])
                room = np.minimum(t1, self.scatter_depth_m[gid[blade]])
                t_out[b] = t_acc[b] + tb + rng.random(b.size) * room
                id_out[b], nrm_out[b] = gid[blade], nrm[blade]
            step = t[through] + _EPS_M
            active = active[through]
            da = da[through]
            cur = cur[through] + step[:, None] * da
            t_acc[active] += step
        return {"t_hit": t_out, "object_id": id_out, "normal": nrm_out}

    def truth_density_grid(self, resolution_m: float = 0.1, robot_height_m: float = 1.0, ground_band_m: float = 0.15):
        """(origin_xy, class_grid, density_kg_m2, max_height_m) of the scene (see replay.sim.truth)."""
        from replay.sim.truth import truth_grid  # truth builds on the ray caster, not on this module

        g = truth_grid(self, resolution_m, robot_height_m, ground_band_m)
        return g.origin_xy, g.class_grid, g.density_kg_m2, g.max_height_m

    def describe(self) -> dict[str, Any]:
        """JSON-able description: objects, classes, materials, terrain, path, layout."""
        return {
            "scene": self.name, "seed": self.seed, "frame": "world", "units": "metres, kg/m², nm",
            "extent_xy": self.extent_xy.tolist(),
            "classes": [c.model_dump() for c in PAPER_CLASSES],
            # the materials this scene uses (the park uses every one of its time, so its table is unchanged)
            "materials": {k: {"class": m.class_name, "description": m.description,
                              "source": type(m.source).__name__.lower()} for k, m in MATERIALS.items()
                          if k in {o.material for o in self.objects}},
            "wavelengths_nm": [float(self.wavelengths_nm[0]), float(self.wavelengths_nm[-1]), 1.0],
            "objects": [o.describe(i) for i, o in enumerate(self.objects)],
            "terrain": self.terrain.describe(),
            "path_xy": np.round(self.path.polyline(0.5), 3).tolist() if self.path is not None else [],
            "layout": self.layout,
            "movers": [{"object_id": oid, "name": self.objects[oid].name, **w.describe()} for oid, w, _, _ in self.movers],
        }


class SceneBuilder:
    """Collects objects (meshes + class + material + a drawn spectrum) and builds a :class:`Scene`.

    Spectra are drawn with ``spectra_rng`` in the order objects are added (deterministic for a seed).
    """

    def __init__(self, name: str, seed: int, terrain: Terrain, extent_xy, spectra_rng: np.random.Generator):
        self.name, self.seed, self.terrain = name, seed, terrain
        self.extent_xy = np.asarray(extent_xy, np.float64)
        self._rng = spectra_rng
        self.objects: list[SceneObject] = []
        self.meshes: list[Mesh] = []
        self.spectra: list[np.ndarray] = []

    def add(self, name: str, material: str, parts: list[Mesh] | Mesh, class_name: str | None = None,
            transmission: float = 0.0, scatter_depth_m: float = 0.0, kind: str = "object") -> int:
        """Add one object; returns its object id."""
        if material not in MATERIALS:
            raise ValueError(f"object {name}: unknown material {material!r}")
        cls = class_name or MATERIALS[material].class_name
        if cls not in CLASS_NAMES:
            raise ValueError(f"object {name}: class {cls!r} not in {CLASS_NAMES}")
        if not 0.0 <= transmission < 1.0:
            raise ValueError(f"object {name}: transmission must be in [0, 1), got {transmission}")
        V, F = merge(parts) if isinstance(parts, list) else parts
        s = draw_spectrum(material, self._rng)
        self.objects.append(SceneObject(name, cls, material, float(transmission), np.stack([V.min(0), V.max(0)]),
                                        kind, float(scatter_depth_m), s.source))
        self.meshes.append((V, F))
        self.spectra.append(s.reflectance)
        return len(self.objects) - 1

    def build(self, path=None, layout: dict | None = None) -> Scene:
        return Scene(self.name, self.seed, self.terrain, self.extent_xy, self.objects, self.meshes,
                     np.stack(self.spectra), path, layout)
