"""Robust sphere fit of one fruit's points, made for partial views.

A sensor sees one side of an apple: the points cover a cap, often less than a hemisphere, with
noise and a few stray leaf points. A plain algebraic fit of a small noisy cap can return any
radius (a flat cap fits a huge sphere). So: RANSAC on 4-point algebraic spheres restricted to a
plausible radius, then a geometric Gauss–Newton refinement with Huber weights (IRLS) and a soft
diameter prior (default 5–10 cm, apples) that only acts when the data drift outside it.

Written here rather than taken from Open3D/pyransac3d: neither offers a radius prior nor
deterministic seeding per call, and a 4×4 solve per sample in numpy is fast enough."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 4


@dataclass(frozen=True)
class SphereFit:
    """Fitted sphere: ``center`` (3,) in the points' coordinates, ``radius`` in metres.

    ``ok`` is False when the fit fell back to the points' extent (too few points, degenerate
    layout); ``inliers`` counts points within the RANSAC tolerance; ``rms`` is the RMS geometric
    residual of the inliers; ``method`` says how the result was obtained."""

    center: np.ndarray
    radius: float
    ok: bool
    inliers: int
    rms: float
    method: str

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius


def fit_sphere_algebraic(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Linear least-squares sphere: |p|² = 2 c·p + (r² - |c|²). Returns (center, radius); NaN if degenerate."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < MIN_POINTS:
        return np.full(3, np.nan), float("nan")
    mu = p.mean(axis=0)
    q = p - mu  # centred for conditioning
    a = np.column_stack([2.0 * q, np.ones(len(q))])
    b = (q * q).sum(axis=1)
    if weights is not None:
        w = np.sqrt(np.asarray(weights, dtype=np.float64))
        a, b = a * w[:, None], b * w
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        return np.full(3, np.nan), float("nan")
    return c + mu, float(np.sqrt(r2))


def _refine(
    p: np.ndarray, c: np.ndarray, r: float, rmin: float, rmax: float, huber: float, prior_weight: float,
    iters: int = 15,
) -> tuple[np.ndarray, float, np.ndarray]:  # fmt: skip
    """Gauss–Newton on geometric residuals |p-c|-r with Huber IRLS weights and a soft radius box prior."""
    n = len(p)
    lam = prior_weight * n  # the prior counts like ``prior_weight`` of the points
    for _ in range(iters):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        dist = np.where(dist < 1e-12, 1e-12, dist)
        res = dist - r
        a = np.abs(res)
        w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-15))
        # Jacobian of res w.r.t. (c, r): (-(p-c)/|p-c|, -1)
        jac = np.column_stack([-d / dist[:, None], -np.ones(n)])
        jtw = jac.T * w
        h = jtw @ jac
        g = jtw @ res
        # prior: penalise only the part of r outside [rmin, rmax]
        excess = r - np.clip(r, rmin, rmax)
        h[3, 3] += lam
        g[3] += lam * excess
        h += np.eye(4) * 1e-10
        try:
            step = np.linalg.solve(h, g)
        except np.linalg.LinAlgError:
            break
        c = c - step[:3]
        r = float(max(r - step[3], 1e-4))
        if np.abs(step).max() < 1e-7:
            break
    res = np.linalg.norm(p - c, axis=1) - r
    return c, r, res


def fit_sphere(
    points: np.ndarray,
    min_diameter: float = 0.05,
    max_diameter: float = 0.10,
    tolerance: float = 0.004,
    iterations: int = 64,
    prior_weight: float = 1.0,
    seed: int = 0,
) -> SphereFit:
    """Robust sphere of ``points`` (n, 3) with a soft diameter prior [min_diameter, max_diameter] metres.

    RANSAC (``iterations`` 4-point samples, seeded) picks the consensus set within ``tolerance``
    metres among spheres of plausible size (0.5–1.5× the prior), then IRLS refines it. With too
    few points or a degenerate layout, returns the bounding extent as diameter and ``ok=False``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    rmin, rmax = min_diameter / 2.0, max_diameter / 2.0
    if len(p) == 0:
        return SphereFit(np.full(3, np.nan), float("nan"), False, 0, float("nan"), "empty")
    if len(p) < MIN_POINTS + 2:
        ext = (
            float(np.clip((p.max(axis=0) - p.min(axis=0)).max() / 2, rmin, rmax))
            if len(p) > 1
            else (rmin + rmax) / 2
        )
        return SphereFit(p.mean(axis=0), ext, False, len(p), float("nan"), "too_few_points")
    mu = p.mean(axis=0)
    q = p - mu
    rng = np.random.default_rng(seed)
    best: tuple[int, float, np.ndarray, float] | None = None
    lo_r, hi_r = 0.5 * rmin, 1.5 * rmax
    # the all-points algebraic fit is a candidate too (often right for well-covered fruit)
    c0, r0 = fit_sphere_algebraic(q)
    # all 4-point samples solved at once (batched 3x3 systems)
    # a repeated index gives a singular system, dropped below
    idx = rng.integers(0, len(q), size=(iterations, 4))
    s = q[idx]  # (k, 4, 3)
    a = 2.0 * (s[:, 1:] - s[:, :1])
    b = (s[:, 1:] ** 2).sum(axis=2) - (s[:, :1] ** 2).sum(axis=2)
    det = np.linalg.det(a)
    good = np.abs(det) > 1e-9 * (np.abs(a).max(axis=(1, 2)) ** 3 + 1e-30)
    cs = np.zeros((iterations, 3))
    if good.any():
        cs[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    rs = np.linalg.norm(s[:, 0] - cs, axis=1)
    keep = good & (rs >= lo_r) & (rs <= hi_r)
    cs, rs = cs[keep], rs[keep]
    if np.isfinite(r0) and lo_r <= r0 <= hi_r:
        cs, rs = np.vstack([c0[None], cs]), np.concatenate([[r0], rs])
    if len(rs):
        res = np.abs(np.linalg.norm(q[None] - cs[:, None], axis=2) - rs[:, None])  # (k, n)
        inl = (res < tolerance).sum(axis=1)
        cost = np.minimum(res, tolerance).sum(axis=1)  # MSAC-style tie break
        k = int(np.lexsort((cost, -inl))[0])
        best = (int(inl[k]), float(cost[k]), cs[k], float(rs[k]))
    if best is not None and best[0] >= MIN_POINTS:
        res = np.abs(np.linalg.norm(q - best[2], axis=1) - best[3])
        sel = q[res < tolerance * 2.5]
        c_init, r_init, method = best[2], best[3], "ransac+irls"
    else:
        # no plausible sample: start from a prior-sized sphere behind the points' centroid
        sel = q
        r_init = (rmin + rmax) / 2
        cov = np.cov(q.T) if len(q) > 2 else np.eye(3)
        normal = np.linalg.eigh(cov)[1][:, 0]
        c_init, method = normal * r_init, "prior+irls"
        if np.isfinite(r0) and r0 > 0:
            c_init = c0 if np.linalg.norm(c0) < 4 * rmax else c_init
    if len(sel) < MIN_POINTS:
        sel = q
    c, r, res = _refine(
        sel, np.asarray(c_init, dtype=np.float64), float(r_init), rmin, rmax, tolerance, prior_weight
    )
    all_res = np.abs(np.linalg.norm(q - c, axis=1) - r)
    inl = all_res < tolerance
    rms = float(np.sqrt(np.mean(all_res[inl] ** 2))) if inl.any() else float("nan")
    ok = bool(np.isfinite(r) and inl.sum() >= MIN_POINTS and 0.5 * rmin <= r <= 1.5 * rmax)
    if not ok:
        r = float(np.clip(r, rmin, rmax)) if np.isfinite(r) else (rmin + rmax) / 2
    return SphereFit(c + mu, float(r), ok, int(inl.sum()), rms, method)


# ============================================================================ noise-aware fit
def _nll_grad(theta: np.ndarray, p: np.ndarray, sigma: float) -> tuple[float, np.ndarray]:
    """Negative log-likelihood of points ``p`` about the sphere ``theta`` = (cx, cy, cz, r) and its gradient.

    Each point is a surface point plus isotropic Gaussian noise ``sigma``, so its distance d to the centre
    follows the non-central chi distribution with 3 degrees of freedom:
    f(d) = d / (r σ √(2π)) · [exp(-(d-r)²/2σ²) - exp(-(d+r)²/2σ²)]. Its mean is about r + σ²/r: a
    least-squares fit returns that, too large by σ²/r (+5.7 mm of diameter at σ = 1 cm); this one does not."""
    c, r = theta[:3], theta[3]
    v = p - c
    d = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    s2 = sigma * sigma
    z = 2.0 * d * r / s2
    em = -np.expm1(-z)  # 1 - exp(-z), > 0
    nll = float(np.sum((d - r) ** 2 / (2 * s2) - np.log(em) + np.log(r) - np.log(d)))
    gz = -np.exp(-z) / em  # d/dz of -log(1 - exp(-z))
    g_r = np.sum(-(d - r) / s2 + gz * 2.0 * d / s2 + 1.0 / r)
    g_d = (d - r) / s2 + gz * 2.0 * r / s2 - 1.0 / d
    g_c = -(g_d / d) @ v
    return nll, np.concatenate([g_c, [g_r]])


@dataclass(frozen=True)
class NoisyFit:
    """Noise-aware sphere: ``center``, ``radius`` (m), ``cov`` (4×4 covariance of (cx, cy, cz, r)),
    ``nll`` (negative log-likelihood of ``used`` points), ``rms`` (geometric residual RMS of them),
    ``cap_deg`` (full angular extent of the visible cap seen from the centre, 180 = a hemisphere) and
    ``ok`` (False when the optimiser or the covariance failed)."""

    center: np.ndarray
    radius: float
    cov: np.ndarray
    nll: float
    rms: float
    cap_deg: float
    used: int
    ok: bool

    @property
    def diameter_sd(self) -> float:
        v = self.cov[3, 3] if self.cov.shape == (4, 4) else np.nan
        return float(2.0 * np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("nan")


def cap_angle_deg(points: np.ndarray, center: np.ndarray, quantile: float = 95.0) -> float:
    """Full angular extent (degrees) of ``points`` seen from ``center``: twice the ``quantile`` angle between
    each point's direction and the mean direction (180 = a hemisphere, 360 = all round)."""
    u = np.asarray(points, np.float64) - center
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    ax = u.mean(axis=0)
    na = np.linalg.norm(ax)
    if len(u) < 2 or na < 1e-9:
        return 360.0 if len(u) >= 2 else 0.0
    ang = np.degrees(np.arccos(np.clip(u @ (ax / na), -1.0, 1.0)))
    return float(min(360.0, 2.0 * np.percentile(ang, quantile)))


def fit_sphere_noisy(
    points: np.ndarray,
    sigma: float,
    init: tuple[np.ndarray, float] | None = None,
    radius_range: tuple[float, float] = (0.005, 0.25),
    trim: float = 3.0,
    rounds: int = 3,
) -> NoisyFit:
    """Maximum-likelihood sphere of ``points`` (n, 3) with known isotropic noise ``sigma`` (m).

    Starts from ``init`` (center, radius) or the algebraic fit, then alternates an L-BFGS-B fit of the
    likelihood (:func:`_nll_grad`) with trimming to the points within ``trim`` σ of the sphere (stray
    leaf points). No diameter prior: the radius is only kept inside the wide ``radius_range``. The
    covariance is the inverse of the likelihood's Hessian (central differences of the gradient)."""
    from scipy.optimize import minimize

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nan = NoisyFit(np.full(3, np.nan), float("nan"), np.full((4, 4), np.nan), float("nan"), float("nan"),
                   0.0, len(p), False)  # fmt: skip
    if len(p) < MIN_POINTS + 1 or not (sigma > 0):
        return nan
    mu = p.mean(axis=0)
    q = p - mu
    if init is None:
        c0, r0 = fit_sphere_algebraic(q)
    else:
        c0, r0 = np.asarray(init[0], np.float64) - mu, float(init[1])
    lo, hi = radius_range
    if not (np.all(np.isfinite(c0)) and np.isfinite(r0)):
        return nan
    r0 = float(np.clip(r0, lo * 1.01, hi * 0.99))
    theta = np.concatenate([c0, [r0]])
    sel = np.ones(len(q), bool)
    span = float(np.abs(q).max()) + hi
    bounds = [(-4 * span, 4 * span)] * 3 + [(lo, hi)]
    for _ in range(rounds):
        res = minimize(_nll_grad, theta, args=(q[sel], sigma), jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": 200, "ftol": 1e-12, "gtol": 1e-9})  # fmt: skip
        theta = res.x
        dist = np.abs(np.linalg.norm(q - theta[:3], axis=1) - theta[3])
        new = dist <= trim * sigma
        if new.sum() < MIN_POINTS + 1 or np.array_equal(new, sel):
            break
        sel = new
    c, r = theta[:3], float(theta[3])
    qs = q[sel]
    # Hessian by central differences of the analytic gradient (4 parameters: 8 evaluations)
    h = np.zeros((4, 4))
    steps = np.array([1e-5, 1e-5, 1e-5, 1e-5]) * max(r, 1e-3) * 10
    for j in range(4):
        e = np.zeros(4)
        e[j] = steps[j]
        h[:, j] = (_nll_grad(theta + e, qs, sigma)[1] - _nll_grad(theta - e, qs, sigma)[1]) / (2 * steps[j])
    h = (h + h.T) / 2
    try:
        w = np.linalg.eigvalsh(h)
        cov = np.linalg.inv(h) if w.min() > 1e-12 * max(w.max(), 1e-300) else np.full((4, 4), np.inf)
    except np.linalg.LinAlgError:
        cov = np.full((4, 4), np.inf)
    geo = np.linalg.norm(qs - c, axis=1) - r
    at_bound = r <= lo * 1.0001 or r >= hi * 0.9999
    return NoisyFit(c + mu, r, cov, float(_nll_grad(theta, qs, sigma)[0]), float(np.sqrt(np.mean(geo**2))),
                    cap_angle_deg(qs, c), int(sel.sum()), bool(np.all(np.isfinite(theta)) and not at_bound))  # fmt: skip



def fit_sphere_los(
    points: np.ndarray,
    sigma: float,
    init: tuple[np.ndarray, float],
    sigma_t: float = 0.0,
    radius_range: tuple[float, float] = (0.005, 0.25),
    trim: float = 3.0,
    iters: int = 30,
) -> NoisyFit:
    """Sphere under noise ``sigma`` (m) of which ``sigma_t`` is tangential to the surface, from ``init``.

    To first order a noisy point's distance to the centre is r + ρ with ρ of sd ``sigma`` and mean
    σ_t²/r (the tangential variance over 2r, two directions): Gauss–Newton on (d - r - σ_t²/r)/σ,
    trimmed at ``trim`` σ; covariance σ² (JᵀJ)⁻¹. ``sigma_t = sigma`` is isotropic noise (what
    :func:`fit_sphere_noisy` models exactly); ``sigma_t = 0`` is noise along the line of sight,
    radial where a sensor sees a cap (laser range, depth and photogrammetric depth noise), where
    that correction would make every fruit too small."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mu = p.mean(axis=0)
    q = p - mu
    c = np.asarray(init[0], np.float64) - mu
    r = float(init[1])
    lo, hi = radius_range
    st2 = sigma_t**2
    sel = np.ones(len(q), bool)
    ok = True
    for it in range(iters):
        v = q - c
        d = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
        z = (d - r - st2 / r) / sigma
        if it in (2, 6):
            new = np.abs(z) <= trim
            if new.sum() >= MIN_POINTS + 1:
                sel = new
        jac = np.column_stack([-v[sel] / d[sel, None], np.full(int(sel.sum()), -1.0 + st2 / r**2)]) / sigma
        try:
            step = np.linalg.solve(jac.T @ jac + np.eye(4) * 1e-12, jac.T @ z[sel])
        except np.linalg.LinAlgError:
            ok = False
            break
        c = c - step[:3]
        r = float(np.clip(r - step[3], lo, hi))
        if np.abs(step).max() < 1e-9:
            break
    v = q - c
    d = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
    jac = np.column_stack([-v[sel] / d[sel, None], np.full(int(sel.sum()), -1.0 + st2 / r**2)]) / sigma
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((4, 4), np.inf)
    z = (d - r - st2 / r) / sigma
    geo = d[sel] - r
    at_bound = r <= lo * 1.0001 or r >= hi * 0.9999
    return NoisyFit(c + mu, r, cov, float(np.sum(z[sel] ** 2) / 2 + sel.sum() * np.log(sigma)),
                    float(np.sqrt(np.mean(geo**2))), cap_angle_deg(q[sel], c), int(sel.sum()),
                    bool(ok and np.all(np.isfinite(c)) and not at_bound))  # fmt: skip
