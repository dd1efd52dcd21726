"""The odometry's per-point passes, compiled (numba, one thread, no temporaries).

- :func:`deskew_to_end`: KISS-ICP 1.3's deskewer (``Preprocessor::Preprocess``) without its range filter:
  each point moved by ``exp((s − 1)·ξ)``, ``s`` its time normalised to 0…1 over the sweep, ``ξ`` the
  twist over the whole sweep (v metres, w radians); the point at the last time keeps its coordinates.
  The same arithmetic as Sophus's ``SE3d::exp`` (Rodrigues; the small-angle branch below 1e-10 rad);
  KISS-ICP's own call spends most of its time in one SE(3) exponential per point through TBB and
  copies the cloud in and out of a ``std::vector``.
- :func:`transform_f32`: ``R·p + t`` for every point, float32 out (the published deskewed scan).
- :func:`in_range`: indices of the points whose squared range lies strictly between two bounds.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _deskew(p, t, t_min, t_max, xi, out):  # pragma: no cover - compiled
    span = t_max - t_min
    v0, v1, v2, w0, w1, w2 = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    th0 = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    for i in range(p.shape[0]):
        a = (t[i] - t_min) / span - 1.0
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        ox, oy, oz = a * w0, a * w1, a * w2
        ux, uy, uz = a * v0, a * v1, a * v2
        th = abs(a) * th0
        th2 = th * th
        # Sophus SO3::expAndTheta: q = (cos(θ/2), sin(θ/2)/θ · ω); R p = p + 2w(v×p) + 2 v×(v×p)
        if th < 1e-10:
            imag = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0
            real = 1.0 - th2 / 8.0 + th2 * th2 / 384.0
            b, c = 0.5, 1.0 / 6.0
        else:
            sh, ch = np.sin(0.5 * th), np.cos(0.5 * th)
            imag, real = sh / th, ch
            # (1 − cos θ)/θ², (θ − sin θ)/θ³ with θ's sine and cosine from the half angle's
            b, c = 2.0 * sh * sh / th2, (th - 2.0 * sh * ch) / (th2 * th)
        qx, qy, qz = imag * ox, imag * oy, imag * oz
        cx, cy, cz = qy * z - qz * y, qz * x - qx * z, qx * y - qy * x
        rx = x + 2.0 * (real * cx + qy * cz - qz * cy)
        ry = y + 2.0 * (real * cy + qz * cx - qx * cz)
        rz = z + 2.0 * (real * cz + qx * cy - qy * cx)
        # translation V·υ with V = I + (1−cos θ)/θ² Ω + (θ − sin θ)/θ³ Ω² (Sophus leftJacobian)
        wx, wy, wz = oy * uz - oz * uy, oz * ux - ox * uz, ox * uy - oy * ux
        wwx, wwy, wwz = oy * wz - oz * wy, oz * wx - ox * wz, ox * wy - oy * wx
        out[i, 0] = rx + ux + b * wx + c * wwx
        out[i, 1] = ry + uy + b * wy + c * wwy
        out[i, 2] = rz + uz + b * wz + c * wwz


def deskew_to_end(points: np.ndarray, times_s: np.ndarray, xi_sweep: np.ndarray) -> np.ndarray:
    """Points (N, 3) float64 at their times (N,) → the same points in the frame at the last time,
    the sensor moving by ``exp(xi_sweep)`` (6,) from the first time to the last (module docstring)."""
    p = np.ascontiguousarray(points, np.float64)
    t = np.ascontiguousarray(times_s, np.float64)
    out = np.empty_like(p)
    if len(p):
        t_min, t_max = float(t.min()), float(t.max())
        if t_max > t_min:
            _deskew(p, t, t_min, t_max, np.ascontiguousarray(xi_sweep, np.float64), out)
        else:
            out[:] = p
    return out


@njit(cache=True, nogil=True)
def _transform_f32(p, R, tr, out):  # pragma: no cover - compiled
    for i in range(p.shape[0]):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        for k in range(3):
            out[i, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * z + tr[k]


def transform_f32(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T`` (4×4) applied to ``points`` (N, 3), float32 (N, 3) out."""
    p = np.ascontiguousarray(points, np.float64)
    out = np.empty(p.shape, np.float32)
    T = np.asarray(T, np.float64)
    _transform_f32(p, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), out)
    return out


@njit(cache=True, nogil=True)
def _in_range(p, lo2, hi2, out):  # pragma: no cover - compiled
    n = 0
    for i in range(p.shape[0]):
        r2 = p[i, 0] * p[i, 0] + p[i, 1] * p[i, 1] + p[i, 2] * p[i, 2]
        if r2 > lo2 and r2 < hi2:
            out[n] = i
            n += 1
    return n


def in_range(points: np.ndarray, min_m: float, max_m: float) -> np.ndarray:
    """Indices (int64) of ``points`` (N, 3) with ``min_m`` < range < ``max_m``."""
    p = np.ascontiguousarray(points)
    out = np.empty(len(p), np.int64)
    n = _in_range(p, float(min_m) ** 2, float(max_m) ** 2, out)
    return out[:n]


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel with the types the odometry calls them with:
    numba's first call in a process costs ~1 s of CPU (its typing context), which would otherwise fall
    on the first scan."""
    p = np.zeros((2, 3))
    deskew_to_end(p, np.array([0.0, 0.1]), np.zeros(6))
    transform_f32(p, np.eye(4))
    in_range(p, 0.0, 1.0)
