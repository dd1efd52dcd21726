"""The cube's per-pixel pass, compiled (numba): sampling, normalisation and ``M`` in one kernel.

:func:`cube_kernel` does per output pixel what :meth:`CubePipeline.process_reference` does with
numpy and OpenCV, with the same float32 arithmetic:

- the band planes are normalised per raw pixel as ``(DN − dark_b) · (gains_b · k)`` into one
  float32 buffer (the reference's planes, before the interpolation), saturation flagged on the way;
- each output pixel's four samples of a band plane (:func:`pack_maps`) are combined with ``cv2.remap``'s bilinear weights for fixed-point (CV_16SC2) maps: the
  fractional position in 1/32 px (``INTER_BITS`` = 5), the float weights
  ``(1 − fy)(1 − fx), (1 − fy) fx, fy (1 − fx), fy fx`` of its ``initInterTab2D``, summed in its
  order; a sample outside the plane counts as 0 (``BORDER_CONSTANT``: a zero ring around the
  planes), a pixel whose four samples all lie outside is 0;
- ``r = M [i; 1]`` per pixel, written interleaved (h, w, B); ``dark`` = every band's intensity
  below the margin; ``sat`` = any band's raw DN at or above the saturation level (raw grid).

The interpolated intensities are bit-identical to the reference's ``cv2.remap``; the M product
sums in another order than OpenCV/BLAS's matmul (float32 rounding, ~1e-7).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange, uint64


def remap_weights() -> np.ndarray:
    """(1024, 4) float32 bilinear weights of ``cv2.remap`` for fixed-point maps, indexed by the
    map's second plane ``fy · 32 + fx``."""
    t = np.arange(32, dtype=np.float32) * np.float32(1.0 / 32)
    one = np.float32(1.0)
    fy, fx = np.meshgrid(t, t, indexing="ij")
    w = np.stack([(one - fy) * (one - fx), (one - fy) * fx, fy * (one - fx), fy * fx], axis=-1)
    return np.ascontiguousarray(w.reshape(1024, 4), np.float32)


def pack_maps(xy: np.ndarray, fxy: np.ndarray) -> np.ndarray:
    """Fixed-point maps (B, h, w, 2) int16 + (B, h, w) uint16 -> (B, h, w) int32 ``k · 1024 + fxy``,
    ``k`` the flat index of the top-left sample in a band plane padded by one zero pixel on every
    side: the padding is ``BORDER_CONSTANT`` 0 for the samples just outside the plane; a pixel
    whose samples all lie outside (remap's constant value) points at the zero corner with weights
    (1, 0, 0, 0)."""
    h, w = xy.shape[1:3]
    sx, sy = xy[..., 0].astype(np.int64), xy[..., 1].astype(np.int64)
    outside = (sx >= w) | (sx + 1 < 0) | (sy >= h) | (sy + 1 < 0)
    k = (sy + 1) * (w + 2) + (sx + 1)
    packed = k * 1024 + (fxy.astype(np.int64) & 1023)
    packed[outside] = 0
    if packed.max() >= 2**31:  # (read as unsigned by the kernel)
        raise ValueError(f"a {h}×{w} band grid is too large for the kernel's int32 maps")
    return np.ascontiguousarray(packed, np.int32)


@njit(cache=True, nogil=True, parallel=True)
def _cube(raw, offs, dark, gk, kf, wtab, Mt, off, dark_margin, sat_dn, norm,
          out_r, out_dark, out_sat):  # pragma: no cover - compiled
    # indices are unsigned (uint64): numba then emits no negative-index wraparound per load
    B, h, w = gk.shape[0], gk.shape[1], gk.shape[2]
    W2, one, three = uint64(w + 2), uint64(1), uint64(3)
    for yy in prange(h):  # the normalised planes (padded by a zero ring) and the saturation flags
        y = uint64(yy)
        for x in range(w):
            out_sat[y, uint64(x)] = False
        for bb in range(B):
            b = uint64(bb)
            r, c0, db = three * y + uint64(offs[b, 0]), uint64(offs[b, 1]), dark[b]
            nr, gr, rr = norm[b, y + one], gk[b, y], raw[r]
            for xx in range(w):
                x = uint64(xx)
                dn = rr[c0 + three * x]
                if dn >= sat_dn:
                    out_sat[y, x] = True
                nr[x + one] = (np.float32(dn) - db) * gr[x]
    for yy in prange(h):  # bilinear samples as cv2.remap takes them, then dark and M
        y = uint64(yy)
        i = np.empty((B, w), np.float32)
        acc = np.empty(w, np.float32)
        for bb in range(B):
            b = uint64(bb)
            n, kr, ir = norm[b].ravel(), kf[b, y], i[b]
            for xx in range(w):
                x = uint64(xx)
                v = uint64(kr[x])
                k, wi = v >> uint64(10), v & uint64(1023)
                ir[x] = (n[k] * wtab[wi, uint64(0)] + n[k + one] * wtab[wi, one]
                         + n[k + W2] * wtab[wi, uint64(2)] + n[k + W2 + one] * wtab[wi, three])
        dk = out_dark[y]  # every band below the margin, band by band (vectorised)
        for xx in range(w):
            dk[uint64(xx)] = True
        for bb in range(B):
            ib = i[uint64(bb)]
            for xx in range(w):
                x = uint64(xx)
                dk[x] = dk[x] & (ib[x] < dark_margin)
        ro = out_r[y]
        for cc in range(B):  # over x innermost (vectorised), each sum in b's order
            c = uint64(cc)
            i0, m0 = i[uint64(0)], Mt[uint64(0), c]
            for xx in range(w):
                acc[uint64(xx)] = i0[uint64(xx)] * m0
            for bb in range(1, B):
                ib, m = i[uint64(bb)], Mt[uint64(bb), c]
                for xx in range(w):
                    acc[uint64(xx)] += ib[uint64(xx)] * m
            o = off[c]
            for xx in range(w):
                ro[uint64(xx), c] = acc[uint64(xx)] + o


def cube_kernel(raw, offs, dark, gk, kf, wtab, Mt, off, dark_margin, sat_dn, norm=None):
    """Raw mosaic (uint16) -> (reflectance (h, w, B) float32, dark (h, w) bool, sat (h, w) bool);
    ``kf`` from :func:`pack_maps`, ``norm`` a (B, h + 2, w + 2) float32 buffer with a zero ring
    (reused across frames; only its interior is written), the rest as
    :class:`~services.camera_calibration.cube.CubePipeline` prepares it."""
    B, h, w = gk.shape
    out_r = np.empty((h, w, B), np.float32)
    out_dark = np.empty((h, w), np.bool_)
    out_sat = np.empty((h, w), np.bool_)
    if norm is None:
        norm = np.zeros((B, h + 2, w + 2), np.float32)
    _cube(raw, offs, dark, gk, kf, wtab, Mt, off, np.float32(dark_margin), sat_dn, norm,
          out_r, out_dark, out_sat)
    return out_r, out_dark, out_sat


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel with the types the cube pipeline calls it with
    (a uint16 mosaic): numba's first call in a process costs ~1 s of CPU (its typing context), which
    would otherwise fall on the first frame. Own tiny buffers: safe beside a frame in progress."""
    cube_kernel(np.zeros((3, 3), np.uint16), np.ones((1, 2), np.int64), np.zeros(1, np.float32),
                np.zeros((1, 1, 1), np.float32), np.zeros((1, 1, 1), np.int32), remap_weights(),
                np.zeros((1, 1), np.float32), np.zeros(1, np.float32), 0.0, 4095)
