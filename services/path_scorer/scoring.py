"""Velocity-loss scores of candidate paths on a mass-density grid (docs/design.md §1.7).

``alpha = exp(−(1/m_R) Σ_{c∈P} d_m(c) a_c)`` with P the cells the footprint sweeps (each once,
``swept.py``), ``a_c`` the cell area (m²), ``d_m`` kg/m², ``m_R`` the robot mass (kg). The largest
alpha is chosen; ties (within 1e-12) go to the shorter path (see :func:`choose`).

The veto (not in the paper): Eq. 7 prices a collision by the mass swept, so a thin solid thing costs
little (a post of two 0.1 m cells at 2400 kg/m² is 48 kg, α × 0.83 for a 250 kg robot) and a path
through it can score above one through a few metres of grass. A candidate whose footprint sweeps a
cell at or above ``veto_kg_m2`` (:data:`common.config.OBSTACLE_KG_M2`) beyond the cells the robot
covers where it stands is *blocked*: never chosen, whatever its α (which is still Eq. 7's). When
every candidate is blocked none is chosen (``chosen`` −1: stop). The cells under the robot's start
pose do not count: it is already there, and a false obstacle under it must not block every path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.frames import RobotProfile
from services.path_scorer.swept import prefix_sums, segment_headings, swept_density_sums


def velocity_ratio(swept_mass_kg: np.ndarray, robot_mass_kg: float) -> np.ndarray:
    """docs/design.md Eq. 7: alpha = exp(−(1/m_R) Σ d_m a_c), from the swept mass Σ d_m a_c (kg)."""
    return np.exp(-np.asarray(swept_mass_kg, np.float64) / float(robot_mass_kg))


def path_lengths(paths: np.ndarray, n_poses: np.ndarray) -> np.ndarray:
    """Length (m, xy) of each path over its first ``n_poses`` poses."""
    x, y = paths[:, :, 0], paths[:, :, 1]
    dx, dy = x[:, 1:] - x[:, :-1], y[:, 1:] - y[:, :-1]
    seg = np.sqrt(dx * dx + dy * dy)
    seg[np.arange(seg.shape[1])[None, :] >= (np.asarray(n_poses)[:, None] - 1)] = 0.0
    return seg.sum(axis=1)


def check_candidates(paths: np.ndarray, n_poses: np.ndarray | None) -> tuple[np.ndarray, str | None]:
    """(n_poses, error): error is a sentence saying what is wrong with the candidates, or None."""
    paths = np.asarray(paths)
    if paths.ndim != 3 or paths.shape[2] not in (2, 3):
        return np.zeros(0, np.int64), f"paths: expected (K, P, 2|3), got shape {paths.shape}"
    K, P = paths.shape[:2]
    if K == 0:
        return np.zeros(0, np.int64), "paths: no candidates (K=0)"
    if P < 2:
        return np.zeros(K, np.int64), f"paths: need at least 2 poses per path, got P={P}"
    n = np.full(K, P, np.int64) if n_poses is None else np.asarray(n_poses, np.int64)
    if n.shape != (K,):
        return n, f"n_poses: expected ({K},), got {n.shape}"
    if (n < 2).any() or (n > P).any():
        bad = int(np.flatnonzero((n < 2) | (n > P))[0])
        return n, f"n_poses[{bad}]={int(n[bad])}: must be within 2..{P}"
    if not np.abs(paths).max() <= 1e6:  # one pass: NaN and inf fail the comparison too
        if not np.isfinite(paths).all():  # frames are checked already; arrays from elsewhere may not be
            return n, f"paths: {int((~np.isfinite(paths)).sum())} non-finite coordinates"
        return n, "paths: coordinates beyond 1e6 m (or yaw beyond 1e6 rad)"
    if paths.shape[2] == 2:
        zero = path_lengths(paths, n) <= 1e-9
        if zero.any():
            return n, f"paths[{int(np.flatnonzero(zero)[0])}]: zero length and no yaw (degenerate path)"
    return n, None


@dataclass
class Scores:
    alpha: np.ndarray          # (K,) velocity ratio
    swept_mass_kg: np.ndarray  # (K,) Σ d_m a_c
    length_m: np.ndarray       # (K,)
    swept_cells: np.ndarray    # (K,) cells swept (each once)
    chosen: int                # index of the largest alpha among the unblocked (ties: shorter); −1: none
    obstacle_cells: np.ndarray | None = None  # (K,) obstacle cells swept beyond the start (veto on); > 0: blocked


def choose(alpha: np.ndarray, length_m: np.ndarray, length_tol_m: float = 1e-3,
           blocked: np.ndarray | None = None) -> int:
    """Index of the largest alpha among the candidates not ``blocked``; among alphas within 1e-12 of
    it, the shortest path (lengths within ``length_tol_m`` are equal: the chords of equally long arcs
    differ by less), then the lowest index. −1 when there is none (no candidate, or all blocked)."""
    ok = np.ones(alpha.shape, bool) if blocked is None else ~np.asarray(blocked, bool)
    if not ok.any():
        return -1
    a = np.where(ok, alpha, -np.inf)
    tied = np.flatnonzero(ok & (a >= a.max() - 1e-12))
    lengths = length_m[tied]
    return int(tied[np.flatnonzero(lengths <= lengths.min() + length_tol_m)[0]])


def obstacle_prefix(density_kg_m2: np.ndarray, veto_kg_m2: float) -> np.ndarray:
    """:func:`prefix_sums` of the obstacle indicator (density ≥ ``veto_kg_m2``; non-finite cells and
    cells outside the grid are unknown, not obstacles): swept sums of it count obstacle cells."""
    d = np.asarray(density_kg_m2)
    out = np.zeros((d.shape[0], d.shape[1] + 1))
    np.cumsum(d >= veto_kg_m2, axis=1, out=out[:, 1:])  # NaN compares False: not an obstacle
    return out


def start_poses(paths: np.ndarray, n_poses: np.ndarray) -> np.ndarray:
    """(K, 2, 3): each path's first pose twice, with the heading of its first segment (a zero-length
    path whose swept region is the footprint where the robot stands)."""
    th = segment_headings(np.asarray(paths, np.float64), n_poses)[:, :1]
    first = np.concatenate([np.asarray(paths, np.float64)[:, :1, :2], th[:, :, None]], axis=2)
    return np.repeat(first, 2, axis=1)


def obstacle_cells(paths: np.ndarray, n_poses: np.ndarray, origin_xy: np.ndarray, resolution_m: float,
                   veto_prefix: np.ndarray, profile: RobotProfile) -> np.ndarray:
    """(K,) obstacle cells each path's footprint sweeps beyond those under its start pose."""
    o = np.asarray(origin_xy, np.float64)
    if not veto_prefix[:, -1].any():  # no obstacle cell in the grid
        return np.zeros(len(paths), np.int64)
    swept, _ = swept_density_sums(paths, n_poses, o, resolution_m, veto_prefix, profile.width_m, profile.length_m, 0.0)
    start = start_poses(paths, n_poses)
    here, _ = swept_density_sums(start, None, o, resolution_m, veto_prefix, profile.width_m, profile.length_m, 0.0)
    return np.rint(swept - here).astype(np.int64)


def score_paths(paths: np.ndarray, n_poses: np.ndarray | None, density_kg_m2: np.ndarray, origin_xy: np.ndarray,
                resolution_m: float, profile: RobotProfile, unknown_kg_m2: float | None = None,
                prefix: np.ndarray | None = None, threads: int = 1, veto_kg_m2: float | None = None,
                veto_prefix: np.ndarray | None = None) -> Scores:
    """Score K candidate paths (world metres) on a density grid (row = y, col = x; Grid geometry).

    ``unknown_kg_m2`` (default: the robot mass read as kg/m²) is used outside the grid and for
    non-finite cells. ``prefix`` may be passed to reuse :func:`prefix_sums` across batches;
    ``threads`` > 1 spreads the candidates over threads. ``veto_kg_m2`` (None: off) blocks the
    candidates that sweep an obstacle cell (module docstring); ``veto_prefix`` reuses
    :func:`obstacle_prefix` of the same grid and threshold.
    Raises ValueError for bad candidates (see :func:`check_candidates`).
    """
    n, err = check_candidates(paths, n_poses)
    if err:
        raise ValueError(err)
    unknown = float(profile.mass_kg if unknown_kg_m2 is None else unknown_kg_m2)
    if prefix is None:
        prefix = prefix_sums(density_kg_m2, unknown)
    sums, cells = swept_density_sums(paths, n, np.asarray(origin_xy, np.float64), resolution_m, prefix,
                                     profile.width_m, profile.length_m, unknown, threads)
    mass = sums * resolution_m * resolution_m
    alpha = velocity_ratio(mass, profile.mass_kg)
    length = path_lengths(paths, n)
    if veto_kg_m2 is None:
        return Scores(alpha, mass, length, cells, choose(alpha, length))
    if veto_prefix is None:
        veto_prefix = obstacle_prefix(density_kg_m2, veto_kg_m2)
    obst = obstacle_cells(paths, n, origin_xy, resolution_m, veto_prefix, profile)
    return Scores(alpha, mass, length, cells, choose(alpha, length, blocked=obst > 0), obst)


def warm_up() -> None:
    """Compile (or load from numba's cache) the span kernel as the service calls it, the veto's
    sweeps included (a fresh checkout compiles for seconds)."""
    from common.config import OBSTACLE_KG_M2
    from services.path_scorer.candidates import paper_fan

    d = np.zeros((4, 4), np.float32)
    d[0, 0] = OBSTACLE_KG_M2
    score_paths(paper_fan(0, 0, 0, 2.0, 4), None, d, np.zeros(2), 0.5, RobotProfile(), veto_kg_m2=OBSTACLE_KG_M2)
