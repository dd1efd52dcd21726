"""Development data of artificial materials: things that must never be taken for a plant.

Four sources (``services/fusion/data/PROVENANCE.md`` says where each comes from):

- ``muufl_cloth`` — MUUFL's dyed cloth (black, blue, green, red; real ASD spectra), split into the
  same ``train``/``test`` halves as every MUUFL material (:func:`split_columns`);
- ``santa_barbara`` — the Santa Barbara urban ASD spectra shipped by the ``earthlib`` package (roofs,
  roads, paints, metal, tiles, …), each category split into halves the same way;
- ``cie_tcs`` — the CIE 1995 test colour samples (Munsell paint chips, skin) from ``colour-science``:
  never used for fitting;
- ``pigment_model`` — (``common/pigments.py``) Kubelka–Munk reflectances R∞ = 1 + q − √(q² + 2q), q = K/S, of green and
  khaki colorants with absorption bands where the pigments have them (:data:`FAMILIES`): chromium
  oxide and phthalocyanine green paints, dyed cotton, pigmented tarpaulin over dark backing — fitted
  on draws of seed ``FIT_SEED``; other draws (``HELD_SEED``) and three whole families
  (:data:`HELD_FAMILIES`: khaki/olive textile, IR-matched camouflage paint, artificial turf) held out.

:func:`build_safety_set` mixes a MUUFL set (``train`` split for fitting, ``test`` for scoring) with
artificial points of one part (``fit`` or ``held``) through the camera's band responses, with the
same illumination, noise and mixed pixels as :func:`build_muufl_set`. Material names are
``source:material`` so scores can be reported per source.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from common.config import CLASS_NAMES
from common.pigments import FAMILIES, PIGMENT_WL, pigment_spectra  # noqa: F401  (the model lives in common/)
from common.spectra import band_responses, load_muufl, read_spectra_npz
from services.fusion.muufl_set import (
    RGB_CENTRES_NM,
    RGB_FWHM_NM,
    LabelledSet,
    build_muufl_set,
    camera_bands,
    split_columns,
)

ARTIFICIAL_NPZ = Path(__file__).resolve().parent / "data" / "artificial_spectra.npz"
FIT_SEED, HELD_SEED = 2401, 2402

#: Santa Barbara category -> the paper's class
SB_CLASS = {"road": "Track", "asphalt": "Track", "parking_lot": "Track", "sidewalk": "Track", "driveway": "Track",
            "gravel": "Track", "bridge": "Building", "comp_shingle": "Building", "wood_shingle": "Building",
            "concrete_tile": "Building", "tile": "Building", "metal": "Building", "glass": "Building",
            "paint": "Obstacle", "manhole": "Obstacle", "other": "Obstacle", "mixed": "Building"}
MUUFL_CLOTH = ("BlackCloth", "BlueCloth", "GreenCloth", "RedCloth")

HELD_FAMILIES = ("khaki_olive_textile", "ir_camouflage_paint", "artificial_turf")


@functools.lru_cache(maxsize=1)
def _library() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return read_spectra_npz(ARTIFICIAL_NPZ)


def artificial_entries(part: str, n_pigment: int = 60) -> list[tuple[str, str, str, np.ndarray, np.ndarray]]:
    """(source, material, class, wavelengths_nm, R (n_wl, n)) of the artificial spectra in ``part``:
    ``fit`` (used for fitting) or ``held`` (never fitted; scored)."""
    if part not in ("fit", "held"):
        raise ValueError(f"part {part!r}: expected fit or held")
    split = "train" if part == "fit" else "test"
    out = []
    muufl = load_muufl()
    for m in MUUFL_CLOTH:
        wl, R = muufl[m]
        out.append(("muufl_cloth", m, "Pedestrian", wl, R[:, split_columns(R.shape[1], split)]))
    for name, (wl, R) in _library().items():
        if name.startswith("SB_"):
            cat = name[3:]
            R = _unique_columns(R)  # the library repeats some spectra: a repeat must not straddle the split
            out.append(("santa_barbara", cat, SB_CLASS[cat], wl, R[:, split_columns(R.shape[1], split)]))
        elif name.startswith("TCS") and part == "held":
            out.append(("cie_tcs", name, "Obstacle", wl, R))
    for fam, spec in FAMILIES.items():
        if fam in HELD_FAMILIES and part == "fit":
            continue
        seed = FIT_SEED if part == "fit" else HELD_SEED
        out.append(("pigment_model", fam, spec["cls"], PIGMENT_WL, pigment_spectra(fam, n_pigment, seed)))
    return out


def _unique_columns(R: np.ndarray) -> np.ndarray:
    """R's distinct columns in their first-seen order."""
    _, first = np.unique(R.T, axis=0, return_index=True)
    return R[:, np.sort(first)]


def prosail_plants() -> tuple[np.ndarray, np.ndarray]:
    """(wavelengths_nm, R (n_wl, n)) of the PROSAIL canopy spectra shipped with the library (Plants of
    another origin than MUUFL; never fitted)."""
    return _library()["PROSAIL_canopy"]


def _camera_matrix(wl: np.ndarray, centres: np.ndarray, fwhm: np.ndarray, with_rgb: bool) -> np.ndarray:
    c, f = (np.r_[centres, RGB_CENTRES_NM], np.r_[fwhm, RGB_FWHM_NM]) if with_rgb else (centres, fwhm)
    return band_responses(wl, c, f)


def sky_spectra(centres_nm: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, B) what a reflectance-calibrated camera reads where it sees the sky: radiance over the white
    reference's, c·(550/λ)^p with c ∈ [0.3, 1.2] and p ∈ [0, 4] per draw (p = 4: a clear Rayleigh sky,
    p → 0: overcast, grey-white)."""
    c = rng.uniform(0.3, 1.2, n)[:, None]
    p = rng.uniform(0.0, 4.0, n)[:, None]
    return (c * (550.0 / np.asarray(centres_nm, np.float64)[None, :]) ** p).astype(np.float32)


def mosaic_offsets() -> np.ndarray:
    """(B, 2) (dy, dx) of each band inside the camera's 3×3 mosaic cell, centred (−1, 0, 1)."""
    from common.camera import default_profile

    prof = default_profile()
    return (prof.channel_offsets()[: prof.n_bands] - 1).astype(np.float32)


def camera_effects(x: np.ndarray, labels: np.ndarray, centres_nm: np.ndarray, rng: np.random.Generator,
                   edge_fraction: float = 0.0,
                   sky_share: float = 0.5, crosstalk_max: float = 0.0, leak_max: float = 0.0,
                   offsets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What a snapshot-mosaic camera does to band spectra x (N, B) (in place; returns x and
    ``mixed_with_plants`` (N,) bool):

    - **edge pixels** (a share ``edge_fraction``): the point's pixel straddles an edge with another
      surface — another point of the set, or the sky (``sky_share``, :func:`sky_spectra`) — and, since
      each band is read at its own place in the 3×3 mosaic cell (``offsets``, :func:`mosaic_offsets`)
      and resampled to the cell centre, each band holds its own share of the other surface:
      a_b = clip(a + s·(u · o_b), 0, 1), own share a ∈ [0.5, 1], s ∈ [0, 0.5] cell, u a random direction;
    - **uncorrected band crosstalk** (until ``tta calibrate spectral``): per point k ∈ [0, crosstalk_max]
      of each neighbouring band and l ∈ [0, leak_max] of the band mean leak into every band.

    The label stays the point's own (its LiDAR return is on it)."""
    n, B = x.shape
    mixed_p = np.zeros(n, bool)
    if edge_fraction > 0:
        o = mosaic_offsets() if offsets is None else np.asarray(offsets, np.float32)
        edge = np.flatnonzero(rng.random(n) < edge_fraction)
        ne = edge.size
        pj = rng.integers(0, n, ne)
        partner, p_lab = x[pj].copy(), labels[pj]
        sky = rng.random(ne) < sky_share
        partner[sky] = sky_spectra(centres_nm, int(sky.sum()), rng)
        a = rng.uniform(0.5, 1.0, ne)[:, None]
        ang = rng.uniform(0, 2 * np.pi, ne)
        u = np.stack([np.sin(ang), np.cos(ang)], 1) * rng.uniform(0.0, 0.5, ne)[:, None]
        ab = np.clip(a + u @ o.T, 0.0, 1.0).astype(np.float32)
        x[edge] = ab * x[edge] + (1.0 - ab) * partner
        plant_ids = [CLASS_NAMES.index("Grass"), CLASS_NAMES.index("Vegetation")]
        mixed_p[edge] = ~sky & np.isin(p_lab, plant_ids)
    if crosstalk_max > 0 or leak_max > 0:
        k = rng.uniform(0.0, crosstalk_max, n).astype(np.float32)[:, None]
        lk = rng.uniform(0.0, leak_max, n).astype(np.float32)[:, None]
        lo = np.concatenate([x[:, :1], x[:, :-1]], axis=1)
        hi = np.concatenate([x[:, 1:], x[:, -1:]], axis=1)
        x[:] = (1 - 2 * k) * x + k * (lo + hi)
        x[:] = (1 - lk) * x + lk * x.mean(axis=1, keepdims=True)
    return x, mixed_p


def build_safety_set(n_points: int, seed: int = 1, part: str = "held", artificial_share: float = 0.3,
                     illum_sigma: float = 0.15, tilt: float = 0.05, noise_rel: float = 0.01, noise_abs: float = 0.004,
                     mix_fraction: float = 0.15, plants: str = "muufl", band_gain_sigma: float = 0.0,
                     edge_fraction: float = 0.0, crosstalk_max: float = 0.0, leak_max: float = 0.0) -> LabelledSet:
    """A labelled camera-band set: MUUFL points (``train`` split when ``part='fit'``, else ``test``) and a
    share ``artificial_share`` of artificial points of ``part`` (each entry equally likely), seen as
    :func:`build_muufl_set` sees its points. ``plants='prosail'`` replaces MUUFL's Plants by the PROSAIL
    canopies (held part only). ``band_gain_sigma``: every point's bands also scaled by independent
    lognormal gains (σ): a camera's residual per-band calibration error, so a fit tolerates it. No RGB
    (the artificial libraries start at 500 nm): blue is the surrogate."""
    rng = np.random.default_rng(seed)
    centres, fwhm = camera_bands()
    centres, fwhm = np.asarray(centres, np.float64), np.asarray(fwhm, np.float64)
    n_art = int(round(n_points * artificial_share))
    base = build_muufl_set(n_points - n_art, seed=seed, split="train" if part == "fit" else "test",
                           illum_sigma=illum_sigma, tilt=tilt, noise_rel=noise_rel, noise_abs=noise_abs,
                           mix_fraction=mix_fraction)
    entries = artificial_entries(part)
    table = [(_camera_matrix(wl, centres, fwhm, False) @ R).T.astype(np.float32) for _, _, _, wl, R in entries]
    names = list(base.material_names) + [f"{s}:{m}" for s, m, _, _, _ in entries]
    cls_of = np.array([CLASS_NAMES.index(c) for _, _, c, _, _ in entries])
    e = rng.integers(0, len(entries), n_art)
    x = np.empty((n_art, centres.size), np.float32)
    for k in range(len(entries)):
        sel = np.flatnonzero(e == k)
        x[sel] = table[k][rng.integers(0, table[k].shape[0], sel.size)]
    pool = np.concatenate(table)
    mix = rng.random(n_art) < mix_fraction
    a = rng.uniform(0.5, 1.0, int(mix.sum())).astype(np.float32)[:, None]
    x[mix] = a * x[mix] + (1.0 - a) * pool[rng.integers(0, pool.shape[0], int(mix.sum()))]
    bright = np.exp(rng.normal(0.0, illum_sigma, n_art)).astype(np.float32)
    slope = ((centres.astype(np.float32) - 690.0) / 140.0)[None, :] * rng.uniform(-tilt, tilt, n_art).astype(np.float32)[:, None]
    x *= bright[:, None] * (1.0 + slope)
    x *= 1.0 + noise_rel * rng.standard_normal(x.shape, dtype=np.float32)
    x += noise_abs * rng.standard_normal(x.shape, dtype=np.float32)
    spectra, labels = base.spectra, base.labels
    material = base.material.astype(np.int32)
    if plants == "prosail":
        if part != "held":
            raise ValueError("PROSAIL plants are held out: part must be held")
        wl, R = prosail_plants()
        pt = (_camera_matrix(wl, centres, fwhm, False) @ R).T.astype(np.float32)
        is_p = np.isin(labels, [CLASS_NAMES.index("Grass"), CLASS_NAMES.index("Vegetation")])
        k = int(is_p.sum())
        spectra = spectra.copy()
        spectra[is_p] = pt[rng.integers(0, pt.shape[0], k)] * np.exp(rng.normal(0, illum_sigma, k)).astype(np.float32)[:, None]
        spectra[is_p] *= 1.0 + noise_rel * rng.standard_normal((k, centres.size), dtype=np.float32)
        spectra[is_p] += noise_abs * rng.standard_normal((k, centres.size), dtype=np.float32)
        names.append("prosail:canopy")
        material[is_p] = len(names) - 1
    spec = np.ascontiguousarray(np.concatenate([spectra, x]))
    lab = np.concatenate([labels, cls_of[e].astype(np.uint8)])
    mixed = np.concatenate([base.mixed, mix])
    if edge_fraction > 0 or crosstalk_max > 0 or leak_max > 0:
        _, mixed_p = camera_effects(spec, lab, centres, rng, edge_fraction=edge_fraction, crosstalk_max=crosstalk_max,
                                    leak_max=leak_max)
        mixed |= mixed_p
    if band_gain_sigma > 0:
        spec *= np.exp(rng.normal(0.0, band_gain_sigma, spec.shape)).astype(np.float32)
    mat = np.concatenate([material, len(base.material_names) + e]).astype(np.int32)
    meta = {"source": "MUUFL + artificial development data (services/fusion/artificial.py)", "part": part,
            "split": "train" if part == "fit" else "test", "seed": seed, "n_points": n_points,
            "artificial_share": artificial_share, "plants": plants, "band_gain_sigma": band_gain_sigma,
            "edge_fraction": edge_fraction, "crosstalk_max": crosstalk_max, "leak_max": leak_max}
    return LabelledSet(spec, centres.astype(np.float32), lab, list(CLASS_NAMES), None, mat, names,
                       fwhm.astype(np.float32), meta, mixed)


def source_of(material_names: list[str]) -> list[str]:
    """Per material name its source (``muufl`` for plain MUUFL names)."""
    return [m.split(":", 1)[0] if ":" in m else "muufl" for m in material_names]


def false_plant_by_source(pred_plants: np.ndarray, ds: LabelledSet, plant_names=("Grass", "Vegetation")) -> dict:
    """Share of ¬Plants points called Plants per source of the set's materials (muufl: MUUFL's own ¬Plants
    materials other than cloth), and the Plants recall of each plants source."""
    src = np.array(source_of(ds.material_names))[ds.material]
    is_p = np.isin(np.asarray(ds.classes)[ds.labels], list(plant_names))
    cloth = np.isin(np.asarray(ds.material_names)[ds.material], MUUFL_CLOTH)
    src = np.where(cloth, "muufl_cloth", src)
    out = {}
    for s in np.unique(src[~is_p]):
        sel = (src == s) & ~is_p
        out[str(s)] = {"n": int(sel.sum()), "to_plants": float(pred_plants[sel].mean())}
    for s in np.unique(src[is_p]):
        sel = (src == s) & is_p
        out[f"{s} (plants recall)"] = {"n": int(sel.sum()), "recall": float(pred_plants[sel].mean())}
    return out
