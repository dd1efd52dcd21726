"""Built-in candidate paths from the robot pose, for when no planner publishes ``paths/candidates``.

- :func:`arc_fan`: constant-curvature arcs, e.g. the paper's seven candidates (:func:`paper_fan`);
- :func:`lattice`: N two-stage arcs (a curvature for the first half, another for the second).
Paths are (K, P, 3) float64: x, y (world metres) and yaw (rad, the arc's tangent).
"""
from __future__ import annotations

import math

import numpy as np


def _integrate_arcs(x0: float, y0: float, yaw0: float, kappa: np.ndarray, ds: float) -> np.ndarray:
    """Integrate exactly along piecewise-constant curvature: ``kappa`` (K, S) per step of ``ds`` metres.
    Returns (K, S+1, 3) poses starting at (x0, y0, yaw0)."""
    K, S = kappa.shape
    yaw = yaw0 + np.concatenate([np.zeros((K, 1)), np.cumsum(kappa * ds, axis=1)], axis=1)
    y_prev, y_next = yaw[:, :-1], yaw[:, 1:]
    dth = y_next - y_prev
    small = np.abs(dth) < 1e-9
    safe = np.where(small, 1.0, dth)
    # exact chord of a circular step: ∫ (cos, sin)(yaw) ds = (sin/−cos differences) / kappa
    dx = np.where(small, ds * np.cos(y_prev), (np.sin(y_next) - np.sin(y_prev)) * ds / safe)
    dy = np.where(small, ds * np.sin(y_prev), (np.cos(y_prev) - np.cos(y_next)) * ds / safe)
    out = np.empty((K, S + 1, 3))
    out[:, 0, 0], out[:, 0, 1] = x0, y0
    out[:, 1:, 0] = x0 + np.cumsum(dx, axis=1)
    out[:, 1:, 1] = y0 + np.cumsum(dy, axis=1)
    out[:, :, 2] = yaw
    return out


def arc_fan(x: float, y: float, yaw: float, curvatures: np.ndarray, length_m: float = 6.0,
            n_poses: int = 56) -> np.ndarray:
    """One constant-curvature arc per curvature (1/m, positive = left), ``length_m`` long."""
    k = np.asarray(curvatures, np.float64)[:, None] * np.ones((1, n_poses - 1))
    return _integrate_arcs(x, y, yaw, k, length_m / (n_poses - 1))


def paper_fan(x: float, y: float, yaw: float, length_m: float = 6.0, n_poses: int = 56,
              max_curvature: float = 0.3) -> np.ndarray:
    """Seven arcs from hard left to hard right, like the paper's Fig. 5 candidates."""
    return arc_fan(x, y, yaw, np.linspace(max_curvature, -max_curvature, 7), length_m, n_poses)


def lattice(x: float, y: float, yaw: float, n: int, length_m: float = 6.0, n_poses: int = 56,
            max_curvature: float = 0.4) -> np.ndarray:
    """``n`` two-stage arcs: n1 first-half curvatures × n2 second-half curvatures (first n kept)."""
    n1 = max(1, int(math.sqrt(n)))
    n2 = math.ceil(n / n1)
    k1 = np.repeat(np.linspace(-max_curvature, max_curvature, n1), n2)[:n]
    k2 = np.tile(np.linspace(-max_curvature, max_curvature, n2), n1)[:n]
    steps = n_poses - 1
    half = steps // 2
    kappa = np.empty((n, steps))
    kappa[:, :half] = k1[:, None]
    kappa[:, half:] = k2[:, None]
    return _integrate_arcs(x, y, yaw, kappa, length_m / steps)
