"""A physical model of green and khaki colorants: Kubelka–Munk reflectances of paints, dyes and pigmented
plastics (things that must never be taken for a plant).

R∞ = 1 + q − √(q² + 2q), q = K/S: scattering S(λ) = s·(λ/600)^−p, absorption K(λ) a flat part (binder,
carbon black) plus Gaussian absorption bands where each pigment has them and an optional blue/yellow
edge (:data:`FAMILIES`). Each family's parameters are uniform ranges, drawn per spectrum from a seed.

Pure numpy, no data file; used by the fusion service's safety set (``services/fusion/artificial.py``:
fitted and held-out draws) and by the simulator's painted / dyed materials (``replay/sim/materials.py``).
The bands were chosen for 450–900 nm (:data:`PIGMENT_WL`); on a wider grid the same formula is
evaluated (no band lies outside it, so the ends follow the scattering and flat absorption).
"""
from __future__ import annotations

import numpy as np

#: the wavelengths the families were designed on, nm
PIGMENT_WL = np.arange(450.0, 901.0, 1.0)

#: Kubelka–Munk colorant families: class, scattering S(λ) = s·(λ/600)^−p, flat absorption k0 (binder,
#: carbon black), absorption bands (centre nm, width σ nm, strength) and an optional blue/yellow edge
#: K += e·exp(−(λ − 450)/L); each parameter a (low, high) range drawn uniformly per spectrum.
FAMILIES: dict[str, dict] = {
    # Cr2O3 (PG17): ligand-field bands near 600 nm (and 450); NIR-bright
    "chromium_oxide_green": {"cls": "Obstacle", "s": (0.8, 1.5), "p": (0.5, 1.5), "k0": (0.005, 0.05),
                             "bands": [((592, 612), (35, 50), (1.5, 6.0))], "edge": ((0.5, 3.0), (25, 50))},
    # phthalocyanine green (PG7/PG36): Q band 620–720 nm, transparent in the NIR
    "phthalo_green": {"cls": "Obstacle", "s": (0.5, 1.5), "p": (0.5, 2.0), "k0": (0.005, 0.08),
                      "bands": [((625, 645), (20, 35), (2.0, 10.0)), ((690, 715), (15, 30), (1.0, 6.0))],
                      "edge": ((0.5, 4.0), (20, 40))},
    # cotton dyed with a blue + a yellow reactive dye: blue dye band 580–670, NIR transparent
    "green_dyed_cotton": {"cls": "Pedestrian", "s": (1.5, 3.0), "p": (0.2, 1.0), "k0": (0.002, 0.03),
                          "bands": [((590, 640), (30, 55), (1.0, 8.0))], "edge": ((1.0, 8.0), (20, 45))},
    # PE/PVC tarpaulin, phthalo pigment with carbon black: low, flat NIR
    "green_tarpaulin": {"cls": "Obstacle", "s": (0.6, 1.2), "p": (0.5, 1.5), "k0": (0.1, 0.8),
                        "bands": [((625, 645), (20, 35), (1.0, 6.0)), ((690, 715), (15, 30), (0.5, 3.0))],
                        "edge": ((0.5, 3.0), (20, 40))},
    # held out: khaki/olive textile (vat dyes: absorption falling with wavelength, weak red band)
    "khaki_olive_textile": {"cls": "Pedestrian", "s": (1.2, 2.5), "p": (0.3, 1.2), "k0": (0.01, 0.08),
                            "bands": [((600, 660), (40, 70), (0.2, 1.5))], "edge": ((1.0, 5.0), (60, 140))},
    # held out: camouflage paint matched to vegetation in the NIR (Cr2O3 + an absorber near 650–680)
    "ir_camouflage_paint": {"cls": "Obstacle", "s": (0.8, 1.5), "p": (0.5, 1.5), "k0": (0.01, 0.06),
                            "bands": [((595, 612), (35, 50), (1.0, 4.0)), ((650, 680), (15, 30), (0.5, 3.0))],
                            "edge": ((1.0, 4.0), (25, 60))},
    # held out: artificial turf (PE with phthalo green + yellow, pigment in a translucent polymer)
    "artificial_turf": {"cls": "Obstacle", "s": (0.3, 0.8), "p": (0.0, 1.0), "k0": (0.01, 0.15),
                        "bands": [((620, 650), (18, 35), (1.5, 8.0)), ((695, 715), (12, 25), (0.5, 4.0))],
                        "edge": ((2.0, 8.0), (25, 50))},
}


def pigment_spectra(family: str, n: int, seed: int, wavelengths_nm: np.ndarray | None = None) -> np.ndarray:
    """(n_wl, n) Kubelka–Munk reflectances of a :data:`FAMILIES` family on ``wavelengths_nm`` (default
    :data:`PIGMENT_WL`). The parameters drawn for (family, n, seed) do not depend on the wavelengths."""
    f = FAMILIES[family]
    rng = np.random.default_rng(seed + 7919 * list(FAMILIES).index(family))
    lam = np.asarray(PIGMENT_WL if wavelengths_nm is None else wavelengths_nm, np.float64)[:, None]

    def u(r):
        return rng.uniform(r[0], r[1], n)[None, :]
    S = u(f["s"]) * (lam / 600.0) ** (-u(f["p"]))
    K = np.broadcast_to(u(f["k0"]), (lam.size, n)).copy()
    for c, w, a in f["bands"]:
        K += u(a) * np.exp(-0.5 * ((lam - u(c)) / u(w)) ** 2)
    if f.get("edge"):
        e, L = f["edge"]
        K += u(e) * np.exp(-(lam - 450.0) / u(L))
    q = K / S
    return 1.0 + q - np.sqrt(q * q + 2.0 * q)
