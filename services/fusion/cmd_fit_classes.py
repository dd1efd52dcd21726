"""Fit the class likelihoods p(s|c) on a labelled spectral set and write them as TOML.

    tta fit-classes DATA.npz --out classes.toml [--priors training|uniform] [--weight Pedestrian=60]
    tta fit-classes DATA.npz --kind safety --out safety.toml [--false-plant-rate 0.01]

``--kind safety`` fits the safety-first open-set model (services/fusion/safe.py): a Plants mixture and
a discriminant on chlorophyll features, its threshold set for the stated false-plant rate on the
set's pure ¬Plants points. The shipped ``services/fusion/data/safety_muufl.toml`` was fitted on
``tta bench segmentation --build-safety fit.npz --part fit --points 200000 --seed 5``.
Spectra at any wavelengths covering the camera's bands are resampled to them first.

DATA.npz is a labelled set (docs/design.md §4.2: spectra, wavelengths_nm, labels, classes; optional material
and mixed arrays as written by ``tta bench segmentation --build-muufl``). Each class becomes a
mixture of Gaussians on spectral-shape features (one per material, k-means components for mixed
pixels); the Plants reference profile (for ed/bc/sa) and the set's Otsu threshold of every metric
are stored with the data's provenance (file, sha256, seed, split). Use a set built from the
``train`` split and score on a ``test`` set (models never see the spectra they are scored on).
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np

#: the common flags this verb takes (common.cli.add_common_arguments)
COMMON_FLAGS: tuple[str, ...] = ()


DEFAULT_WEIGHTS = {"Pedestrian": 60.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", help="labelled set .npz")
    p.add_argument("--out", required=True, help="class model TOML to write")
    p.add_argument("--priors", choices=("training", "uniform"), default="training",
                   help="class priors: training frequencies (default) or uniform (Eq. 4 as written)")
    p.add_argument("--weight", action="append", default=None, metavar="CLASS=W",
                   help="prior weight of a class (asymmetric cost; default Pedestrian=60; 'none' for none)")
    p.add_argument("--mixed-groups", type=int, default=16, help="k-means components per class for mixed pixels")
    p.add_argument("--shrinkage", type=float, default=0.05, help="covariance shrinkage towards its diagonal")
    p.add_argument("--kind", choices=("gmm", "safety"), default="gmm",
                   help="gmm: class likelihoods (method=model); safety: the open-set default (method=safe)")
    p.add_argument("--false-plant-rate", type=float, default=0.01,
                   help="safety: share of pure ¬Plants fitting points allowed through (sets the threshold)")
    p.add_argument("--open-quantile", type=float, default=0.003,
                   help="safety: share of Plants fitting points the open-set test may reject")
    p.add_argument("--k-plants", type=int, default=3, help="safety: Gaussian components of the Plants mixture")
    p.add_argument("--hidden", type=int, default=16, help="safety: hidden units of the discriminant")
    p.add_argument("--sky-powers", default=None, metavar="P,P,...",
                   help="safety: remove a sky component c·(550/λ)^p (p of these) from every spectrum before the "
                        "features (default: none)")
    p.add_argument("--add-plants", action="append", default=None, metavar="SPECTRA.npz",
                   help="safety: also fit on the Plants points of this camera's own spectra (as written by "
                        "tta bench sim-spectra --save); they do not set the threshold")
    p.add_argument("--sky-keep", type=float, default=0.3,
                   help="safety: the plant part keeps at least this share of every band when the sky is removed")


def parse_weights(items: list[str] | None) -> dict[str, float]:
    if items is None:
        return dict(DEFAULT_WEIGHTS)
    out = {}
    for it in items:
        if it.lower() == "none":
            continue
        k, sep, v = it.partition("=")
        if not sep:
            raise ValueError(f"--weight {it!r}: expected CLASS=W")
        out[k] = float(v)
    return out


def fit_file(data: str | Path, priors: str = "training", weights: dict[str, float] | None = None,
             mixed_groups: int = 16, shrinkage: float = 0.05):
    from common.config import CLASS_NAMES, PAPER_CLASSES, PLANTS
    from services.fusion.classes import GaussianClassModel, now_utc
    from services.fusion.indices import METRICS, PLANTS_HIGH, compute_metric
    from services.fusion.muufl_set import LabelledSet, camera_band_names, camera_bands
    from services.fusion.otsu import otsu_threshold
    from services.fusion.segmentation import METRIC_RANGE

    ds = LabelledSet.load(data).to_bands(*camera_bands(), camera_band_names())
    digest = hashlib.sha256(Path(data).read_bytes()).hexdigest()
    w = DEFAULT_WEIGHTS if weights is None else weights
    prov = {"tool": "tta fit-classes", "created": now_utc(), "data": Path(data).name, "data_sha256": digest,
            "n_points": int(ds.labels.size), "priors": priors, "class_weights": {k: float(v) for k, v in w.items()},
            "mixed_groups": mixed_groups, "shrinkage": shrinkage,
            "set": {k: v for k, v in (ds.meta or {}).items() if not isinstance(v, dict)}}
    model = GaussianClassModel.fit(ds.spectra, ds.wavelengths_nm, ds.labels, ds.classes, groups=ds.material,
                                   group_names=ds.material_names, mixed=ds.mixed, mixed_groups=mixed_groups,
                                   priors=priors, class_weights=w, shrinkage=shrinkage, fwhm_nm=ds.fwhm_nm,
                                   provenance=prov)
    plant_names = [c.name for c in PAPER_CLASSES if c.macro == PLANTS] if set(ds.classes) >= set(CLASS_NAMES) else ds.classes[:2]
    plants = np.isin(np.asarray(ds.classes)[ds.labels], plant_names)
    model.references[PLANTS] = ds.spectra[plants].mean(axis=0)
    ref = model.references[PLANTS]
    for m in METRICS:
        v = compute_metric(m, ds.spectra, ds.wavelengths_nm, rgb=ds.rgb, reference=ref)
        t = otsu_threshold(v, value_range=METRIC_RANGE.get(m))
        if np.isfinite(t):
            model.otsu[m] = t
    _ = PLANTS_HIGH
    return model, ds


def fit_safety_file(data: str | Path, false_plant_rate: float = 0.01, open_quantile: float = 0.003,
                    k_plants: int = 3, hidden: int = 16, sky_powers=(), sky_keep: float = 0.3,
                    add_plants: list[str | Path] | None = None):
    from common.config import PLANTS
    from services.fusion.classes import now_utc
    from services.fusion.muufl_set import LabelledSet, camera_band_names, camera_bands
    from services.fusion.safe import SafetyModel

    ds = LabelledSet.load(data).to_bands(*camera_bands(), camera_band_names())
    digest = hashlib.sha256(Path(data).read_bytes()).hexdigest()
    from common.config import PAPER_CLASSES
    plant_names = [c.name for c in PAPER_CLASSES if c.macro == PLANTS]
    is_p = np.isin(np.asarray(ds.classes)[ds.labels], plant_names)
    prov = {"tool": "tta fit-classes --kind safety", "created": now_utc(), "data": Path(data).name,
            "data_sha256": digest, "n_points": int(ds.labels.size),
            "set": {k: v for k, v in (ds.meta or {}).items() if not isinstance(v, dict)}}
    spectra, mixed = ds.spectra, ds.mixed
    for extra in add_plants or ():
        # the camera's own plants (e.g. a scenario seed's points through its cube): Plants examples only, and
        # marked mixed so the threshold stays set by the development set's pure ¬Plants points
        with np.load(extra, allow_pickle=False) as z:
            names, lab, wl = [str(c) for c in z["class_names"]], z["labels"], z["wavelengths_nm"]
            sel = np.isin(np.asarray(names)[lab], plant_names)
            x = z["spectra"][sel].astype(np.float32)
        if wl.shape != ds.wavelengths_nm.shape or np.max(np.abs(wl - ds.wavelengths_nm)) > 5.0:
            raise ValueError(f"{extra}: bands {np.round(wl).tolist()} nm differ from the set's")
        spectra = np.concatenate([spectra, x])
        is_p = np.concatenate([is_p, np.ones(x.shape[0], bool)])
        mixed = np.concatenate([np.zeros(ds.labels.size, bool) if mixed is None else mixed, np.ones(x.shape[0], bool)])
        prov.setdefault("added_plants", []).append({"data": Path(extra).name, "n_points": int(x.shape[0]),
                                                   "sha256": hashlib.sha256(Path(extra).read_bytes()).hexdigest()})
    model = SafetyModel.fit(spectra, is_p, ds.wavelengths_nm, k_plants=k_plants, open_quantile=open_quantile,
                            false_plant_rate=false_plant_rate, hidden=hidden, mixed=mixed, provenance=prov,
                            sky_powers=sky_powers, sky_keep=sky_keep)
    return model, ds


def main(args: argparse.Namespace) -> int:
    if args.kind == "safety":
        sky = tuple(float(v) for v in args.sky_powers.split(",")) if args.sky_powers else ()
        model, ds = fit_safety_file(args.data, args.false_plant_rate, args.open_quantile, args.k_plants, args.hidden,
                                    sky, args.sky_keep, args.add_plants)
        model.save(args.out)
        print(f"fitted the safety model ({len(model.mu)} Plants components, {model.W1.shape[1]} hidden units; "
              f"tau_open {model.tau_open:.2f}, tau_lr {model.tau_lr:.2f} for a false-plant rate of "
              f"{args.false_plant_rate}) on {ds.labels.size} points ({Path(args.data).name}); wrote {args.out}")
        return 0
    model, ds = fit_file(args.data, args.priors, parse_weights(args.weight), args.mixed_groups, args.shrinkage)
    model.save(args.out)
    print(f"fitted {len(model.components)} Gaussian components for {len(model.class_names)} classes on "
          f"{ds.labels.size} points ({Path(args.data).name}); wrote {args.out}")
    return 0
