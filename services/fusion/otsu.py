"""Otsu's threshold on a metric (NaN/inf masked) and a threshold that stays stable across frames.

``otsu_threshold(values)`` maximises the between-class variance of a histogram (numpy only). For
large inputs the histogram is built on an evenly strided sample of at most ``max_samples`` values
(default 2^18 of 6.2 M): the threshold is a property of the distribution and the sample's histogram
estimates it to well under one bin, while the full-size comparison ``values > t`` stays exact.
"""
from __future__ import annotations

import numpy as np

DEFAULT_BINS = 256
DEFAULT_MAX_SAMPLES = 1 << 18


def otsu_from_histogram(counts: np.ndarray, edges: np.ndarray) -> float:
    """Threshold (a value between bin centres) maximising ω0 ω1 (μ0 − μ1)² (Otsu 1979); when a run of
    empty bins makes the maximum a plateau, the middle of the plateau."""
    c = np.asarray(counts, np.float64)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(c)
    total = w0[-1]
    if total <= 0:
        return float("nan")
    m = np.cumsum(c * centres)
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        mu0 = m / w0
        mu1 = (m[-1] - m) / w1
        between = w0 * w1 * (mu0 - mu1) ** 2
    between[~np.isfinite(between)] = -1.0
    b = between[:-1] if len(between) > 1 else between
    best = float(b.max())
    if not best > 0:  # one value only (or all in one bin): nothing to split
        return float("nan")
    # empty bins between well-separated modes give a plateau of equal variance: take its middle
    plateau = np.flatnonzero(b >= best * (1.0 - 1e-6))
    k0, k1 = int(plateau[0]), int(plateau[-1])
    return float(0.5 * (centres[k0] + centres[min(k1 + 1, len(centres) - 1)]))


def otsu_threshold(values: np.ndarray, bins: int = DEFAULT_BINS, max_samples: int = DEFAULT_MAX_SAMPLES,
                   value_range: tuple[float, float] | None = None) -> float:
    """Otsu threshold of the finite values of ``values`` (NaN when fewer than two distinct values).

    ``value_range`` fixes the histogram range (bounded metrics such as NDVI in [−1, 1]); without
    it the 0.5–99.5 percentiles of the sample are used.
    """
    v = np.asarray(values).reshape(-1)
    if max_samples and v.size > max_samples:
        v = v[:: -(-v.size // max_samples)]
    v = v[np.isfinite(v)]
    if v.size < 2:
        return float("nan")
    if value_range is None:  # robust range: outliers of unbounded ratios must not squeeze the histogram
        lo, hi = (float(x) for x in np.percentile(v, (0.5, 99.5)))
    else:
        lo, hi = value_range
    if not hi > lo:
        return float("nan")
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    return otsu_from_histogram(counts, edges)


def binarize(values: np.ndarray, threshold: float, plants_high: bool) -> np.ndarray:
    """Plants mask: values above (``plants_high``) or below the threshold; NaN is never Plants."""
    return (values > threshold) if plants_high else (values < threshold)


class StableThreshold:
    """Otsu thresholds smoothed across frames: an exponential moving average with weight
    ``alpha`` of each new frame's threshold, ignoring frames with too few finite values (their
    threshold is noise). Starts at ``initial`` (e.g. the training set's threshold) when given."""

    def __init__(self, alpha: float = 0.2, min_values: int = 200, initial: float | None = None,
                 value_range: tuple[float, float] | None = None):
        self.alpha, self.min_values = float(alpha), int(min_values)
        self.value_range = value_range
        self.value = float("nan") if initial is None else float(initial)
        self.updates = 0

    def update(self, values: np.ndarray) -> float:
        n = int(np.count_nonzero(np.isfinite(values)))
        if n >= self.min_values:
            t = otsu_threshold(values, value_range=self.value_range)
            if np.isfinite(t):
                self.value = t if not np.isfinite(self.value) else (1 - self.alpha) * self.value + self.alpha * t
                self.updates += 1
        return self.value


def ndvi_otsu(nir: np.ndarray, red: np.ndarray, max_samples: int = DEFAULT_MAX_SAMPLES,
              chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray, float]:
    """NDVI + Otsu in one pass over the data: (ndvi (N,) float32, Plants mask (N,), threshold).

    The threshold comes first, from the NDVI of the same evenly strided sample that
    :func:`otsu_threshold` would take of the full NDVI (identical result); then one chunked pass
    computes NDVI and the mask while each chunk is in cache. ``nir``/``red`` may be strided column
    views of an (N, B) array or contiguous band planes.
    """
    n = nir.shape[0]
    step = max(1, -(-n // max_samples)) if max_samples else 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t = otsu_threshold(normalized_ndvi_sample(nir[::step], red[::step]), max_samples=0, value_range=(-1.0, 1.0))
        out = np.empty(n, np.float32)
        mask = np.empty(n, bool)
        tmp = np.empty(min(chunk, n), np.float32)
        tt = np.float32(t)
        for a in range(0, n, chunk):
            o = out[a:a + chunk]
            s = tmp[: o.shape[0]]
            nn, rr = nir[a:a + chunk], red[a:a + chunk]
            np.subtract(nn, rr, out=o)
            np.add(nn, rr, out=s)
            np.divide(o, s, out=o)
            np.greater(o, tt, out=mask[a:a + chunk])
    return out, mask, t


def normalized_ndvi_sample(nir: np.ndarray, red: np.ndarray) -> np.ndarray:
    d = np.subtract(nir, red, dtype=np.float32)
    return np.divide(d, np.add(nir, red, dtype=np.float32), out=d)
