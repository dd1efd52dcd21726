"""Map → grid core (DESIGN §1.6): a local copy of the voxel map kept from MapUpdate deltas, turned
into a robot-centred multi-layer grid (grid_map style: named float32 layers, one geometry).

- :class:`VoxelStore` applies MapUpdate frames (changed voxels replace old ones, evicted voxels
  go, ``full`` replaces everything), sorted packed keys, vectorised (no Python loop per voxel).
- :func:`build_grid` removes the ground (per-tile RANSAC planes, ``ground.py``) and everything
  above the robot's height over the ground, then per cell: ``density_kg_m2`` = max density of the
  remaining voxels of its Z column; cells that saw only ground = 0; never seen = ``unknown_kg_m2``
  (the robot mass read as kg/m², the paper's initial value: unknown space is costly).

Layers: ``density_kg_m2`` (kg/m²), ``known`` (1/0), ``ground_z`` (m, world; NaN without a ground
plane), ``max_height`` (m above ground of the highest kept voxel top; 0 for bare ground, NaN
unknown), ``p_plants`` (of the densest voxel of the column: obstacle voxels, else ground voxels;
NaN unknown), ``class`` (class id of that voxel, index into the map's ``class_names``; −1 unknown).
Cell (r, c) covers x ∈ [x0 + c·res, +res), y ∈ [y0 + r·res, +res) (row = y, col = x).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from common.codec import FrameError
from common.frames import MapUpdate
from services.grid_publisher.ground import GroundModel, GroundSettings, lowest_per_column

_OFF = 1 << 20
_LIM = 1 << 20
LAYERS = ("density_kg_m2", "known", "ground_z", "max_height", "p_plants", "class")


def pack_ijk(ijk: np.ndarray) -> np.ndarray:
    """int32 (M, 3) voxel indices -> int64 keys (21 bits per axis, ±2^20 voxels)."""
    a = np.asarray(ijk, np.int64) + _OFF
    return (a[:, 0] << 42) | (a[:, 1] << 21) | a[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    return np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1).astype(np.int64) - _OFF


class VoxelStore:
    """The grid publisher's copy of the map: sorted keys plus per-voxel attributes."""

    FIELDS = ("ijk_", "density_max", "p_plants", "class_id", "hits")

    def __init__(self) -> None:
        self.voxel_size_m: float | None = None
        self.class_names: list[str] = []
        self.clear()

    def clear(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.ijk_ = np.zeros((0, 3), np.int32)
        self.density_max = np.zeros(0, np.float32)
        self.p_plants = np.zeros(0, np.float32)
        self.class_id = np.zeros(0, np.uint8)
        self.hits = np.zeros(0, np.uint32)

    def __len__(self) -> int:
        return len(self.keys)

    def ijk(self) -> np.ndarray:
        """(M, 3) int32 voxel indices, in key order."""
        return self.ijk_

    def apply(self, up: MapUpdate) -> np.ndarray | None:
        """Apply one update; returns the (M, 3) ijk of changed/evicted voxels (None = everything
        changed). Raises FrameError for indices beyond ±2^20 voxels."""
        for name in ("ijk", "evicted_ijk"):
            a = getattr(up, name)
            if len(a) and np.abs(a.astype(np.int64)).max() >= _LIM:
                raise FrameError(up.schema_id, name, f"voxel index beyond ±{_LIM} (map too far from the origin)")
        everything = False
        if self.voxel_size_m is not None and abs(self.voxel_size_m - up.voxel_size_m) > 1e-9 and len(self):
            self.clear()  # a new map geometry: the old voxels mean nothing any more
            everything = True
        self.voxel_size_m = float(up.voxel_size_m)
        if up.class_names:
            self.class_names = list(up.class_names)
        new_keys = pack_ijk(up.ijk)
        # last occurrence wins inside one update
        order = np.argsort(new_keys, kind="stable")
        sk = new_keys[order]
        last = np.r_[sk[1:] != sk[:-1], True] if len(sk) else np.zeros(0, bool)
        sel = order[last]
        new_keys = new_keys[sel]
        if up.full:
            self.clear()
            everything = True
        ev = pack_ijk(up.evicted_ijk) if len(up.evicted_ijk) else np.zeros(0, np.int64)
        if len(ev) and len(self.keys):  # evictions: one compaction pass
            pos = np.minimum(np.searchsorted(self.keys, ev), len(self.keys) - 1)
            hit = pos[self.keys[pos] == ev]
            if len(hit):
                keep = np.ones(len(self.keys), bool)
                keep[hit] = False
                for f in ("keys",) + self.FIELDS:
                    setattr(self, f, getattr(self, f)[keep])
        vals = {"ijk_": up.ijk[sel].astype(np.int32), "density_max": up.density_max_kg_m2[sel], "p_plants": up.p_plants[sel],
                "class_id": up.class_id[sel], "hits": up.hits[sel]}
        at = np.searchsorted(self.keys, new_keys)
        found = at < len(self.keys)
        found[found] = self.keys[at[found]] == new_keys[found]
        if found.any():  # re-observed voxels: overwritten in place
            for f, v in vals.items():
                getattr(self, f)[at[found]] = v[found]
        fresh = ~found
        if fresh.any():  # new voxels: inserted in key order
            a = at[fresh]
            self.keys = np.insert(self.keys, a, new_keys[fresh])
            for f, v in vals.items():
                setattr(self, f, np.insert(getattr(self, f), a, v[fresh], axis=0))
        if everything:
            return None
        return np.concatenate([up.ijk, up.evicted_ijk]).astype(np.int64)


@dataclass
class GridSettings:
    size_m: float = 40.0
    resolution_m: float = 0.1
    robot_height_m: float = 1.0
    unknown_kg_m2: float = 250.0
    ground_tol_m: float | None = None  # fixed ground band (m); None: adaptive per tile, see ground_band()
    max_ground_tol_m: float = 0.35     # cap of the adaptive band
    ground_refit_s: float = 2.0        # dirty ground tiles are refitted at most this often (the ground changes slowly)
    min_hits: int = 1
    ground: GroundSettings = field(default_factory=GroundSettings)


class GridBuilder:
    """Keeps the voxel store and the ground model; ``build(robot_xy)`` makes the layers."""

    def __init__(self, settings: GridSettings | None = None):
        self.s = settings or GridSettings()
        self.store = VoxelStore()
        self.ground = GroundModel(self.s.ground)
        self._dirty: set[tuple[int, int]] | None = None  # None = refit every tile
        self._all_dirty = True
        self._gz_cache: tuple | None = None
        self._last_refit = -1e18

    def apply(self, up: MapUpdate) -> None:
        changed = self.store.apply(up)
        if changed is None:
            self._all_dirty = True
            return
        if self._all_dirty or not len(changed):
            return
        vs = self.store.voxel_size_m
        tx, ty = self.ground.tile_of((changed[:, 0] + 0.5) * vs, (changed[:, 1] + 0.5) * vs)
        tiles = set(zip(tx.tolist(), ty.tolist(), strict=True)) if len(tx) < 100_000 else None
        if tiles is None:
            self._all_dirty = True
        else:
            self._dirty = (self._dirty or set()) | tiles

    def _refit_ground(self, ijk: np.ndarray) -> None:
        vs = self.store.voxel_size_m
        now = time.monotonic()
        if not self._all_dirty and now - self._last_refit < self.s.ground_refit_s:
            new_tiles = {t for t in (self._dirty or ()) if t not in self.ground.level}
            if new_tiles:  # tiles never seen get a plane at once; the others wait for the period
                self._refit_tiles(ijk, new_tiles)
                self._dirty -= new_tiles
            return
        self._last_refit = now
        if self._all_dirty:
            low = ijk[lowest_per_column(ijk)]
            self.ground.refit((low + 0.5) * vs, None)
        elif self._dirty:
            self._refit_tiles(ijk, set(self._dirty))
        self._all_dirty = False
        self._dirty = set()

    def _refit_tiles(self, ijk: np.ndarray, tiles: set[tuple[int, int]]) -> None:
        vs = self.store.voxel_size_m
        tx, ty = self.ground.tile_of((ijk[:, 0] + 0.5) * vs, (ijk[:, 1] + 0.5) * vs)
        dirty = np.array(sorted(tiles), np.int64).reshape(-1, 2)
        m = np.isin(tx * 1_000_003 + ty, dirty[:, 0] * 1_000_003 + dirty[:, 1])
        sub = ijk[m]
        low = sub[lowest_per_column(sub)]
        self.ground.refit((low + 0.5) * vs, tiles)

    def origin_for(self, robot_xy: np.ndarray) -> tuple[np.ndarray, int]:
        """Grid origin (snapped to the resolution lattice) and side in cells for a robot position."""
        res = self.s.resolution_m
        n = int(round(self.s.size_m / res))
        origin = np.round((np.asarray(robot_xy, np.float64) - 0.5 * n * res) / res) * res
        return origin, n

    def build(self, robot_xy: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(origin_xy, layers) of the grid centred on ``robot_xy`` (world metres)."""
        s = self.s
        res = s.resolution_m
        origin, n = self.origin_for(robot_xy)
        layers = empty_layers(n, n, s.unknown_kg_m2)
        st = self.store
        if not len(st):
            return origin, layers
        vs = st.voxel_size_m
        ijk_all = st.ijk()
        self._refit_ground(ijk_all)
        # voxels whose xy square touches the window
        lo = np.floor((origin - vs) / vs).astype(np.int64)
        hi = np.ceil((origin + n * res + vs) / vs).astype(np.int64)
        m = ((ijk_all[:, 0] >= lo[0]) & (ijk_all[:, 0] <= hi[0]) & (ijk_all[:, 1] >= lo[1]) & (ijk_all[:, 1] <= hi[1])
             & (st.hits >= s.min_hits))
        ijk = ijk_all[m]
        if not len(ijk):
            return origin, layers
        dens, pp, cls = st.density_max[m], st.p_plants[m], st.class_id[m]
        # voxel xy squares -> the cells whose centres they contain (a voxel at least a cell wide covers several)
        sub = max(1, int(round(vs / res)))
        offs = (np.arange(sub) + 0.5) * (vs / sub)
        ox, oy = np.meshgrid(offs, offs, indexing="xy")
        col = np.floor(((ijk[:, 0] * vs)[:, None] + ox.ravel()[None, :] - origin[0]) / res).astype(np.int64).ravel()
        row = np.floor(((ijk[:, 1] * vs)[:, None] + oy.ravel()[None, :] - origin[1]) / res).astype(np.int64).ravel()
        rep = np.repeat(np.arange(len(ijk)), sub * sub)
        inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        cell, v = (row * n + col)[inside], rep[inside]
        # height above the ground plane of the cell's tile
        ground = self._ground_layer(origin, n)
        h = (ijk[v, 2] + 0.5) * vs - ground.reshape(-1)[cell]
        cx, cy = origin[0] + (cell % n + 0.5) * res, origin[1] + (cell // n + 0.5) * res
        tol = ground_band(h, self.ground.tile_of(cx, cy), vs, s)
        is_ground = h <= tol
        is_obst = (~is_ground) & (h - 0.5 * vs < s.robot_height_m)  # any part of the voxel below the robot's top
        keep = is_ground | is_obst
        cell, v, h, is_obst = cell[keep], v[keep], h[keep], is_obst[keep]
        flat = {k: a.reshape(-1) for k, a in layers.items()}
        flat["known"][cell] = 1.0
        ob = is_obst
        density = np.full(n * n, -np.inf, np.float32)
        np.maximum.at(density, cell[ob], dens[v[ob]])
        has_ob = np.isfinite(density)
        known = flat["known"] > 0
        flat["density_kg_m2"][known] = 0.0
        flat["density_kg_m2"][has_ob] = density[has_ob]
        top = np.full(n * n, -np.inf, np.float32)
        np.maximum.at(top, cell[ob], (h[ob] + 0.5 * vs).astype(np.float32))
        flat["max_height"][known] = 0.0
        flat["max_height"][has_ob] = top[has_ob]
        # semantics of the densest voxel: obstacles where there are some, else the ground voxels
        gd = np.full(n * n, -np.inf, np.float32)
        gr = ~ob
        np.maximum.at(gd, cell[gr], dens[v[gr]])
        best = np.where(has_ob, density, gd)
        win = dens[v] >= best[cell]
        win &= np.where(has_ob[cell], ob, True)
        flat["p_plants"][cell[win]] = pp[v[win]]
        flat["class"][cell[win]] = cls[v[win]].astype(np.float32)
        layers["ground_z"][:] = ground
        return origin, layers

    def _ground_layer(self, origin: np.ndarray, n: int) -> np.ndarray:
        key = (float(origin[0]), float(origin[1]), n, self.ground.version)
        if self._gz_cache is None or self._gz_cache[0] != key:
            res = self.s.resolution_m
            cx = origin[0] + (np.arange(n) + 0.5) * res
            cy = origin[1] + (np.arange(n) + 0.5) * res
            X, Y = np.meshgrid(cx, cy, indexing="xy")
            self._gz_cache = (key, self.ground.height(X, Y).astype(np.float32))
        return self._gz_cache[1]


def ground_band(h: np.ndarray, tiles: tuple[np.ndarray, np.ndarray], voxel_size_m: float, s: GridSettings) -> np.ndarray:
    """Height above the ground plane (m) up to which a voxel centre is ground, per voxel.

    Fixed ``s.ground_tol_m`` when set. Otherwise per tile: the ground layer of a map built from
    drifting poses is a few voxels thick and the plane (fitted on the lowest points) sits near its
    bottom. The layer's centre is the median height of the voxels within ``±max_ground_tol_m`` of
    the plane; nothing lies below the ground, so the spread under the centre (95th percentile)
    mirrored above it gives the band's top: centre + spread, at least 0.6·voxel + 5 cm and at most
    ``s.max_ground_tol_m``. One percentile per tile (a loop over tiles, not voxels).
    """
    floor = 0.6 * voxel_size_m + 0.05
    if s.ground_tol_m is not None:
        return np.full(h.shape, float(s.ground_tol_m))
    cap = max(floor, s.max_ground_tol_m)
    tol = np.full(h.shape, floor)
    near = np.isfinite(h) & (np.abs(h) <= cap)
    if not near.any():
        return tol
    tx, ty = tiles
    key = tx * 1_000_003 + ty
    uk, inv = np.unique(key, return_inverse=True)
    band = np.full(len(uk), floor)
    ki = inv[near]
    order = np.argsort(ki, kind="stable")
    ks, hs = ki[order], h[near][order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    for a, b in zip(starts, ends, strict=True):
        if b - a < 20:
            continue
        layer = hs[a:b]
        centre = float(np.median(layer))
        under = centre - layer[layer < centre]
        spread = float(np.percentile(under, 95)) if len(under) else 0.0
        band[ks[a]] = float(np.clip(centre + spread, floor, cap))
    return band[inv]


def empty_layers(rows: int, cols: int, unknown_kg_m2: float) -> dict[str, np.ndarray]:
    """Layers of a grid that has seen nothing: density = unknown, known = 0, the rest NaN / −1."""
    return {
        "density_kg_m2": np.full((rows, cols), unknown_kg_m2, np.float32),
        "known": np.zeros((rows, cols), np.float32),
        "ground_z": np.full((rows, cols), np.nan, np.float32),
        "max_height": np.full((rows, cols), np.nan, np.float32),
        "p_plants": np.full((rows, cols), np.nan, np.float32),
        "class": np.full((rows, cols), -1.0, np.float32),
    }


#: value of each layer for cells outside a grid (windows that reach past it)
def fill_value(layer: str, unknown_kg_m2: float) -> float:
    return {"density_kg_m2": unknown_kg_m2, "known": 0.0, "class": -1.0}.get(layer, float("nan"))
