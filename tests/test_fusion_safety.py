"""The safety-first default (method=safe): artificial materials the shipped fit never saw are rarely
taken for plants, where NDVI + Otsu takes most of them; the model round-trips and refuses bad input."""
from __future__ import annotations

import numpy as np
import pytest

from common.config import PAPER_CLASSES
from services.fusion.artificial import (
    FAMILIES,
    HELD_FAMILIES,
    artificial_entries,
    build_safety_set,
    false_plant_by_source,
    pigment_spectra,
)
from services.fusion.indices import compute_metric
from services.fusion.muufl_set import build_muufl_set
from services.fusion.otsu import otsu_threshold
from services.fusion.safe import FEATURE_NAMES, SafetyModel, features
from services.fusion.segmentation import DEFAULT_SAFETY_MODEL, Segmenter


@pytest.fixture(scope="module")
def shipped() -> SafetyModel:
    return SafetyModel.load(DEFAULT_SAFETY_MODEL)


def test_held_and_fitted_parts_share_no_spectrum():
    fit = {(s, m): R for s, m, _, _, R in artificial_entries("fit")}
    held = {(s, m): R for s, m, _, _, R in artificial_entries("held")}
    assert {s for s, _ in held} >= {"muufl_cloth", "santa_barbara", "cie_tcs", "pigment_model"}
    assert not any(s == "cie_tcs" for s, _ in fit)
    assert not any(m in HELD_FAMILIES for _, m in fit)
    for key, R in held.items():
        if key in fit:
            a, b = fit[key].T, R.T
            assert not (a[:, None, :] == b[None, :, :]).all(axis=2).any(), key


def test_pigment_models_are_reflectances_with_their_absorption_bands():
    for fam in FAMILIES:
        R = pigment_spectra(fam, 20, 1)
        assert np.all((R > 0) & (R < 1)), fam
    cr = pigment_spectra("chromium_oxide_green", 50, 1)
    wl = np.arange(450.0, 901.0)
    assert np.all(cr[wl == 600][0] < cr[wl == 850][0])  # the Cr³⁺ band near 600 nm, bright NIR


def test_safe_default_rejects_artificial_materials_ndvi_takes_for_plants(shipped):
    ds = build_safety_set(60000, seed=21, part="held", artificial_share=0.5)
    truth = np.isin(np.asarray(ds.classes)[ds.labels], ["Grass", "Vegetation"])
    v = compute_metric("ndvi", ds.spectra, ds.wavelengths_nm)
    ndvi = false_plant_by_source(v > otsu_threshold(v, value_range=(-1.0, 1.0)), ds)
    safe_pred = shipped.plants(ds.spectra, ds.wavelengths_nm)
    safe = false_plant_by_source(safe_pred, ds)
    assert ndvi["muufl_cloth"]["to_plants"] > 0.5 and ndvi["pigment_model"]["to_plants"] > 0.5
    assert safe["muufl_cloth"]["to_plants"] < 0.03
    assert safe["santa_barbara"]["to_plants"] < 0.02
    assert safe["pigment_model"]["to_plants"] < ndvi["pigment_model"]["to_plants"] / 5
    assert safe_pred[truth].mean() > 0.93


def test_safe_default_keeps_muufl_plants(shipped):
    ds = build_muufl_set(60000, seed=22, split="test")
    truth = np.isin(np.asarray(ds.classes)[ds.labels], ["Grass", "Vegetation"])
    pred = shipped.plants(ds.spectra, ds.wavelengths_nm)
    tp = (pred & truth).sum()
    f1 = 2 * tp / (2 * tp + (pred & ~truth).sum() + (~pred & truth).sum())
    assert f1 > 0.96


def test_fit_threshold_holds_the_stated_false_plant_rate_on_its_data(tmp_path):
    ds = build_safety_set(30000, seed=23, part="fit")
    is_p = np.isin(np.asarray(ds.classes)[ds.labels], ["Grass", "Vegetation"])
    m = SafetyModel.fit(ds.spectra, is_p, ds.wavelengths_nm, false_plant_rate=0.02, mixed=ds.mixed, maxiter=60,
                        max_train=10000)
    pred = m.plants(ds.spectra, ds.wavelengths_nm)
    pure_neg = ~is_p & ~ds.mixed
    assert pred[pure_neg].mean() <= 0.02 + 1e-9
    assert pred[is_p].mean() > 0.8
    m.save(tmp_path / "s.toml")
    back = SafetyModel.load(tmp_path / "s.toml")
    assert np.array_equal(back.plants(ds.spectra, ds.wavelengths_nm), pred)


def test_bad_spectra_give_no_answer_and_other_bands_are_refused(shipped):
    x = np.full((4, 8), 0.2, np.float32)
    x[0] = np.nan
    x[1] = 0.0
    x[2, 3] = np.inf
    p, ok = shipped.p_plants(x, np.asarray(shipped.wavelengths_nm))
    assert list(ok) == [False, False, False, True] and np.all(p[:3] == 0)
    with pytest.raises(ValueError, match="bands"):
        shipped.plants(x, np.arange(8) * 10.0 + 600)
    f, okf = features(x)
    assert f.shape == (4, len(FEATURE_NAMES))


def test_segmenter_defaults_to_safe_and_falls_back_to_the_index_on_other_bands(shipped):
    seg = Segmenter(list(PAPER_CLASSES))
    assert seg.method == "safe"
    ds = build_muufl_set(5000, seed=24, split="test")
    r = seg.run(ds.spectra, ds.wavelengths_nm)
    assert r.method == "safe" and np.allclose(r.class_prob[r.ok].sum(axis=1), 1.0, atol=1e-5)
    r2 = seg.run(ds.spectra[:, :6], ds.wavelengths_nm[:6])
    assert r2.method == "index" and seg.fallbacks == 1
    base = Segmenter(list(PAPER_CLASSES), method="index")
    r3 = base.run(ds.spectra, ds.wavelengths_nm)
    assert r3.method == "index"


def test_camera_effects_mix_each_band_by_its_place_in_the_mosaic_and_keep_grey_grey():
    from services.fusion.artificial import camera_effects, mosaic_offsets

    rng = np.random.default_rng(3)
    centres = np.array([550.0, 590.0, 630.0, 670.0, 710.0, 750.0, 790.0, 830.0])
    grey = np.full((2000, 8), 0.3, np.float32)
    labels = np.zeros(2000, np.uint8)
    out, _ = camera_effects(grey.copy(), labels, centres, rng, crosstalk_max=0.15, leak_max=0.08)
    assert np.allclose(out, 0.3, atol=1e-6)  # crosstalk and leak move light between bands, not its level
    x = np.zeros((4000, 8), np.float32)
    x[:2000] = 1.0  # half white, half black: an edge pixel of either mixes with the other
    out, _ = camera_effects(x.copy(), np.zeros(4000, np.uint8), centres, rng, edge_fraction=1.0, sky_share=0.0)
    o = mosaic_offsets()
    assert o.shape == (8, 2) and np.abs(o).max() <= 1
    rows = {int(r) for r in o[:, 0]}
    assert len(rows) == 3  # the CMS-V mosaic: bands on three rows
    top, bottom = np.flatnonzero(o[:, 0] == o[:, 0].min()), np.flatnonzero(o[:, 0] == o[:, 0].max())
    d = out[:, top].mean(axis=1) - out[:, bottom].mean(axis=1)
    assert np.abs(d).max() > 0.1  # bands read at different places hold different shares of the other side
    assert np.all((out >= 0) & (out <= 1))


def test_sim_spectra_bench_scores_both_methods_on_the_scenarios_own_camera(tmp_path):
    import json

    from deploy.cli import main

    rec, out = tmp_path / "p.mcap", tmp_path / "s.json"
    assert main(["sim", "--seconds", "0.2", "--truth-resolution", "0.5", "--lidar-columns", "500", "--seed", "3",
                 "--out", str(rec)]) == 0
    saved = tmp_path / "set.npz"
    assert main(["bench", "sim-spectra", "--recording", str(rec), "--every", "1", "--json", str(out),
                 "--save", str(saved)]) == 0
    r = json.loads(out.read_text())
    # the saved set is a labelled set tta fit-classes reads (a class model fitted on the field's own camera)
    assert main(["fit-classes", str(saved), "--out", str(tmp_path / "field.toml")]) == 0
    assert "gaussian_mixture" in (tmp_path / "field.toml").read_text()
    assert r["points"] > 200 and r["plants_points"] > 50
    for m in ("ndvi_otsu", "safe"):
        assert 0.0 <= r[m]["f1"] <= 1.0 and "Grass" in r[m]["to_plants_by_class"]
    assert r["ndvi_otsu"]["to_plants_by_class"]["Grass"] > 0.5  # the scenario's lawn and grass are green


def test_sky_unmixing_takes_most_of_an_added_sky_off_a_leaf_and_round_trips(tmp_path):
    ds = build_muufl_set(4000, seed=3, split="test")
    is_p = np.isin(np.asarray(ds.classes)[ds.labels], ["Grass", "Vegetation"])
    leaf = ds.spectra[is_p & ~ds.mixed][:500]
    wl = np.asarray((550.0, 590.0, 630.0, 670.0, 710.0, 750.0, 790.0, 830.0))
    sky = (0.4 * (550.0 / wl) ** 4).astype(np.float32)
    ndvi = FEATURE_NAMES.index("ndvi")
    f_leaf, _ = features(leaf, (2, 3, 4), 0.3)
    f_sky, _ = features(leaf + sky, (2, 3, 4), 0.3)
    f_raw, _ = features(leaf + sky)
    f_clean, _ = features(leaf)
    # the sky flattens NDVI; unmixed, leaf + sky is much nearer the unmixed leaf than raw leaf + sky is to the leaf
    err_unmixed = np.median(np.abs(f_sky[:, ndvi] - f_leaf[:, ndvi]))
    err_raw = np.median(np.abs(f_raw[:, ndvi] - f_clean[:, ndvi]))
    assert err_raw > 0.2 and err_unmixed < 0.6 * err_raw
    # no sky powers: the plain features
    assert np.array_equal(features(leaf, (), 0.3)[0], f_clean)
    # a model with sky unmixing keeps it through its TOML
    fit = build_safety_set(20000, seed=24, part="fit", edge_fraction=0.3)
    is_pf = np.isin(np.asarray(fit.classes)[fit.labels], ["Grass", "Vegetation"])
    m = SafetyModel.fit(fit.spectra, is_pf, fit.wavelengths_nm, false_plant_rate=0.02, mixed=fit.mixed, maxiter=40,
                        max_train=8000, sky_powers=(2, 3, 4), sky_keep=0.3)
    m.save(tmp_path / "sky.toml")
    back = SafetyModel.load(tmp_path / "sky.toml")
    assert back.sky_powers == (2.0, 3.0, 4.0) and back.sky_keep == 0.3
    assert np.array_equal(back.margins(fit.spectra)[0], m.margins(fit.spectra)[0])
    plain = SafetyModel(**{**m.__dict__, "sky_powers": ()})
    assert not np.array_equal(plain.margins(fit.spectra)[0], m.margins(fit.spectra)[0])


def test_fit_with_the_cameras_own_plants_learns_them_and_keeps_the_threshold_on_the_development_set(tmp_path):
    from services.fusion.cmd_fit_classes import fit_safety_file

    fit = build_safety_set(20000, seed=25, part="fit")
    fit.save(tmp_path / "fit.npz")
    # "the camera's own plants": MUUFL plants seen with a strong added sky and band crosstalk, which the
    # development set alone never shows
    own = build_muufl_set(6000, seed=26, split="train")
    p = np.isin(np.asarray(own.classes)[own.labels], ["Grass", "Vegetation"])
    wl = np.asarray(own.wavelengths_nm, np.float64)
    x = own.spectra[p] + (0.3 * (550.0 / wl) ** 4).astype(np.float32)
    x = 0.8 * x + 0.1 * (np.roll(x, 1, axis=1) + np.roll(x, -1, axis=1))
    np.savez_compressed(tmp_path / "own.npz", spectra=x[:3000], labels=own.labels[p][:3000],
                        class_names=np.asarray(own.classes), wavelengths_nm=own.wavelengths_nm)
    plain, ds = fit_safety_file(tmp_path / "fit.npz", 0.02)
    with_own, _ = fit_safety_file(tmp_path / "fit.npz", 0.02, add_plants=[tmp_path / "own.npz"])
    assert with_own.provenance["added_plants"][0]["n_points"] == 3000
    held = x[3000:]
    wln = np.asarray(with_own.wavelengths_nm)
    assert with_own.plants(held, wln).mean() > plain.plants(held, wln).mean() + 0.2
    is_p = np.isin(np.asarray(ds.classes)[ds.labels], ["Grass", "Vegetation"])
    pure_neg = ~is_p & ~ds.mixed
    assert with_own.plants(ds.spectra, wln)[pure_neg].mean() <= 0.02 + 1e-9
