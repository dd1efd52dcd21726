"""Map → grid builder (docs/design.md §1.6): the grid publisher's copy of the voxel map turned into a
robot-centred multi-layer grid (grid_map style: named float32 layers, one geometry). The rooms:

- :mod:`~services.grid_publisher.voxel_store` — :class:`VoxelStore`, the copy of the map kept from
  MapUpdate deltas (per-voxel columns over the voxel index shared with the map keeper);
- :mod:`~services.grid_publisher.ground` — the ground planes (per-tile RANSAC) and
  :mod:`~services.grid_publisher.ground_band` — the per-tile ground band above them;
- :mod:`~services.grid_publisher.layers` — the layer names, empty and fill values, the terrain
  layers and the world-lattice layer box;
- :mod:`~services.grid_publisher.ground_refit` — which ground tiles are refitted when;
- here: :class:`GridSettings` and :class:`GridBuilder`. A build removes the ground and everything
  above the robot's height over the ground, then per cell reduces the remaining voxels of its
  column (:meth:`GridBuilder._reduce`): cells that saw only ground = 0; never seen =
  ``unknown_kg_m2`` (the robot mass read as kg/m², the paper's initial value: unknown space is costly).

:class:`GridBuilder` keeps the per-cell layers on the world cell lattice for the tiles around the
window and, per build, recomputes only the cells the MapUpdates since the last build touched (plus
the cells of tiles whose ground plane changed, and those a moved ground band passes); the window is
a crop. :meth:`GridBuilder.full_layers` recomputes the window from every voxel: the reference the
incremental result equals exactly (tests/test_grid_incremental.py). A tile's ground band is computed
over the whole tile, so a cell's values never depend on where the window is.

Where the CPU of an update goes: the column-range lookups of the recomputed cells
(``range_slots``), the pairs and the reduction, the store apply, the tiles' near-ground multisets
(one insert/delete per touched tile) and the periodic ground refit (figures: docs/benchmarks.md §9).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.frames import MapUpdate
from common.voxel_index import column_bounds, column_keys, pack_ijk
from services.grid_publisher.ground import GroundModel, GroundSettings
from services.grid_publisher.ground_band import (
    TILE_KEY,
    band_floor,
    band_of_sorted,
    tile_bands,
)
from services.grid_publisher.ground_refit import GroundRefit
from services.grid_publisher.kernels import multiset_update_many, neighbour_cue_cells, reduce_cells
from services.grid_publisher.layers import (
    GROUND_LAYERS,
    WorldLayers,
    empty_layers,
    hidden_layers,
    terrain_layers,
)
from services.grid_publisher.voxel_store import VoxelStore


@dataclass
class GridSettings:
    size_m: float = 40.0
    resolution_m: float = 0.1
    robot_height_m: float = 1.0
    unknown_kg_m2: float = 250.0
    #: density (kg/m²) of a voxel seen only by points without a spectrum (no class evidence); None = unknown_kg_m2
    unclassified_kg_m2: float | None = None
    #: pseudo-points of the unclassified density pooled with a column's spectral evidence (see _reduce)
    evidence_prior_points: float = 8.0
    #: the LiDAR-geometry cue of a column without spectral evidence (see _reduce): it is a solid
    #: (``solid_kg_m2``) when the beams aimed at its voxels stopped in them at least ``solid_min_beams``
    #: times and went through at most ``solid_max_permeability`` of the time; off: it stays unclassified
    geometric_cue: bool = True
    solid_max_permeability: float = 0.15
    solid_min_beams: int = 8
    solid_kg_m2: float = 2400.0
    #: the cue over spectral evidence too, with more stopped beams: a column that stops the beams like a
    #: solid is one whatever its spectrum says (a green-painted post, a tarpaulin; 0: evidence decides)
    solid_evidence_min_beams: int = 16
    #: a column that stopped at least this many beams itself (at the permeability bound) is a solid when
    #: an 8-neighbour passes the cue alone (:func:`neighbour_solids`; 0: off) ...
    solid_neighbour_min_beams: int = 4
    solid_core_min_beams: int = 64  # ... with at least this many stopped beams (a surface seen well)
    #: a column whose lowest voxel lies this far (m) or less above the tile's ground plane counts heights from it
    local_ground_m: float = 0.3
    ground_tol_m: float | None = None  # fixed ground band (m); None: adaptive per tile, see ground_band.tile_bands()
    max_ground_tol_m: float = 0.35     # cap of the adaptive band
    ground_refit_s: float = 2.0        # dirty ground tiles are queued for a refit at most this often (the ground changes slowly)
    ground_refit_tiles: int = 8        # ... and at most this many queued tiles, longest waiting first, are refitted per build
    min_hits: int = 1
    incremental: bool = True           # False: every build recomputes the window from all voxels (the reference)
    ground: GroundSettings = field(default_factory=GroundSettings)


class GridBuilder:
    """Keeps the voxel store and the ground model; ``build(robot_xy)`` makes the layers.

    Incremental (``settings.incremental``, the default): the per-cell layers live on the world cell
    lattice (:class:`WorldLayers`); a build recomputes only the cells of the voxel columns touched by
    the MapUpdates applied since the last build, plus every cell of the tiles whose ground plane or
    ground band changed, and the robot-centred window is a crop of that state. The result equals
    :meth:`full_layers` (the window recomputed from all voxels) exactly — see tests/test_grid_incremental.py.
    """

    def __init__(self, settings: GridSettings | None = None):
        self.s = settings or GridSettings()
        self.store = VoxelStore(beams_matter=self.s.geometric_cue,
                                beams_of_evidence=self.s.geometric_cue and self.s.solid_evidence_min_beams > 0)
        self.ground = GroundModel(self.s.ground)
        #: which ground tiles are refitted when (:class:`~services.grid_publisher.ground_refit.GroundRefit`)
        self.refit = GroundRefit(self.ground, self.store, self.s.ground_refit_s, self.s.ground_refit_tiles)
        # incremental state
        self.world = WorldLayers(self.s.unknown_kg_m2)
        self._rebuild = True                      # next build recomputes every cell
        self._dirty_cols: list[np.ndarray] = []   # (M, 2) voxel columns touched since the last build
        self._member_cols: list[np.ndarray] = []  # (M, 4) i, j, k, ±1: voxels that entered/left the kept set
        self._near: dict[int, tuple[np.ndarray, ...]] = {}  # tile -> near-ground pairs (h sorted, R, C, voxel key)
        self._act: tuple[int, int, int, int] | None = None  # active tiles (tx0, tx1, ty0, ty1): the window ± 1 tile
        self._band: dict[int, float] = {}         # tile key -> ground band (m)
        self._rebuild_bands = True
        self._gz_version = -1
        self.cells_recomputed = 0                 # cells recomputed by the last build (all cells on a rebuild)

    def apply(self, up: MapUpdate) -> None:
        n_before = len(self.store)
        changed = self.store.apply(up, min_hits=self.s.min_hits, ground_hits=self.s.ground.min_hits)
        if changed is None:
            self.refit.everything()
            self._rebuild = True
            self._dirty_cols, self._member_cols = [], []
            return
        if not self._rebuild and len(changed):
            self._dirty_cols.append(changed[:, :2])
            self._member_cols.append(np.column_stack([self.store.last_membership_ijk,
                                                      self.store.last_membership_sign.astype(np.int64)]))
        if n_before and not len(self.store):
            self._rebuild = True
        if len(changed):
            self.refit.touched(self.store.last_presence_ijk)  # the planes are fitted from these voxels

    def prune(self, center_xy: np.ndarray, radius_m: float) -> int:
        """Forget the voxels whose centre lies farther than ``radius_m`` (horizontal, metres) from
        ``center_xy`` (world), as an eviction through :meth:`apply` (so tiles and cells follow).
        Returns how many. The map keeper evicts them too, but an eviction lost with a dropped
        MapUpdate would otherwise stay in this copy for ever: in a 10 Hz soak with queue drops the
        copy held 6.6 M voxels against the keeper's 2.1 M, and the process grew ~40 MB a minute."""
        st = self.store
        if not len(st) or st.voxel_size_m is None:
            return 0
        ijk = st.live_ijk()  # any order: the eviction sorts what it removes
        vs = st.voxel_size_m
        dx = (ijk[:, 0] + 0.5) * vs - float(center_xy[0])
        dy = (ijk[:, 1] + 0.5) * vs - float(center_xy[1])
        far = ijk[dx * dx + dy * dy > radius_m * radius_m]
        if len(far):
            z = np.zeros(0)
            self.apply(MapUpdate(robot="local", seq=0, stamp_ns=0, frame_id="world", voxel_size_m=vs,
                                 ijk=np.zeros((0, 3), np.int32), hits=z.astype(np.uint32),
                                 density_kg_m2=z.astype(np.float32), density_raised_kg_m2=z.astype(np.float32),
                                 spectral_points=z.astype(np.float32),
                                 density_max_kg_m2=z.astype(np.float32),
                                 density_mean_kg_m2=z.astype(np.float32),
                                 p_plants=z.astype(np.float32), class_id=z.astype(np.uint8),
                                 last_seen_ns=z.astype(np.int64), evicted_ijk=far.astype(np.int32)))
        return len(far)

    def _window(self, robot_xy: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
        """(origin_xy, side in cells, world cell (col, row) of the window's cell (0, 0))."""
        res = self.s.resolution_m
        n = int(round(self.s.size_m / res))
        K = np.round((np.asarray(robot_xy, np.float64) - 0.5 * n * res) / res)
        return K * res, n, K.astype(np.int64)

    # --- shared per-cell kernels (the full and the incremental build use the same ones) ---------
    def _pairs(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(voxel index, world row R, world col C) of every (voxel, cell) pair of the voxels ``idx``
        (in key order): a voxel's xy square gives the cells whose centres its sub-samples fall in."""
        vs, res = self.store.voxel_size_m, self.s.resolution_m
        ijk = self.store.col("ijk_")[idx]
        sub = max(1, int(round(vs / res)))
        offs = (np.arange(sub) + 0.5) * (vs / sub)
        ox, oy = np.meshgrid(offs, offs, indexing="xy")
        C = np.floor(((ijk[:, 0] * vs)[:, None] + ox.ravel()[None, :]) / res).astype(np.int64).ravel()
        R = np.floor(((ijk[:, 1] * vs)[:, None] + oy.ravel()[None, :]) / res).astype(np.int64).ravel()
        return np.repeat(idx, sub * sub), R, C

    def _tile_keys(self, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        res = self.s.resolution_m
        tx, ty = self.ground.tile_of((C + 0.5) * res, (R + 0.5) * res)
        return tx * TILE_KEY + ty

    def _ground_at(self, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Ground z (float32, as in the ground_z layer) at the centres of cells (R, C)."""
        res = self.s.resolution_m
        x, y = np.broadcast_arrays((C + 0.5) * res, (R + 0.5) * res)
        return self.ground.height(x, y).astype(np.float32)

    def _height(self, v: np.ndarray, g: np.ndarray) -> np.ndarray:
        vs = self.store.voxel_size_m
        return (self.store.col("ijk_")[v, 2] + 0.5) * vs - g

    def _reduce(self, cell: np.ndarray, ncell: int, v: np.ndarray, h: np.ndarray, tol: np.ndarray) -> dict[str, np.ndarray]:
        """Per cell (index ``cell`` < ``ncell``) of its pairs: the layers of docs/design.md §1.6 (flat
        arrays) — :meth:`_reduce_numpy` compiled (kernels.reduce_cells: one pass over the pairs
        instead of ~30 numpy passes; tests/test_grid_kernels.py checks them equal)."""
        s, st = self.s, self.store
        flat = {k: a.reshape(-1) for k, a in (empty_layers(1, ncell, s.unknown_kg_m2)
                                              | hidden_layers(1, ncell, s.unknown_kg_m2)).items() if k not in GROUND_LAYERS}
        unclassified = s.unknown_kg_m2 if s.unclassified_kg_m2 is None else s.unclassified_kg_m2
        reduce_cells(np.asarray(cell, np.int64), int(ncell), np.asarray(v, np.int64), np.asarray(h, np.float64),
                      np.asarray(tol, np.float64), st.col("density_up"), st.col("weight"), st.col("p_plants"),
                      st.col("class_id"), st.col("through"), st.col("stopped"), float(st.voxel_size_m),
                      float(s.local_ground_m), float(s.robot_height_m), float(unclassified),
                      float(s.evidence_prior_points), bool(s.geometric_cue), float(s.solid_max_permeability),
                      int(s.solid_min_beams), int(s.solid_evidence_min_beams), float(s.solid_kg_m2),
                      flat["density_kg_m2"], flat["known"], flat["classified"], flat["max_height"], flat["p_plants"],
                      flat["class"], flat["beams_through"], flat["beams_stopped"])
        flat["density_own"][:] = flat["density_kg_m2"]
        return flat

    def _reduce_numpy(self, cell: np.ndarray, ncell: int, v: np.ndarray, h: np.ndarray, tol: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`_reduce` in numpy: the definition the compiled kernel is checked against."""
        s, st, vs = self.s, self.store, self.store.voxel_size_m
        flat = {k: a.reshape(-1) for k, a in (empty_layers(1, ncell, s.unknown_kg_m2)
                                              | hidden_layers(1, ncell, s.unknown_kg_m2)).items() if k not in GROUND_LAYERS}
        # the column's own ground: where its lowest voxel sits above the tile's plane by up to
        # ``local_ground_m`` (the plane of a 5 m tile runs under a bump, a track's camber, the strip
        # the low beams see thick at close range), heights count from that voxel instead
        if s.local_ground_m > 0 and len(h):
            low = np.full(ncell, np.inf)
            np.minimum.at(low, cell, h)
            off = np.where((low > 0) & (low <= s.local_ground_m), low, 0.0)
            h = h - off[cell]
        is_ground = h <= tol
        is_obst = (~is_ground) & (h - 0.5 * vs < s.robot_height_m)  # any part of the voxel below the robot's top
        keep = is_ground | is_obst
        cell, v, h, ob = cell[keep], v[keep], h[keep], is_obst[keep]
        flat["known"][cell] = 1.0
        known = flat["known"] > 0
        flat["density_kg_m2"][known] = 0.0
        flat["max_height"][known] = 0.0
        flat["classified"][known] = 1.0
        # The cell's density is Eq. 4 on the spectral evidence of its whole column above the ground
        # band: the voxels' evidence densities weighted by their spectral points (= the column's
        # summed class probabilities; a voxel holds ~2 such points, too few to trust one alone, and
        # the max of many thin estimates calls most tall grass an obstacle). Up there the
        # ground-surface classes are set aside (a soil spectrum above the ground saw it through a
        # gap). The unclassified density enters as a prior worth ``evidence_prior_points`` spectral
        # points: the column's estimate moves from it to its evidence as spectra accumulate (the
        # posterior mean under a prior of that weight), so the one or two mixed-pixel ¬Plants
        # spectra a grass top or a silhouette gets (the pixel saw what lay behind) stay near the
        # unknown, while a post's or a trunk's dozens decide. Voxels without evidence add geometry
        # only: a column with no evidence at all takes the unclassified density and ``classified`` 0.
        d_up, w = st.col("density_up")[v], st.col("weight")[v]
        ev = ob & (d_up >= 0)
        wsum = np.bincount(cell[ev], w[ev], ncell)
        num = np.bincount(cell[ev], (w * d_up)[ev], ncell)
        has_ob = np.bincount(cell[ob], minlength=ncell) > 0
        has_ev = wsum > 0
        unclassified = s.unknown_kg_m2 if s.unclassified_kg_m2 is None else s.unclassified_kg_m2
        k = s.evidence_prior_points
        post = (num + k * unclassified) / np.where(has_ev, wsum + k, 1.0)
        flat["density_kg_m2"][has_ob] = np.where(has_ev[has_ob], post[has_ob], unclassified)
        flat["classified"][has_ob & ~has_ev] = 0.0
        t = np.bincount(cell[ob], st.col("through")[v[ob]].astype(np.float64), ncell)
        p = np.bincount(cell[ob], st.col("stopped")[v[ob]].astype(np.float64), ncell)
        flat["beams_through"][has_ob], flat["beams_stopped"][has_ob] = t[has_ob], p[has_ob]
        if s.geometric_cue:
            solid = stops_like_a_solid(t, p, s.solid_max_permeability, s.solid_min_beams) & has_ob & ~has_ev
            if s.solid_evidence_min_beams > 0:
                solid |= stops_like_a_solid(t, p, s.solid_max_permeability, s.solid_evidence_min_beams) & has_ev
            flat["density_kg_m2"][solid] = np.maximum(flat["density_kg_m2"][solid], s.solid_kg_m2)
        top = np.full(ncell, -np.inf, np.float32)
        np.maximum.at(top, cell[ob], (h[ob] + 0.5 * vs).astype(np.float32))
        flat["max_height"][has_ob] = top[has_ob]
        # semantics: the weighted Plants probability of the evidence up there, and the class of its
        # heaviest voxel; for a column of ground only (or no evidence up there), those of the ground
        # voxel with the most evidence
        pp = st.col("p_plants")[v]
        flat["p_plants"][has_ev] = (np.bincount(cell[ev], (w * pp)[ev], ncell) / np.where(has_ev, wsum, 1.0))[has_ev]
        src = np.where(has_ev[cell], ev, ~ob)
        best = np.full(ncell, -np.inf)
        np.maximum.at(best, cell[src], w[src])
        win = src & (w >= best[cell])
        flat["class"][cell[win]] = st.col("class_id")[v[win]].astype(np.float32)
        gwin = win & ~has_ev[cell]
        flat["p_plants"][cell[gwin]] = pp[gwin]
        flat["density_own"][:] = flat["density_kg_m2"]
        return flat

    # --- the reference: the window from all voxels ----------------------------------------------
    def full_layers(self, robot_xy: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(origin_xy, layers) of the window centred on ``robot_xy`` recomputed from every voxel with
        the current ground model (no refit). The ground band of a tile is taken over the whole tile."""
        s = self.s
        res = s.resolution_m
        origin, n, K = self._window(robot_xy)
        layers = empty_layers(n, n, s.unknown_kg_m2)
        st = self.store
        if not len(st):
            return origin, layers
        vs = st.voxel_size_m
        cols, rows = K[0] - 1 + np.arange(n + 2), K[1] - 1 + np.arange(n + 2)
        ring = self._ground_at(rows[:, None], cols[None, :])
        layers["ground_z"][:] = ring[1:-1, 1:-1]
        layers.update(terrain_layers(ring, res))
        # voxels whose xy square touches the window or a tile that does (whole tiles: their ground bands)
        pad = s.ground.tile_m + 2 * vs
        lo = np.floor((origin - pad) / vs).astype(np.int64)
        hi = np.ceil((origin + n * res + pad) / vs).astype(np.int64)
        order = st.key_order()
        ijk_all = st.col("ijk_")[order]
        m = ((ijk_all[:, 0] >= lo[0]) & (ijk_all[:, 0] <= hi[0]) & (ijk_all[:, 1] >= lo[1]) & (ijk_all[:, 1] <= hi[1])
             & (st.col("hits")[order] >= s.min_hits))
        v, R, C = self._pairs(order[m])
        if not len(v):
            return origin, layers
        h = self._height(v, self._ground_at(R, C))
        tkey = self._tile_keys(R, C)
        tol = self._band_of(h, tkey)
        # the window and a one-cell ring round it: the ring's columns enter the neighbours' LiDAR cue
        m2 = n + 2
        row, col = R - K[1] + 1, C - K[0] + 1
        inside = (col >= 0) & (col < m2) & (row >= 0) & (row < m2)
        flat = self._reduce((row * m2 + col)[inside], m2 * m2, v[inside], h[inside], tol[inside])
        ringed = {k: a.reshape(m2, m2) for k, a in flat.items()}
        for k, a in ringed.items():
            if k in layers:
                layers[k][:] = a[1:-1, 1:-1]
        layers["density_kg_m2"][:] = self._neighbour_cue(ringed)
        return origin, layers

    def _neighbour_cue(self, a: dict[str, np.ndarray]) -> np.ndarray:
        """The density of the interior of ``a``'s (H + 2, W + 2) cell arrays (``density_own``,
        ``classified``, ``beams_through``, ``beams_stopped``) with :func:`neighbour_solids`."""
        s = self.s
        if not (s.geometric_cue and s.solid_neighbour_min_beams > 0):
            return a["density_own"][1:-1, 1:-1].copy()
        return neighbour_solids(a["density_own"], a["classified"], a["beams_through"], a["beams_stopped"],
                                s.solid_max_permeability, s.solid_min_beams, s.solid_evidence_min_beams,
                                s.solid_neighbour_min_beams, s.solid_core_min_beams, s.solid_kg_m2)

    def _band_of(self, h: np.ndarray, tkey: np.ndarray) -> np.ndarray:
        """Ground band per pair from the pairs of whole tiles (see :func:`tile_bands`)."""
        uk, band, inv = tile_bands(h, tkey, self.store.voxel_size_m, self.s.ground_tol_m, self.s.max_ground_tol_m)
        return band[inv]

    # --- the incremental build ------------------------------------------------------------------
    def build(self, robot_xy: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(origin_xy, layers) of the grid centred on ``robot_xy`` (world metres)."""
        st = self.store
        if not len(st):
            self._rebuild = True
            origin, n, _ = self._window(robot_xy)
            return origin, empty_layers(n, n, self.s.unknown_kg_m2)
        self.refit.run(robot_xy)
        changed_tiles = {t[0] * TILE_KEY + t[1] for t in self.ground.take_changed()}
        if not self.s.incremental:
            return self.full_layers(robot_xy)
        origin, n, K = self._window(robot_xy)
        self._update_state(changed_tiles, K, n)
        return origin, self.world.crop(int(K[1]), int(K[0]), n)

    def _active_for(self, K: np.ndarray, n: int) -> tuple[int, int, int, int]:
        """Tile rectangle (tx0, tx1, ty0, ty1) holding every cell of the window at world cell K."""
        res = self.s.resolution_m
        tx, ty = self.ground.tile_of((np.array([K[0], K[0] + n - 1]) + 0.5) * res, (np.array([K[1], K[1] + n - 1]) + 0.5) * res)
        return int(tx[0]), int(tx[1]), int(ty[0]), int(ty[1])

    def _all_active(self) -> list[int]:
        tx0, tx1, ty0, ty1 = self._act
        tx, ty = np.meshgrid(np.arange(tx0, tx1 + 1), np.arange(ty0, ty1 + 1), indexing="ij")
        return (tx.ravel() * TILE_KEY + ty.ravel()).tolist()

    def _in_active(self, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        tx0, tx1, ty0, ty1 = self._act
        res = self.s.resolution_m
        tx, ty = self.ground.tile_of((C + 0.5) * res, (R + 0.5) * res)
        return (tx >= tx0) & (tx <= tx1) & (ty >= ty0) & (ty <= ty1)

    def _set_active(self, need: tuple[int, int, int, int], margin: int = 1) -> set[int]:
        """Make the active tiles cover ``need`` (re-centred with ``margin`` tiles around it when they
        do not); the world box then covers every cell of the active tiles. Returns the tile keys
        that became active (their cells must be computed)."""
        old = self._act
        if old is not None and need[0] >= old[0] and need[1] <= old[1] and need[2] >= old[2] and need[3] <= old[3]:
            return set()
        act = (need[0] - margin, need[1] + margin, need[2] - margin, need[3] + margin)
        res, T = self.s.resolution_m, self.s.ground.tile_m
        self.world.realloc(int(np.floor(act[2] * T / res)) - 1, int(np.ceil((act[3] + 1) * T / res)) + 1,
                           int(np.floor(act[0] * T / res)) - 1, int(np.ceil((act[1] + 1) * T / res)) + 1, margin=0)
        self._gz_version = -1
        tx, ty = np.meshgrid(np.arange(act[0], act[1] + 1), np.arange(act[2], act[3] + 1), indexing="ij")
        keys = set((tx.ravel() * TILE_KEY + ty.ravel()).tolist())
        if old is not None:
            ox, oy = np.meshgrid(np.arange(old[0], old[1] + 1), np.arange(old[2], old[3] + 1), indexing="ij")
            keys -= set((ox.ravel() * TILE_KEY + oy.ravel()).tolist())
        self._act = act
        tx0, tx1, ty0, ty1 = act
        for t in list(self._band):  # bands of tiles no longer active are forgotten
            x = (t + TILE_KEY // 2) // TILE_KEY
            y = t - x * TILE_KEY
            if not (tx0 <= x <= tx1 and ty0 <= y <= ty1):
                del self._band[t]
        return keys

    def _refresh_ground_z(self, changed_tiles: set[int] | None = None) -> None:
        """ground_z of the world box: every cell after a re-allocation, else the cells of the tiles
        whose plane changed."""
        if self._gz_version == self.ground.version:
            return
        if self._gz_version >= 0 and changed_tiles is not None:
            if changed_tiles:
                R, C = self._tile_cells(np.array(sorted(changed_tiles), np.int64))
                f = self.world.flat_index(R, C)
                ok = f >= 0
                self.world.a["ground_z"].reshape(-1)[f[ok]] = self._ground_at(R[ok], C[ok])
                self._refresh_terrain(f[ok])
            self._gz_version = self.ground.version
            return
        H, W = self.world.shape
        R = self.world.r0 + np.arange(H)
        C = self.world.c0 + np.arange(W)
        self.world.a["ground_z"][:] = self._ground_at(R[:, None], C[None, :])
        self._refresh_terrain(None)
        self._gz_version = self.ground.version

    def _refresh_terrain(self, flat: np.ndarray | None) -> None:
        """slope_deg / step_m of the world box from its ground_z (:func:`terrain_layers`): every cell
        (``flat`` None), else the cells ``flat`` (flat indices) whose ground moved and their
        neighbours. The box's outermost cells have no ring: NaN (never inside a window)."""
        a = self.world.a
        H, W = a["ground_z"].shape
        if flat is None or H < 3 or W < 3:
            g = np.pad(a["ground_z"], 1, constant_values=np.nan)
            out = terrain_layers(g, self.s.resolution_m)
            for k, v in out.items():
                a[k][:] = v
                a[k][[0, -1], :] = np.nan
                a[k][:, [0, -1]] = np.nan
            return
        r, c = flat // W, flat % W
        r = np.clip(np.concatenate([r, r - 1, r + 1, r, r]), 1, H - 2)
        c = np.clip(np.concatenate([c, c, c, c - 1, c + 1]), 1, W - 2)
        mark = np.zeros(H * W, bool)  # the sorted unique cells, without np.unique's sort
        mark[r * W + c] = True
        cells = np.flatnonzero(mark)
        r, c = cells // W, cells % W
        g = a["ground_z"]
        ring = np.stack([g[r - 1, c - 1], g[r - 1, c], g[r - 1, c + 1], g[r, c - 1], g[r, c], g[r, c + 1],
                         g[r + 1, c - 1], g[r + 1, c], g[r + 1, c + 1]], axis=-1).reshape(-1, 3, 3)
        out = terrain_layers(ring.transpose(1, 2, 0), self.s.resolution_m)  # (3, 3, M) -> (1, 1, M) centres
        for k, v in out.items():
            a[k].reshape(-1)[cells] = v.reshape(-1)

    def _column_voxels(self, cols: np.ndarray, unique: bool = False) -> np.ndarray:
        """Slots (key order; :meth:`VoxelStore.col`) of the stored voxels of the unique (i, j) columns ``cols``."""
        if not len(cols):
            return np.zeros(0, np.int64)
        ck = column_keys(cols)
        ck = np.sort(ck) if unique else np.unique(ck)
        # runs of adjacent columns (j, j + 1, … of one i row) are one key range: a tile's 2 500
        # columns become ~50 ranges, the same slots in the same key order for far fewer searches
        brk = np.flatnonzero(ck[1:] != ck[:-1] + 1)
        lo, _ = column_bounds(ck[np.r_[0, brk + 1]])
        _, hi = column_bounds(ck[np.r_[brk, len(ck) - 1]])
        return self.store.range_slots(lo, hi)

    def _voxel_cols_of_cells(self, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        """(M, 2) voxel columns (i, j) whose xy squares may put a pair in the cells (R, C) (a superset)."""
        vs, res = self.store.voxel_size_m, self.s.resolution_m
        sub = max(1, int(round(vs / res)))
        r, eps = res / vs, 0.25 / sub

        def rng(X):
            a = np.ceil(X * r - 1 + eps).astype(np.int64)
            b = np.floor((X + 1) * r - eps).astype(np.int64)
            return a, np.maximum(b, a)
        ia, ib = rng(C)
        ja, jb = rng(R)
        L = int(max((ib - ia).max(), (jb - ja).max())) + 1
        d = np.arange(L)
        ii = ia[:, None, None] + d[None, :, None]
        jj = ja[:, None, None] + d[None, None, :]
        ok = (ii <= ib[:, None, None]) & (jj <= jb[:, None, None])
        ii, jj = np.broadcast_arrays(ii, jj)
        return np.stack([ii[ok], jj[ok]], axis=1)

    def _tile_cells(self, tkeys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World cells (R, C) whose centres lie in the tiles ``tkeys``."""
        if not len(tkeys):
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        res, T = self.s.resolution_m, self.s.ground.tile_m
        tx = np.floor_divide(tkeys + (TILE_KEY // 2), TILE_KEY)
        ty = tkeys - tx * TILE_KEY
        m = int(np.ceil(T / res)) + 3
        d = np.arange(m)
        C = (np.floor(tx * T / res).astype(np.int64) - 1)[:, None, None] + d[None, :, None]
        R = (np.floor(ty * T / res).astype(np.int64) - 1)[:, None, None] + d[None, None, :]
        C, R = np.broadcast_arrays(C, R)
        C, R = C.ravel(), R.ravel()
        keep = np.isin(self._tile_keys(R, C), tkeys)
        return R[keep], C[keep]

    def _pairs_of_cells(self, R: np.ndarray, C: np.ndarray):
        """(v, R, C, flat) of the pairs of the kept voxels (hits ≥ min_hits, key order) that fall in
        the cells (R, C) (inside the world box; duplicates allowed), and the sorted unique flat
        indices of those cells."""
        world = self.world
        want = np.zeros(world.a["known"].size, bool)
        fw = world.flat_index(R, C)
        want[fw[fw >= 0]] = True
        cells = np.flatnonzero(want)
        if not len(cells):
            z = np.zeros(0, np.int64)
            return z, z, z, z, z
        H, W = world.shape
        one = abs(self.store.voxel_size_m - self.s.resolution_m) < 1e-12  # one voxel column per cell and back
        idx = self._column_voxels(self._voxel_cols_of_cells(world.r0 + cells // W, world.c0 + cells % W), unique=one)
        idx = idx[self.store.col("hits")[idx] >= self.s.min_hits]
        v, PR, PC = self._pairs(idx)
        f = world.flat_index(PR, PC)
        sel = (f >= 0) & want[np.maximum(f, 0)]
        return v[sel], PR[sel], PC[sel], f[sel], cells

    def _band_lookup(self, R: np.ndarray, C: np.ndarray, floor: float) -> np.ndarray:
        """Cached ground band of the tile of each cell (R, C) (``floor`` for tiles without one)."""
        res = self.s.resolution_m
        tx, ty = self.ground.tile_of((C + 0.5) * res, (R + 0.5) * res)
        if not len(tx):
            return np.zeros(0)
        x0, y0 = int(tx.min()), int(ty.min())
        lut = np.full((int(tx.max()) - x0 + 1, int(ty.max()) - y0 + 1), floor)
        if self._band:
            t = np.fromiter(self._band.keys(), np.int64, len(self._band))
            b = np.fromiter(self._band.values(), np.float64, len(self._band))
            x = (t + TILE_KEY // 2) // TILE_KEY
            i, j = x - x0, t - x * TILE_KEY - y0
            ok = (i >= 0) & (i < lut.shape[0]) & (j >= 0) & (j < lut.shape[1])
            lut[i[ok], j[ok]] = b[ok]
        return lut[tx - x0, ty - y0]

    def _update_state(self, changed_tiles: set[int], K: np.ndarray, n: int) -> None:
        """One incremental build for the window of ``n`` cells at world cell ``K``: the active tiles
        follow the window, ground_z follows the planes that changed (``changed_tiles``, tile keys),
        and the cells that can have changed are recomputed — those of the voxel columns touched
        since the last build, every cell of the tiles that entered or whose plane changed, and the
        cells a moved ground band passes (:meth:`_update_bands`)."""
        if self._rebuild:
            self._reset_world()
        entering = self._set_active(self._active_for(K, n))
        keys = np.array(sorted(changed_tiles), np.int64)
        changed = set(self._active_keys(keys).tolist())
        # ground_z also of the world box's one-cell ring round the active tiles, which lies in their
        # neighbours: the slope and step of the active edge cells read it
        self._refresh_ground_z(set(self._active_keys(keys, grow=1).tolist()))
        dcols, mijk = self._take_touched()
        self._rebuild = False
        full = changed | entering  # tiles whose every cell is recomputed
        # cells of the touched columns (whether their voxels are still there or not), active ones only
        DR, DC = self._cells_of(dcols)
        keep = self._in_active(DR, DC)
        R, C = [DR[keep]], [DC[keep]]
        self._forget_inactive_bands()
        adaptive = self.s.ground_tol_m is None
        refetch = self._to_refetch(full) if adaptive else set()
        if full:
            FR, FC = self._tile_cells(np.array(sorted(full), np.int64))
            R.append(FR)
            C.append(FC)
        # one fetch of the pairs of the touched cells, of the full tiles and of the tiles whose
        # near-ground pairs are fetched again (both uses read it: they overlap by the full tiles)
        XR, XC = self._tile_cells(np.array(sorted(refetch - full), np.int64))
        pre = self._pairs_of_cells(np.concatenate(R + [XR]), np.concatenate(C + [XC]))
        if adaptive:  # adaptive bands: further cells whose voxels a moved band passed
            for r, c in self._update_bands(full, mijk, refetch, pre):
                R.append(r)
                C.append(c)
        self._rebuild_bands = False
        self._recompute_cells(np.concatenate(R), np.concatenate(C), len(full), pre)

    def _reset_world(self) -> None:
        """Forget the world-lattice layers, the active tiles and the bands: the next build recomputes all."""
        self._act = None
        self.world = WorldLayers(self.s.unknown_kg_m2)
        self._band = {}
        self._rebuild_bands = True

    def _take_touched(self) -> tuple[np.ndarray, np.ndarray]:
        """(the (M, 2) voxel columns touched, the (M, 4) i, j, k, ±1 voxels that entered / left the
        kept set) since the last build; both lists start empty again."""
        dcols = np.concatenate(self._dirty_cols) if self._dirty_cols else np.zeros((0, 2), np.int64)
        mijk = np.concatenate(self._member_cols) if self._member_cols else np.zeros((0, 4), np.int64)
        self._dirty_cols, self._member_cols = [], []
        return dcols, mijk

    def _active_keys(self, keys: np.ndarray, grow: int = 0) -> np.ndarray:
        """The tile keys among ``keys`` that are active (``grow``: or within that many tiles of them)."""
        tx0, tx1, ty0, ty1 = self._act
        x = (keys + TILE_KEY // 2) // TILE_KEY
        y = keys - x * TILE_KEY
        return keys[(x >= tx0 - grow) & (x <= tx1 + grow) & (y >= ty0 - grow) & (y <= ty1 + grow)]

    def _cells_of(self, ij: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World cells (R, C) of the sub-samples of the voxels (or columns) ``ij`` (M, ≥2), per voxel
        row-major (``sub²`` per voxel, as :meth:`_pairs`)."""
        vs, res = self.store.voxel_size_m, self.s.resolution_m
        sub = max(1, int(round(vs / res)))
        offs = (np.arange(sub) + 0.5) * (vs / sub)
        ox, oy = np.meshgrid(offs, offs, indexing="xy")
        ij = ij.astype(np.int64)
        C = np.floor(((ij[:, 0] * vs)[:, None] + ox.ravel()[None, :]) / res).astype(np.int64).ravel()
        R = np.floor(((ij[:, 1] * vs)[:, None] + oy.ravel()[None, :]) / res).astype(np.int64).ravel()
        return R, C

    def _forget_inactive_bands(self) -> None:
        """Drop the near-ground multisets of the tiles no longer active (all of them on a rebuild)."""
        if self._rebuild_bands:
            self._near = {}
        if self._near:
            known = np.fromiter(self._near, np.int64, len(self._near))
            for t in np.setdiff1d(known, self._active_keys(known), assume_unique=True).tolist():
                del self._near[t]

    def _to_refetch(self, full: set[int]) -> set[int]:
        """The tiles whose near-ground multisets are fetched again: new, fully recomputed ones and
        active ones without one."""
        return set(full) | set(self._active_keys(np.array(sorted(set(self._all_active()) - set(self._near)),
                                                          np.int64)).tolist())

    def _update_bands(self, full: set[int], mijk: np.ndarray, refetch: set[int],
                      pre: tuple[np.ndarray, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Bring the active tiles' near-ground multisets and bands up to date — merge the voxels
        that entered / left the kept set into them (:meth:`_merge_members`), fetch those of the
        tiles ``refetch`` (:meth:`_to_refetch`; their pairs are in ``pre``, a
        :meth:`_pairs_of_cells` result) and of ambiguous ones again (:meth:`_refetch_bands`) — and
        return the cells (R, C) of the pairs a moved band passed (they change side: ground / not ground)."""
        moved: dict[int, tuple[float, float]] = {}  # tile -> (lower, higher) of its old and new band
        refetch = set(refetch)
        covered = set(refetch)
        if len(mijk):
            self._merge_members(mijk, refetch, moved)
        if refetch:
            self._refetch_bands(refetch, full, moved, pre, covered)
        out = []
        for t, (lo, hi) in moved.items():  # a pair changes side (ground / not ground) iff lo < h <= hi
            hs, R, C, _ = self._near[t]
            # a column's own ground lifts its heights by up to local_ground_m: those pairs flip too
            a, b = np.searchsorted(hs, lo, "right"), np.searchsorted(hs, hi + self.s.local_ground_m, "right")
            out.append((R[a:b], C[a:b]))
        return out

    def _near_range(self) -> tuple[float, float]:
        """Heights (m above the tile's plane) of the pairs a tile's near-ground multiset holds."""
        cap = max(band_floor(self.store.voxel_size_m), self.s.max_ground_tol_m)
        return -cap, cap + self.s.local_ground_m

    def _set_band(self, t: int, near: tuple[np.ndarray, ...], moved: dict[int, tuple[float, float]] | None,
                  band: float | None = None) -> None:
        """Tile ``t``'s near-ground multiset becomes ``near`` and its band (``band`` when already
        known) follows; a band that moved is recorded in ``moved`` (unless None)."""
        self._near[t] = near
        floor = band_floor(self.store.voxel_size_m)
        if band is None:
            band = band_of_sorted(near[0], self.store.voxel_size_m, self.s.max_ground_tol_m)
        b_new, b_old = band, self._band.get(t, floor)
        if moved is not None and b_new != b_old:
            moved[t] = (min(b_new, b_old), max(b_new, b_old))
        self._band[t] = b_new

    def _merge_members(self, mijk: np.ndarray, refetch: set[int], moved: dict[int, tuple[float, float]]) -> None:
        """Merge the near-ground pairs of the voxels that came (+1) or went (−1) (``mijk``: i, j, k,
        sign) into their tiles' multisets, one merge per tile; a tile whose removal is ambiguous
        joins ``refetch``."""
        vs = self.store.voxel_size_m
        world = self.world
        gz = world.a["ground_z"].reshape(-1)
        lo, hi = self._near_range()
        MR, MC = self._cells_of(mijk[:, :3])
        rep = len(MR) // len(mijk)
        msign = np.repeat(mijk[:, 3], rep)
        mkey = np.repeat(pack_ijk(mijk[:, :3]), rep)
        f = world.flat_index(MR, MC)
        ok = (f >= 0) & self._in_active(MR, MC)
        h = (np.repeat(mijk[:, 2], rep) + 0.5) * vs - gz[np.maximum(f, 0)]
        near = ok & np.isfinite(h) & (h >= lo) & (h <= hi)
        tk = self._tile_keys(MR, MC)
        sel = np.flatnonzero(near & ~np.isin(tk, np.array(sorted(refetch), np.int64)))
        if not len(sel):
            return
        order = sel[np.argsort(tk[sel], kind="stable")]
        ks = tk[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        tiles = ks[starts].tolist()
        # every tile's merge and band in one compiled call (kernels.multiset_update_many)
        floor = band_floor(vs)
        got, bands = multiset_update_many([self._near[t] for t in tiles], h[order], MR[order], MC[order], mkey[order],
                                          msign[order], np.r_[starts, len(ks)], floor, max(floor, self.s.max_ground_tol_m))
        for t, g, b in zip(tiles, got, bands.tolist(), strict=True):
            if g is None:  # an ambiguous removal: fetch the tile's pairs again
                refetch.add(t)
                continue
            self._set_band(t, g, moved, b)

    def _refetch_bands(self, refetch: set[int], full: set[int], moved: dict[int, tuple[float, float]],
                       pre: tuple[np.ndarray, ...], covered: set[int]) -> None:
        """The near-ground multisets of the tiles ``refetch`` from their pairs, and their bands (a
        band move of a tile in ``full`` is not recorded: every cell of it is recomputed anyway).
        The pairs of the tiles ``covered`` are taken from ``pre`` (:meth:`_pairs_of_cells` of cells
        that include all of theirs), those of the others fetched."""
        gz = self.world.a["ground_z"].reshape(-1)
        lo, hi = self._near_range()
        v, PR, PC, f = self._pairs_in(pre, *self._tile_cells(np.array(sorted(refetch & covered), np.int64)))
        rest = refetch - covered
        if rest:  # tiles found ambiguous by the merge: their pairs were not fetched yet
            w, QR, QC, g, _ = self._pairs_of_cells(*self._tile_cells(np.array(sorted(rest), np.int64)))
            v, PR, PC, f = np.r_[v, w], np.r_[PR, QR], np.r_[PC, QC], np.r_[f, g]
        h = self._height(v, gz[f])
        tk = self._tile_keys(PR, PC)
        near = np.isfinite(h) & (h >= lo) & (h <= hi)
        vkey = self.store.col("keys")[v]
        order = np.flatnonzero(near)
        order = order[np.lexsort((h[order], tk[order]))]
        ks = tk[order]
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if len(ks) else np.zeros(0, np.int64)
        ends = np.r_[starts[1:], len(ks)] if len(ks) else np.zeros(0, np.int64)
        got_t = {}
        for a, b in zip(starts, ends, strict=True):
            o = order[a:b]
            got_t[int(ks[a])] = (h[o], PR[o], PC[o], vkey[o])
        empty = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
        for t in refetch:
            self._set_band(t, got_t.get(t, empty), None if t in full else moved)

    def _pairs_in(self, pre: tuple[np.ndarray, ...], R: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, ...]:
        """(v, R, C, flat) of the pairs of ``pre`` (a :meth:`_pairs_of_cells` result) in the cells (R, C)."""
        want = np.zeros(self.world.a["known"].size, bool)
        fw = self.world.flat_index(R, C)
        want[fw[fw >= 0]] = True
        sel = want[pre[3]]
        return pre[0][sel], pre[1][sel], pre[2][sel], pre[3][sel]

    def _recompute_cells(self, R: np.ndarray, C: np.ndarray, n_full: int, pre: tuple[np.ndarray, ...]) -> None:
        """Recompute the layers of the world cells (R, C) (duplicates allowed) from their pairs;
        ``n_full`` tiles were recomputed whole (all active ones: :attr:`cells_recomputed` counts the box).
        The pairs of the cells ``pre`` covers (a :meth:`_pairs_of_cells` result) are taken from it, the
        others' fetched. A cell's pairs come from one of the two, in key order as fetched: a cell's
        layers depend on the order of its own pairs only (sums, last write wins), so the result is
        that of one fetch of all."""
        world = self.world
        if not len(R):
            self.cells_recomputed = 0
            return
        gz = world.a["ground_z"].reshape(-1)
        want = np.zeros(world.a["known"].size, bool)
        fw = world.flat_index(R, C)
        want[fw[fw >= 0]] = True
        cells = np.flatnonzero(want)
        have = want.copy()
        have[pre[4]] = False  # wanted cells pre does not cover
        sel = want[pre[3]]
        v, PR, PC, f = pre[0][sel], pre[1][sel], pre[2][sel], pre[3][sel]
        rest = np.flatnonzero(have)
        if len(rest):
            W = world.shape[1]
            w, QR, QC, g, _ = self._pairs_of_cells(world.r0 + rest // W, world.c0 + rest % W)
            v, PR, PC, f = np.r_[v, w], np.r_[PR, QR], np.r_[PC, QC], np.r_[f, g]
        h = self._height(v, gz[f])
        if self.s.ground_tol_m is None:
            tol = self._band_lookup(PR, PC, band_floor(self.store.voxel_size_m))
        else:
            tol = np.full(h.shape, float(self.s.ground_tol_m))
        pos = np.zeros(world.a["known"].size, np.int64)
        pos[cells] = np.arange(len(cells))
        out = self._reduce(pos[f], len(cells), v, h, tol)
        for k, a in out.items():
            world.a[k].reshape(-1)[cells] = a
        # the neighbours' cue: every cell within one of a recomputed one, from its 3 × 3 columns
        # (neighbour_solids compiled for those cells only; the box outside holds no voxels)
        s = self.s
        H, W = world.shape
        a = {k: world.a[k].reshape(-1) for k in ("density_own", "classified", "beams_through", "beams_stopped",
                                                 "density_kg_m2")}
        on = s.geometric_cue and s.solid_neighbour_min_beams > 0
        neighbour_cue_cells(cells.astype(np.int64), H, W, a["density_own"], a["classified"], a["beams_through"],
                            a["beams_stopped"], a["density_kg_m2"], float(s.solid_max_permeability),
                            int(s.solid_min_beams), int(s.solid_evidence_min_beams),
                            int(s.solid_neighbour_min_beams) if on else np.iinfo(np.int32).max,
                            int(s.solid_core_min_beams), float(s.solid_kg_m2))
        tx0, tx1, ty0, ty1 = self._act
        n_act = (tx1 - tx0 + 1) * (ty1 - ty0 + 1)
        self.cells_recomputed = int(len(cells)) if n_full < n_act else int(world.a["known"].size)

def neighbour_solids(density_own: np.ndarray, classified: np.ndarray, through: np.ndarray, stopped: np.ndarray,
                     max_permeability: float, min_beams: int, evidence_min_beams: int, own_min_beams: int,
                     core_min_beams: int, solid_kg_m2: float) -> np.ndarray:
    """(H, W) densities (kg/m²) of the interior of (H + 2, W + 2) per-cell arrays: ``density_own``
    (the column alone: Eq. 4 or unclassified, its own LiDAR cue applied), ``classified`` (1: spectral
    evidence), the beams aimed at the column's raised voxels that went ``through`` / ``stopped``.
    A column is a *core* solid when it passes the cue alone (stopped ≥ ``min_beams``, or
    ``evidence_min_beams`` with evidence — 0 there: evidence decides — at most ``max_permeability``
    through) and stopped at least ``core_min_beams`` (a surface seen well: the park's false cores, bushes
    opaque to the simulator's LiDAR, mostly stopped fewer). A column beside a core (8-neighbours) that stopped at least ``own_min_beams`` beams
    itself at the same permeability bound is a solid too (``solid_kg_m2``, or its own density when
    higher): an opaque object's rim columns (a person's arms and sides, a post's edge) are reached by
    too few beams to pass the cue alone. A porous column beside a solid keeps its own density (its
    permeability is too high); rims do not spread (only a core makes a rim)."""
    t, p = np.asarray(through, np.float64), np.asarray(stopped, np.float64)
    H, W = t.shape[0] - 2, t.shape[1] - 2
    need = np.where(classified > 0.5, evidence_min_beams if evidence_min_beams > 0 else np.inf, min_beams)
    core = stops_like_a_solid(t, p, max_permeability, np.maximum(need, core_min_beams))
    near = np.zeros((H, W), bool)
    for i in range(3):
        for j in range(3):
            if i != 1 or j != 1:
                near |= core[i:i + H, j:j + W]
    rim = near & stops_like_a_solid(t[1:-1, 1:-1], p[1:-1, 1:-1], max_permeability, own_min_beams)
    d = density_own[1:-1, 1:-1]
    return np.where(rim, np.maximum(d, np.float32(solid_kg_m2)), d).astype(np.float32)


def solid_columns(cell: np.ndarray, through: np.ndarray, stopped: np.ndarray, ncell: int, max_permeability: float,
                  min_beams: int) -> np.ndarray:
    """(ncell,) bool: the columns whose voxels (column index ``cell`` per voxel, the beams aimed at
    it that went ``through`` it and that ``stopped`` in it) stop the LiDAR like a solid surface: at
    least ``min_beams`` beams stopped in them and the column's permeability, through / (through +
    stopped) pooled over its voxels, is at most ``max_permeability``. Porous vegetation lets a good
    part of the beams aimed into it through to something behind; a rock, a trunk, a wall or a person
    stops nearly all of those that reach it."""
    t = np.bincount(cell, np.asarray(through, np.float64), ncell)
    p = np.bincount(cell, np.asarray(stopped, np.float64), ncell)
    return stops_like_a_solid(t, p, max_permeability, min_beams)


def stops_like_a_solid(through: np.ndarray, stopped: np.ndarray, max_permeability: float, min_beams) -> np.ndarray:
    """The LiDAR cue on pooled beam counts: at least ``min_beams`` (per element allowed) stopped and at
    most ``max_permeability`` of them through."""
    return (stopped >= min_beams) & (through <= max_permeability * (through + stopped))
