"""Real reflectance spectra and band simulation.

- :func:`load_muufl` reads the MUUFL Gulfport ASD field spectra (325–1075 nm, 1 nm; Gader et al.
  2013, MIT) from ``../shared/data/spectra/muufl_asd``: material -> (wavelengths_nm, R (n_wl, n)).
- :func:`band_matrix` gives Gaussian spectral response functions (centres/FWHM in nm) as a
  row-normalised (B, n_wl) matrix, so ``band_matrix(wl, c, f) @ R`` is the band reflectance.
"""
from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np

DEFAULT_MUUFL = Path(__file__).resolve().parents[2] / "shared" / "data" / "spectra" / "muufl_asd" / "ASD_Spectra"

#: MUUFL material (file stem without the numbers) -> the paper's class it stands for in a field
MUUFL_CLASS = {
    "GrassByBuilding": "Grass", "GrassClumpInSun": "Grass", "DarkGreenByBuilding": "Grass", "LandHyacinth": "Vegetation",
    "LiveOakLeaves": "Vegetation", "FriendshipOak": "Vegetation", "LeavesBarkMixed": "Vegetation",
    "PsuedoGreenByBldg": "Vegetation",
    "DriedLeaves": "Other", "DeadWees": "Other", "GroundLitter": "Other",
    "Dirt": "Track", "BeachSand": "Track", "SandInSun": "Track", "SandInSunHH": "Track",
    "AsphaltBeachParkingLot": "Track", "AsphaltByHardy": "Track", "SidewalkInSun": "Track",
    "SidewalkInShade": "Track",
    "Building": "Building", "ConcreteAndMetalSquare": "Building", "Pillar": "Building", "YellowCurb": "Obstacle",
    "Bark": "Obstacle", "FriendshipOakBark": "Obstacle", "BeachStairWood": "Obstacle",
    "BlackCloth": "Pedestrian", "BlueCloth": "Pedestrian", "GreenCloth": "Pedestrian", "RedCloth": "Pedestrian",
    "Butterfly": "Other", "Powder": "Other",
}


def muufl_root() -> Path:
    return Path(os.environ.get("TTA_MUUFL_DIR", DEFAULT_MUUFL))


def _material_of(path: Path) -> str:
    stem = re.sub(r"[\d_]+$", "", path.stem)
    stem = stem[0].upper() + stem[1:]
    return {"PsuedoGreenByBldg": "PsuedoGreenByBldg"}.get(stem, stem)


def read_asd_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """One ASD text file: (wavelengths_nm (n_wl,), R (n_wl, n_spectra))."""
    text = Path(path).read_text().replace("\t", ",").split("\n")
    rows = [[float(x) for x in line.split(",") if x.strip()] for line in text if line.strip()]
    a = np.array(rows, dtype=np.float64)
    return a[:, 0], a[:, 1::2]


@functools.lru_cache(maxsize=4)
def load_muufl(root: str | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """All MUUFL ASD spectra by material: name -> (wavelengths_nm (751,), R (751, n)), reflectance 0..1."""
    base = Path(root) if root else muufl_root()
    if not base.is_dir():
        raise FileNotFoundError(f"MUUFL ASD spectra not found at {base} (set TTA_MUUFL_DIR)")
    out: dict[str, list[np.ndarray]] = {}
    wl_ref = None
    for f in sorted(base.glob("*/*.txt")):
        wl, R = read_asd_file(f)
        if wl_ref is None:
            wl_ref = wl
        elif wl.shape != wl_ref.shape or not np.allclose(wl, wl_ref):
            raise ValueError(f"{f}: wavelengths differ from the other MUUFL files")
        out.setdefault(_material_of(f), []).append(R)
    return {k: (wl_ref, np.clip(np.concatenate(v, axis=1), 0.0, 1.5)) for k, v in out.items()}


def band_matrix(wavelengths_nm: np.ndarray, centres_nm, fwhm_nm) -> np.ndarray:
    """Gaussian spectral responses, rows sum to 1: (B, n_wl). Band reflectance = M @ R."""
    wl = np.asarray(wavelengths_nm, np.float64)[None, :]
    c = np.asarray(centres_nm, np.float64)[:, None]
    sigma = np.asarray(fwhm_nm, np.float64)[:, None] / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    w = np.exp(-0.5 * ((wl - c) / sigma) ** 2)
    s = w.sum(axis=1, keepdims=True)
    if np.any(s <= 0):
        raise ValueError("a band lies outside the spectral range")
    return w / s


def resample(R: np.ndarray, wavelengths_nm: np.ndarray, centres_nm, fwhm_nm) -> np.ndarray:
    """Band values of spectra ``R`` (n_wl, n) -> (n, B)."""
    return (band_matrix(wavelengths_nm, centres_nm, fwhm_nm) @ R).T
