"""The safety-first class model (the default): open-set, Plants only where a Plants class explains the spectrum.

Calling a solid thing a plant costs far more than the reverse (the robot drives through it), so the
decision is built the other way round from a closed-set classifier:

- **features** (:func:`features`, per point, brightness-free): the spectrum's shape — the first seven
  bands divided by the sum of all bands — and what only chlorophyll produces: NDVI (790/670 nm),
  red-edge position (linear four-point interpolation over 670/710/750/790 nm, Guyot & Baret 1988),
  red-edge slope (750 vs 710 nm), red absorption depth (670 nm below the 550–750 nm continuum) and
  the flatness of the NIR plateau (830 vs 750 nm).
- **open-set test**: a Gaussian mixture fitted on the Plants classes only; ``score_P`` = the log
  density of the best-explaining component. A spectrum no Plants component explains
  (``score_P < tau_open``: the ``open_quantile`` of the Plants training points) is ¬Plants, whatever
  the ¬Plants classes say — unseen materials land there.
- **closed-set ratio**: a mixture on the ¬Plants training points (MUUFL's and the artificial
  development data's fitting part); ``llr = score_P − score_N``.
- **decision**: margin ``m = min(score_P − tau_open, llr − tau_llr)``; Plants iff ``m ≥ 0``;
  p(Plants | s) = 1 / (1 + e^−m). ``tau_llr`` is chosen on the fitting data for a **stated
  false-plant rate** (``false_plant_rate``: the share of ¬Plants fitting points let through), not
  for IoU.

The per-point evaluation is one compiled pass (numba) over blocks of points with the points in the
inner loops, so it vectorises: no (N, F) temporaries beyond one block.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from common.config import PLANTS, ClassSpec
from services.fusion.classes import spread_plants_probability

#: band centres (nm) the features are defined on: the CMS-V layout
FEATURE_BANDS_NM = (550.0, 590.0, 630.0, 670.0, 710.0, 750.0, 790.0, 830.0)
FEATURE_NAMES = ("shape550", "shape590", "shape630", "shape670", "shape710", "shape750", "shape790", "ndvi",
                 "red_edge_position", "red_edge_slope", "red_depth", "nir_flatness")
N_FEAT = len(FEATURE_NAMES)
BLOCK = 256
EPS = np.float32(1e-4)
#: fast-math without the no-NaN/no-inf assumptions: bad spectra must still be detected
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def sky_shapes(powers) -> np.ndarray:
    """(P, 8) float32 sky components (550/λ)^p at :data:`FEATURE_BANDS_NM` (radiance over a white
    reference: p = 4 a clear Rayleigh sky, p → 0 overcast); (0, 8) for no powers."""
    wl = np.asarray(FEATURE_BANDS_NM, np.float64)
    return np.ascontiguousarray([(550.0 / wl) ** float(p) for p in powers], np.float32).reshape(-1, 8)


def _sky_table(powers) -> np.ndarray:
    """(P, 17) float32 for the kernels: :func:`sky_shapes`, their reciprocals and their band sums."""
    S = sky_shapes(powers).astype(np.float64)
    return np.ascontiguousarray(np.c_[S, 1.0 / S, S.sum(axis=1)], np.float32).reshape(-1, 17)


@numba.njit(cache=True, fastmath=FASTMATH, inline="always")
def _feat_block(x, a, nb, f, ok, S, keep):
    """Features of rows a .. a+nb of x (N, 8) float32 into f (N_FEAT, BLOCK), ok (BLOCK,) as 0/1.

    With sky components ``S`` (P, 17) (:func:`_sky_table`; P = 0: none), each spectrum first loses the
    most sky it can hold: per p, c_p = (1 − keep)·min_b x_b / S_pb (the plant part keeps at least
    ``keep`` of every band, so it stays non-negative), and the p removing the most (c_p·Σ_b S_pb)
    is subtracted."""
    P = S.shape[0]
    for i in range(nb):
        b0, b1, b2, b3 = x[a + i, 0], x[a + i, 1], x[a + i, 2], x[a + i, 3]
        b4, b5, b6, b7 = x[a + i, 4], x[a + i, 5], x[a + i, 6], x[a + i, 7]
        if P > 0:
            best_e = np.float32(0.0)
            bq = -1
            bc = np.float32(0.0)
            for q in range(P):  # S[q, 8:16] = 1 / S[q, :8], S[q, 16] = Σ_b S[q, b] (:func:`_sky_table`)
                mn = min(b0 * S[q, 8], b1 * S[q, 9], b2 * S[q, 10], b3 * S[q, 11],
                         b4 * S[q, 12], b5 * S[q, 13], b6 * S[q, 14], b7 * S[q, 15])
                c = (np.float32(1.0) - keep) * mn
                e = c * S[q, 16]
                if e > best_e:  # False for NaN: such a spectrum is left as it is
                    best_e, bq, bc = e, q, c
            if bq >= 0:
                b0 -= bc * S[bq, 0]
                b1 -= bc * S[bq, 1]
                b2 -= bc * S[bq, 2]
                b3 -= bc * S[bq, 3]
                b4 -= bc * S[bq, 4]
                b5 -= bc * S[bq, 5]
                b6 -= bc * S[bq, 6]
                b7 -= bc * S[bq, 7]
        s = b0 + b1 + b2 + b3 + b4 + b5 + b6 + b7
        good = (s > 8 * EPS) and (s < np.float32(1e30))  # False for NaN too
        inv = np.float32(1.0) / max(s, EPS)
        f[0, i] = b0 * inv
        f[1, i] = b1 * inv
        f[2, i] = b2 * inv
        f[3, i] = b3 * inv
        f[4, i] = b4 * inv
        f[5, i] = b5 * inv
        f[6, i] = b6 * inv
        r3, r4, r5, r6 = max(b3, EPS), max(b4, EPS), max(b5, EPS), max(b6, EPS)
        f[7, i] = (r6 - r3) / (r6 + r3)
        d = r5 - r4
        d = d if abs(d) > EPS else EPS
        rep = np.float32(0.5) * (r3 + r6) - r4
        rep = rep / d
        f[8, i] = min(max(rep, np.float32(-1.5)), np.float32(2.0))
        f[9, i] = (r5 - r4) / (r5 + r4)
        cont = max(b0 + np.float32(0.6) * (b5 - b0), EPS)
        f[10, i] = min(max(np.float32(1.0) - r3 / cont, np.float32(-2.0)), np.float32(1.0))
        r7 = max(b7, EPS)
        f[11, i] = (r7 - r5) / (r7 + r5)
        ok[i] = np.float32(1.0) if good else np.float32(0.0)


@numba.njit(cache=True, fastmath=FASTMATH)
def _features(x, S, keep):
    n = x.shape[0]
    out = np.empty((n, N_FEAT), np.float32)
    ok = np.empty(n, np.bool_)
    f = np.empty((N_FEAT, BLOCK), np.float32)
    g = np.empty(BLOCK, np.float32)
    for a in range(0, n, BLOCK):
        nb = min(BLOCK, n - a)
        _feat_block(x, a, nb, f, g, S, keep)
        for i in range(nb):
            for j in range(N_FEAT):
                out[a + i, j] = f[j, i]
            ok[a + i] = g[i] > 0
    return out, ok


@numba.njit(cache=True, fastmath=FASTMATH)
def _best_score(f, nb, mu, L, const, start, stop, best, y, d, t):
    """best[i] = max over components k in [start, stop) of const_k − ½‖L_k (f_i − μ_k)‖² (L_k upper
    triangular); the loops over the block's points are innermost so they vectorise."""
    for i in range(nb):
        best[i] = np.float32(-1e30)
    for k in range(start, stop):
        for c in range(N_FEAT):
            m = mu[k, c]
            for i in range(nb):
                d[c, i] = f[c, i] - m
        for i in range(nb):
            y[i] = np.float32(0.0)
        for r in range(N_FEAT):
            for i in range(nb):
                t[i] = np.float32(0.0)
            for c in range(r, N_FEAT):
                w = L[k, r, c]
                for i in range(nb):
                    t[i] += w * d[c, i]
            for i in range(nb):
                y[i] += t[i] * t[i]
        ck = const[k]
        for i in range(nb):
            best[i] = max(best[i], ck - np.float32(0.5) * y[i])


@numba.njit(cache=True, fastmath=FASTMATH)
def _logit(f, nb, fmean, fscale, W1, b1, w2, c0, out, z, h):
    """out[i] = w2 · relu(W1ᵀ z_i + b1) + c0 with z = (f_i − mean) / scale: a one-hidden-layer network."""
    for r in range(N_FEAT):
        m, s = fmean[r], np.float32(1.0) / fscale[r]
        for i in range(nb):
            z[r, i] = (f[r, i] - m) * s
    for i in range(nb):
        out[i] = c0
    for u in range(W1.shape[1]):
        bu = b1[u]
        for i in range(nb):
            h[i] = bu
        for r in range(N_FEAT):
            w = W1[r, u]
            for i in range(nb):
                h[i] += w * z[r, i]
        wu = w2[u]
        for i in range(nb):
            out[i] += wu * max(h[i], np.float32(0.0))


@numba.njit(cache=True, fastmath=FASTMATH)
def _margins_range(x, lo, hi, S, keep, mu, L, const, fmean, fscale, W1, b1, w2, c0, tau_open, tau_lr, out_m, out_sp,
                   out_lr):
    K = mu.shape[0]
    f = np.empty((N_FEAT, BLOCK), np.float32)
    ok = np.empty(BLOCK, np.float32)
    sp = np.empty(BLOCK, np.float32)
    lr = np.empty(BLOCK, np.float32)
    y = np.empty(BLOCK, np.float32)
    t = np.empty(BLOCK, np.float32)
    d = np.empty((N_FEAT, BLOCK), np.float32)
    for a in range(lo, hi, BLOCK):
        nb = min(BLOCK, hi - a)
        _feat_block(x, a, nb, f, ok, S, keep)
        _best_score(f, nb, mu, L, const, 0, K, sp, y, d, t)
        _logit(f, nb, fmean, fscale, W1, b1, w2, c0, lr, d, t)
        for i in range(nb):
            m = min(sp[i] - tau_open, lr[i] - tau_lr)
            out_m[a + i] = m if ok[i] > 0 else np.float32(np.nan)
            out_sp[a + i] = sp[i]
            out_lr[a + i] = lr[i]


@numba.njit(cache=True, fastmath=FASTMATH, parallel=True, nogil=True)
def _margins(x, n_chunks, S, keep, mu, L, const, fmean, fscale, W1, b1, w2, c0, tau_open, tau_lr, out_m, out_sp, out_lr):
    """:func:`_margins_range` over ``n_chunks`` contiguous chunks of whole blocks, one per thread."""
    n = x.shape[0]
    per = ((n + n_chunks - 1) // n_chunks + BLOCK - 1) // BLOCK * BLOCK
    for c in numba.prange(n_chunks):
        lo = c * per
        hi = min(n, lo + per)
        if lo < hi:
            _margins_range(x, lo, hi, S, keep, mu, L, const, fmean, fscale, W1, b1, w2, c0, tau_open, tau_lr,
                           out_m, out_sp, out_lr)


def features(spectra: np.ndarray, sky_powers=(), sky_keep: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8) band reflectance at :data:`FEATURE_BANDS_NM` → (N, 12) float32 features, ok (N,); with
    ``sky_powers``, of the spectra with their sky part removed (:func:`_feat_block`)."""
    x = np.ascontiguousarray(spectra, np.float32)
    if x.ndim != 2 or x.shape[1] != 8:
        raise ValueError(f"safety features need (N, 8) spectra at {FEATURE_BANDS_NM} nm, got {x.shape}")
    return _features(x, _sky_table(sky_powers), np.float32(sky_keep))


@dataclass
class SafetyModel:
    """Open-set Plants model (module doc): a Plants mixture (mu, L, const) and a one-hidden-layer logistic
    discriminant (fmean, fscale, W, b, c0) on :func:`features`."""

    mu: np.ndarray          # (K, F) float32 Plants component means
    L: np.ndarray           # (K, F, F) float32 upper-triangular, Σ_k⁻¹ = L_kᵀ L_k
    const: np.ndarray       # (K,) log w_k − ½ log det Σ_k
    fmean: np.ndarray       # (F,) standardisation of the discriminant's features
    fscale: np.ndarray      # (F,)
    W1: np.ndarray          # (F, H) hidden-layer weights of the discriminant
    b1: np.ndarray          # (H,)
    w2: np.ndarray          # (H,) output weights
    c0: float
    tau_open: float
    tau_lr: float
    wavelengths_nm: np.ndarray = field(default_factory=lambda: np.asarray(FEATURE_BANDS_NM))
    provenance: dict = field(default_factory=dict)
    name: str = "safety_open_set"
    #: sky unmixing before the features (:func:`_feat_block`): powers p of (550/λ)^p; () = none
    sky_powers: tuple = ()
    sky_keep: float = 0.3

    def check_bands(self, wavelengths_nm: np.ndarray, tol_nm: float = 5.0) -> None:
        wl = np.asarray(wavelengths_nm, np.float64)
        if wl.shape != self.wavelengths_nm.shape or np.max(np.abs(wl - self.wavelengths_nm)) > tol_nm:
            raise ValueError(f"safety model needs bands {np.round(self.wavelengths_nm).tolist()} nm, data has "
                             f"{np.round(wl).tolist()} nm: resample (LabelledSet.to_bands) or refit")

    def margins(self, spectra: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(margin m, score_P, discriminant logit) per point, float32; m is NaN where the spectrum gives no answer."""
        x = np.ascontiguousarray(spectra, np.float32)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"safety model needs (N, 8) spectra, got {x.shape}")
        n = x.shape[0]
        m, sp, lr = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
        chunks = 1 if n < 65536 else numba.get_num_threads()
        _margins(x, chunks, _sky_table(self.sky_powers), np.float32(self.sky_keep), self.mu, self.L, self.const,
                 self.fmean, self.fscale, self.W1, self.b1, self.w2, np.float32(self.c0),
                 np.float32(self.tau_open), np.float32(self.tau_lr), m, sp, lr)
        return m, sp, lr

    def plants(self, spectra: np.ndarray, wavelengths_nm: np.ndarray) -> np.ndarray:
        """(N,) bool: Plants (m ≥ 0; no answer: not Plants)."""
        self.check_bands(wavelengths_nm)
        return self.margins(spectra)[0] >= 0

    def p_plants(self, spectra: np.ndarray, wavelengths_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p(Plants | s) = 1 / (1 + e^−m) (N,) float32 and ok (N,)."""
        self.check_bands(wavelengths_nm)
        m = self.margins(spectra)[0]
        ok = np.isfinite(m)
        p = np.zeros(m.size, np.float32)
        p[ok] = 1.0 / (1.0 + np.exp(-np.clip(m[ok], -50, 50)))
        return p, ok

    def predict_classes(self, spectra: np.ndarray, wavelengths_nm: np.ndarray,
                        classes: list[ClassSpec]) -> tuple[np.ndarray, np.ndarray]:
        """p(c | s) (N, C): p(Plants) shared evenly by the Plants classes, the rest by the ¬Plants ones."""
        p, ok = self.p_plants(spectra, wavelengths_nm)
        prob = spread_plants_probability(p, classes)
        prob[~ok] = 0.0
        return prob, ok

    # -- fitting
    @classmethod
    def fit(cls, spectra: np.ndarray, is_plants: np.ndarray, wavelengths_nm: np.ndarray, k_plants: int = 3,
            open_quantile: float = 0.003, false_plant_rate: float = 0.01, other_weight: float = 1.0,
            l2: float = 1e-4, hidden: int = 16, maxiter: int = 300, max_train: int = 40000, shrinkage: float = 0.05, floor: float = 1e-4, seed: int = 0,
            mixed: np.ndarray | None = None, provenance: dict | None = None, sky_powers=(),
            sky_keep: float = 0.3) -> SafetyModel:
        """Fit on camera-band spectra (N, 8) with Plants truth ``is_plants``: ``k_plants`` k-means Gaussian
        components on the Plants points (covariances shrunk to their diagonal and floored) with
        ``tau_open`` = their ``open_quantile`` of score_P; a one-hidden-layer (ReLU) logistic discriminant Plants vs
        ¬Plants (¬Plants points weighted ``other_weight``: the asymmetric cost; L2 ``l2``); ``tau_lr``
        so that at most ``false_plant_rate`` of the pure ¬Plants points (not ``mixed``: a boundary pixel
        half plant is no solid thing) pass both tests. ``sky_powers``: the features are those of the spectra
        with their sky part removed (:func:`_feat_block`), in the fit and whenever the model is used."""
        from scipy.cluster.vq import kmeans2
        from scipy.optimize import minimize

        wl = np.asarray(wavelengths_nm, np.float64)
        if wl.shape != (8,) or np.max(np.abs(wl - np.asarray(FEATURE_BANDS_NM))) > 5.0:
            raise ValueError(f"safety model is defined on bands {FEATURE_BANDS_NM} nm, data has {wl.round().tolist()}")
        sky_powers = tuple(float(p) for p in sky_powers)
        feats, ok = features(spectra, sky_powers, sky_keep)
        is_p = np.asarray(is_plants, bool)
        pure = np.ones(len(is_p), bool) if mixed is None else ~np.asarray(mixed, bool)
        if (is_p & ok).sum() < 8 * N_FEAT or (~is_p & ok).sum() < 8 * N_FEAT:
            raise ValueError(f"too few points to fit: {(is_p & ok).sum()} Plants, {(~is_p & ok).sum()} ¬Plants")
        rng = np.random.default_rng(seed)
        z = feats[is_p & ok].astype(np.float64)
        zs = (z - z.mean(axis=0)) / (z.std(axis=0) + 1e-9)
        _, lab = kmeans2(zs, k_plants, minit="++", seed=int(rng.integers(1 << 31)))
        mus, Ls, consts = [], [], []
        for j in range(k_plants):
            p = z[lab == j]
            if len(p) < 4 * N_FEAT:
                continue
            cov = np.cov(p, rowvar=False)
            cov = (1 - shrinkage) * cov + shrinkage * np.diag(np.diag(cov)) + floor * np.eye(N_FEAT)
            C = np.linalg.cholesky(np.linalg.inv(cov))  # Σ⁻¹ = C Cᵀ, C lower → L = Cᵀ (upper)
            mus.append(p.mean(axis=0))
            Ls.append(C.T)
            consts.append(math.log(len(p) / len(z)) - 0.5 * np.linalg.slogdet(cov)[1])
        # the discriminant: one hidden ReLU layer, logistic loss, L-BFGS on standardised features
        sub = np.flatnonzero(ok)
        if sub.size > max_train:  # the discriminant learns from a fixed random subset (fit time)
            sub = np.sort(rng.choice(sub, max_train, replace=False))
        X = feats[sub].astype(np.float64)
        fmean, fscale = X.mean(axis=0), X.std(axis=0) + 1e-9
        Z = (X - fmean) / fscale
        yv = is_p[sub].astype(np.float64)
        sw = np.where(yv > 0, 1.0, other_weight)
        sw /= sw.sum()
        F, H = N_FEAT, hidden
        sizes = (F * H, H, H, 1)

        def unpack(w):
            a = np.cumsum((0,) + sizes)
            return w[a[0]:a[1]].reshape(F, H), w[a[1]:a[2]], w[a[2]:a[3]], w[a[3]]

        def loss(w):
            W1, b1, w2, c = unpack(w)
            pre = Z @ W1 + b1
            hid = np.maximum(pre, 0.0)
            t = hid @ w2 + c
            val = np.sum(sw * (np.logaddexp(0.0, t) - yv * t)) + 0.5 * l2 * (np.sum(W1 ** 2) + np.sum(w2 ** 2))
            gt = sw * (1.0 / (1.0 + np.exp(-t)) - yv)
            gw2 = hid.T @ gt + l2 * w2
            gh = np.outer(gt, w2) * (pre > 0)
            gW1 = Z.T @ gh + l2 * W1
            return val, np.concatenate([gW1.ravel(), gh.sum(axis=0), gw2, [gt.sum()]])
        w0 = np.concatenate([rng.normal(0, 1.0 / math.sqrt(F), F * H), np.zeros(H), rng.normal(0, 1.0 / math.sqrt(H), H), [0.0]])
        res = minimize(loss, w0, jac=True, method="L-BFGS-B", options={"maxiter": maxiter})
        W1, b1, w2, c = unpack(res.x)
        model = cls(np.asarray(mus, np.float32), np.ascontiguousarray(np.asarray(Ls, np.float32)),
                    np.asarray(consts, np.float32), fmean.astype(np.float32), fscale.astype(np.float32),
                    np.ascontiguousarray(W1, np.float32), b1.astype(np.float32), w2.astype(np.float32), float(c),
                    0.0, 0.0, provenance=dict(provenance or {}), sky_powers=sky_powers, sky_keep=float(sky_keep))
        _, sp, lr = model.margins(spectra)
        model.tau_open = float(np.quantile(sp[is_p & ok], open_quantile))
        neg = ~is_p & ok & pure
        passed = lr[neg & (sp >= model.tau_open)]
        allowed = int(math.floor(false_plant_rate * neg.sum()))
        # the smallest tau_lr with at most `allowed` pure ¬Plants points passing both tests
        # (just above the (allowed+1)-th largest logit: a point passes when logit ≥ tau_lr, in float32)
        model.tau_lr = (float(np.nextafter(np.float32(np.sort(passed)[passed.size - allowed - 1]), np.float32(np.inf)))
                        if passed.size > allowed else -50.0)
        model.provenance.update({"open_quantile": open_quantile, "false_plant_rate": false_plant_rate,
                                 "other_weight": other_weight, "l2": l2, "hidden": hidden, "k_plants": k_plants, "shrinkage": shrinkage,
                                 "n_plants_points": int((is_p & ok).sum()), "n_other_points": int((~is_p & ok).sum()),
                                 "optimizer": str(res.message), "sky_powers": list(sky_powers), "sky_keep": sky_keep})
        return model

    # -- TOML
    def save(self, path: str | Path) -> None:
        import tomli_w

        def fl(a):
            return [float(x) for x in np.asarray(a, np.float64).reshape(-1)]
        d = {"model": {"kind": self.name, "version": 2 if self.sky_powers else 1, "features": list(FEATURE_NAMES),
                       "wavelengths_nm": fl(self.wavelengths_nm), "tau_open": float(self.tau_open),
                       "tau_lr": float(self.tau_lr),
                       **({"sky_powers": [float(p) for p in self.sky_powers], "sky_keep": float(self.sky_keep)}
                          if self.sky_powers else {})},
             "discriminant": {"feature_mean": fl(self.fmean), "feature_scale": fl(self.fscale),
                              "W1": [fl(r) for r in self.W1], "b1": fl(self.b1), "w2": fl(self.w2),
                              "c0": float(self.c0)},
             "provenance": _plain(self.provenance),
             "component": [{"const": float(self.const[k]), "mean": fl(self.mu[k]), "L": [fl(r) for r in self.L[k]]}
                           for k in range(len(self.mu))]}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text("# tta safety-first open-set Plants model, written by `tta fit-classes --kind safety`\n"
                              + tomli_w.dumps(d))

    @classmethod
    def load(cls, path: str | Path) -> SafetyModel:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"safety model {p} does not exist (make one with tta fit-classes --kind safety)")
        d = tomllib.loads(p.read_text())
        try:
            m, q = d["model"], d["discriminant"]
            if m.get("kind") != "safety_open_set":
                raise ValueError(f"{p}: model kind {m.get('kind')!r} is not safety_open_set")
            if int(m.get("version", 1)) > 2:
                raise ValueError(f"{p}: safety model version {m['version']} is newer than this code reads (2)")
            if list(m["features"]) != list(FEATURE_NAMES):
                raise ValueError(f"{p}: features {m['features']} differ from this version's {list(FEATURE_NAMES)}")
            comps = d["component"]
            mu = np.asarray([c["mean"] for c in comps], np.float32)
            L = np.ascontiguousarray(np.asarray([c["L"] for c in comps], np.float32))
            W1 = np.ascontiguousarray(np.asarray(q["W1"], np.float32))
            b1, w2 = np.asarray(q["b1"], np.float32), np.asarray(q["w2"], np.float32)
            if (mu.ndim != 2 or mu.shape[1] != N_FEAT or L.shape[1:] != (N_FEAT, N_FEAT) or W1.ndim != 2
                    or W1.shape[0] != N_FEAT or b1.shape != (W1.shape[1],) or w2.shape != (W1.shape[1],)):
                raise ValueError(f"{p}: components or discriminant do not have {N_FEAT} features")
            return cls(mu, L, np.asarray([c["const"] for c in comps], np.float32),
                       np.asarray(q["feature_mean"], np.float32), np.asarray(q["feature_scale"], np.float32), W1,
                       b1, w2, float(q["c0"]), float(m["tau_open"]), float(m["tau_lr"]),
                       np.asarray(m["wavelengths_nm"], np.float64), dict(d.get("provenance", {})),
                       sky_powers=tuple(float(v) for v in m.get("sky_powers", ())),
                       sky_keep=float(m.get("sky_keep", 0.3)))
        except KeyError as e:
            raise ValueError(f"{p}: missing key {e} in safety model") from None


def _plain(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if v is None:
            continue
        out[k] = _plain(v) if isinstance(v, dict) else (v.item() if isinstance(v, np.generic) else v)
    return out


def plants_classes(classes: list[ClassSpec]) -> list[str]:
    return [c.name for c in classes if c.macro == PLANTS]
