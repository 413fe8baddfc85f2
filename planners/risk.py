"""Collision risk of a path under the paper's Gaussian noise model, computed the same way for everyone.

A path (a planner's polyline or the DQN's executed steps) is executed open loop as a sequence of steps
whose means are the path's step points μ[0..T]. The state distribution is propagated with
``Σ[t+1] = A Σ[t] Aᵀ + P_w`` from ``Σ[0] = 0`` (docs/model.md, "Baselines"). At every step t ≥ 1 the probability of
being inside an obstacle is bounded, per obstacle, by a single half-plane that contains it:

* polygon ``{x : a_f·x ≤ b_f ∀ f}`` → the tightest face, ``min_f Φ((b_f − a_f·μ)/√(a_fᵀ Σ a_f))``;
* disc (centre c, radius r) → its tangent half-plane facing μ, ``n = (μ − c)/|μ − c|``:
  ``Φ((r − |μ − c|)/√(nᵀ Σ n))``;
* each arena wall (leaving the arena) → ``Φ((b − a·μ)/√(aᵀ Σ a))`` for the outside half-plane.

The per-step risk is the sum of these bounds over all obstacles (a union bound, so it can exceed the
true probability but never undercuts it). A path's **maximum risk** is the max over steps and its
**accumulated risk** the sum over steps (an upper bound on the probability of any collision).
:func:`monte_carlo_risk` samples the same open-loop model to check the bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from qnav.planners.problem import NoiseModel, Problem
from qnav.sim import geometry
from scipy.special import ndtr

#: Slack when turning a fractional step clock into whole steps (rounding never adds a step).
_CLOCK_EPS = 1e-9


def step_clock(p0: np.ndarray, p1: np.ndarray, step: float) -> np.ndarray:
    """Steps taken by a robot moving along segments p0→p1 (…, 2) at ``step`` px per axis per step.

    One step moves at most B px along each axis, so a straight segment takes ``max(|dx|, |dy|)/B``
    steps (fractional: the next segment continues the same step). A path's clock is therefore
    independent of how it is cut into segments.
    """
    d = np.abs(np.asarray(p1, dtype=np.float64) - np.asarray(p0, dtype=np.float64))
    return d.max(axis=-1) / step


def path_clock(path: np.ndarray, step: float) -> np.ndarray:
    """Cumulative step clock (L,) at the vertices of a polyline (L, 2)."""
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([[0.0], np.cumsum(step_clock(p[:-1], p[1:], step))])


def execution_points(path: np.ndarray, step: float) -> np.ndarray:
    """Step means (T + 1, 2) of a polyline executed at ``step`` px per axis per step.

    Point t (t = 1 … T − 1) is where the path's clock reaches t; the last point is the path's end,
    reached at step T = ⌈clock⌉. Every move between consecutive points fits one step (|dx|, |dy| ≤ B).
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        return p.copy()
    clock = path_clock(p, step)
    total = clock[-1]
    n_steps = max(int(np.ceil(total - _CLOCK_EPS)), 1)
    times = np.minimum(np.arange(1, n_steps + 1, dtype=np.float64), total)
    seg = np.clip(np.searchsorted(clock, times, side="left") - 1, 0, len(p) - 2)
    span = clock[seg + 1] - clock[seg]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(span > 0, (times - clock[seg]) / span, 1.0)
    pts = p[seg] + np.clip(frac, 0.0, 1.0)[:, None] * (p[seg + 1] - p[seg])
    pts[-1] = p[-1]
    return np.vstack([p[:1], pts])


@dataclass(frozen=True)
class RiskReport:
    per_step: np.ndarray
    """(T + 1,) per-step risk bound; entry 0 (the known start) is 0 unless the start is in collision."""

    @property
    def maximum(self) -> float:
        return float(self.per_step[1:].max()) if len(self.per_step) > 1 else 0.0

    @property
    def accumulated(self) -> float:
        return float(self.per_step[1:].sum())

    @property
    def n_steps(self) -> int:
        return len(self.per_step) - 1


def _z(num: np.ndarray, var: np.ndarray) -> np.ndarray:
    """num/√var, with the σ = 0 limit: +inf when num ≥ 0 (on or inside the half-plane), else −inf."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = num / np.sqrt(var)
    return np.where(var > 0, z, np.where(num >= 0, np.inf, -np.inf))


class RiskModel:
    """Per-step risk bounds for one problem (its polygons, balls at their current positions, walls)."""

    def __init__(self, problem: Problem, noise: NoiseModel | None = None):
        self.problem = problem
        self.noise = noise or problem.noise or NoiseModel()
        polys = problem.polys
        self.normals = polys.normals  # (P, F, 2), padding faces are 0·x ≤ 1
        self.offsets = polys.offsets
        w, h = problem.width, problem.height
        # Outside-the-arena half-planes a·x ≤ b (collision side), closed like the walls' contact test.
        self.wall_normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        self.wall_offsets = np.array([0.0, -w, 0.0, -h])
        self.balls = problem.balls
        self.radius = problem.ball_radius
        self._normal_sq = np.sum(self.normals**2, axis=-1)  # 1 for real faces, 0 for padding
        # Fast path for isotropic Σ (the paper's A = I, P_w = 5 I): σ² per step, unit normals, no einsum.
        # Padding faces (0·x ≤ 1) get an offset so large that they never are the tightest face.
        p, f = self.normals.shape[:2]
        self._flat_normals = self.normals.reshape(p * f, 2)
        self._flat_offsets = np.where(self._normal_sq > 0, self.offsets, 1e300).reshape(p * f)
        self._cov: np.ndarray
        self._var: np.ndarray | None
        self._grow(64)

    def covariances(self, steps: np.ndarray) -> np.ndarray:
        """Σ at the given step indices (M,) → (M, 2, 2)."""
        steps = np.asarray(steps, dtype=np.int64)
        self._ensure(int(steps.max(initial=0)))
        return self._cov[steps]

    def _ensure(self, top: int) -> None:
        """Make the Σ table cover step ``top``."""
        if top >= len(self._cov):
            self._grow(max(top + 1, 2 * len(self._cov)))

    def _grow(self, n: int) -> None:
        """Σ[0..n−1], and σ²[0..n−1] when every Σ is isotropic (σ² I), for the fast path."""
        c = self.noise.covariances(n - 1)
        self._cov = c
        iso = np.all(c[:, 0, 1] == 0) and np.all(c[:, 1, 0] == 0) and np.all(c[:, 0, 0] == c[:, 1, 1])
        self._var = c[:, 0, 0].copy() if iso else None

    def risk_at_steps(self, means: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """:meth:`point_risk` for states at step indices (M,), i.e. covariance Σ[step]."""
        mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
        steps = np.asarray(steps, dtype=np.int64)
        self._ensure(int(steps.max(initial=0)))
        var = self._var
        if var is None:
            return self.point_risk(mu, self._cov[steps])
        s = var[steps]
        if not np.all(s > 0):
            return self.point_risk(mu, self._cov[steps])
        sigma = np.sqrt(s)[:, None]
        p = self.normals.shape[0]
        zs = []
        if p:
            num = self._flat_offsets - mu @ self._flat_normals.T
            zs.append((num / sigma).reshape(len(mu), p, -1).min(axis=-1))
        zs.append((self.wall_offsets - mu @ self.wall_normals.T) / sigma)
        if len(self.balls):
            dist = np.sqrt(((mu[:, None, :] - self.balls[None]) ** 2).sum(axis=-1))
            zs.append((self.radius - dist) / sigma)
        return ndtr(np.concatenate(zs, axis=1)).sum(axis=1)

    def point_risk(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """Summed per-obstacle bounds (M,) for states N(means (M, 2), covs (M, 2, 2)).

        Φ is increasing, so the tightest face of a polygon is the one with the least z = (b − a·μ)/σ;
        all z values are collected first and Φ is evaluated once.
        """
        mu = np.asarray(means, dtype=np.float64).reshape(-1, 2)
        covs = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
        isotropic = bool(
            np.all(covs[:, 0, 1] == 0) and np.all(covs[:, 1, 0] == 0) and np.all(covs[:, 0, 0] == covs[:, 1, 1])
        )
        s = covs[:, 0, 0]
        zs = []
        if self.normals.shape[0]:
            num = self.offsets[None] - np.einsum("mk,pfk->mpf", mu, self.normals)
            if isotropic:
                var = s[:, None, None] * self._normal_sq[None]
            else:
                var = np.einsum("pfi,mij,pfj->mpf", self.normals, covs, self.normals)
            zs.append(_z(num, var).min(axis=-1))
        num = self.wall_offsets[None] - mu @ self.wall_normals.T
        var = (
            np.repeat(s[:, None], 4, axis=1)
            if isotropic
            else np.einsum("wi,mij,wj->mw", self.wall_normals, covs, self.wall_normals)
        )
        zs.append(_z(num, var))
        if len(self.balls):
            rel = mu[:, None, :] - self.balls[None]  # (M, K, 2)
            dist = np.hypot(rel[..., 0], rel[..., 1])
            if isotropic:
                var = np.repeat(s[:, None], len(self.balls), axis=1)
            else:
                with np.errstate(divide="ignore", invalid="ignore"):
                    n = rel / dist[..., None]
                n = np.where(dist[..., None] > 0, n, np.array([1.0, 0.0]))
                var = np.einsum("mki,mij,mkj->mk", n, covs, n)
            zs.append(np.where(dist > 0, _z(self.radius - dist, var), np.inf))
        return ndtr(np.concatenate(zs, axis=1)).sum(axis=1)

    def steps_risk(self, points: np.ndarray) -> RiskReport:
        """Risk of executed step means (T + 1, 2): step t has covariance Σ[t]."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return RiskReport(self.risk_at_steps(pts, np.arange(len(pts))))

    def path_risk(self, path: np.ndarray) -> RiskReport:
        """Risk of a planned polyline executed in steps of ≤ B px per axis along it."""
        return self.steps_risk(execution_points(path, self.noise.step))

    def edges_max_risk(self, p0: np.ndarray, clock0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Largest per-step risk along edges p0→p1 (M, 2) that start at step clock ``clock0`` (M,).

        The steps checked are every whole step t with clock0 < t < clock1 (the point the robot reaches
        at that step) and the edge's end at step ⌈clock1⌉ (conservative: the bound grows with Σ).
        Returns the worst risk (M,) and the clock at each edge's end (M,).
        """
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
        c0 = np.asarray(clock0, dtype=np.float64).reshape(-1)
        c1 = c0 + step_clock(p0, p1, self.noise.step)
        if len(p0) == 0:
            return np.zeros(0), c1
        first = np.floor(c0 + _CLOCK_EPS).astype(np.int64) + 1
        last = np.maximum(np.ceil(c1 - _CLOCK_EPS).astype(np.int64), first)
        k = last - first + 1
        edge = np.repeat(np.arange(len(p0)), k)
        t = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k) + first[edge]
        span = c1 - c0
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(span[edge] > 0, (t - c0[edge]) / span[edge], 1.0)
        frac = np.minimum(frac, 1.0)
        pts = p0[edge] + frac[:, None] * (p1[edge] - p0[edge])
        risk = self.risk_at_steps(pts, t)
        worst = np.maximum.reduceat(risk, np.cumsum(k) - k)  # each edge's steps are contiguous
        return worst, c1


def path_risk(problem: Problem, path: np.ndarray) -> RiskReport:
    """Risk of a planned path (see the module docstring)."""
    return RiskModel(problem).path_risk(path)


def steps_risk(problem: Problem, points: np.ndarray) -> RiskReport:
    """Risk of an executed step sequence, e.g. the DQN's positions q[0..T]."""
    return RiskModel(problem).steps_risk(points)


@dataclass(frozen=True)
class MonteCarloRisk:
    per_step: np.ndarray
    """(T + 1,) fraction of samples inside an obstacle (or outside the arena) at step t."""
    any_collision: float
    """Fraction of samples in collision at one step t ≥ 1 or more."""
    n_samples: int

    def standard_error(self, p: float | np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum(p, 1.0 / self.n_samples) * (1 - np.minimum(p, 1.0)) / self.n_samples)


def monte_carlo_risk(
    problem: Problem,
    points: np.ndarray,
    n_samples: int = 20000,
    seed: int = 0,
    noise: NoiseModel | None = None,
) -> MonteCarloRisk:
    """Sample the open-loop execution of step means (T + 1, 2) and count point collisions per step.

    ``x[t] = A x[t−1] + (μ[t] − A μ[t−1]) + w[t]``, ``x[0] = μ[0]``: the commanded displacements of the
    nominal path with the process noise added, exactly the model behind the bound.
    """
    noise = noise or problem.noise or NoiseModel()
    mu = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    a = noise.a
    chol = np.linalg.cholesky(noise.p_w)
    x = np.repeat(mu[:1], n_samples, axis=0)
    hits = np.zeros((len(mu), n_samples), dtype=bool)
    hits[0] = ~problem_points_free(problem, x)
    for t in range(1, len(mu)):
        u = mu[t] - a @ mu[t - 1]
        x = x @ a.T + u + rng.standard_normal((n_samples, 2)) @ chol.T
        hits[t] = ~problem_points_free(problem, x)
    per_step = hits.mean(axis=1)
    any_hit = hits[1:].any(axis=0).mean() if len(mu) > 1 else 0.0
    return MonteCarloRisk(per_step, float(any_hit), n_samples)


def problem_points_free(problem: Problem, points: np.ndarray) -> np.ndarray:
    """Point test against the physical obstacles (ball radius without the planning clearance)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return ~geometry.segments_hit_static(
        p, p, problem.polys, problem.width, problem.height, problem.balls, problem.ball_radius
    )
