"""Episode starts (the paper's eqs. 18–20): balls, start and goal for many envs at once, by vectorised
rejection sampling from each env's own counter-based stream (:mod:`qnav.sim.rng`).

Balls keep ``LAMBDA_MIN_GAP`` of free gap to the polygons, the walls and each other; the start keeps
``START_BALL_GAP`` to every ball and ``START_CLEARANCE`` to everything static; the goal lies within λ of the
start, keeps ``GOAL_CLEARANCE`` (its nearest lattice point is free) and ``GOAL_BALL_GAP`` to every ball. Stage s
of an env (ball j: tag 100 + j, start: 200, goal: 300) draws the candidates of attempt a from
``derive(key, tag, a)``, so an env's episode does not depend on the other envs of its batch.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from qnav.core import model
from qnav.core.errors import QnavError
from qnav.core.maps import Map
from qnav.sim import clearance, geometry, rng

#: Candidates proposed per env in one rejection-sampling attempt. Balls and starts are drawn from the
#: cells of the clearance grid that can be clear (see :meth:`clearance.ClearanceGrid.sample`), so most
#: candidates are accepted and a few per attempt suffice.
CANDIDATES = 8
#: Attempts of one sampling stage (one ball, the start or the goal) before the env's whole episode is
#: redrawn. Redrawing matters: a start can leave no room for any goal (a corner next to a ball with a
#: small λ), and retrying only the goal would then never end.
STAGE_ATTEMPTS = 25
#: Redraws of a whole episode before the world declares the map too crowded.
EPISODE_TRIES = 8
#: Counter tag of episode redraws (distinct from the stage tags 100+j, 200 and 300).
_TAG_REDRAW = 1000


def _all_far(centres: np.ndarray, points: np.ndarray, min_dist: float) -> np.ndarray:
    """True where points (M, 2) are at least min_dist from each of their centres (M, K, 2)."""
    dx = centres[:, :, 0] - points[:, 0:1]
    dy = centres[:, :, 1] - points[:, 1:2]
    return (dx * dx + dy * dy >= min_dist * min_dist).all(axis=1)


@functools.lru_cache(maxsize=8)
def _clearance_grid(world_map: Map) -> clearance.ClearanceGrid:
    return clearance.ClearanceGrid(geometry.PolygonSet.from_map(world_map), world_map.width, world_map.height)


class WorldConfigError(QnavError):
    """An invalid world option, or a map too crowded for the options."""


class EpisodeSampler:
    """Samples episodes on one map for one world config (ball radius, ball slots)."""

    def __init__(self, config, world_map: Map):
        self.config = config
        self.map = world_map
        self.clearance = _clearance_grid(world_map)
        self.size = np.array([world_map.width, world_map.height])

    def sample(
        self, keys: np.ndarray, lam: np.ndarray, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Balls, start and goal (eqs. 18–20) for each key; an env whose stages fail is redrawn whole.

        Stage s (ball j: tag 100 + j, start: 200, goal: 300) of an env draws the candidates of attempt a
        from ``derive(key, tag, a)``; the first attempt's uniforms of every stage come from one call.
        An env with ``counts`` below the slot count draws only its first ``count`` balls (the same draws as
        a world of that many balls) and parks the other slots at :data:`model.PARKED_BALL`.
        """
        n, k = len(keys), self.config.n_balls
        tags = np.array([*(100 + j for j in range(k)), 200, 300], dtype=np.int64)
        balls = np.zeros((n, k, 2))
        start = np.zeros((n, 2))
        goal = np.zeros((n, 2))
        pending = np.arange(n)
        for attempt in range(EPISODE_TRIES):
            ek = keys[pending] if attempt == 0 else rng.derive(keys[pending], _TAG_REDRAW, attempt)
            m = len(ek)
            stage_keys = rng.derive(np.repeat(ek, len(tags)), np.tile(tags, m))
            first_u = rng.uniform(rng.derive(stage_keys, 0), 2 * CANDIDATES).reshape(m, len(tags), -1)
            stage_keys = stage_keys.reshape(m, len(tags))
            b, ok = self._sample_balls(stage_keys[:, :k], first_u[:, :k], counts[pending])
            rows = np.flatnonzero(ok)
            s, ok_s = self._sample_start(stage_keys[rows, k], first_u[rows, k], b[rows])
            rows = rows[ok_s]
            g, ok_g = self._sample_goal(
                stage_keys[rows, k + 1], first_u[rows, k + 1], s[ok_s], b[rows], lam[pending[rows]]
            )
            rows = rows[ok_g]
            done = pending[rows]
            balls[done] = b[rows]
            start[done] = s[ok_s][ok_g]
            goal[done] = g[ok_g]
            if rows.size == m:
                return balls, start, goal
            pending = np.setdiff1d(pending, done, assume_unique=True)
        raise WorldConfigError(
            f"could not place the episode on map {self.map.name!r} after {EPISODE_TRIES} redraws of "
            f"{STAGE_ATTEMPTS} x {CANDIDATES} candidates per ball, start and goal (map too crowded for "
            "these options)"
        )

    def _sample_points(
        self,
        stage_keys: np.ndarray,
        first_u: np.ndarray,
        margin: float,
        accept: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
        propose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        start_attempt: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised rejection sampling, :data:`CANDIDATES` proposals per env and attempt.

        A candidate is accepted when it is at least ``margin`` from every polygon and wall and
        ``accept(cand, rows)`` (the other conditions; None: none) holds. ``propose(u, rows)`` maps
        uniforms (M, 2) to candidates (default: uniform over the grid cells that can be clear for
        ``margin``, which makes the accepted points uniform over the free space); ``rows`` index the envs
        being sampled. Attempt 0 uses ``first_u`` (N, 2·CANDIDATES), attempt a > 0 the uniforms of
        ``derive(stage_keys, a)``. Each env takes its first accepted candidate. Returns the points and
        which envs found one within :data:`STAGE_ATTEMPTS` attempts (from ``start_attempt`` on, for
        envs whose earlier attempts are known to have failed).
        """
        grid = self.clearance
        n = len(stage_keys)
        out = np.zeros((n, 2))
        found = np.zeros(n, dtype=bool)
        pending = np.arange(n)
        slots = np.arange(CANDIDATES)
        for attempt in range(start_attempt, STAGE_ATTEMPTS):
            m = len(pending)
            if attempt == 0:
                u = first_u.reshape(-1, 2)
            else:
                u = rng.uniform(rng.derive(stage_keys[pending], attempt), 2 * CANDIDATES).reshape(-1, 2)
            rows = np.repeat(pending, CANDIDATES) if (accept or propose) else None
            if propose is None:
                cand, status = grid.sample_classified(u, margin)
            else:
                cand = propose(u, rows)
                status = grid.classify(cand, margin)
            if accept is not None:
                status[~accept(cand, rows)] = grid.BLOCKED
            status = status.reshape(m, CANDIDATES)
            unsure = status == grid.UNSURE
            if unsure.any():
                # Only unsure candidates before an env's first surely accepted one can change its pick.
                sure = status == grid.CLEAR
                first_sure = np.where(sure.any(axis=1), sure.argmax(axis=1), CANDIDATES)
                need = np.flatnonzero(unsure & (slots < first_sure[:, None]))
                if need.size:
                    exact = grid.clear_exact(cand.take(need, axis=0), margin)
                    status.reshape(-1)[need] = np.where(exact, grid.CLEAR, grid.BLOCKED)
            ok = status == grid.CLEAR
            got = ok.any(axis=1)
            chosen = cand.take(np.arange(m) * CANDIDATES + ok.argmax(axis=1), axis=0)
            if attempt == 0 and got.all():
                return chosen, got
            out[pending[got]] = chosen[got]
            found[pending[got]] = True
            pending = pending[~got]
            if pending.size == 0:
                break
        return out, found

    def _sample_balls(
        self, stage_keys: np.ndarray, first_u: np.ndarray, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ball centres, one stage per ball (each must keep its gap to the earlier ones); env i draws its
        first ``counts[i]`` balls and parks the rest.

        Fast path: the first attempt of every ball at once, with one exact check of all its unsure
        candidates; an env whose ball j has no accepted candidate there continues through
        :meth:`_sample_points` from ball j's second attempt on (the same picks as stage by stage).
        """
        n, k = stage_keys.shape
        balls = np.zeros((n, k, 2))
        found = np.ones(n, dtype=bool)
        if k == 0:
            return balls, found
        grid = self.clearance
        r = self.config.ball_radius
        margin = r + model.LAMBDA_MIN_GAP
        far = 2 * r + model.LAMBDA_MIN_GAP
        cand, status = grid.sample_classified(first_u.reshape(-1, 2), margin)
        unsure = np.flatnonzero(status == grid.UNSURE)
        if unsure.size:
            exact = grid.clear_exact(cand.take(unsure, axis=0), margin)
            status[unsure] = np.where(exact, grid.CLEAR, grid.BLOCKED)
        static_ok = (status == grid.CLEAR).reshape(n, k, CANDIDATES)
        cand = cand.reshape(n, k, CANDIDATES, 2)
        resume = np.full(n, k)  # the ball each env continues with on the slow path (k: none)
        everyone = np.arange(n)
        for j in range(k):
            ok = static_ok[:, j]
            if j:
                dx = cand[:, j, :, 0, None] - balls[:, None, :j, 0]  # (N, C, j)
                dy = cand[:, j, :, 1, None] - balls[:, None, :j, 1]
                ok = ok & (dx * dx + dy * dy >= far * far).all(axis=2)
            balls[:, j] = cand[everyone, j, ok.argmax(axis=1)]
            resume[(resume == k) & ~ok.any(axis=1) & (counts > j)] = j
        for j0 in np.unique(resume[resume < k]):
            group = np.flatnonzero(resume == j0)
            for j in range(j0, k):
                idx = group[found[group] & (counts[group] > j)]
                placed = balls[idx, :j]

                def accept(c: np.ndarray, rows: np.ndarray, placed: np.ndarray = placed) -> np.ndarray:
                    return _all_far(placed[rows], c, far)

                pts, ok = self._sample_points(
                    stage_keys[idx, j], first_u[idx, j], margin, accept if j else None,
                    start_attempt=1 if j == j0 else 0,
                )
                balls[idx, j] = pts
                found[idx[~ok]] = False
        balls[np.arange(k) >= counts[:, None]] = model.PARKED_BALL
        return balls, found

    def _sample_start(
        self, stage_keys: np.ndarray, first_u: np.ndarray, balls: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        r = self.config.ball_radius

        def accept(q: np.ndarray, rows: np.ndarray) -> np.ndarray:
            return _all_far(balls[rows], q, r + model.START_BALL_GAP)

        check = accept if balls.shape[1] else None
        return self._sample_points(stage_keys, first_u, model.START_CLEARANCE, check)

    def _sample_goal(
        self,
        stage_keys: np.ndarray,
        first_u: np.ndarray,
        start: np.ndarray,
        balls: np.ndarray,
        lam: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        r = self.config.ball_radius
        diag = float(np.hypot(*self.size))
        everywhere = lam >= diag  # λ covers the arena: the goal is uniform over the free space

        def propose(u: np.ndarray, rows: np.ndarray) -> np.ndarray:
            # Uniform in the disc of radius λ around the start (free cells where λ covers the arena).
            rad = lam[rows] * np.sqrt(u[:, 0])
            ang = 2 * np.pi * u[:, 1]
            disc = start[rows] + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            if not everywhere.any():
                return disc
            cand, _ = self.clearance.sample_classified(u, model.GOAL_CLEARANCE)
            return np.where(everywhere[rows][:, None], cand, disc)

        def accept(g: np.ndarray, rows: np.ndarray) -> np.ndarray:
            dx, dy = g[:, 0] - start[rows, 0], g[:, 1] - start[rows, 1]
            dist2 = dx * dx + dy * dy
            ok = (dist2 > model.MIN_START_GOAL**2) & (dist2 < lam[rows] ** 2)
            if balls.shape[1]:
                ok &= _all_far(balls[rows], g, r + model.GOAL_BALL_GAP)
            return ok

        return self._sample_points(
            stage_keys, first_u, model.GOAL_CLEARANCE, accept, None if everywhere.all() else propose
        )
