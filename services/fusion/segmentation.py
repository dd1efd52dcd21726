"""Segmentation of spectra: metric → (stable) Otsu threshold → p(c|s) → Eq. 4 density.

:class:`Segmenter` is what the fusion service runs on the spectra of one scan; it is numpy in,
numpy out. ``method='safe'`` (the default) is the safety-first open-set model
(:class:`services.fusion.safe.SafetyModel`: Plants only where a Plants class explains the spectrum);
``method='index'`` is the paper's baseline (normalised index around the Otsu threshold);
``method='model'`` uses the fitted class likelihoods (:class:`GaussianClassModel`). ``safe`` and
``model`` fall back to the index when their bands do not match the camera's.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import PLANTS, ClassSpec
from common.plants import is_plants, plant_names
from services.fusion.classes import GaussianClassModel, NormalizedIndexModel
from services.fusion.density import class_densities, density_with_prior
from services.fusion.indices import DISTANCE_METRICS, METRICS, compute_metric
from services.fusion.otsu import StableThreshold
from services.fusion.safe import SafetyModel

log = logging.getLogger("tta.fusion")

DEFAULT_MODEL = Path(__file__).resolve().parent / "data" / "classes_muufl.toml"
DEFAULT_SAFETY_MODEL = Path(__file__).resolve().parent / "data" / "safety_muufl.toml"
METHODS = ("safe", "index", "model")

#: fixed histogram ranges of the bounded metrics (others: robust percentiles)
METRIC_RANGE: dict[str, tuple[float, float]] = {"ndvi": (-1.0, 1.0), "mgrvi": (-1.0, 1.0), "gli": (-1.0, 1.0),
                                                "mpri": (-1.0, 1.0), "rgbvi": (-1.0, 1.0), "bc": (0.0, 1.0),
                                                "sa": (0.0, float(np.pi))}


def plants_mask_from_prob(class_prob: np.ndarray, classes: list[ClassSpec]) -> np.ndarray:
    """Plants where Σ_{c ∈ Plants} p(c|s) ≥ common.plants.PLANTS_P_MIN (columns in the order of ``classes``)."""
    return is_plants(class_prob, [c.name for c in classes], plant_names(classes))


def align_columns(prob: np.ndarray, from_names: list[str], to_names: list[str]) -> np.ndarray:
    """Reorder class-probability columns by name; classes the model lacks get 0."""
    out = np.zeros((prob.shape[0], len(to_names)), np.float32)
    for j, n in enumerate(to_names):
        if n in from_names:
            out[:, j] = prob[:, from_names.index(n)]
    return out


@dataclass
class SegmentResult:
    index: np.ndarray        # (M,) float32 metric value
    class_prob: np.ndarray   # (M, C) float32 in the class table's order
    ok: np.ndarray           # (M,) bool: the spectrum gave an answer
    threshold: float
    method: str


@dataclass
class Segmenter:
    classes: list[ClassSpec]
    metric: str = "ndvi"
    method: str = "safe"
    model: GaussianClassModel | None = None
    safety: SafetyModel | None = None
    width: float = 0.2
    blue_nm: float | None = None
    reference: np.ndarray | None = None
    threshold: StableThreshold = field(default_factory=StableThreshold)
    fallbacks: int = 0

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"metric {self.metric!r}: choose one of {', '.join(METRICS)}")
        if self.method not in METHODS:
            raise ValueError(f"method {self.method!r}: choose one of {', '.join(METHODS)}")
        if self.method == "safe" and self.safety is None:
            self.safety = SafetyModel.load(DEFAULT_SAFETY_MODEL)
        if self.method == "safe":  # compile (or load the numba cache) now, not on the first scan
            self.safety.margins(np.full((1, self.safety.wavelengths_nm.size), 0.1, np.float32))
        if self.method == "model" and self.model is None:
            self.model = GaussianClassModel.load(DEFAULT_MODEL)
        if self.metric in DISTANCE_METRICS and self.reference is None:
            m = self.model or GaussianClassModel.load(DEFAULT_MODEL)
            self.reference = m.plants_reference([c.name for c in self.classes if c.macro == PLANTS])
        if not np.isfinite(self.threshold.value) and self.model is not None and self.metric in self.model.otsu:
            self.threshold.value = float(self.model.otsu[self.metric])
        if self.threshold.value_range is None:
            self.threshold.value_range = METRIC_RANGE.get(self.metric)
        self._index_model = NormalizedIndexModel(self.classes, self.metric, self.width)
        self._names = [c.name for c in self.classes]

    def run(self, spectra: np.ndarray, wavelengths_nm: np.ndarray, rgb: np.ndarray | None = None) -> SegmentResult:
        """Metric, threshold update and p(c|s) for the spectra (M, B) of one frame."""
        ref = self.reference
        if ref is not None and ref.size != spectra.shape[1]:
            ref = None
        if self.metric in DISTANCE_METRICS and ref is None:
            raise ValueError(f"metric {self.metric}: reference profile has {self.reference.size} bands, "
                             f"spectra have {spectra.shape[1]}")
        index = compute_metric(self.metric, spectra, wavelengths_nm, rgb=rgb, reference=ref, blue_nm=self.blue_nm)
        t = self.threshold.update(index)
        if self.method == "safe":
            try:
                prob, ok = self.safety.predict_classes(spectra, wavelengths_nm, self.classes)
                return SegmentResult(index, prob, ok, t, "safe")
            except ValueError as e:
                self._fallback(e)
        if self.method == "model":
            try:
                self.model.check_bands(wavelengths_nm)
                prob, ok = self.model.predict(spectra, wavelengths_nm)
                prob = align_columns(prob, self.model.class_names, self._names)
                # classes of the model missing from the class table: renormalise over those present;
                # a spectrum whose whole mass lies outside the table gets no answer (prior density)
                mass = prob.sum(axis=1)
                ok &= mass > 1e-6
                prob[ok] /= mass[ok, None]
                prob[~ok] = 0.0
                return SegmentResult(index, prob, ok, t, "model")
            except ValueError as e:
                self._fallback(e)
        prob, ok = self._index_model.predict(index, t)
        return SegmentResult(index, prob, ok, t, "index")

    def _fallback(self, e: Exception) -> None:
        self.fallbacks += 1
        if self.fallbacks == 1 or self.fallbacks % 100 == 0:
            log.warning("model_fallback method=%s reason=%s count=%d", self.method, e, self.fallbacks)

    def densities(self, class_prob_all: np.ndarray, has_spectrum: np.ndarray, prior_kg_m2: float | None) -> np.ndarray:
        """Eq. 4 per point with the prior where there is no spectrum."""
        return density_with_prior(class_prob_all, has_spectrum, class_densities(self.classes), prior_kg_m2)



def warm_up() -> None:
    """Compile (or load from numba's cache) the shipped class model's and safety model's kernels
    (~15 s of CPU cold, ~0.3 s from the cache) on a few spectra at the demo camera's bands."""
    from common.camera import default_profile

    wl = default_profile().centres_nm()
    spectra = np.full((4, len(wl)), 0.3, np.float32)
    GaussianClassModel.load(DEFAULT_MODEL).predict(spectra, wl)
    SafetyModel.load(DEFAULT_SAFETY_MODEL).plants(spectra, wl)
