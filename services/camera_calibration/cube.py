"""One raw mosaic -> calibrated reflectance cube, with every map precomputed once per profile.

Steps (the reference, :meth:`CubePipeline.process_reference`): split the 3×3 mosaic into band planes; saturation flags on the raw DN;
dark/flat/exposure normalisation; one ``cv2.remap`` per band that both interpolates the band to
the superpixel centres and undistorts (maps from ``cv2.initUndistortRectifyMap`` with the
profile's K kept as the cube's K); ``r = M [i; 1]`` per pixel; ``valid`` = inside the image,
not saturated, not dark.

There the M product is single-core matmuls on row blocks (see ``_apply_M``), the normalisation
stacks no uint16 copy of the planes and allocates no float32 temporaries, and the 8 band remaps are
most of what remains: each band has its own sub-pixel shift, and folding the shift into a separate
resample would change the values (two bilinear steps ≠ one).

:meth:`CubePipeline.process` (the default) runs the normalisation, the sampling with remap's own
weights from the same fixed-point maps, M and the dark and saturation flags as one compiled pass
(:mod:`services.camera_calibration.kernels`): the reference's intensities bit for bit, M to float32
rounding, at less than half its CPU (figures: docs/benchmarks.md §6 and the camera item of §10).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraProfile
from common.demosaic import channel_maps, check_mosaic
from common.radiometry import exposure_factor, gain_maps
from services.camera_calibration.kernels import cube_kernel, pack_maps, remap_weights


@dataclass
class CubeResult:
    reflectance: np.ndarray  # (h, w, B) float32, 0..1
    valid: np.ndarray  # (h, w) bool
    saturated_fraction: float  # of superpixels with a saturated channel (raw grid)
    dark_fraction: float


class CubePipeline:
    """Precomputed maps for one profile; :meth:`process` turns a raw frame into a cube."""

    MM_ROWS = 4096  # pixels per block of the M product (see _apply_M)

    def __init__(self, profile: CameraProfile, threads: int = 1):
        self.profile = profile
        h, w = profile.grid_shape
        self.shape = (h, w)
        B = profile.n_bands
        self.B = B
        K, dist = profile.K_array(), profile.distortion_array()
        map_x, map_y = cv2.initUndistortRectifyMap(K, dist, None, K, (w, h), cv2.CV_32FC1)
        self.maps = channel_maps(map_x, map_y, profile)[:B]
        self.inside = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
        self.centre_maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        self.gains = gain_maps(profile)[:B]
        self.dark = profile.dark_array()[:B, None, None]
        M = profile.M_array()
        self.Mt = np.ascontiguousarray(M[:, :B].T, np.float32)
        self.offset = M[:, B].astype(np.float32)
        self.K = K
        self.distortion = np.zeros(5)
        self._norm = np.empty((B, h, w), np.float32)  # per-frame buffer of the normalised planes
        self._gk, self._gk_for = self.gains, None
        # the kernel's inputs: the same fixed-point maps stacked per band, remap's weight table
        self.threads = max(1, int(threads))
        self._offs = np.ascontiguousarray(profile.channel_offsets()[:B], np.int64)
        self._kf = pack_maps(np.stack([m[0] for m in self.maps]), np.stack([m[1] for m in self.maps]))
        self._norm_pad = np.zeros((B, h + 2, w + 2), np.float32)  # the kernel's planes, zero ring
        self._wtab = remap_weights()
        self._dark32 = np.ascontiguousarray(self.dark[:, 0, 0], np.float32)

    def intensities(self, raw: np.ndarray, exposure_s: float, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted, aligned band intensities (B, h, w) float32 (planar) and the raw saturation map (h, w).

        The per-band arithmetic reads the strided channel views of ``raw`` directly into one float32
        buffer (no stacked uint16 copy, no float32 temporaries; ``gains · k`` is kept for the last
        exposure/gain): the same float32 operations in the same order as ``(DN − dark) · gains · k``."""
        p = self.profile
        h, w = self.shape
        cells = raw[: 3 * h, : 3 * w].reshape(h, 3, w, 3)
        views = [cells[:, dy, :, dx] if dy >= 0 else np.zeros((h, w), raw.dtype)
                 for dy, dx in p.channel_offsets()[: self.B]]
        sat = views[0] >= p.saturation_dn
        for v in views[1:]:
            sat |= v >= p.saturation_dn
        gk = self._gains_k(exposure_s, gain)
        norm = self._norm
        for b, v in enumerate(views):
            np.subtract(v, self.dark[b], out=norm[b], dtype=np.float32)
        np.multiply(norm, gk, out=norm)
        out = np.empty((self.B, h, w), np.float32)
        for b in range(self.B):
            cv2.remap(norm[b], self.maps[b][0], self.maps[b][1], cv2.INTER_LINEAR, dst=out[b],
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out, sat

    def _apply_M(self, i: np.ndarray) -> np.ndarray:
        """``r = M [i; 1]`` of planar intensities (B, h, w) -> (h, w, B) float32.

        One (h·w × B)·(B × B) product in row blocks of ``MM_ROWS``: each block is below OpenBLAS's
        threading threshold, so it runs on one core (the whole product spawned BLAS threads that
        contend with the other services), and the blocks write the interleaved result in place:
        several times less CPU than the BLAS-free ``einsum`` used before, same values
        (docs/benchmarks.md §6)."""
        B = self.B
        h, w = self.shape
        flat = i.reshape(B, h * w)
        out = np.empty((h * w, B), np.float32)
        n = self.MM_ROWS
        for s in range(0, h * w, n):
            np.matmul(flat[:, s:s + n].T, self.Mt, out=out[s:s + n])
        out += self.offset
        return out.reshape(h, w, B)

    def _gains_k(self, exposure_s: float, gain: float) -> np.ndarray:
        k = np.float32(exposure_factor(exposure_s, gain, self.profile))
        if self._gk_for != k:
            self._gk, self._gk_for = self.gains * k, k
        return self._gk

    def process(self, raw: np.ndarray, exposure_s: float, gain: float, bit_depth: int | None = None) -> CubeResult:
        """Raw mosaic -> cube in one compiled pass (module docstring); the values of
        :meth:`process_reference` (intensities bit-identical, M product to float32 rounding)."""
        check_mosaic(raw, self.profile, bit_depth)
        if (self._offs < 0).any():  # a band without a mosaic cell: only the reference handles it
            return self.process_reference(raw, exposure_s, gain)
        import numba

        p = self.profile
        gk = self._gains_k(exposure_s, gain)
        numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
        r, dark, sat = cube_kernel(np.ascontiguousarray(raw), self._offs, self._dark32, gk, self._kf, self._wtab,
                                   self.Mt, self.offset, p.dark_margin, int(p.saturation_dn), self._norm_pad)
        sat_u = cv2.remap(sat.view(np.uint8), self.centre_maps[0], self.centre_maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=1)
        valid = self.inside & (sat_u == 0)
        valid &= ~dark
        n = sat.size  # counts: the same fractions as the reference's means (exact sums of 0/1)
        return CubeResult(r, valid, np.count_nonzero(sat) / n, np.count_nonzero(dark) / n)

    def process_reference(self, raw: np.ndarray, exposure_s: float, gain: float,
                          bit_depth: int | None = None) -> CubeResult:
        """The numpy/OpenCV path (normalised planes, 8 ``cv2.remap``, blocked matmul)."""
        check_mosaic(raw, self.profile, bit_depth)
        i, sat = self.intensities(raw, exposure_s, gain)
        h, w = self.shape
        r = self._apply_M(i)
        sat_u = cv2.remap(sat.view(np.uint8), self.centre_maps[0], self.centre_maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=1)
        dark = (i < self.profile.dark_margin).all(axis=0)
        valid = self.inside & (sat_u == 0) & ~dark
        return CubeResult(r, valid, float(sat.mean()), float(dark.mean()))
