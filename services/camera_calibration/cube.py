"""One raw mosaic -> calibrated reflectance cube, with every map precomputed once per profile.

Steps (vectorised): split the 3×3 mosaic into band planes; saturation flags on the raw DN;
dark/flat/exposure normalisation; one ``cv2.remap`` per band that both interpolates the band to
the superpixel centres and undistorts (maps from ``cv2.initUndistortRectifyMap`` with the
profile's K kept as the cube's K); ``r = M [i; 1]`` per pixel; ``valid`` = inside the image,
not saturated, not dark.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraProfile
from services.camera_calibration.demosaic import channel_maps, check_mosaic, split_planes
from services.camera_calibration.radiometry import exposure_factor, gain_maps


@dataclass
class CubeResult:
    reflectance: np.ndarray  # (h, w, B) float32, 0..1
    valid: np.ndarray  # (h, w) bool
    saturated_fraction: float  # of superpixels with a saturated channel (raw grid)
    dark_fraction: float


class CubePipeline:
    """Precomputed maps for one profile; :meth:`process` turns a raw frame into a cube."""

    def __init__(self, profile: CameraProfile):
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

    def intensities(self, raw: np.ndarray, exposure_s: float, gain: float) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted, aligned band intensities (B, h, w) float32 (planar) and the raw saturation map (h, w)."""
        p = self.profile
        planes = split_planes(raw, p)[: self.B]
        sat = (planes >= p.saturation_dn).any(axis=0)
        k = np.float32(exposure_factor(exposure_s, gain, p))
        norm = (planes.astype(np.float32) - self.dark) * (self.gains * k)
        h, w = self.shape
        out = np.empty((self.B, h, w), np.float32)
        for b in range(self.B):
            out[b] = cv2.remap(norm[b], self.maps[b][0], self.maps[b][1], cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out, sat

    def process(self, raw: np.ndarray, exposure_s: float, gain: float, bit_depth: int | None = None) -> CubeResult:
        check_mosaic(raw, self.profile, bit_depth)
        i, sat = self.intensities(raw, exposure_s, gain)
        h, w = self.shape
        # einsum without BLAS: a (h·w × 8)·(8 × 8) product is memory-bound, and OpenBLAS threads
        # contending on a loaded machine made the BLAS path 10× slower (measured)
        r = np.einsum("chw,cb->hwb", i, self.Mt, optimize=False)
        r += self.offset
        sat_u = cv2.remap(sat.view(np.uint8), self.centre_maps[0], self.centre_maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=1)
        dark = (i < self.profile.dark_margin).all(axis=0)
        valid = self.inside & (sat_u == 0) & ~dark
        return CubeResult(r, valid, float(sat.mean()), float(dark.mean()))
