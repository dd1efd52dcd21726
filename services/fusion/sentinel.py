"""NDVI + Otsu on the real Sentinel-2 L1C patch of eo-learn's TestEOPatch (1 km², 101×100 px).

Red = band index 3 (B04, 665 nm), NIR = index 7 (B08, 842 nm) of ``REFERENCE_SCENES.npy``
(5 dates × 101 × 100 × 13); land cover ``mask_timeless/LULC.npy``: vegetation = cultivated (1),
forest (2), grassland (3), shrubland (4); ¬vegetation = artificial (8); no data (0) and other codes
are left out of the scores. Otsu is computed on every pixel of the image (unsupervised), scores on
the labelled ones.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from services.fusion.indices import ndvi
from services.fusion.otsu import otsu_threshold

DEFAULT_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "multispectral" / "eolearn_testeopatch"
RED, NIR = 3, 7
VEGETATION_CODES = (1, 2, 3, 4)
NOT_VEGETATION_CODES = (8,)


def load_patch(root: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(scenes (T, H, W, 13) float32 reflectance, lulc (H, W) uint16)."""
    base = Path(root) if root else DEFAULT_DIR
    f = base / "REFERENCE_SCENES.npy"
    g = base / "TestEOPatch" / "mask_timeless" / "LULC.npy"
    if not f.is_file() or not g.is_file():
        raise FileNotFoundError(f"Sentinel-2 patch not found under {base} (REFERENCE_SCENES.npy, LULC.npy)")
    scenes = np.load(f).astype(np.float32)
    lulc = np.load(g)[..., 0]
    if scenes.ndim != 4 or scenes.shape[1:3] != lulc.shape or scenes.shape[3] <= NIR:
        raise ValueError(f"unexpected patch shapes: scenes {scenes.shape}, LULC {lulc.shape}")
    return scenes, lulc


def segment_patch(scenes: np.ndarray, lulc: np.ndarray) -> dict:
    """Per date and pooled: (pred Plants, truth Plants) on the labelled pixels, thresholds."""
    labelled = np.isin(lulc, VEGETATION_CODES + NOT_VEGETATION_CODES)
    truth = np.isin(lulc, VEGETATION_CODES)[labelled]
    per_date = []
    values = []
    for t in range(scenes.shape[0]):
        v = ndvi(scenes[t, ..., NIR], scenes[t, ..., RED])
        values.append(v)
        th = otsu_threshold(v.reshape(-1), value_range=(-1.0, 1.0))
        per_date.append((v[labelled] > th, truth, th))
    pooled = np.stack(values)
    th = otsu_threshold(pooled.reshape(-1), value_range=(-1.0, 1.0))
    pred = np.concatenate([(v[labelled] > th) for v in values])
    return {"per_date": per_date, "pooled": (pred, np.tile(truth, len(values)), th),
            "n_labelled": int(labelled.sum()), "n_vegetation": int(truth.sum()), "n_artificial": int((~truth).sum())}
