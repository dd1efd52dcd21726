"""The grid's layers (docs/design.md §1.6): their names, the values of a grid that has seen nothing
(:func:`empty_layers`) and of cells outside a grid (:func:`fill_value`), the terrain layers derived
from ``ground_z`` (:func:`terrain_layers`), and :class:`WorldLayers`, the per-cell layers on the
world cell lattice that the incremental grid builder keeps.

Layers: ``density_kg_m2`` (kg/m²), ``known`` (1/0), ``classified`` (1: the column has spectral
evidence or is bare ground), ``ground_z`` (m, world; NaN without a ground plane), ``slope_deg``,
``step_m`` (from ``ground_z``), ``max_height`` (m above ground of the highest kept voxel top; 0 for
bare ground, NaN unknown), ``p_plants`` (NaN unknown), ``class`` (class id, index into the map's
``class_names``; −1 unknown). Cell (r, c) of a window covers x ∈ [x0 + c·res, +res),
y ∈ [y0 + r·res, +res) (row = y, col = x).
"""
from __future__ import annotations

import numpy as np

LAYERS = ("density_kg_m2", "known", "classified", "ground_z", "slope_deg", "step_m", "max_height", "p_plants", "class")
#: the layers from the ground model, not from the column's voxels
GROUND_LAYERS = ("ground_z", "slope_deg", "step_m")
#: per-cell state the builder keeps beside the layers and never publishes: the density from the
#: column alone (before its neighbours' LiDAR cue, kg/m²) and the beams aimed at its voxels above the
#: ground band that went through / stopped in them (the cue's input, its own and its 8 neighbours')
HIDDEN_LAYERS = ("density_own", "beams_through", "beams_stopped")


def hidden_layers(rows: int, cols: int, unknown_kg_m2: float) -> dict[str, np.ndarray]:
    """:data:`HIDDEN_LAYERS` of cells that have seen nothing."""
    return {"density_own": np.full((rows, cols), unknown_kg_m2, np.float32),
            "beams_through": np.zeros((rows, cols), np.float32), "beams_stopped": np.zeros((rows, cols), np.float32)}


def terrain_layers(ground_z_ring: np.ndarray, resolution_m: float) -> dict[str, np.ndarray]:
    """``slope_deg`` (degrees from level, central differences) and ``step_m`` (largest |Δ ground_z| to
    a 4-neighbour, m) of the n × n window from its ground_z with a one-cell ring round it
    ((n+2) × (n+2), m, NaN without ground): the same ground model as ``ground_z``, so a tile border
    where two planes disagree shows as a step. NaN where a value needs a cell without ground."""
    g = np.asarray(ground_z_ring, np.float32)  # (n+2, n+2, ...): trailing axes are independent windows
    c = g[1:-1, 1:-1]
    with np.errstate(invalid="ignore"):
        dzdx = (g[1:-1, 2:] - g[1:-1, :-2]) / np.float32(2 * resolution_m)
        dzdy = (g[2:, 1:-1] - g[:-2, 1:-1]) / np.float32(2 * resolution_m)
        slope = np.degrees(np.arctan(np.hypot(dzdx, dzdy))).astype(np.float32)
        step = np.maximum(np.maximum(np.abs(g[1:-1, 2:] - c), np.abs(g[1:-1, :-2] - c)),
                          np.maximum(np.abs(g[2:, 1:-1] - c), np.abs(g[:-2, 1:-1] - c)))
    return {"slope_deg": slope, "step_m": step.astype(np.float32)}


def empty_layers(rows: int, cols: int, unknown_kg_m2: float) -> dict[str, np.ndarray]:
    """Layers of a grid that has seen nothing: density = unknown, known = 0, the rest NaN / −1."""
    return {
        "density_kg_m2": np.full((rows, cols), unknown_kg_m2, np.float32),
        "known": np.zeros((rows, cols), np.float32),
        "classified": np.zeros((rows, cols), np.float32),
        "ground_z": np.full((rows, cols), np.nan, np.float32),
        "slope_deg": np.full((rows, cols), np.nan, np.float32),
        "step_m": np.full((rows, cols), np.nan, np.float32),
        "max_height": np.full((rows, cols), np.nan, np.float32),
        "p_plants": np.full((rows, cols), np.nan, np.float32),
        "class": np.full((rows, cols), -1.0, np.float32),
    }


#: value of each layer for cells outside a grid (windows that reach past it)
def fill_value(layer: str, unknown_kg_m2: float) -> float:
    return {"density_kg_m2": unknown_kg_m2, "known": 0.0, "classified": 0.0, "class": -1.0}.get(layer, float("nan"))


class WorldLayers:
    """Per-cell layers on the world cell lattice (cell (R, C) covers x ∈ [C·res, +res), y ∈ [R·res, +res)),
    dense over a box [r0, r0 + H) × [c0, c0 + W) that covers every voxel's cells and every ground tile;
    cells outside the box are unknown (and have no ground)."""

    def __init__(self, unknown_kg_m2: float):
        self.unknown = unknown_kg_m2
        self.r0 = self.c0 = 0
        self.a = empty_layers(0, 0, unknown_kg_m2) | hidden_layers(0, 0, unknown_kg_m2)

    @property
    def shape(self) -> tuple[int, int]:
        return self.a["known"].shape

    def realloc(self, rmin: int, rmax: int, cmin: int, cmax: int, margin: int = 64) -> None:
        """New box [rmin − margin, rmax + margin] × [cmin − margin, cmax + margin]; the overlap is kept."""
        r0, c0 = rmin - margin, cmin - margin
        H, W = rmax - rmin + 1 + 2 * margin, cmax - cmin + 1 + 2 * margin
        new = self._copy_into(empty_layers(H, W, self.unknown) | hidden_layers(H, W, self.unknown), r0, c0)
        self.a, self.r0, self.c0 = new, r0, c0

    def _copy_into(self, dst: dict[str, np.ndarray], r0: int, c0: int) -> dict[str, np.ndarray]:
        """Copy the overlap of this box into layers ``dst`` whose cell (0, 0) is world cell (r0, c0)."""
        H, W = self.shape
        dh, dw = next(iter(dst.values())).shape
        rr0, rr1 = max(r0, self.r0), min(r0 + dh, self.r0 + H)
        cc0, cc1 = max(c0, self.c0), min(c0 + dw, self.c0 + W)
        if rr0 < rr1 and cc0 < cc1:
            for k in dst:
                dst[k][rr0 - r0:rr1 - r0, cc0 - c0:cc1 - c0] = self.a[k][rr0 - self.r0:rr1 - self.r0, cc0 - self.c0:cc1 - self.c0]
        return dst

    def flat_index(self, R: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Flat index into the box of cells (R, C); −1 outside."""
        H, W = self.shape
        r, c = R - self.r0, C - self.c0
        ok = (r >= 0) & (r < H) & (c >= 0) & (c < W)
        return np.where(ok, r * W + c, -1)

    def crop(self, R0: int, C0: int, n: int, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """The n × n cells from world cell (R0, C0): every published layer (:data:`LAYERS`), or ``names`` only."""
        want = names or LAYERS
        dst = empty_layers(n, n, self.unknown)
        if any(k in HIDDEN_LAYERS for k in want):  # a build crops the published ones only
            dst |= hidden_layers(n, n, self.unknown)
        return self._copy_into({k: dst[k] for k in want}, R0, C0)
