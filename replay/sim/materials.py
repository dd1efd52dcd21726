"""Materials of the simulated field, each with a REAL reflectance spectrum.

Three sources, never invented curves:

- MUUFL Gulfport ASD field spectra (``common.spectra.load_muufl``; Gader et al. 2013, MIT): one
  measured sample per object instance, drawn with the scene's seeded rng.
- PROSAIL (``prosail`` package, PROSPECT-D leaf model + 4SAIL canopy model with its own measured
  dry/wet soil spectra) for vegetation canopies whose chlorophyll (cab, µg/cm²), equivalent water
  thickness (cw, cm), dry matter (cm, g/cm²) and leaf-area index (lai, m²/m²) are drawn per object
  from agronomically plausible ranges.

- the Kubelka–Munk colorant model of ``common.pigments`` (:class:`Pigment`) for painted, dyed and
  pigmented things no measured set here has (green paint, khaki cloth, green tarpaulin): each
  instance one draw of the named family's pigment parameters, seeded by the scene's rng. The same
  model (other draws) is in the fusion service's safety set, so a scene of them is not an
  independent test of a model fitted on those draws.

All spectra are reflectance 0..1 on :data:`WAVELENGTHS_NM` (400–1000 nm, 1 nm): the range both
sources cover, wide enough for the CMS-V bands (550–830 nm) and the LiDAR's 905 nm.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.spectra import load_muufl

#: the scene's spectral grid, nm
WAVELENGTHS_NM = np.arange(400.0, 1001.0, 1.0, dtype=np.float32)

#: LiDAR wavelength band used for intensity (Hesai XT-32: 905 nm), nm
LIDAR_BAND_NM = (895.0, 915.0)


@dataclass(frozen=True)
class Muufl:
    """A material measured in the MUUFL set: one of ``keys`` (MUUFL material names) per instance."""

    keys: tuple[str, ...]


@dataclass(frozen=True)
class Prosail:
    """A canopy simulated by PROSPECT-D + 4SAIL; each field is a (low, high) uniform range."""

    cab: tuple[float, float] = (30.0, 60.0)     # chlorophyll a+b, µg/cm²
    car: tuple[float, float] = (6.0, 12.0)      # carotenoids, µg/cm²
    cbrown: tuple[float, float] = (0.0, 0.2)    # senescent pigment, arbitrary units
    cw: tuple[float, float] = (0.008, 0.02)     # equivalent water thickness, cm
    cm: tuple[float, float] = (0.004, 0.009)    # dry matter, g/cm²
    n: tuple[float, float] = (1.4, 1.9)         # leaf structure parameter
    lai: tuple[float, float] = (2.0, 5.0)       # leaf-area index, m²/m²
    lidfa: tuple[float, float] = (45.0, 65.0)   # mean leaf inclination, degrees
    psoil: tuple[float, float] = (0.2, 0.8)     # soil moisture mix (1 = dry)


@dataclass(frozen=True)
class Pigment:
    """A painted / dyed material: one draw of ``family`` (``common.pigments.FAMILIES``) per instance."""

    family: str


@dataclass(frozen=True)
class Material:
    """A named material: its spectral source and the paper class it usually stands for."""

    name: str
    source: Muufl | Prosail | Pigment
    class_name: str
    description: str = ""


def _m(name: str, source, cls: str, text: str) -> tuple[str, Material]:
    return name, Material(name, source, cls, text)


#: every material the scenarios use
MATERIALS: dict[str, Material] = dict([
    _m("lawn", Muufl(("GrassByBuilding", "DarkGreenByBuilding", "GrassClumpInSun")), "Grass", "mown lawn (ground)"),
    _m("tall_grass", Prosail(cab=(25.0, 55.0), lai=(2.0, 4.5), cw=(0.008, 0.018), lidfa=(60.0, 75.0), cbrown=(0.0, 0.4)),
       "Grass", "tall grass, PROSAIL"),
    _m("crop", Prosail(cab=(40.0, 70.0), lai=(1.5, 3.5), cw=(0.01, 0.02), lidfa=(50.0, 65.0)), "Vegetation",
       "crop row canopy, PROSAIL"),
    _m("canopy", Prosail(cab=(30.0, 60.0), lai=(3.0, 6.0), cw=(0.012, 0.025), lidfa=(35.0, 55.0)), "Vegetation",
       "tree crown, PROSAIL"),
    _m("oak_leaves", Muufl(("LiveOakLeaves", "FriendshipOak")), "Vegetation", "tree crown, measured oak leaves"),
    _m("shrub", Muufl(("LeavesBarkMixed", "PsuedoGreenByBldg", "LandHyacinth")), "Vegetation", "bush, measured"),
    _m("bush", Prosail(cab=(35.0, 65.0), lai=(2.5, 5.0), cw=(0.01, 0.02), lidfa=(40.0, 60.0)), "Vegetation", "bush, PROSAIL"),
    _m("dried_leaves", Muufl(("DriedLeaves", "GroundLitter")), "Other", "leaf litter"),
    _m("dead_weeds", Muufl(("DeadWees",)), "Other", "clump of dead weeds"),
    _m("dirt", Muufl(("Dirt",)), "Track", "dirt track / field soil"),
    _m("sand", Muufl(("BeachSand", "SandInSun", "SandInSunHH")), "Track", "sand"),
    _m("asphalt", Muufl(("AsphaltBeachParkingLot", "AsphaltByHardy")), "Track", "asphalt"),
    _m("sidewalk", Muufl(("SidewalkInSun", "SidewalkInShade")), "Track", "concrete sidewalk"),
    _m("building", Muufl(("Building",)), "Building", "building wall"),
    _m("concrete", Muufl(("ConcreteAndMetalSquare", "Pillar")), "Building", "concrete"),
    _m("bark", Muufl(("Bark", "FriendshipOakBark")), "Obstacle", "tree bark"),
    _m("wood", Muufl(("BeachStairWood",)), "Obstacle", "weathered wood (posts)"),
    _m("cloth_black", Muufl(("BlackCloth",)), "Pedestrian", "black cloth"),
    _m("cloth_blue", Muufl(("BlueCloth",)), "Pedestrian", "blue cloth"),
    _m("cloth_green", Muufl(("GreenCloth",)), "Pedestrian", "green cloth"),
    _m("cloth_red", Muufl(("RedCloth",)), "Pedestrian", "red cloth"),
    # plant-like colours on solid things (the safety scenario); no measured spectrum of them is shipped
    _m("green_paint", Pigment("chromium_oxide_green"), "Obstacle",
       "green-painted post: chromium oxide green paint (Kubelka–Munk, NIR-bright like leaves)"),
    _m("green_tarpaulin", Pigment("green_tarpaulin"), "Obstacle",
       "green PE/PVC tarpaulin: phthalocyanine pigment with carbon black (Kubelka–Munk)"),
    _m("cloth_khaki", Pigment("khaki_olive_textile"), "Pedestrian", "khaki / olive cotton, vat dyes (Kubelka–Munk)"),
])


def _muufl_on_grid(key: str) -> np.ndarray:
    """MUUFL spectra of ``key`` on :data:`WAVELENGTHS_NM`: (n_wl, n_samples)."""
    lib = load_muufl()
    if key not in lib:
        raise FileNotFoundError(f"MUUFL material {key!r} missing from the spectra folder (have {sorted(lib)})")
    wl, R = lib[key]
    idx = np.searchsorted(wl, WAVELENGTHS_NM)
    if idx.max() >= len(wl) or not np.allclose(wl[idx], WAVELENGTHS_NM):
        raise ValueError(f"MUUFL {key}: wavelengths do not cover 400–1000 nm at 1 nm")
    return R[idx]


def prosail_spectrum(params: dict[str, float]) -> np.ndarray:
    """Canopy reflectance (PROSPECT-D + 4SAIL, SDR factor) on :data:`WAVELENGTHS_NM`.

    Geometry: sun zenith 35°, view zenith 60° (a ground robot looks obliquely), relative azimuth 90°.
    """
    import prosail

    r = prosail.run_prosail(params["n"], params["cab"], params["car"], params["cbrown"], params["cw"], params["cm"],
                            params["lai"], params["lidfa"], 0.01, 35.0, 60.0, 90.0, prospect_version="D",
                            rsoil=1.0, psoil=params["psoil"])
    # prosail returns 400..2500 nm at 1 nm
    return np.asarray(r[: len(WAVELENGTHS_NM)], np.float64)


@dataclass
class SpectrumDraw:
    """One object's spectrum and where it came from (for the scene description)."""

    reflectance: np.ndarray                 # (n_wl,) float32, 0..1
    source: dict = field(default_factory=dict)


def draw_spectrum(material: str, rng: np.random.Generator) -> SpectrumDraw:
    """A real spectrum for one instance of ``material``: a MUUFL sample or a PROSAIL variant."""
    m = MATERIALS.get(material)
    if m is None:
        raise ValueError(f"unknown material {material!r}; known: {sorted(MATERIALS)}")
    src = m.source
    if isinstance(src, Muufl):
        key = src.keys[int(rng.integers(len(src.keys)))]
        R = _muufl_on_grid(key)
        j = int(rng.integers(R.shape[1]))
        refl, info = R[:, j], {"source": "muufl", "material": key, "sample": j}
    elif isinstance(src, Pigment):
        from common.pigments import pigment_spectra

        seed = int(rng.integers(2**31))
        refl = pigment_spectra(src.family, 1, seed, WAVELENGTHS_NM)[:, 0]
        info = {"source": "pigment_model", "model": "Kubelka-Munk (common.pigments)", "family": src.family, "seed": seed}
    else:
        params = {k: float(rng.uniform(*getattr(src, k))) for k in ("n", "cab", "car", "cbrown", "cw", "cm", "lai", "lidfa", "psoil")}
        refl, info = prosail_spectrum(params), {"source": "prosail", "model": "PROSPECT-D+4SAIL",
                                                 **{k: round(v, 5) for k, v in params.items()}}
    return SpectrumDraw(np.clip(refl, 0.0, 1.0).astype(np.float32), info)


def check_spectra_available() -> None:
    """Raise FileNotFoundError (with what to do) if any MUUFL material used here is missing."""
    for m in MATERIALS.values():
        if isinstance(m.source, Muufl):
            for k in m.source.keys:
                _muufl_on_grid(k)


def band_mean(reflectance: np.ndarray, band_nm: tuple[float, float] = LIDAR_BAND_NM) -> np.ndarray:
    """Mean reflectance of (…, n_wl) spectra over ``band_nm`` (default the LiDAR's 905 nm band)."""
    sel = (WAVELENGTHS_NM >= band_nm[0]) & (WAVELENGTHS_NM <= band_nm[1])
    return np.asarray(reflectance)[..., sel].mean(axis=-1)
