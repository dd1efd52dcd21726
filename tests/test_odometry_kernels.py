"""The odometry's compiled per-point passes against what they replace: KISS-ICP's own deskewer
(the real kiss_icp Preprocessor) and the numpy expressions."""
from __future__ import annotations

import numpy as np
import pytest
from kiss_icp.preprocess import Preprocessor

from services.lidar_odometry.kernels import deskew_to_end, in_range, transform_f32
from services.lidar_odometry.odometry import se3_exp


def _cloud(n: int = 5000, seed: int = 0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-40.0, 40.0, (n, 3))
    t = np.sort(rng.uniform(0.0, 0.1, n))
    return p, t


@pytest.mark.parametrize("xi", [
    [0.15, 0.02, 0.01, 0.01, -0.02, 0.03],  # driving and turning over one sweep
    [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],  # pure translation (the small-angle branch)
    [0.1, 0.1, 0.1, 1e-12, 0.0, 0.0],
    [0.3, -0.1, 0.05, 0.2, 0.3, -0.4],  # a fast turn
])
def test_deskew_matches_kiss_icp(xi):
    p, t = _cloud()
    xi = np.asarray(xi, float)
    kiss = np.asarray(Preprocessor(max_range=1e12, min_range=0.0, deskew=True, max_num_threads=1)
                      .preprocess(p, t, se3_exp(xi)))
    ours = deskew_to_end(p, t, xi)
    assert ours.shape == kiss.shape
    np.testing.assert_allclose(ours, kiss, rtol=0, atol=1e-12)
    last = int(np.argmax(t))
    np.testing.assert_array_equal(ours[last], p[last])  # the point at the last time keeps its coordinates
    assert np.abs(ours - p).max() > 1e-3  # it did move the others


def test_deskew_equal_times_is_a_copy():
    p, _ = _cloud(100)
    out = deskew_to_end(p, np.full(100, 0.05), np.ones(6))
    np.testing.assert_array_equal(out, p)
    assert out is not p


def test_transform_and_range_match_numpy():
    p, _ = _cloud(3000, seed=1)
    T = se3_exp(np.array([1.0, -2.0, 0.5, 0.3, -0.2, 1.1]))
    want = (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    got = transform_f32(p, T)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    r2 = np.einsum("ij,ij->i", p, p)
    np.testing.assert_array_equal(in_range(p, 5.0, 30.0), np.flatnonzero((r2 > 25.0) & (r2 < 900.0)))
    assert in_range(p[:0], 0.0, 1.0).size == 0
