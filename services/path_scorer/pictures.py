"""Pictures of the grid and of scored paths (the paper's Fig. 5). Stable library API:

- ``plot_grid(grid, out_png, class_names=None)``: one panel per layer of a ``tta.Grid/1`` frame
  (semantic classes coloured, density in grey, known, ground height, max height);
- ``plot_scores(grid, scores, out_png, class_names=None, title=None)``: left the semantic grid,
  right the density (cost) grid in grey, both with the candidate paths coloured by alpha (red 0 …
  green 1), alpha written at each path's end, the chosen path drawn thick and outlined, paths the obstacle
  veto blocked dotted and marked ``blocked``.

``class_names`` name the ``class`` layer's ids (default: the paper's seven classes, the config
order). Both write a PNG (matplotlib, Agg backend) and return the path.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, to_rgb  # noqa: E402

from common.config import CLASS_NAMES  # noqa: E402
from common.frames import Grid, PathScores  # noqa: E402

#: colours of the paper's classes (Grass, Vegetation, Track, Building, Pedestrian, Obstacle, Other)
CLASS_COLOURS = {"Grass": "#7fc97f", "Vegetation": "#1b7837", "Track": "#bf9b6f", "Building": "#984ea3",
                 "Pedestrian": "#e41a1c", "Obstacle": "#377eb8", "Other": "#999999"}
UNKNOWN_COLOUR = "#2b2b2b"
GROUND_COLOUR = "#e8e2d0"


def _extent(grid: Grid) -> list[float]:
    rows, cols = grid.shape
    ox, oy = grid.origin_xy
    return [ox, ox + cols * grid.resolution_m, oy, oy + rows * grid.resolution_m]


def _semantic(ax, grid: Grid, class_names) -> None:
    """Classes coloured; cells observed without a class (bare ground) light, never observed dark.
    A ``ground_class`` layer (truth grids) colours the bare ground by its surface class."""
    names = list(class_names or CLASS_NAMES)
    cls = grid.layers.get("class")
    if cls is None:
        ax.text(0.5, 0.5, "no class layer", transform=ax.transAxes, ha="center")
        return
    n = len(names)
    valid = np.isfinite(cls) & (cls >= 0) & (cls < n)
    known = grid.layers.get("known")
    seen = (known > 0) if known is not None else valid
    base = [CLASS_COLOURS.get(nm, plt.cm.tab10(i % 10)) for i, nm in enumerate(names)]
    light = [tuple(0.55 * np.array(to_rgb(c)) + 0.45) for c in base]  # ground surfaces: the class colour, paler
    colours = [UNKNOWN_COLOUR, GROUND_COLOUR] + base + light
    idx = np.where(seen, 1, 0)
    gc = grid.layers.get("ground_class")
    if gc is not None:
        g_ok = seen & ~valid & np.isfinite(gc) & (gc >= 0) & (gc < n)
        idx = np.where(g_ok, np.where(g_ok, gc, 0) + 2 + n, idx)
    idx = np.where(valid & seen, np.where(valid, cls, 0) + 2, idx).astype(int)
    ax.imshow(idx, origin="lower", extent=_extent(grid), cmap=ListedColormap(colours), vmin=-0.5,
              vmax=len(colours) - 0.5, interpolation="nearest")
    present = sorted(set(np.unique(idx).tolist()))
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[i]) for i in present]
    labels = [("unknown", "ground")[i] if i < 2 else (names[i - 2] if i < 2 + n else f"ground: {names[i - 2 - n]}")
              for i in present]
    ax.legend(handles, labels, loc="upper left", fontsize=7, framealpha=0.8)
    ax.set_title("semantic grid (class layer)")


def _density(ax, grid: Grid) -> None:
    d = grid.layers.get("density_kg_m2")
    if d is None:
        return
    shown = np.log10(1.0 + np.where(np.isfinite(d), d, np.nanmax(d) if np.isfinite(d).any() else 1.0))
    im = ax.imshow(shown, origin="lower", extent=_extent(grid), cmap="Greys", interpolation="nearest")
    cb = plt.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    cb.set_label("log10(1 + density kg/m²)")
    ax.set_title("mass density (cost)")


def _robot(ax, grid: Grid) -> None:
    x, y, yaw = grid.robot_xy_yaw
    ax.plot([x], [y], marker="o", color="#00bcd4", ms=6, mec="k")
    ax.arrow(x, y, 0.8 * np.cos(yaw), 0.8 * np.sin(yaw), width=0.08, color="#00bcd4", length_includes_head=True)


def _paths(ax, scores: PathScores, label: bool) -> None:
    if scores.paths is None:
        return
    cmap = plt.cm.RdYlGn
    order = np.argsort(scores.alpha)  # best drawn last, on top
    for k in order:
        p = scores.paths[k]
        chosen = k == scores.chosen
        blocked = scores.obstacle_cells is not None and scores.obstacle_cells[k] > 0
        if chosen:
            ax.plot(p[:, 0], p[:, 1], color="k", lw=5.0, solid_capstyle="round", zorder=3)
        ax.plot(p[:, 0], p[:, 1], color=cmap(float(scores.alpha[k])), lw=3.0 if chosen else 1.6, zorder=4 if chosen else 2,
                ls=":" if blocked else "-")
        if label and len(scores.alpha) <= 40:
            ax.text(p[-1, 0], p[-1, 1], f" {scores.alpha[k]:.2f}{' blocked' if blocked else ''}", fontsize=8, zorder=5,
                    fontweight="bold" if chosen else "normal",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "alpha": 0.7, "lw": 0})


def _zoom(ax, grid: Grid, scores: PathScores | None) -> None:
    ext = _extent(grid)
    if scores is None or scores.paths is None:
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        return
    xy = scores.paths[:, :, :2].reshape(-1, 2)
    lo = np.minimum(xy.min(axis=0), grid.robot_xy_yaw[:2]) - 4.0
    hi = np.maximum(xy.max(axis=0), grid.robot_xy_yaw[:2]) + 4.0
    ax.set_xlim(max(lo[0], ext[0]), min(hi[0], ext[1]))
    ax.set_ylim(max(lo[1], ext[2]), min(hi[1], ext[3]))


def plot_grid(grid: Grid, out_png: str | Path, class_names=None) -> Path:
    """One panel per layer of ``grid`` (world metres on both axes, x right, y up)."""
    names = [n for n in ("class", "density_kg_m2", "known", "ground_z", "max_height", "p_plants") if n in grid.layers]
    names += [n for n in grid.layers if n not in names]
    n = max(1, len(names))
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.6 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names, strict=False):
        if name == "class":
            _semantic(ax, grid, class_names)
        elif name == "density_kg_m2":
            _density(ax, grid)
        else:
            im = ax.imshow(grid.layers[name], origin="lower", extent=_extent(grid), interpolation="nearest",
                           cmap="viridis")
            plt.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
            ax.set_title(name)
        _robot(ax, grid)
        ax.set_xlabel("x (m, world)")
        ax.set_ylabel("y (m, world)")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(f"grid {grid.robot} seq {grid.seq}: {grid.shape[0]}×{grid.shape[1]} cells at {grid.resolution_m} m")
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_scores(grid: Grid, scores: PathScores, out_png: str | Path, class_names=None, title: str | None = None) -> Path:
    """The paper's Fig. 5: semantic grid and density grid with candidates coloured by alpha."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 6))
    _semantic(a1, grid, class_names)
    _density(a2, grid)
    for ax in (a1, a2):
        _paths(ax, scores, label=True)
        _robot(ax, grid)
        _zoom(ax, grid, scores)
        ax.set_xlabel("x (m, world)")
        ax.set_ylabel("y (m, world)")
        ax.set_aspect("equal")
    sm = plt.cm.ScalarMappable(cmap=plt.cm.RdYlGn, norm=plt.Normalize(0, 1))
    cb = fig.colorbar(sm, ax=[a1, a2], orientation="horizontal", fraction=0.05, pad=0.1, aspect=50)
    cb.set_label("alpha (velocity ratio, docs/design.md Eq. 7)")
    best = f"chosen #{scores.chosen}: alpha {scores.alpha[scores.chosen]:.2f}, swept {scores.swept_mass_kg[scores.chosen]:.1f} kg" \
        if scores.chosen >= 0 else "no candidate"
    fig.suptitle(title or f"{len(scores.alpha)} candidates on grid seq {scores.grid_seq}; {best}")
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
