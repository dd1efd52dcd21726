"""LiDAR → camera extrinsics ``T_cam_lidar`` from a checkerboard seen by both sensors.

Per view: the board pose in the camera by PnP on the detected corners (plane ``n_c·x = d_c``,
``n_c`` the board z axis in the camera frame, metres); the board in the LiDAR scan by Open3D
``segment_plane`` (ground plane removed first, then the board plane among the rest). Then
``R n_l = n_c`` over all views (Kabsch) and ``n_c·t = d_c − d_l`` (least squares), refined by
point-to-plane least squares over every LiDAR board point: ``Σ (n_c·(R p + t) − d_c)²``, and
finally a joint maximum-likelihood refinement (:func:`refine_joint`) of T_cam_lidar with every
board pose: image corners reprojected (px) and LiDAR points on their board plane (m).
The board edges seen by the LiDAR (ends of each ring's run on the board) are checked against the
camera's board outline afterwards (``edge_residual_m``).
"""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from common.geometry import make_T, rotation_angle_deg, transform_points
from services.camera_calibration.intrinsics import find_corners, object_points


def board_pose(img: np.ndarray, K: np.ndarray, dist: np.ndarray, cols: int, rows: int,
               square_m: float) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(T_cam_board (4×4) by PnP on the inner corners, the corners (n, 2) px), or (None, None)
    when the board is not found."""
    c = find_corners(img, cols, rows)
    if c is None:
        return None, None
    obj = object_points(cols, rows, square_m)
    ok, rv, tv = cv2.solvePnP(obj, c, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None, None
    rv, tv = cv2.solvePnPRefineLM(obj, c, K, dist, rv, tv)
    return make_T(cv2.Rodrigues(rv)[0], tv.ravel()), c.astype(np.float64)


def board_plane_cam(T_cam_board: np.ndarray) -> tuple[np.ndarray, float]:
    """(n_c, d_c): unit normal (board z, pointing away from the camera) and distance (m)."""
    n = T_cam_board[:3, 2]
    d = float(n @ T_cam_board[:3, 3])
    return (n, d) if d > 0 else (-n, -d)


def segment_board(points: np.ndarray, ground_dist_m: float = 0.05, board_dist_m: float = 0.03,
                  max_range_m: float = 10.0, min_points: int = 80, seed: int = 0) -> np.ndarray | None:
    """Indices of the board's points in a LiDAR scan (N, 3): remove the largest (ground) plane,
    then take the largest plane among what is left within ``max_range_m``; None when too few."""
    o3d.utility.random.seed(seed)
    idx = np.flatnonzero(np.linalg.norm(points, axis=1) < max_range_m)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[idx].astype(np.float64)))
    _, ground = pc.segment_plane(ground_dist_m, 3, 2000)
    rest = np.setdiff1d(np.arange(len(idx)), ground)
    if len(rest) < min_points:
        return None
    pr = pc.select_by_index(rest.tolist())
    _, inl = pr.segment_plane(board_dist_m, 3, 2000)
    if len(inl) < min_points:
        return None
    board = idx[rest[np.asarray(inl)]]
    # keep the largest connected cluster (other planar bits behind do not belong to the board)
    lab = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[board].astype(np.float64)))
                     .cluster_dbscan(eps=0.12, min_points=5))
    if (lab >= 0).any():
        board = board[lab == np.bincount(lab[lab >= 0]).argmax()]
    return board if len(board) >= min_points else None


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (n, d) with n·p = d, n pointing away from the origin (the sensor)."""
    c = points.mean(axis=0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][-1]
    d = float(n @ c)
    return (n, d) if d > 0 else (-n, -d)


def solve(cam_planes: list[tuple[np.ndarray, float]], lidar_points: list[np.ndarray]) -> dict:
    """T_cam_lidar from ≥ 3 views with non-parallel boards. Returns T, and residuals:
    ``rot_residual_deg`` (per view, angle between R n_l and n_c), ``plane_rms_m`` (point-to-plane)."""
    if len(cam_planes) < 3:
        raise ValueError(f"extrinsics: {len(cam_planes)} usable views, need ≥ 3 with differently tilted boards")
    lid = [fit_plane(p) for p in lidar_points]
    Nc = np.stack([n for n, _ in cam_planes])
    Nl = np.stack([n for n, _ in lid])
    if np.linalg.svd(Nc, compute_uv=False)[-1] < 0.05:
        raise ValueError("extrinsics: the board normals are nearly coplanar — tilt the board in more directions")
    U, _, Vt = np.linalg.svd(Nc.T @ Nl)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    b = np.array([dc - dl for (_, dc), (_, dl) in zip(cam_planes, lid, strict=True)])
    t = np.linalg.lstsq(Nc, b, rcond=None)[0]
    P = np.concatenate(lidar_points)
    view = np.concatenate([np.full(len(p), k) for k, p in enumerate(lidar_points)])
    n_pt, d_pt = Nc[view], np.array([d for _, d in cam_planes])[view]
    w = 1.0 / np.sqrt(np.bincount(view)[view])  # each view weighs the same whatever its point count

    def resid(x):
        Rx = Rotation.from_rotvec(x[:3]).as_matrix()
        return w * (np.einsum("ij,ij->i", n_pt, P @ Rx.T + x[3:]) - d_pt)

    x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    sol = least_squares(resid, x0, method="lm", xtol=1e-12, ftol=1e-12)
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    t = sol.x[3:]
    T = make_T(R, t)
    rot_res = [rotation_angle_deg(_align(R @ nl, nc)) for nl, nc in zip(Nl, Nc, strict=True)]
    d_all = np.einsum("ij,ij->i", n_pt, P @ R.T + t) - d_pt
    return {"T_cam_lidar": T, "rot_residual_deg": rot_res, "plane_rms_m": float(np.sqrt(np.mean(d_all ** 2))),
            "n_views": len(cam_planes), "n_points": int(len(P))}


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector a to b (for reporting the angle between them)."""
    v, c = np.cross(a, b), float(np.clip(a @ b, -1, 1))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1 / (1 + c))


def edge_residual_m(T_cam_lidar: np.ndarray, T_cam_board: np.ndarray, board_points: np.ndarray, ring: np.ndarray,
                    outline_board: np.ndarray) -> float:
    """Mean distance (m) of each ring's two end points on the board to the board's outline edges,
    in the board plane (ends lie on the edges up to an azimuth step): the edge check."""
    pb = transform_points(np.linalg.inv(T_cam_board) @ T_cam_lidar, board_points)[:, :2]
    x0, y0 = outline_board[:, :2].min(0)
    x1, y1 = outline_board[:, :2].max(0)
    ends = []
    for r in np.unique(ring):  # ≤ 32 rings
        q = pb[ring == r]
        if len(q) >= 4:
            ends += [q[q[:, 0].argmin()], q[q[:, 0].argmax()]]
    if not ends:
        return float("nan")
    e = np.array(ends)
    d = np.minimum.reduce([np.abs(e[:, 0] - x0), np.abs(e[:, 0] - x1), np.abs(e[:, 1] - y0), np.abs(e[:, 1] - y1)])
    return float(d.mean())


def refine_joint(T_cam_lidar0: np.ndarray, poses_cam_board: list[np.ndarray], corners_px: list[np.ndarray],
                 obj_pts: np.ndarray, lidar_points: list[np.ndarray], K: np.ndarray, dist: np.ndarray,
                 sigma_px: float = 0.15, sigma_m: float = 0.01) -> dict:
    """Maximum-likelihood refinement of T_cam_lidar together with every board pose (in the LiDAR
    frame): image corners reprojected through ``K, dist`` (σ = ``sigma_px``) and LiDAR board points
    on their board plane (σ = ``sigma_m``). The LiDAR fixes each board's plane far better than PnP
    (hundreds of points), the camera its position in the image; T_cam_lidar ties the two."""
    from common.geometry import inv_T, project_points

    V = len(poses_cam_board)
    T_l_b0 = [inv_T(T_cam_lidar0) @ T for T in poses_cam_board]

    def unpack(x):
        Tcl = make_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6])
        Rs = Rotation.from_rotvec(x[6:].reshape(V, 6)[:, :3]).as_matrix()
        ts = x[6:].reshape(V, 6)[:, 3:]
        return Tcl, Rs, ts

    n_c = len(obj_pts)
    pts = np.concatenate(lidar_points)
    view = np.concatenate([np.full(len(p), k) for k, p in enumerate(lidar_points)])
    obs = np.concatenate(corners_px)

    def resid(x):
        Tcl, Rs, ts = unpack(x)
        # corners: board -> lidar -> camera -> pixels, all views at once
        pl = np.einsum("vij,nj->vni", Rs, obj_pts) + ts[:, None, :]
        uv, _, _ = project_points(pl.reshape(-1, 3), K, Tcl, dist)
        r_img = ((uv - obs) / sigma_px).ravel()
        # LiDAR points: distance to their board's plane z = 0 (board frame)
        z = np.einsum("ni,ni->n", pts - ts[view], Rs[view][:, :, 2])
        return np.concatenate([r_img, z / sigma_m])

    from scipy.sparse import lil_matrix

    n_res = 2 * n_c * V + len(pts)
    S = lil_matrix((n_res, 6 + 6 * V), dtype=np.int8)
    S[:, :6] = 0
    for k in range(V):
        S[2 * n_c * k: 2 * n_c * (k + 1), :6] = 1
        S[2 * n_c * k: 2 * n_c * (k + 1), 6 + 6 * k: 12 + 6 * k] = 1
    rows = 2 * n_c * V + np.arange(len(pts))
    for j in range(6):
        S[rows, 6 + 6 * view + j] = 1
    x0 = np.concatenate([Rotation.from_matrix(T_cam_lidar0[:3, :3]).as_rotvec(), T_cam_lidar0[:3, 3]]
                        + [np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]) for T in T_l_b0])
    sol = least_squares(resid, x0, jac_sparsity=S.tocsr(), method="trf", x_scale="jac", xtol=1e-9, ftol=1e-9,
                        max_nfev=60)
    Tcl, _, _ = unpack(sol.x)
    r = sol.fun
    return {"T_cam_lidar": Tcl, "reprojection_px": float(np.sqrt(np.mean((r[:2 * n_c * V] * sigma_px) ** 2))),
            "plane_rms_m": float(np.sqrt(np.mean((r[2 * n_c * V:] * sigma_m) ** 2))), "nfev": int(sol.nfev)}
