"""Fruit sizes that hold on noisy clouds: noise model, per-fruit uncertainty, merged fruit, shrinkage,
yield intervals and size classes (used by the `count` stage, :mod:`orchard_yield.stages.count`).

1. Noise: one scale σ per workspace, the robust spread (lower quartile of |residual| / 0.3186, corrected
   for the 4 fitted parameters) of the apple points about their own fitted spheres (:func:`estimate_noise`);
   each fruit then pools it with its own residuals (:func:`fruit_sigma`). Squared residuals against the
   angle to each cap's axis split σ into isotropic and axial (line-of-sight) parts (:class:`Noise`);
   a seeded parametric bootstrap (:func:`_debias`; line of sight: σ ≥ 2 mm, along each cap's axis;
   isotropic: the axial part ≥ 2 mm) removes part of the bias such noise gives a one-sided cap's fit.
2. Per fruit (:func:`size_fruit`): RANSAC start, a sphere fitted under that noise with no diameter prior —
   ``noise_model`` "line_of_sight" (default; :func:`orchard_yield.geometry.spherefit.fit_sphere_los`: noise along the
   rays is radial on a seen cap, no σ²/r correction) or "isotropic" (:func:`~orchard_yield.geometry.spherefit.
   fit_sphere_noisy`, the exact non-central-χ likelihood), the cap's
   angular extent, and the diameter's standard deviation from the likelihood's curvature. A fruit is
   *sized* only when the fit is plausible (within 0.5 × min … 1.5 × max of the diameter range), its cap
   is at least ``min_cap_deg`` and its diameter's sd (measured as a curvature: scaled by (d_mid/d)²
   below the range's middle, so that a collapsed small sphere is not "precise") is at most
   ``max_diameter_sd``; else its diameter is NaN with a ``size_reason``. Never a clamped bound.
3. Merged fruit: an instance wider than ``merge_extent`` × the range's middle diameter is split by
   k-means into k = 2…``max_merged`` parts, each fitted; the k with the lowest BIC (sum of the
   points' likelihoods under their best sphere + 4k·log n) wins (``fruit_count_k``).
4. Oversized fits (:func:`oversized`): touching apples that segment as one instance, or an apple smeared
   with leaf points, fit as one sphere bigger than the fruit, and nothing smaller stands against them: the
   error is one-sided. With ``oversized`` on and at least ``OVERSIZED_MIN`` sized parts, a two-component
   mixture (the block's sizes, normal; anything from its mean up to the plausibility bound, uniform) gives
   each measurement's chance of being a fruit's size; below one half it is unsized (``size_reason``
   "oversized") and takes its tree's distribution, unless most of its tree's sizes are (a tree of larger
   fruit). On clean blocks the uniform part gets no weight.
5. Shrinkage (:func:`shrink`): empirical Bayes with three levels, block → tree → fruit. The block's
   mean and true-size spread τ² (Paule–Mandel), split into between-tree ω² and within-tree τw² by
   moments; each tree's mean is the precision-weighted mix of the block mean and its fruits (each
   weighted by 1/(τw² + sd²)); each fruit's posterior mixes its tree's and its own measurement;
   unsized fruits take their tree's distribution.
6. Yield (:func:`yield_draws`): Monte-Carlo draws (fixed seed) of block mean → tree means → fruit
   diameters give kg per tree (and by summing, per row and block) with 95 % intervals; a count
   calibration factor's interval multiplies in as a log-normal.
7. Size classes (:func:`size_class_table`): expected fruits per diameter bin from each fruit's
   posterior (unsized fruit spread by their tree's distribution), plus the measured ones."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orchard_yield.geometry.spherefit import MIN_POINTS, fit_sphere, fit_sphere_los, fit_sphere_noisy

YIELD_DRAWS = 400  # Monte-Carlo draws for the kg intervals
NOISE_FLOOR = 0.0005  # m, below this the scanner's noise is not resolved by ~1000 residuals anyway
BOOTSTRAP_MIN_AXIAL = 0.002  # m, below this axial noise the bias it causes (< 0.1 mm) is not worth 8 refits
NOISE_CEILING = 0.05  # m, noisier than this no apple is measurable; the estimate stops here
FEW_SIZED = 20  # fewer sized fruit than this (or under 20 % of them): the summary warns
OVERSIZED_MIN = 15  # sized parts below this: too few to tell the block's sizes from oversized fits
OVERSIZED_WIDTH = 50.0  # mm, the oversized fits' uniform density is at most 1 / this
_TAU_W_FLOOR = 1.0  # mm, within-tree spread floor (the shrinkage never trusts a tree to be uniform)
_OMEGA_FLOOR = 0.5  # mm, between-tree spread floor


@dataclass
class FruitSize:
    """Sizing of one apple instance (``k`` fruit when merged). Lengths in metres; NaN when not sized."""

    center: np.ndarray
    k: int
    sized: bool
    reason: str  # "" when sized, else why not (too_few_points, small_cap, uncertain, implausible, fit_failed, oversized)
    diameter: float  # mean of the sized parts
    diameter_sd: float
    cap_deg: float
    rms: float
    sigma: float  # noise scale used for this fruit
    parts_d: list[float] = field(default_factory=list)  # per part (k entries, NaN where not sized)
    parts_sd: list[float] = field(default_factory=list)
    oversized_parts: int = 0  # parts whose fit :func:`oversized` set aside (their parts_d are NaN)


# ============================================================================ noise
def _robust_residuals(p: np.ndarray, sigma: float, seed: int, opts) -> tuple[np.ndarray, np.ndarray]:
    """(residuals corrected for the 4 fitted parameters, cos of each point's direction to the cap axis)."""
    init = _ransac_init(p, sigma, opts, seed)
    f = fit_sphere_noisy(p, sigma, init=init, radius_range=_radius_range(opts), trim=4.0)
    if not (f.ok and 0.5 * opts.min_diameter <= 2 * f.radius <= 1.5 * opts.max_diameter):
        return np.zeros(0), np.zeros(0)  # not a fruit-sized sphere: its residuals say nothing about the noise
    v = p - f.center
    dist = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
    u = v / dist[:, None]
    ax = u.mean(axis=0)
    cos = u @ (ax / max(np.linalg.norm(ax), 1e-12))
    return (dist - f.radius) * math.sqrt(len(p) / (len(p) - 4)), cos


@dataclass(frozen=True)
class Noise:
    """The cloud's noise: ``sigma`` (m) the robust radial spread about fitted spheres; of it, ``iso`` (m) is
    isotropic and ``axial`` (m) along each fruit's cap axis (range noise of a one-sided view: it stretches a
    cap along the view and biases its fit; the parametric bootstrap in :func:`_fit_part` removes that)."""

    sigma: float
    iso: float
    axial: float


def estimate_noise(groups: list[np.ndarray], opts, max_fruits: int = 300) -> Noise:
    """Noise of a cloud from the spread of its apple points about their own fitted spheres.

    Uses fruits with ≥ 15 points (the ``max_fruits`` largest, for speed), two rounds (σ enters the fit):
    σ = lower quartile of |residual| / 0.3186 (robust to leaf points and merged fruit); then squared residuals
    (within 4σ) regressed on cos² of the angle to the cap axis split it into isotropic and axial parts.
    ``opts.noise`` set → that σ, isotropic."""
    if getattr(opts, "noise", None):
        return Noise(float(opts.noise), float(opts.noise), 0.0)
    big = sorted((g for g in groups if len(g) >= 15), key=len, reverse=True)[:max_fruits]
    if not big:
        s = max(opts.fit_tolerance / 2, NOISE_FLOOR)
        return Noise(s, s, 0.0)
    sigma = max(opts.fit_tolerance, NOISE_FLOOR)
    res, cos = np.zeros(0), np.zeros(0)
    for rnd in range(2):
        rc = [_robust_residuals(g, sigma, opts.seed + i, opts) for i, g in enumerate(big)]
        res = np.concatenate([r for r, _ in rc])
        cos = np.concatenate([c for _, c in rc])
        if not len(res):
            if rnd == 0:  # no instance fits a fruit-sized sphere: too noisy to measure
                return Noise(NOISE_CEILING, NOISE_CEILING, 0.0)
            break
        # the lower quartile of |residual| (0.3186 σ for Gaussian noise): stray leaf points only add large ones
        sigma = min(max(float(np.percentile(np.abs(res), 25)) / 0.3186, NOISE_FLOOR), NOISE_CEILING)
    keep = np.abs(res) < 4 * sigma
    if keep.sum() < 20:
        return Noise(sigma, sigma, 0.0)
    a = np.column_stack([np.ones(int(keep.sum())), cos[keep] ** 2])
    (i2, a2), *_ = np.linalg.lstsq(a, res[keep] ** 2, rcond=None)
    if a2 <= 0:
        return Noise(sigma, sigma, 0.0)
    i2 = max(i2, 0.0)
    scale = sigma**2 / max(i2 + a2 * float(np.mean(cos[keep] ** 2)), 1e-30)  # keep σ the robust scale
    return Noise(sigma, math.sqrt(i2 * scale), math.sqrt(a2 * scale))


def fruit_sigma(sigma_ws: float, rms: float, n: int, prior_dof: float = 10.0) -> float:
    """The fruit's noise: the workspace σ (worth ``prior_dof`` residuals) pooled with its own residuals."""
    dof = max(n - 4, 0)
    if not np.isfinite(rms) or dof == 0:
        return sigma_ws
    s2 = rms * rms * n / max(dof, 1)
    return float(math.sqrt((prior_dof * sigma_ws**2 + dof * s2) / (prior_dof + dof)))


# ============================================================================ one fruit
def _radius_range(opts) -> tuple[float, float]:
    return 0.2 * opts.min_diameter / 2, 2.0 * opts.max_diameter / 2


def _ransac_init(p: np.ndarray, sigma: float, opts, seed: int) -> tuple[np.ndarray, float] | None:
    """RANSAC start (:func:`fit_sphere` with the noise-inflated tolerance); its prior only guides the start."""
    f = fit_sphere(p, opts.min_diameter, opts.max_diameter, max(opts.fit_tolerance, 2.5 * sigma), seed=seed,
                   prior_weight=0.0)  # fmt: skip
    if not (np.all(np.isfinite(f.center)) and np.isfinite(f.radius)):
        return None
    return f.center, f.radius


def _sd_as_curvature(d: float, sd: float, opts) -> float:
    """The diameter's sd judged as a curvature: a small sphere's sd is scaled up by (d_mid/d)²."""
    mid = (opts.min_diameter + opts.max_diameter) / 2
    return sd * max(1.0, (mid / d) ** 2)


def _fit_part(p: np.ndarray, noise: Noise, opts, seed: int) -> tuple[object, float, str, float]:
    """(NoisyFit, σ used, reason or "", effective diameter sd) of one fruit's points."""
    lo, hi = 0.5 * opts.min_diameter, 1.5 * opts.max_diameter
    sigma_ws = noise.sigma
    init = _ransac_init(p, sigma_ws, opts, seed)
    f = fit_sphere_noisy(p, sigma_ws, init=init, radius_range=_radius_range(opts))
    sigma = sigma_ws
    if np.isfinite(f.radius):
        sigma = fruit_sigma(sigma_ws, f.rms, f.used)
        if opts.noise_model == "line_of_sight":  # the likelihood's σ²/r correction would over-correct
            f = fit_sphere_los(p, sigma, init=(f.center, f.radius), sigma_t=0.0, radius_range=_radius_range(opts))
        elif abs(sigma - sigma_ws) > 0.05 * sigma_ws:
            f = fit_sphere_noisy(p, sigma, init=(f.center, f.radius), radius_range=_radius_range(opts))
    if not (f.ok and np.isfinite(f.radius)):
        return f, sigma, "fit_failed", float("nan")
    d = 2 * f.radius
    sd_fit = f.diameter_sd
    los = opts.noise_model == "line_of_sight"
    anisotropic = noise.axial >= BOOTSTRAP_MIN_AXIAL and noise.axial > 0.25 * noise.iso
    if lo <= d <= hi and opts.bootstrap > 0 and ((los and sigma >= BOOTSTRAP_MIN_AXIAL) or (not los and anisotropic)):
        f, sd_fit = _debias(p, f, sigma, noise, opts, seed)
        d = 2 * f.radius
    sd = _sd_as_curvature(d, sd_fit, opts)
    if not lo <= d <= hi:
        return f, sigma, "implausible", sd
    if f.cap_deg < opts.min_cap_deg:
        return f, sigma, "small_cap", sd
    if not (np.isfinite(sd) and sd <= opts.max_diameter_sd):
        return f, sigma, "uncertain", sd
    return f, sigma, "", sd


def _debias(p: np.ndarray, f, sigma: float, noise: Noise, opts, seed: int, rounds: int = 2):
    """Parametric bootstrap (indirect inference): copies of the fitted cap (the points' directions from the
    fitted centre, on a sphere of radius r) with the noise model, refitted the same way; r is solved so
    that the copies' mean fit equals the observed fit (``rounds`` fixed-point steps of ``opts.bootstrap``
    copies each, seeded). Returns (the fit with the corrected radius, the larger of the likelihood's and
    the copies' diameter sd)."""
    from dataclasses import replace as dc_replace

    rng = np.random.default_rng(seed + 104729)
    v = p - f.center
    ax = (v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)).mean(axis=0)
    ax /= max(np.linalg.norm(ax), 1e-12)
    los = opts.noise_model == "line_of_sight"
    axial, iso = (sigma, NOISE_FLOOR) if los else (noise.axial, noise.iso)  # line of sight ≈ the cap's axis
    lo, hi = _radius_range(opts)
    r_obs, r = f.radius, f.radius
    sd = f.diameter_sd
    for _ in range(rounds):
        # a sphere of radius r behind the same cap: the centre moves along the axis, the apex stays
        c_r = f.center - (r - r_obs) * ax
        w = p - c_r
        s = c_r + r * w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
        ds = []
        for _ in range(opts.bootstrap):
            q = s + axial * rng.standard_normal((len(s), 1)) * ax + iso * rng.standard_normal(s.shape)
            if los:
                g = fit_sphere_los(q, sigma, init=(c_r, r), radius_range=(lo, hi))
            else:
                g = fit_sphere_noisy(q, sigma, init=(c_r, r), radius_range=(lo, hi))
            if g.ok:
                ds.append(2 * g.radius)
        if len(ds) < 3:
            return f, f.diameter_sd
        r = float(np.clip(r_obs - (np.mean(ds) / 2 - r), lo, hi))
        sd = float(max(f.diameter_sd, np.std(ds, ddof=1)))
    return dc_replace(f, radius=r), sd


def _point_nll(p: np.ndarray, centers: np.ndarray, radii: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """Per-point negative log-likelihood under the best of several spheres, capped at 3σ (an outlier's cost)."""
    d = np.linalg.norm(p[:, None] - centers[None], axis=2)
    s2 = sigmas[None] ** 2
    r = radii[None]
    z = 2 * np.maximum(d, 1e-9) * r / s2
    nll = (d - r) ** 2 / (2 * s2) - np.log(-np.expm1(-z)) + np.log(r / np.maximum(d, 1e-9)) + np.log(sigmas[None])
    cap = 4.5 + np.log(sigmas[None])  # (3σ)²/2σ²
    return np.minimum(nll, cap).min(axis=1)


def size_fruit(points: np.ndarray, noise: Noise | float, opts, seed: int = 0) -> FruitSize:
    """Sizing of one apple instance's points (see the module docstring); ``noise`` a :class:`Noise` or σ (m)."""
    if not isinstance(noise, Noise):
        noise = Noise(float(noise), float(noise), 0.0)
    sigma_ws = noise.sigma
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    centre = p.mean(axis=0) if n else np.full(3, np.nan)
    if n < max(opts.size_min_points, MIN_POINTS + 2):
        return FruitSize(centre, 1, False, "too_few_points", float("nan"), float("nan"), float("nan"),
                         float("nan"), sigma_ws, [float("nan")], [float("nan")])  # fmt: skip
    f, sigma, reason, sd = _fit_part(p, noise, opts, seed)
    parts = [(f, sigma, reason, sd)]
    k = 1
    mid = (opts.min_diameter + opts.max_diameter) / 2
    q = p - centre
    axis = np.linalg.eigh(q.T @ q)[1][:, -1]
    proj = q @ axis
    extent = float(np.percentile(proj, 98) - np.percentile(proj, 2)) - 4 * sigma_ws  # noise widens a cloud by ~±2σ
    if opts.max_merged >= 2 and extent > opts.merge_extent * mid and n >= 2 * opts.size_min_points:
        parts, k = _split(p, noise, opts, seed, parts)
    ds = [2 * pf.radius if not rs else float("nan") for pf, _, rs, _ in parts]
    sds = [s if not rs else float("nan") for _, _, rs, s in parts]
    ok = [not rs for _, _, rs, _ in parts]
    main, main_reason = parts[0][0], parts[0][2]
    good_centre = k == 1 and np.all(np.isfinite(main.center)) and main_reason not in ("fit_failed", "implausible")
    c = main.center if good_centre else centre
    if any(ok):
        dm, sdm = _parts_mean(ds, sds)
        return FruitSize(c, k, True, "", dm, sdm, float(np.mean([pf.cap_deg for pf, *_ in parts])),
                         float(np.mean([pf.rms for pf, *_ in parts])), float(np.mean([s for _, s, _, _ in parts])),
                         ds, sds)  # fmt: skip
    return FruitSize(c, k, False, parts[0][2], float("nan"), float("nan"),
                     float(parts[0][0].cap_deg) if np.isfinite(parts[0][0].cap_deg) else float("nan"),
                     float(parts[0][0].rms), parts[0][1], ds, sds)  # fmt: skip


def _parts_mean(ds: list[float], sds: list[float]) -> tuple[float, float]:
    """(diameter, sd) of an instance from its parts' diameters and sds, NaN where a part is not sized: the
    sized parts' mean and the sd of that mean."""
    keep = [(d, s) for d, s in zip(ds, sds) if np.isfinite(d)]
    return float(np.mean([d for d, _ in keep])), float(math.sqrt(sum(s * s for _, s in keep)) / len(keep))


def _split(p, noise, opts, seed, single):
    """Best of 1…max_merged spheres by BIC; parts of at least ``size_min_points`` points each."""
    from scipy.cluster.vq import kmeans2

    n = len(p)

    def bic(fits) -> float:
        good = [(pf, s) for pf, s, rs, _ in fits if rs != "fit_failed" and np.isfinite(pf.radius)]
        if len(good) < len(fits):
            return float("inf")
        c = np.array([pf.center for pf, _ in good])
        r = np.array([pf.radius for pf, _ in good])
        s = np.array([s for _, s in good])
        return float(2 * _point_nll(p, c, r, s).sum() + 4 * len(good) * math.log(n))

    best, best_k, best_bic = single, 1, bic(single)
    if single[0][2] == "implausible" and 2 * single[0][0].radius > 1.5 * opts.max_diameter:
        best_bic = float("inf")  # one sphere far too big for a fruit: not a candidate
    for k in range(2, opts.max_merged + 1):
        if n < k * opts.size_min_points:
            break
        best_lab, best_in = None, np.inf
        for rep in range(4):  # k-means++ restarts, seeded; the tightest wins
            cen, lab = kmeans2(p, k, minit="++", seed=np.random.default_rng([seed, k, rep]))
            inertia = float(np.sum((p - cen[lab]) ** 2))
            if inertia < best_in:
                best_lab, best_in = lab, inertia
        lab = best_lab
        if np.bincount(lab, minlength=k).min() < opts.size_min_points:
            continue
        fits = [_fit_part(p[lab == j], noise, opts, seed + j) for j in range(k)]
        if any(rs == "implausible" for _, _, rs, _ in fits):
            continue
        b = bic(fits)
        if b < best_bic:
            best, best_k, best_bic = fits, k, b
    return best, best_k


# ============================================================================ shrinkage
@dataclass
class Shrunk:
    """Posterior fruit sizes (mm): ``mean``/``sd`` per part; tree means per ``trees`` id; block mean."""

    mean: np.ndarray
    sd: np.ndarray
    trees: np.ndarray
    tree_mean: np.ndarray
    tree_sd: np.ndarray
    block_mean: float
    block_se: float
    tau: float  # true-size spread in the block (mm)
    tau_w: float  # within-tree spread
    omega: float  # between-tree spread of tree means
    measured: int
    from_prior: bool  # no fruit sized: the block mean is the diameter range's middle (stated in the summary)


def _paule_mandel(x: np.ndarray, s2: np.ndarray) -> tuple[float, float, float]:
    """(mean, its se, τ²) of a random-effects mean: Σ (x-μ)²/(s²+τ²) = n-1 solved for τ² by bisection."""

    def mu_w(t2):
        w = 1.0 / (s2 + t2)
        return float(np.sum(w * x) / np.sum(w)), w

    n = len(x)
    if n == 1:
        return float(x[0]), float(math.sqrt(s2[0])), 0.0
    lo, hi = 0.0, float(np.var(x)) * 4 + 1e-9
    mu, w = mu_w(0.0)
    if np.sum(w * (x - mu) ** 2) > n - 1:
        for _ in range(60):
            mid = (lo + hi) / 2
            mu, w = mu_w(mid)
            if np.sum(w * (x - mu) ** 2) > n - 1:
                lo = mid
            else:
                hi = mid
        t2 = (lo + hi) / 2
    else:
        t2 = 0.0
    mu, w = mu_w(t2)
    return mu, float(1.0 / math.sqrt(np.sum(w))), t2


def _robust_block(x: np.ndarray, s2: np.ndarray, c: float = 2.5) -> tuple[float, float, float]:
    """:func:`_paule_mandel` on measurements winsorised at ``c`` × sqrt(s² + τ²) from the mean (Huber-like):
    a few wrong sizes (false fruit, a bad fit that passed the gates) do not widen the block's spread."""
    mu, se, t2 = _paule_mandel(x, s2)
    if len(x) < 4:
        return mu, se, t2
    med = float(np.median(x))
    mad2 = (1.4826 * float(np.median(np.abs(x - med)))) ** 2
    mu, t2 = med, max(mad2 - float(np.median(s2)), 0.0)
    for _ in range(20):
        w = c * np.sqrt(s2 + t2)
        xw = np.clip(x, mu - w, mu + w)
        mu2, se, t2n = _paule_mandel(xw, s2)
        if abs(mu2 - mu) < 1e-6 and abs(t2n - t2) < 1e-6:
            break
        mu, t2 = mu2, t2n
    return mu, se, t2


def shrink(x_mm: np.ndarray, sd_mm: np.ndarray, tree: np.ndarray, prior_mm: tuple[float, float]) -> Shrunk:
    """Empirical-Bayes posterior sizes of parts with measured diameters ``x_mm`` (NaN: not sized) and sd
    ``sd_mm``, grouped by ``tree`` (0 = orphans, one group). ``prior_mm`` (mean, sd) stands in for the block
    only when nothing is sized."""
    x = np.asarray(x_mm, np.float64)
    s2 = np.asarray(sd_mm, np.float64) ** 2
    tree = np.asarray(tree, np.int64)
    m = np.isfinite(x) & np.isfinite(s2)
    trees = np.unique(tree)
    from_prior = not m.any()
    if from_prior:
        mu, se, tau2 = prior_mm[0], prior_mm[1], prior_mm[1] ** 2
    else:
        mu, se, tau2 = _robust_block(x[m], s2[m])
    # within-tree spread: pooled within-tree variance of the measurements minus their mean noise variance
    ss, dof, nv = 0.0, 0, []
    for t in trees:
        g = m & (tree == t)
        if g.sum() >= 2:
            lim = 2.5 * np.sqrt(s2[g] + tau2)
            xg = np.clip(x[g], mu - lim, mu + lim)
            ss += float(np.sum((xg - xg.mean()) ** 2))
            dof += int(g.sum()) - 1
            nv.append(s2[g])
    if dof:
        tw2 = max(ss / dof - float(np.mean(np.concatenate(nv))), _TAU_W_FLOOR**2)
        tw2 = min(tw2, max(tau2, _TAU_W_FLOOR**2))
    else:
        tw2 = max(tau2, _TAU_W_FLOOR**2)
    om2 = max(tau2 - tw2, _OMEGA_FLOOR**2)
    t_mean = np.zeros(len(trees))
    t_var = np.zeros(len(trees))
    post_m = np.zeros(len(x))
    post_v = np.zeros(len(x))
    for i, t in enumerate(trees):
        g = tree == t
        gm = g & m
        prec = 1.0 / (om2 + se**2) + float(np.sum(1.0 / (tw2 + s2[gm])))
        t_var[i] = 1.0 / prec
        t_mean[i] = t_var[i] * (mu / (om2 + se**2) + float(np.sum(x[gm] / (tw2 + s2[gm]))))
        pv = tw2 + t_var[i]
        post_v[g] = pv
        post_m[g] = t_mean[i]
        if gm.any():
            v = 1.0 / (1.0 / pv + 1.0 / s2[gm])
            post_m[gm] = v * (t_mean[i] / pv + x[gm] / s2[gm])
            post_v[gm] = v
    return Shrunk(post_m, np.sqrt(post_v), trees, t_mean, np.sqrt(t_var), float(mu), float(se),
                  float(math.sqrt(tau2)), float(math.sqrt(tw2)), float(math.sqrt(om2)), int(m.sum()), from_prior)  # fmt: skip


def expected_mass_g(mean_mm: np.ndarray, sd_mm: np.ndarray, density: float) -> np.ndarray:
    """E[ρ π d³ / 6] in grams for d ~ N(mean, sd²) (mm): ρ π/6 (m³ + 3 m s²), d in cm."""
    m, s = np.asarray(mean_mm) / 10.0, np.asarray(sd_mm) / 10.0
    return density * np.pi * (m**3 + 3 * m * s**2) / 6.0


def yield_draws(sh: Shrunk, x_mm: np.ndarray, sd_mm: np.ndarray, tree: np.ndarray, density: float,
                seed: int, draws: int = YIELD_DRAWS) -> np.ndarray:  # fmt: skip
    """(draws, len(sh.trees)) kg per tree: block mean → tree means → fruit diameters, jointly drawn."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x_mm, np.float64)
    s2 = np.asarray(sd_mm, np.float64) ** 2
    tree = np.asarray(tree, np.int64)
    m = np.isfinite(x) & np.isfinite(s2)
    tw2, om2 = sh.tau_w**2, sh.omega**2
    mu = sh.block_mean + sh.block_se * rng.standard_normal(draws)  # (S,)
    out = np.zeros((draws, len(sh.trees)))
    for i, t in enumerate(sh.trees):
        g = tree == t
        gm = g & m
        prec = 1.0 / om2 + float(np.sum(1.0 / (tw2 + s2[gm])))
        v = 1.0 / prec
        mt = v * (mu / om2 + float(np.sum(x[gm] / (tw2 + s2[gm])))) + math.sqrt(v) * rng.standard_normal(draws)
        # fruit given its tree mean: measured ones combine with their measurement
        fv = np.where(m[g], 1.0 / (1.0 / tw2 + 1.0 / np.where(m[g], s2[g], 1.0)), tw2)
        xm = np.where(m[g], x[g], 0.0)
        w_obs = np.where(m[g], fv / np.where(m[g], s2[g], 1.0), 0.0)
        fm = (1 - w_obs)[None] * mt[:, None] + (w_obs * xm)[None]
        d = fm + np.sqrt(fv)[None] * rng.standard_normal((draws, int(g.sum())))
        out[:, i] = density * np.pi * (np.maximum(d, 0) / 10.0) ** 3 / 6.0 @ np.ones(int(g.sum())) / 1000.0
    return out


def interval(draws: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95 % interval (2.5 and 97.5 percentiles) of Monte-Carlo draws."""
    return np.percentile(draws, 2.5, axis=axis), np.percentile(draws, 97.5, axis=axis)


def calibration_draws(low: float, factor: float, high: float, seed: int, draws: int = YIELD_DRAWS) -> np.ndarray:
    """Log-normal draws of a count factor whose 95 % interval is [low, high] around ``factor``."""
    rng = np.random.default_rng(seed + 7919)
    if not (low > 0 and high > 0 and factor > 0):
        return np.full(draws, factor)
    s = (math.log(high) - math.log(low)) / (2 * 1.959964)
    return factor * np.exp(s * rng.standard_normal(draws))


# ============================================================================ size classes
def class_labels(edges_mm) -> list[str]:
    e = [float(v) for v in edges_mm]
    fmt = lambda v: f"{v:g}"  # noqa: E731
    return [f"<{fmt(e[0])}"] + [f"{fmt(a)}-{fmt(b)}" for a, b in zip(e[:-1], e[1:])] + [f">{fmt(e[-1])}"]


def class_probabilities(mean_mm: np.ndarray, sd_mm: np.ndarray, edges_mm) -> np.ndarray:
    """(n, len(edges)+1) probability of each fruit's diameter in each class under N(mean, sd²)."""
    from scipy.special import ndtr

    e = np.concatenate([[-np.inf], np.asarray(edges_mm, np.float64), [np.inf]])
    s = np.maximum(np.asarray(sd_mm, np.float64), 1e-6)
    cdf = ndtr((e[None] - np.asarray(mean_mm, np.float64)[:, None]) / s[:, None])
    return np.diff(cdf, axis=1)


def size_class_table(tree: np.ndarray, row: np.ndarray, post_mean: np.ndarray, post_sd: np.ndarray,
                     measured_mm: np.ndarray, edges_mm, trees: list[int], rows: list[int]):  # fmt: skip
    """Long table: one row per (tree, class) for ``trees`` (with their ``rows``) and per class for the block
    (tree_id 0 = all fruits on trees). ``fruits``: expected count from the posteriors; ``fruits_measured``:
    sized fruits whose own diameter falls in the class."""
    import pandas as pd

    labels = class_labels(edges_mm)
    e = np.concatenate([[-np.inf], np.asarray(edges_mm, np.float64), [np.inf]])
    prob = class_probabilities(post_mean, post_sd, edges_mm) if len(post_mean) else np.zeros((0, len(labels)))
    x = np.asarray(measured_mm, np.float64)
    meas = np.zeros_like(prob)
    ok = np.isfinite(x)
    if ok.any():
        j = np.searchsorted(e, x[ok], side="right") - 1
        meas[np.flatnonzero(ok), np.clip(j, 0, len(labels) - 1)] = 1.0
    recs = []

    def add(level, tid, r, sel):
        for c, lab in enumerate(labels):
            recs.append({"level": level, "tree_id": int(tid), "row": int(r), "size_class": lab,
                         "lower_mm": float(e[c]), "upper_mm": float(e[c + 1]),
                         "fruits": round(float(prob[sel, c].sum()), 4),
                         "fruits_measured": int(meas[sel, c].sum())})  # fmt: skip

    for t, r in zip(trees, rows):
        add("tree", t, r, tree == t)
    add("block", 0, 0, tree > 0)
    return pd.DataFrame(recs, columns=["level", "tree_id", "row", "size_class", "lower_mm", "upper_mm", "fruits",
                                       "fruits_measured"])  # fmt: skip


# ============================================================================ the count stage's view
@dataclass
class BlockSizes:
    """What the count stage writes: per instance (fruit row), per tree (``trees`` order) and block values."""

    k: np.ndarray  # fruits per instance
    post_mm: np.ndarray  # posterior mean diameter per instance (mean over its parts)
    post_sd_mm: np.ndarray
    mass_g: np.ndarray  # expected mass per instance (sum over its parts)
    tree_mean_mm: np.ndarray  # per tree in ``trees``: shrunk mean diameter and 95 % interval
    tree_low_mm: np.ndarray
    tree_high_mm: np.ndarray
    tree_draws_kg: np.ndarray  # (draws, len(trees))
    orphan_draws_kg: np.ndarray  # (draws,)
    shrunk: Shrunk
    part_tree: np.ndarray
    part_post_mm: np.ndarray
    part_post_sd_mm: np.ndarray
    part_measured_mm: np.ndarray
    oversized_parts: int = 0  # fits set aside as oversized, over all instances (a merged one's parts each)


def block_sizes(sizes: list[FruitSize], f_tree: np.ndarray, trees: list[int], opts) -> BlockSizes:
    """Shrinkage, masses and kg draws for the block's fruit (``sizes`` per instance, their trees)."""
    n = len(sizes)
    k = np.array([s.k for s in sizes], np.int64)
    owner = np.repeat(np.arange(n), k)
    px = np.array([d for s in sizes for d in s.parts_d], np.float64) * 1000.0
    ps = np.array([v for s in sizes for v in s.parts_sd], np.float64) * 1000.0
    pt = np.asarray(f_tree, np.int64)[owner] if n else np.zeros(0, np.int64)
    mid = (opts.min_diameter + opts.max_diameter) / 2 * 1000.0
    prior = (mid, (opts.max_diameter - opts.min_diameter) / 4 * 1000.0)
    sh = shrink(px, ps, pt, prior)
    pm = expected_mass_g(sh.mean, sh.sd, opts.density)
    mass = np.bincount(owner, weights=pm, minlength=n) if n else np.zeros(0)
    post = np.bincount(owner, weights=sh.mean, minlength=n) / np.maximum(k, 1) if n else np.zeros(0)
    pvar = np.bincount(owner, weights=sh.sd**2, minlength=n) / np.maximum(k, 1) if n else np.zeros(0)
    draws = yield_draws(sh, px, ps, pt, opts.density, opts.seed) if n else np.zeros((YIELD_DRAWS, 0))
    col = {int(t): i for i, t in enumerate(sh.trees)}
    nt = len(trees)
    tdraws = np.zeros((YIELD_DRAWS, nt))
    tm, tl, th = np.full(nt, np.nan), np.full(nt, np.nan), np.full(nt, np.nan)
    for j, t in enumerate(trees):
        i = col.get(int(t))
        if i is None:  # a tree without fruit: its mean is the block's
            tm[j], sd = sh.block_mean, math.sqrt(sh.omega**2 + sh.block_se**2)
        else:
            tdraws[:, j] = draws[:, i]
            tm[j], sd = sh.tree_mean[i], sh.tree_sd[i]
        tl[j], th[j] = tm[j] - 1.959964 * sd, tm[j] + 1.959964 * sd
    orphan = draws[:, col[0]] if 0 in col else np.zeros(YIELD_DRAWS)
    return BlockSizes(k, post, np.sqrt(pvar), mass, tm, tl, th, tdraws, orphan, sh, pt, sh.mean, sh.sd, px,
                      sum(s.oversized_parts for s in sizes))  # fmt: skip


def size_fruits(groups: list[np.ndarray], opts, ids: np.ndarray,
                trees: np.ndarray | None = None) -> tuple[Noise, list[FruitSize]]:  # fmt: skip
    """(noise, sizing per instance) of the apple instances' point arrays ``groups`` (their ``trees``, 0 or
    None: unknown); with ``opts.oversized`` the parts :func:`oversized` rejects are unsized ("oversized")."""
    noise = estimate_noise(groups, opts)
    sizes = [size_fruit(g, noise, opts, seed=opts.seed + int(i)) for g, i in zip(groups, ids)]
    if getattr(opts, "oversized", True):
        sizes = _drop_oversized(sizes, opts, groups, np.zeros(len(sizes), np.int64) if trees is None else trees)
    return noise, sizes


def oversized(x_mm: np.ndarray, sd_mm: np.ndarray, upper_mm: float, iters: int = 100) -> np.ndarray:
    """Which finite measurements ``x_mm`` (sd ``sd_mm``) are more likely oversized fits than fruit sizes.

    EM on a two-component mixture: the block's sizes N(μ, sd² + τ²) and, above μ only, a uniform density on
    (μ, ``upper_mm``] (merged or smeared instances can only make a fit bigger; at least ``OVERSIZED_WIDTH``
    wide, so that a tight diameter range does not make it dense); weight π ≤ 0.5. A measurement is oversized
    when above μ with responsibility for the normal part below one half. Fewer than ``OVERSIZED_MIN``
    measurements: none is."""
    x = np.asarray(x_mm, np.float64)
    s2 = np.asarray(sd_mm, np.float64) ** 2
    ok = np.isfinite(x) & np.isfinite(s2)
    out = np.zeros(len(x), bool)
    if ok.sum() < OVERSIZED_MIN:
        return out
    xv, sv = x[ok], s2[ok]
    med = float(np.median(xv))
    mu, t2 = med, max((1.4826 * float(np.median(np.abs(xv - med)))) ** 2 - float(np.median(sv)), _TAU_W_FLOOR**2)
    pi = 0.1

    def responsibility(mu: float, t2: float, pi: float) -> np.ndarray:  # E-step: each size's share of the normal
        v = sv + t2
        g = np.exp(-((xv - mu) ** 2) / (2 * v)) / np.sqrt(2 * np.pi * v)
        u = np.where(xv > mu, 1.0 / max(upper_mm - mu, OVERSIZED_WIDTH), 0.0)
        return (1 - pi) * g / np.maximum((1 - pi) * g + pi * u, 1e-300)

    for _ in range(iters):
        r = responsibility(mu, t2, pi)
        pi = float(np.clip(1.0 - r.mean(), 0.0, 0.5))
        w = r / (sv + t2)
        mu_n = float(np.sum(w * xv) / np.sum(w))
        t2_n = max(float(np.sum(r * ((xv - mu_n) ** 2 - sv)) / max(float(r.sum()), 1e-9)), _TAU_W_FLOOR**2)
        done = abs(mu_n - mu) < 1e-6 and abs(t2_n - t2) < 1e-6
        mu, t2 = mu_n, t2_n
        if done:
            break
    out[np.flatnonzero(ok)] = (xv > mu) & (responsibility(mu, t2, pi) < 0.5)  # of the final μ, τ² and π
    return out


def _drop_oversized(sizes: list[FruitSize], opts, groups: list[np.ndarray], trees: np.ndarray) -> list[FruitSize]:
    """``sizes`` with the parts :func:`oversized` rejects unsized; an instance left with no sized part is
    unsized with reason "oversized" and placed at its points' mean (``groups``: the instances' points), as
    an implausible fit is.
    A tree (id > 0 in ``trees``) with at least 3 sized parts of which most are rejected keeps them: a tree
    whose fruit are larger than the block's, not one of merged clusters. A rejected instance still counts
    its ``k`` fruit (a merged cluster the split could not separate stays one fruit)."""
    from dataclasses import replace as dc_replace

    d = np.array([v for s in sizes for v in s.parts_d], np.float64) * 1000.0
    sd = np.array([v for s in sizes for v in s.parts_sd], np.float64) * 1000.0
    bad = oversized(d, sd, 1.5 * opts.max_diameter * 1000.0)
    if not bad.any():
        return sizes
    part_tree = np.repeat(np.asarray(trees, np.int64), [len(s.parts_d) for s in sizes])
    sized = np.isfinite(d) & np.isfinite(sd)
    for t in np.unique(part_tree[bad & (part_tree > 0)]):
        g = sized & (part_tree == t)
        if g.sum() >= 3 and bad[g].sum() > g.sum() / 2:
            bad[g] = False
    out, j = [], 0
    for s, pts in zip(sizes, groups):
        b = bad[j : j + len(s.parts_d)]
        j += len(s.parts_d)
        if not b.any():
            out.append(s)
            continue
        pd_ = [float("nan") if bb else v for v, bb in zip(s.parts_d, b)]
        ps_ = [float("nan") if bb else v for v, bb in zip(s.parts_sd, b)]
        if np.isfinite(pd_).any():
            dm, sdm = _parts_mean(pd_, ps_)
            out.append(dc_replace(s, diameter=dm, diameter_sd=sdm, parts_d=pd_, parts_sd=ps_, oversized_parts=int(b.sum())))
        else:
            out.append(dc_replace(s, sized=False, reason="oversized", diameter=float("nan"), diameter_sd=float("nan"),
                                  parts_d=pd_, parts_sd=ps_,
                                  center=np.asarray(pts, np.float64).reshape(-1, 3).mean(axis=0) if s.k == 1 else s.center,
                                  oversized_parts=int(b.sum())))  # fmt: skip
    return out


def _r(v: float) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else round(float(v), 6)


def add_summary(summary: dict, bs: BlockSizes, noise: Noise, fruits, per_tree, cal, opts) -> None:
    """Add the kg intervals (block, rows; calibrated too) and the sizing statistics to the count summary."""
    rows = per_tree["row"].to_numpy()
    d = bs.tree_draws_kg
    lo, hi = interval(d.sum(axis=1))
    summary["yield_kg_low"], summary["yield_kg_high"] = _r(lo), _r(hi)
    cd = calibration_draws(cal.low, cal.factor, cal.high, opts.seed) if cal else None
    for rec in summary["by_row"]:
        sel = rows == rec["row"]
        rlo, rhi = interval(d[:, sel].sum(axis=1))
        rec["yield_kg_low"], rec["yield_kg_high"] = _r(rlo), _r(rhi)
        if cd is not None:
            clo, chi = interval(d[:, sel].sum(axis=1) * cd)
            rec["yield_kg_calibrated_low"], rec["yield_kg_calibrated_high"] = _r(clo), _r(chi)
    if cd is not None:
        clo, chi = interval(d.sum(axis=1) * cd)
        summary["yield_kg_calibrated_low"], summary["yield_kg_calibrated_high"] = _r(clo), _r(chi)
    sh = bs.shrunk
    n_inst = len(fruits)
    warning = ""
    if n_inst and (sh.measured < FEW_SIZED or sh.measured < 0.2 * n_inst):
        warning = (f"only {sh.measured} of {n_inst} fruit could be sized (noise {noise.sigma * 1000:.1f} mm): the "
                   "block's size distribution rests on few fruit; see the intervals")  # fmt: skip
    if sh.from_prior:
        warning = "no fruit could be sized: sizes and kg use the diameter range's middle, not a measurement"
    reasons = fruits.loc[~fruits["diameter_fit_ok"], "size_reason"].value_counts().sort_index()
    summary["sizing"] = {
        "method": "noise-aware maximum-likelihood sphere per fruit, empirical-Bayes shrinkage block → tree → fruit",
        "noise_mm": _r(noise.sigma * 1000.0), "noise_isotropic_mm": _r(noise.iso * 1000.0),
        "noise_axial_mm": _r(noise.axial * 1000.0),
        "noise_source": "option" if getattr(opts, "noise", None) else "apple points about their fitted spheres",
        "block_diameter_mm": _r(sh.block_mean),
        "block_diameter_low_mm": _r(sh.block_mean - 1.959964 * sh.block_se),
        "block_diameter_high_mm": _r(sh.block_mean + 1.959964 * sh.block_se),
        "size_spread_mm": _r(sh.tau), "within_tree_spread_mm": _r(sh.tau_w), "between_tree_spread_mm": _r(sh.omega),
        "fruits_measured": sh.measured,
        "unsized_by_reason": {str(k): int(v) for k, v in reasons.items()},
        "merged_instances": int((fruits["fruit_count_k"] > 1).sum()),
        "fruits_in_merged": int(fruits.loc[fruits["fruit_count_k"] > 1, "fruit_count_k"].sum()),
        "oversized_parts": bs.oversized_parts,
        "from_prior": sh.from_prior,
        "warning": warning,
        "size_classes_mm": [float(v) for v in opts.size_classes],
        "orphan_kg_low": _r(interval(bs.orphan_draws_kg)[0]), "orphan_kg_high": _r(interval(bs.orphan_draws_kg)[1]),
    }
