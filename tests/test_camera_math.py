"""Pure cores of the camera calibration: profile files, demosaic, radiometry, r = M i."""
from __future__ import annotations

import numpy as np
import pytest

from common.camera import CameraProfile, default_profile
from common.demosaic import MosaicError, check_mosaic, split_planes
from services.camera_calibration.cube import CubePipeline
from services.camera_calibration.spectral import SingularDesign, apply_M, fit_M, leave_one_out_rms


def small(profile=None, raw_w=96, raw_h=72, **kw):
    p = profile or default_profile()
    h, w = raw_h // 3, raw_w // 3
    K = [[80.0, 0.0, (w - 1) / 2], [0.0, 80.0, (h - 1) / 2], [0.0, 0.0, 1.0]]
    return p.updated(raw_width=raw_w, raw_height=raw_h, K=K, **kw)


def test_profile_toml_round_trip_and_default_grid(tmp_path):
    p = default_profile()
    assert p.grid_shape == (341, 426) and p.n_bands == 8 and p.has_pan
    assert [b.centre_nm for b in p.bands][0] == 550 and p.bands[-1].centre_nm == 830
    q = CameraProfile.from_toml(p.to_toml(tmp_path / "c.toml"))
    assert q == p
    assert q.flat_maps().shape == (9, 341, 426)


@pytest.mark.parametrize("change, text", [
    ({"mosaic": [["B550", "B550", "B630"], ["B670", "PAN", "B710"], ["B750", "B790", "B830"]]}, "exactly once"),
    ({"M": np.eye(8).tolist()}, "M must be 8×9"),
    ({"dark_dn": [64.0] * 8}, "dark_dn and flat need 9"),
    ({"K": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}, "positive focal"),
])
def test_inconsistent_profiles_are_refused_with_a_reason(change, text, tmp_path):
    with pytest.raises(ValueError, match=text):
        default_profile().updated(**change)


def test_split_planes_puts_each_mosaic_cell_in_its_channel():
    p = small()
    h, w = p.grid_shape
    raw = np.zeros((p.raw_height, p.raw_width), np.uint16)
    for dy in range(3):
        for dx in range(3):
            raw[dy::3, dx::3] = 10 * (3 * dy + dx) + 1
    planes = split_planes(raw, p)
    names = p.channel_names
    for dy, row in enumerate(p.mosaic):
        for dx, c in enumerate(row):
            assert (planes[names.index(c)] == 10 * (3 * dy + dx) + 1).all()
    assert planes.shape == (9, h, w)


def test_wrong_mosaic_size_or_bit_depth_raises_a_clear_error():
    p = small()
    with pytest.raises(MosaicError, match="expects 72×96"):
        check_mosaic(np.zeros((72, 95), np.uint16), p)
    with pytest.raises(MosaicError, match="10-bit"):
        check_mosaic(np.zeros((72, 96), np.uint16), p, bit_depth=10)


def synthetic_raw(p: CameraProfile, intensity, exposure_s: float, gain: float) -> np.ndarray:
    """Raw DN whose channel c at band-grid position (x, y) holds intensity(c, x, y) exactly (no noise)."""
    h, w = p.grid_shape
    raw = np.zeros((p.raw_height, p.raw_width))
    flat = p.flat_maps()
    names = p.channel_names
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    for dy, row in enumerate(p.mosaic):
        for dx, c in enumerate(row):
            ci = names.index(c)
            x, y = jj + (dx - 1) / 3, ii + (dy - 1) / 3
            dn = intensity(ci, x, y) * p.full_scale_dn * flat[ci] * exposure_s / p.exposure_ref_s * gain + p.dark_dn[ci]
            raw[dy: 3 * h: 3, dx: 3 * w: 3] = dn
    return np.clip(np.rint(raw), 0, p.full_scale_dn).astype(np.uint16)


def test_demosaic_radiometry_recover_a_linear_intensity_field_at_the_superpixel_centres():
    p = small(distortion=[0.0] * 5)
    ramp = lambda c, x, y: 0.05 + 0.01 * c + 0.002 * x + 0.002 * y  # noqa: E731 - linear: bilinear is exact
    raw = synthetic_raw(p, ramp, exposure_s=0.008, gain=2.0)  # 4× the reference exposure: normalised away
    i, sat = CubePipeline(p).intensities(raw, 0.008, 2.0)
    i = i.transpose(1, 2, 0)
    h, w = p.grid_shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    want = np.stack([ramp(c, jj, ii) for c in range(8)], axis=-1)
    err = np.abs(i - want)[1:-1, 1:-1]
    assert err.max() < 2e-3 / 4 + 1e-4, err.max()  # quantisation: 0.5 DN of 4095 at 4× exposure
    assert not sat.any()


def test_cube_applies_M_and_marks_saturated_and_dark_pixels_invalid():
    rng = np.random.default_rng(3)
    M = np.hstack([np.eye(8) * 1.3 + 0.02 * rng.normal(size=(8, 8)), 0.01 * np.ones((8, 1))])
    p = small(distortion=[0.0] * 5, M=M.tolist())
    raw = synthetic_raw(p, lambda c, x, y: 0.3 + 0 * x, 0.004, 1.0)
    raw[30:36, 30:36] = p.full_scale_dn  # saturated superpixels
    raw[0:18, 0:18] = np.array(p.dark_dn)[0]  # dark
    res = CubePipeline(p).process(raw, 0.004, 1.0, 12)
    want = apply_M(np.full(8, 0.3), M)
    np.testing.assert_allclose(res.reflectance[15, 15], want, atol=2e-3)
    assert not res.valid[10:12, 10:12].any() and not res.valid[2, 2] and res.valid[15, 15]
    assert 0 < res.saturated_fraction < 0.05


def test_fit_M_recovers_a_known_matrix_and_refuses_singular_designs():
    rng = np.random.default_rng(0)
    M = np.hstack([np.eye(8) + 0.1 * rng.normal(size=(8, 8)), 0.02 * rng.normal(size=(8, 1))])
    i = rng.uniform(0.02, 0.9, size=(24, 8))
    r = apply_M(i, M)
    np.testing.assert_allclose(fit_M(i, r), M, atol=1e-9)
    assert leave_one_out_rms(i, r).max() < 1e-9
    with pytest.raises(SingularDesign, match="8 patches for 9 unknowns"):
        fit_M(i[:8], r[:8])
    greys = np.linspace(0.05, 0.9, 24)[:, None] * np.ones((1, 8))  # 24 greys: rank 2
    with pytest.raises(SingularDesign, match="rank 2 of 9"):
        fit_M(greys, greys)
    with pytest.raises(ValueError, match="takes 8"):
        apply_M(np.ones(7), M)


def test_shipped_cms_v_profile_is_valid_and_calibrated():
    from pathlib import Path

    p = CameraProfile.from_toml(Path(__file__).resolve().parents[1] / "services/camera_calibration/profiles/cms_v.toml")
    assert p.grid_shape == (341, 426) and p.camera == "cms"
    assert not np.allclose(p.M_array(), default_profile().M_array())  # crosstalk-corrected, not the nominal M


@pytest.mark.parametrize("distortion", [[0.0] * 5, [-2.0, 0.5, 0.004, -0.003, 0.0], [6.0, 0.0, 0.0, 0.0, 0.0]])
def test_cube_kernel_matches_the_numpy_opencv_reference(distortion):
    """The compiled pass (process) against the numpy/OpenCV path (process_reference) on a textured,
    noisy mosaic with saturated and dark patches: with M = 1.3·I + offset the intensities, hence the
    reflectance, are bit-identical (cv2.remap's 1/32-px weights, BORDER_CONSTANT 0, including the
    pixels whose samples lie partly or wholly outside the plane); with a full M, float32 rounding."""
    rng = np.random.default_rng(11)
    p = small(raw_w=99, raw_h=75, distortion=distortion)  # 33×25 grid
    tex = lambda c, x, y: 0.3 + 0.2 * np.sin(0.7 * x + c) * np.cos(0.5 * y - c)  # noqa: E731
    raw = synthetic_raw(p, tex, 0.003, 1.5).astype(np.int64) + rng.integers(-40, 40, (p.raw_height, p.raw_width))
    raw[30:39, 60:72] = p.full_scale_dn  # saturated superpixels
    raw[45:48, 9:15] = p.saturation_dn  # saturated: at the level
    raw[3:15, 3:24] = np.array(p.dark_dn)[0]  # dark
    raw = np.clip(raw, 0, p.full_scale_dn).astype(np.uint16)
    for exact, M in ((True, np.hstack([1.3 * np.eye(8), 0.01 * np.ones((8, 1))])),
                     (False, np.hstack([np.eye(8) + 0.05 * rng.normal(size=(8, 8)), 0.02 * rng.normal(size=(8, 1))]))):
        pipe = CubePipeline(p.updated(M=M.tolist()))
        got, ref = pipe.process(raw, 0.003, 1.5, 12), pipe.process_reference(raw, 0.003, 1.5, 12)
        assert got.reflectance.shape == ref.reflectance.shape == (25, 33, 8) and got.reflectance.dtype == np.float32
        if exact:
            assert np.array_equal(got.reflectance, ref.reflectance)
        else:
            np.testing.assert_allclose(got.reflectance, ref.reflectance, rtol=0, atol=1e-6)
        assert np.array_equal(got.valid, ref.valid)
        assert (got.saturated_fraction, got.dark_fraction) == (ref.saturated_fraction, ref.dark_fraction)
        assert 0 < got.saturated_fraction and 0 < got.dark_fraction and 0.3 < got.valid.mean() < 1
    sx, sy = (np.stack([m[0][..., k] for m in pipe.maps]).astype(int) for k in (0, 1))
    wholly_out = (sx < -1) | (sx >= 33) | (sy < -1) | (sy >= 25)
    partly_out = ~wholly_out & ((sx == -1) | (sx == 32) | (sy == -1) | (sy == 24))
    # the border cases are exercised: samples partly outside the plane (no or pincushion distortion),
    # wholly outside (pincushion corners); barrel distortion samples inside only
    assert (partly_out.any(), wholly_out.any()) == (distortion[0] >= 0, distortion[0] > 0)
