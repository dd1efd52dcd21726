"""Top view of a scene (``tta sim --preview park.png``): classes coloured, the robot path, the final
pose and the layout regions, from the truth grid (world frame, metres)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.config import CLASS_NAMES

#: class -> colour of objects; ground surfaces use a paler version
CLASS_COLOURS = {"Grass": "#7cc242", "Vegetation": "#1b6b2a", "Track": "#b8864b", "Building": "#7d7d8a",
                 "Pedestrian": "#e6197a", "Obstacle": "#4a2f1c", "Other": "#f29b1d"}


def _rgb(hexcol: str) -> np.ndarray:
    return np.array([int(hexcol[i:i + 2], 16) for i in (1, 3, 5)], np.float64) / 255.0


def class_image(class_grid: np.ndarray, ground_class: np.ndarray, top_class: np.ndarray | None = None) -> np.ndarray:
    """RGB image (rows, cols, 3) 0..1: classes within the robot height in full colour, objects only
    above it (tree crowns) half-tone, ground surfaces pale."""
    pal = np.array([_rgb(CLASS_COLOURS[c]) for c in CLASS_NAMES])
    img = np.ones(class_grid.shape + (3,))
    g = ground_class >= 0
    img[g] = 0.55 + 0.45 * pal[ground_class[g]]
    if top_class is not None:
        t = top_class >= 0
        img[t] = 0.5 * img[t] + 0.5 * pal[top_class[t]]
    o = class_grid >= 0
    img[o] = pal[class_grid[o]]
    return img


def draw_preview(scene, path_xy: np.ndarray, out: Path, resolution_m: float = 0.2) -> Path:
    """Write the top view PNG of ``scene`` with the driven ``path_xy`` (N, 2) to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Polygon

    from replay.sim.truth import truth_grid

    g = truth_grid(scene, resolution_m)
    (x0, y0), (x1, y1) = scene.extent_xy
    fig, ax = plt.subplots(figsize=(14, 14 * (y1 - y0) / (x1 - x0) + 1.0), dpi=110)
    ax.imshow(class_image(g.class_grid, g.ground_class, g.top_class), origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")
    if scene.path is not None:
        track = scene.path.polyline(0.5)
        ax.plot(track[:, 0], track[:, 1], "--", color="#6b4a2b", lw=0.8, label="track")
    ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="#1f4cff", lw=2.0, label="robot path (this recording)")
    ax.plot(*path_xy[0], "o", color="#1f4cff")
    fp = scene.layout.get("final_pose")
    if fp:
        x, y, yaw = fp["xy_yaw"]
        ax.arrow(x, y, 1.5 * np.cos(yaw), 1.5 * np.sin(yaw), width=0.25, color="#1f4cff", zorder=5)
    for name, reg in scene.layout.get("regions", {}).items():
        poly = np.asarray(reg["polygon_xy"])
        ax.add_patch(Polygon(poly, closed=True, fill=False, ls=":", lw=1.5, ec="k"))
        ax.annotate(name, reg["aim_xy"], ha="center", fontsize=8, color="k", weight="bold")
        if "via_xy" in reg and fp:
            way = np.array([fp["xy_yaw"][:2], *reg["via_xy"], reg["aim_xy"]])
            ax.plot(way[:, 0], way[:, 1], ":", color="#1f4cff", lw=1.2)
    handles = [Patch(color=CLASS_COLOURS[c], label=c) for c in CLASS_NAMES]
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], loc="upper left", fontsize=8, framealpha=0.85)
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    ax.set_title(f"scene {scene.name}, seed {scene.seed}: {len(scene.objects)} objects (full colour: within robot height; half-tone: above it; pale: ground)")
    ax.set_aspect("equal")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
