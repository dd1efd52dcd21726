"""What the demo and the pipeline benchmark measure, as pure functions over frames and arrays.

- :func:`percentiles` — latency p50/p95/p99 (ms).
- :func:`segmentation_scores` — Plants vs ¬Plants (docs/design.md §1.3 macro-classes) of the fused clouds
  against the scenario's ``truth/labels``: IoU, F1, precision, recall, accuracy on the points that got
  a spectrum (``in_fov``). Cloud points are paired with the labelled raw scan points by index when
  the counts agree, else by nearest neighbour in the LiDAR frame (the odometry range-filters and
  deskews; deskewing moves points by at most the motion during one sweep).
- :func:`odometry_drift` — ATE, end error, KITTI-style drift and world tilt of ``odom/pose``
  against ``truth/pose``, paired by ``stamp_ns`` (:mod:`common.metrics`).
- :func:`grid_error` — mean absolute error (kg/m²) of the published grid's density against
  ``truth/grid`` on the cells the grid has observed (``known`` layer > 0.5 when present).
- :func:`path_summary` — alpha per candidate and the chosen path of the last ``paths/scores``.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from common.config import OBSTACLE_KG_M2, PAPER_CLASSES
from common.frames import DensityCloud, Grid, LidarScan, PathScores, PointLabels, Pose
from common.geometry import inv_T, transform_points
from common.metrics import scores_from_counts, trajectory_metrics
from common.plants import is_plants, plant_names

PLANT_NAMES = plant_names(PAPER_CLASSES)  # the truth labels' Plants classes



def percentiles(values_ms: Iterable[float]) -> dict[str, float | int | None]:
    """p50/p95/p99/max (ms) and the count; None values when there is nothing to measure."""
    v = np.asarray(list(values_ms), np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    p = np.percentile(v, [50, 95, 99])
    return {"p50": round(float(p[0]), 2), "p95": round(float(p[1]), 2), "p99": round(float(p[2]), 2),
            "max": round(float(v.max()), 2), "n": int(v.size)}


def cloud_plants(cloud: DensityCloud) -> np.ndarray:
    """Plants per point (common.plants: p(Plants | s) ≥ PLANTS_P_MIN)."""
    return is_plants(cloud.class_prob, cloud.class_names)


def match_cloud_to_scan(cloud: DensityCloud, scan_points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the raw scan point for every cloud point, and the pairing distance (m)."""
    pts = cloud.points.astype(np.float64)
    if cloud.frame_id == "world":
        pts = transform_points(inv_T(cloud.T_world_lidar), pts)
    if pts.shape[0] == scan_points_lidar.shape[0]:
        d = np.linalg.norm(pts - scan_points_lidar, axis=1)
        if np.median(d) < 0.5:
            return np.arange(pts.shape[0]), d
    from scipy.spatial import cKDTree

    d, idx = cKDTree(scan_points_lidar).query(pts, k=1, workers=1)
    return idx.astype(np.int64), d


class SegmentationScores:
    """Plants vs ¬Plants scores accumulated cloud by cloud (clouds are large: none is kept)."""

    def __init__(self, max_pair_m: float = 0.3):
        self.max_pair_m = max_pair_m
        self.tp = self.fp = self.fn = self.tn = 0
        self.scans = 0
        self.without_spectra = 0  # clouds with no point in the camera's view (no cube paired, or none inside)
        self.pair_d: list[float] = []

    def add(self, cloud: DensityCloud, labels: PointLabels, scan: LidarScan) -> None:
        idx, d = match_cloud_to_scan(cloud, scan.points.astype(np.float64))
        ok = cloud.in_fov & (d <= self.max_pair_m)
        plant_label = np.isin(np.asarray(labels.class_names), list(PLANT_NAMES))
        truth = plant_label[labels.labels[idx[ok]]]
        pred = cloud_plants(cloud)[ok]
        self.tp += int(np.count_nonzero(pred & truth))
        self.fp += int(np.count_nonzero(pred & ~truth))
        self.fn += int(np.count_nonzero(~pred & truth))
        self.tn += int(np.count_nonzero(~pred & ~truth))
        if cloud.in_fov.any():
            self.pair_d.append(float(np.median(d[cloud.in_fov])))
        else:
            self.without_spectra += 1
        self.scans += 1

    def result(self) -> dict:
        if not self.scans:
            return {"iou": None, "f1": None, "scans": 0, "reason": "no fused cloud matched a labelled scan"}
        out = scores_from_counts(self.tp, self.fp, self.fn, self.tn)
        out.update(scans=self.scans, scans_without_spectra=self.without_spectra,
                   pair_distance_m_median=round(float(np.median(self.pair_d)), 4) if self.pair_d else None)
        return out


def segmentation_scores(clouds: Iterable[DensityCloud], labels: dict[int, PointLabels],
                        scans: dict[int, LidarScan], max_pair_m: float = 0.3) -> dict:
    """Plants vs ¬Plants scores over every cloud whose scan has truth labels (see the module doc)."""
    acc = SegmentationScores(max_pair_m)
    for c in clouds:
        lab, scan = labels.get(c.scan_seq), scans.get(c.scan_seq)
        if lab is not None and scan is not None:
            acc.add(c, lab, scan)
    return acc.result()


def _matched_poses(estimated: Sequence[Pose], truth: Sequence[Pose]) -> tuple[np.ndarray, np.ndarray]:
    """(E, T): estimated and true T_world_lidar stacks (K, 4, 4) at the stamps both have, in order."""
    t_by_stamp = {p.stamp_ns: p.T_world_lidar for p in truth}
    pairs = [(p.T_world_lidar, t_by_stamp[p.stamp_ns]) for p in sorted(estimated, key=lambda p: p.stamp_ns)
             if p.stamp_ns in t_by_stamp]
    if not pairs:
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
    return np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])


def _first_pose_alignment(E: np.ndarray, T: np.ndarray) -> np.ndarray:
    """T_truthworld_estworld that puts the first estimated pose on the first true one."""
    return T[0] @ inv_T(E[0])


def frame_alignment(estimated: Sequence[Pose], truth: Sequence[Pose]) -> np.ndarray | None:
    """T_truthworld_estworld from the first pose both have (the odometry's world frame is where its
    first scan was, the scenario's is the field's), or None without a common stamp."""
    E, T = _matched_poses(estimated, truth)
    return _first_pose_alignment(E, T) if len(E) else None


def odometry_drift(estimated: Sequence[Pose], truth: Sequence[Pose]) -> dict:
    """The truth metrics of :func:`common.metrics.trajectory_metrics` (``ate_rmse_m`` first-pose
    aligned, ``end_error_pct``, ``drift_pct`` KITTI-style, ``tilt_deg``, ...) of ``odom/pose``
    against ``truth/pose``, paired by stamp; rounded for metrics.json."""
    E, T = _matched_poses(estimated, truth)
    if len(E) < 2:
        return {"drift_pct": None, "poses": len(E), "reason": "fewer than two odometry poses matched truth stamps"}
    m = trajectory_metrics(E, T)
    out = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()}
    out["final_error_m"] = out["end_error_m"]  # the older name
    return out


def cell_centres(grid: Grid, T_truth_est: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(X, Y) world metres (rows, cols) of ``grid``'s cell centres in its own frame, and (rows, cols, 3)
    those centres, each at its ``ground_z`` (0 where missing or NaN), mapped by ``T_truth_est`` into
    the truth's frame (None without it)."""
    rows, cols = grid.shape
    res = grid.resolution_m
    X, Y = np.meshgrid(grid.origin_xy[0] + (np.arange(cols) + 0.5) * res,
                       grid.origin_xy[1] + (np.arange(rows) + 0.5) * res)  # row = y, col = x
    if T_truth_est is None:
        return X, Y, None
    gz = grid.layers.get("ground_z")
    Z = np.nan_to_num(gz.astype(np.float64), nan=0.0) if gz is not None else np.zeros_like(X)
    return X, Y, np.stack([X, Y, Z], axis=-1) @ T_truth_est[:3, :3].T + T_truth_est[:3, 3]


def truth_cells(grid: Grid, truth: Grid, T_truth_est: np.ndarray | None):
    """``grid``'s cell centres and the ``truth`` cell under each: (X, Y) world metres in the grid's own
    frame, P (rows, cols, 3) in the truth's frame (:func:`cell_centres`; None without ``T_truth_est``,
    the centres are then taken as they are), (R, C) the truth row and column of each centre (0 where
    it lies outside the truth grid) and ``inside`` (rows, cols) bool."""
    X, Y, P = cell_centres(grid, T_truth_est)
    tx, ty = (X, Y) if P is None else (P[..., 0], P[..., 1])
    C = np.floor((tx - truth.origin_xy[0]) / truth.resolution_m).astype(np.int64)
    R = np.floor((ty - truth.origin_xy[1]) / truth.resolution_m).astype(np.int64)
    rows, cols = truth.shape
    inside = (R >= 0) & (R < rows) & (C >= 0) & (C < cols)
    return X, Y, P, np.where(inside, R, 0), np.where(inside, C, 0), inside


def grid_error(grid: Grid, truth: Grid, T_truth_est: np.ndarray | None = None) -> dict:
    """MAE (kg/m²) of ``grid``'s density against ``truth`` on the cells ``grid`` observed, sampled at
    each estimated cell's centre (world metres). ``T_truth_est`` (4×4, :func:`frame_alignment`) maps
    the estimate's world frame (the odometry's) into the truth's; a cell centre is taken at its
    ``ground_z`` height (0 where the layer is missing or NaN) before the transform.
    ``obstacle_recall``: the fraction of true obstacle cells (>= 1000 kg/m²) the grid calls >= 1000."""
    est = grid.layers.get("density_kg_m2")
    true = truth.layers.get("density_kg_m2")
    if est is None or true is None:
        return {"density_mae_kg_m2": None, "reason": "a grid has no density_kg_m2 layer"}
    _, _, _, R, C, inside = truth_cells(grid, truth, T_truth_est)
    known = grid.layers.get("known")
    observed = inside & (known > 0.5 if known is not None else np.ones_like(inside))
    if not observed.any():
        return {"density_mae_kg_m2": None, "cells": 0, "reason": "no observed grid cell lies inside the truth grid"}
    e = est[observed].astype(np.float64)
    t = true[R[observed], C[observed]].astype(np.float64)
    return {"density_mae_kg_m2": round(float(np.mean(np.abs(e - t))), 3),
            "density_median_ae_kg_m2": round(float(np.median(np.abs(e - t))), 3),
            "cells": int(observed.sum()), "observed_fraction": round(float(observed.sum() / est.size), 4),
            "obstacle_recall": _recall(e >= 1000, t >= 1000), "aligned": T_truth_est is not None}


def _recall(pred: np.ndarray, truth: np.ndarray) -> float | None:
    n = int(truth.sum())
    return round(float((pred & truth).sum() / n), 4) if n else None


def path_summary(scores: PathScores | None) -> dict:
    """alpha per candidate and the chosen index of the last PathScores."""
    if scores is None:
        return {"alphas": [], "chosen": None, "reason": "no paths/scores came out"}
    return {"alphas": [round(float(a), 4) for a in scores.alpha], "chosen": int(scores.chosen),
            "chosen_alpha": round(float(scores.alpha[scores.chosen]), 4) if scores.chosen >= 0 else None,
            "swept_mass_kg": [round(float(m), 2) for m in scores.swept_mass_kg], "grid_seq": scores.grid_seq}


def pose_alignment_at(estimated: Sequence[Pose], truth: Sequence[Pose], stamp_ns: int) -> np.ndarray | None:
    """T_truthworld_estworld from the estimated and true poses at ``stamp_ns`` (the nearest estimated
    stamp at or before it that truth also has), or None without one. Aligning with the pose at a
    grid's own stamp measures the grid, not the odometry's drift since the first scan."""
    t_by_stamp = {p.stamp_ns: p.T_world_lidar for p in truth}
    best = None
    for p in estimated:
        if p.stamp_ns <= stamp_ns and p.stamp_ns in t_by_stamp and (best is None or p.stamp_ns > best.stamp_ns):
            best = p
    if best is None:
        return None
    return t_by_stamp[best.stamp_ns] @ inv_T(best.T_world_lidar)


def _disc(radius_cells: int) -> np.ndarray:
    r = np.arange(-radius_cells, radius_cells + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius_cells ** 2


def grid_truth_scores(grid: Grid, truth: Grid, T_truth_est: np.ndarray, robot_xy_est: np.ndarray,
                      radius_m: float = 15.0, tol_m: float = 0.2,
                      plant_class_ids: Sequence[int] | None = None,
                      movers: Sequence[dict] = (), stamp_s: float | None = None, behind_s: float = 2.0) -> dict:
    """How a planner would judge ``grid`` against the scenario's ``truth`` grid (both ``Grid`` frames).

    Cells: the grid's observed cells (``known`` > 0.5) within ``radius_m`` of ``robot_xy_est``
    (the robot in the grid's world frame), each cell centre taken at its ``ground_z`` and mapped into
    the truth's frame with ``T_truth_est`` (:func:`pose_alignment_at`). A cell is an obstacle at
    ``density_kg_m2`` >= :data:`OBSTACLE_KG_M2` (truth and estimate alike).

    - ``obstacle_precision``: of the cells called obstacles, those with a true obstacle within
      ``tol_m``; ``obstacle_recall``: of the observed cells that are true obstacles, those with a
      cell called obstacle within ``tol_m``.
    - ``grass_called_obstacle``: of the cells whose truth holds a Plants object (tall grass, crops,
      bushes: truth ``class`` in ``plant_class_ids``) and no true obstacle within ``tol_m``, the
      fraction called obstacles; ``bare_ground_called_obstacle``: the same for cells with no object
      at all (truth ``class`` −1).
    - ``ground_z_mae_m``: mean |ground_z − true ground_z| (m) over the observed cells with a ground.

    The truth grid is static; the scenario's ``movers`` (a walking pedestrian) are in none of its
    cells. With ``movers`` and ``stamp_s`` (the grid's stamp, s since the recording's start), the
    cells a mover covers (its ``radius_m``) from ``behind_s`` before ``stamp_s`` until then are left
    out of precision and of the grass / bare-ground fractions (where it stands it is an obstacle, and
    a trail younger than ``behind_s`` may still be in the map: :func:`trail_scores` judges the older
    trail), and it is judged apart: ``mover_cells``, the observed cells it covers over the last LiDAR
    sweep (0.1 s), and ``mover_called_obstacle``, the fraction of those with a cell called obstacle
    within ``tol_m`` (a person the grid does not call an obstacle where it stands).
    """
    from scipy.ndimage import binary_dilation

    if plant_class_ids is None:
        names = [c.name for c in PAPER_CLASSES]
        plant_class_ids = [names.index(n) for n in PLANT_NAMES]
    est = grid.layers.get("density_kg_m2")
    if est is None or "density_kg_m2" not in truth.layers:
        return {"reason": "a grid has no density_kg_m2 layer"}
    res = grid.resolution_m
    X, Y, P, R, C, inside = truth_cells(grid, truth, T_truth_est)
    gz = grid.layers.get("ground_z")
    tr = truth.resolution_m
    t_dens = truth.layers["density_kg_m2"]
    known = grid.layers.get("known")
    near = (X - robot_xy_est[0]) ** 2 + (Y - robot_xy_est[1]) ** 2 <= radius_m ** 2
    obs = inside & near & (known > 0.5 if known is not None else True)
    if not obs.any():
        return {"cells": 0, "reason": "no observed grid cell near the robot lies inside the truth grid"}
    Rc, Cc = np.where(obs, R, 0), np.where(obs, C, 0)
    t_obst_grid = t_dens >= OBSTACLE_KG_M2
    t_near_obst = binary_dilation(t_obst_grid, _disc(max(1, int(round(tol_m / tr)))))
    pred = (est >= OBSTACLE_KG_M2) & obs
    pred_near = binary_dilation(pred, _disc(max(1, int(round(tol_m / res)))))
    mover_now = np.zeros(est.shape, bool)
    mover_zone = np.zeros(est.shape, bool)  # where a mover is or was in the last behind_s, with the tolerance
    if movers and stamp_s is not None:
        mover_now = _mover_cells(P, movers, stamp_s - 0.1, stamp_s) & obs
        mover_zone = binary_dilation(_mover_cells(P, movers, stamp_s - behind_s, stamp_s),
                                     _disc(max(1, int(round(tol_m / res)))))
    t_obst = t_obst_grid[Rc, Cc] & obs
    t_cls = truth.layers["class"][Rc, Cc] if "class" in truth.layers else np.full(est.shape, np.nan)
    plants = np.isin(t_cls, list(plant_class_ids)) & obs & ~t_near_obst[Rc, Cc] & ~mover_zone
    bare = (t_cls == -1) & obs & ~t_near_obst[Rc, Cc] & ~mover_zone

    def frac(num: np.ndarray, den: np.ndarray) -> float | None:
        n = int(den.sum())
        return round(float((num & den).sum()) / n, 4) if n else None

    out = {"cells": int(obs.sum()), "radius_m": radius_m, "tol_m": tol_m,
           "obstacle_precision": frac(t_near_obst[Rc, Cc], pred & ~mover_zone), "obstacle_recall": frac(pred_near, t_obst),
           "obstacle_cells": int(pred.sum()), "true_obstacle_cells": int(t_obst.sum()),
           "grass_called_obstacle": frac(pred, plants), "grass_cells": int(plants.sum()),
           "bare_ground_called_obstacle": frac(pred, bare), "bare_ground_cells": int(bare.sum())}
    if movers and stamp_s is not None:
        out["mover_cells"] = int(mover_now.sum())
        out["mover_called_obstacle"] = frac(pred_near, mover_now)
    if gz is not None and "ground_z" in truth.layers:
        g_ok = obs & np.isfinite(gz)
        if g_ok.any():
            err = np.abs(P[..., 2][g_ok] - truth.layers["ground_z"][Rc[g_ok], Cc[g_ok]].astype(np.float64))
            out["ground_z_mae_m"] = round(float(np.mean(err)), 4)
            out["ground_z_p95_m"] = round(float(np.percentile(err, 95)), 4)
    if plants.any():
        out["grass_density_median_kg_m2"] = round(float(np.median(est[plants])), 2)
    if "classified" in grid.layers:
        out["classified_fraction"] = round(float((grid.layers["classified"][obs] > 0.5).mean()), 4)
    return out


def trail_scores(grid: Grid, T_truth_est: np.ndarray, movers: Sequence[dict], stamp_s: float, behind_s: float = 2.0,
                 step_s: float = 0.1) -> dict:
    """Where the scenario's movers were ``behind_s`` or more before ``stamp_s`` (s since the
    recording's start) and are not any more: the fraction of those cells (within each mover's
    ``radius_m`` of its past positions, none within it of a position since) that ``grid`` calls an
    obstacle. ``movers``: the ``movers`` list of the scene description (``replay.sim.scene.Walk``)."""
    est = grid.layers["density_kg_m2"]
    _, _, P = cell_centres(grid, T_truth_est)
    known = grid.layers.get("known")
    past_cells = _mover_cells(P, movers, 0.0, max(stamp_s - behind_s, 0.0), step_s)
    recent_cells = _mover_cells(P, movers, max(stamp_s - behind_s, 0.0), stamp_s, step_s)
    trail = past_cells & ~recent_cells & (known > 0.5 if known is not None else True)
    n = int(trail.sum())
    return {"trail_cells": n, "behind_s": behind_s,
            "trail_called_obstacle": round(float((est[trail] >= OBSTACLE_KG_M2).mean()), 4) if n else None}


def _mover_cells(P: np.ndarray, movers: Sequence[dict], t_lo_s: float, t_hi_s: float, step_s: float = 0.05) -> np.ndarray:
    """(rows, cols) mask of the cell centres ``P`` (rows, cols, 3; truth frame, metres) within each
    mover's ``radius_m`` of where it was between ``t_lo_s`` and ``t_hi_s`` (s since the recording's
    start, both included; sampled every ``step_s``). ``movers``: the scene description's list
    (``replay.sim.scene.Walk.describe``: stands at ``start_xy`` until ``t0_s``, walks at
    ``velocity_m_s`` until ``t1_s``)."""
    out = np.zeros(P.shape[:2], bool)
    ts = np.arange(t_lo_s, t_hi_s + 1e-9, step_s) if t_hi_s >= t_lo_s else np.zeros(0)
    for m in movers:
        start, v = np.asarray(m["start_xy"], float), np.asarray(m["velocity_m_s"], float)
        t0, t1, r = float(m["t0_s"]), float(m["t1_s"]), float(m.get("radius_m", 0.35))
        for xy in start + np.clip(ts - t0, 0.0, t1 - t0)[:, None] * v:
            out |= (P[..., 0] - xy[0]) ** 2 + (P[..., 1] - xy[1]) ** 2 <= r * r
    return out
