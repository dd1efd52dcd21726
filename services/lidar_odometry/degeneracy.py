"""Degeneracy of a scan registration: is the geometry enough to fix all six degrees of freedom?

Open fields (only ground) leave translation along the ground and yaw unconstrained — KISS-ICP's
known weak case. We look at the point-to-plane Gauss–Newton Hessian of the scan against its own
surfaces (Zhang, Kaess & Singh, *On degeneracy of optimization-based state estimation*, ICRA 2016):

    H = (1/N) Σ_i J_iᵀ J_i,   J_i = [ n_iᵀ , (p_i × n_i)ᵀ / L ]

with ``n_i`` the unit surface normal at point ``p_i`` (LiDAR frame, metres) and ``L`` the median
range (metres) so that the rotation block is in the same units as the translation block.
``condition = λ_max / λ_min`` of H (dimensionless, larger = worse); a registration is degenerate
when it exceeds a threshold. The weakest direction is the eigenvector of λ_min (tx, ty, tz, rx, ry, rz).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


@dataclass
class DegeneracyReport:
    degenerate: bool
    condition: float
    eigenvalues: np.ndarray  # (6,) ascending
    weakest: np.ndarray  # (6,) unit eigenvector of the smallest eigenvalue


def surface_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals (N, 3) of ``points`` (N, 3) from the covariance of their ``k`` nearest neighbours."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(k)))
    return np.asarray(pcd.normals)


def plane_hessian(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The 6×6 point-to-plane Hessian H (module docstring), rotation scaled by the median range."""
    p = np.asarray(points, np.float64)
    L = max(float(np.median(np.linalg.norm(p, axis=1))), 1e-3)
    J = np.concatenate([normals, np.cross(p, normals) / L], axis=1)  # (N, 6)
    return J.T @ J / max(len(p), 1)


def assess_degeneracy(points: np.ndarray, threshold: float = 100.0, k: int = 12,
                      max_points: int = 2000) -> DegeneracyReport:
    """Condition of the registration of ``points`` (N, 3), LiDAR frame; degenerate if > ``threshold``.
    At most ``max_points`` (an even stride through the cloud) are used: the figure is a ratio."""
    p = np.asarray(points, np.float64)
    if len(p) > max_points:
        p = p[:: int(np.ceil(len(p) / max_points))]
    if len(p) < max(k, 6):
        return DegeneracyReport(True, 1e12, np.zeros(6), np.zeros(6))  # no geometry: worst, but finite
    H = plane_hessian(p, surface_normals(p, k))
    w, V = np.linalg.eigh(H)
    lam_min = max(float(w[0]), 1e-12)
    cond = float(w[-1] / lam_min)
    cond = min(cond, 1e12)  # finite for the wire (Pose.condition), 1e12 = "no constraint at all"
    return DegeneracyReport(bool(cond > threshold), cond, w, V[:, 0])
