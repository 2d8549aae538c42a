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
