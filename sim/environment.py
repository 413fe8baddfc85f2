"""The world around the vehicle: one :class:`~qnav.sim.world.BatchWorld` episode driven by a scenario.

This is the world/sensors half of the SITL (the vehicle's modes and arming live in
:mod:`qnav.sim.vehicle`): the scenario's fixed start/goal/balls, the timed goal changes, the per-step
sample that the MAVLink world set publishes, collision labelling and the episode record that goes into
the summary JSON. The perception component uses it beside an external vehicle, the SITL vehicle on top
of it.
"""

from __future__ import annotations

import math

import numpy as np
from qnav.core import model
from qnav.core import state as state_layout
from qnav.core.episode import EpisodeRecord
from qnav.core.frames import MapFrame
from qnav.core.model import Outcome
from qnav.link.protocol import WorldSample, collision_detail, encode_world_set
from qnav.sim import clearance
from qnav.sim.scenario import GoalChange, Scenario, ScenarioError
from qnav.sim.world import BatchWorld, StepResult

#: Episodes tried when sampled balls collide with a fixed start or goal of the scenario.
MAX_EPISODE_TRIES = 50




def _round(v: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in np.asarray(v).ravel()]


class SimEnvironment:
    """A single-episode world following a scenario, with recording for the episode summary."""

    def __init__(
        self, scenario: Scenario, frame_offset_ne: tuple[float, float] = (0.0, 0.0), record: bool = True
    ):
        self.scenario = scenario.validate()
        cfg = scenario.world_config()
        #: Noise is drawn only on steps the vehicle drives (see :meth:`step`); this is the scenario switch.
        self.noise_enabled = cfg.noise
        self.world = BatchWorld(1, cfg, seed=scenario.seed, autoreset=False)
        self.map = self.world.map
        self.frame = MapFrame.for_map(self.map.height, offset_ne=frame_offset_ne)
        self.arena_diagonal_px = math.hypot(self.map.width, self.map.height)
        self.record = record
        self.episodes: list[EpisodeRecord] = []
        self._pending_changes: list[GoalChange] = []
        self.step_index = 0
        self._start_episode(first=True)

    # ------------------------------------------------------------------------------ properties
    @property
    def pos(self) -> np.ndarray:
        return self.world.pos[0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self.world.goal[0].copy()

    @property
    def balls(self) -> np.ndarray:
        return self.world.balls[0].copy()

    @property
    def ranges(self) -> np.ndarray:
        return self.world.obs[0, state_layout.RANGES].astype(np.float64)

    @property
    def goal_radius(self) -> float:
        return self.world.config.goal_radius

    @property
    def kappa(self) -> float:
        return float(self.world.kappa[0])

    @property
    def current(self) -> EpisodeRecord:
        return self.episodes[-1]

    def set_kappa(self, kappa: float) -> None:
        """Change the ball speed κ from the next step on (PARAM_SET)."""
        self.world.config.replace(kappa=float(kappa)).validate()
        self.world.kappa[0] = float(kappa)

    def sample(self, time_boot_ms: int) -> WorldSample:
        return WorldSample(time_boot_ms, self.ranges, self.balls, self.goal, self.goal_radius)

    def world_set(self, mav, time_boot_ms: int, streams: frozenset[int] | None = None) -> list:
        """This step's world set as messages of ``mav`` (see :func:`qnav.link.protocol.encode_world_set`)."""
        return encode_world_set(
            mav, self.sample(time_boot_ms), self.frame, self.world.config.d_max, self.arena_diagonal_px, streams
        )

    def map_summary(self) -> dict:
        """The map as run summaries name it."""
        m = self.map
        return {"name": m.name, "hash": m.hash, "width": m.width, "height": m.height}

    # -------------------------------------------------------------------------------- episodes
    def reset(self) -> None:
        """Next episode of the world's stream, with the scenario's fixed parts applied."""
        self._start_episode(first=False)

    def _start_episode(self, first: bool) -> None:
        sc = self.scenario
        if not first:
            self.world.reset_envs(np.array([0]))
        for _ in range(MAX_EPISODE_TRIES):
            self.world.set_episode(
                0,
                start=None if sc.start is None else np.array(sc.start),
                goal=None if sc.goal is None else np.array(sc.goal),
                balls=None if sc.balls is None else np.array(sc.balls),
            )
            if self._episode_ok():
                break
            self.world.reset_envs(np.array([0]))
        else:
            raise ScenarioError(
                f"{sc.source}: could not sample an episode that fits the fixed start/goal/balls "
                f"in {MAX_EPISODE_TRIES} tries (start and goal too close, or no room for the balls)"
            )
        self._pending_changes = list(sc.goal_changes)
        self.step_index = 0
        rec = EpisodeRecord(
            _round(self.pos), _round(self.goal), seed=sc.seed, index=len(self.episodes),
            world_episode=int(self.world.episode[0]),
        )
        self.episodes.append(rec)
        self._record_step(0, 0)
        rec.goals.append([0, *_round(self.goal)])

    def _episode_ok(self) -> bool:
        """Sampled parts must fit the fixed ones: balls clear of a fixed start/goal, goal apart from start."""
        sc = self.scenario
        if np.linalg.norm(self.world.goal[0] - self.world.pos[0]) <= model.MIN_START_GOAL:
            return False
        r = self.world.config.ball_radius
        b = self.world.balls[0]
        if len(b) == 0 or sc.balls is not None:
            return True
        ok = True
        if sc.start is not None:
            ok &= bool(np.all(np.linalg.norm(b - np.array(sc.start), axis=1) >= r + model.START_BALL_GAP))
        goals = ([] if sc.goal is None else [sc.goal]) + [change.goal for change in sc.goal_changes]
        for goal in goals:  # clear of every goal the scenario will set, not only the first
            ok &= bool(np.all(np.linalg.norm(b - np.array(goal), axis=1) >= r + model.GOAL_BALL_GAP))
        return ok

    def apply_goal_changes(self, time_s: float, step: int | None = None) -> list[np.ndarray]:
        """Apply the scenario's goal changes due at world step ``step`` (default: the current step) or sim
        time ``time_s``; returns the new goals."""
        changed = []
        step = self.step_index if step is None else step
        while self._pending_changes and self._pending_changes[0].due(step, time_s):
            change = self._pending_changes.pop(0)
            self.set_goal(np.array(change.goal))
            changed.append(np.array(change.goal))
        return changed

    def set_goal(self, goal_px: np.ndarray) -> None:
        self.world.set_episode(0, goal=np.asarray(goal_px, dtype=np.float64))
        if self.record:
            self.current.goals.append([self.step_index, *_round(goal_px)])

    # ---------------------------------------------------------------------------------- stepping
    def step(self, move_px: np.ndarray, noise: bool, time_boot_ms: int, balls_move: bool = True) -> StepResult:
        """One world step with the robot commanded by ``move_px`` (clipped per axis to ±B); with
        ``balls_move`` False the balls stand still for it (perception: the robot's part of a step only)."""
        self.world.noise[0] = bool(noise and self.noise_enabled)
        move = np.asarray(move_px, dtype=np.float64).reshape(1, 2)
        if balls_move:
            result = self.world.step_moves(move)
        else:
            kappa = float(self.world.kappa[0])
            self.world.kappa[0] = 0.0
            try:
                result = self.world.step_moves(move)
            finally:
                self.world.kappa[0] = kappa
        self.step_index += 1
        self._record_step(self.step_index, time_boot_ms)
        return result

    def place_robot(self, pos_px: np.ndarray) -> None:
        """Put the robot at ``pos_px`` without a step (perception: follow an external vehicle)."""
        self.world.set_episode(0, start=np.asarray(pos_px, dtype=np.float64))

    def collision_label(self, outcome: int, balls_before: np.ndarray) -> str:
        """Human label of what the robot hit: ``ball j``, ``polygon NAME`` or ``wall``."""
        p = self.world.pos[0]
        if outcome == Outcome.BALL:
            after = self.world.balls[0]
            gap = np.minimum(np.linalg.norm(balls_before - p, axis=1), np.linalg.norm(after - p, axis=1))
            return collision_detail("ball", int(np.argmin(gap)))
        if outcome == Outcome.POLYGON:
            d = clearance.point_polygon_distance(p.reshape(1, 2), self.world.polys)[0]
            j = int(np.argmin(d))
            return collision_detail("polygon", j, self.map.polygon_names[j])
        return collision_detail("wall")

    def record_event(self, time_boot_ms: int, kind: str, detail: str) -> None:
        if self.record:
            self.current.events.append([self.step_index, int(time_boot_ms), kind, detail])

    def set_outcome(self, outcome: str, detail: str = "") -> None:
        self.current.outcome = outcome
        self.current.outcome_detail = detail

    def _record_step(self, step: int, time_boot_ms: int) -> None:
        if not self.record:
            return
        rec = self.current
        rec.trajectory.append([step, int(time_boot_ms), *_round(self.world.pos[0])])
        rec.obstacles.append([_round(b) for b in self.world.balls[0]])

    def summary(self) -> list[dict]:
        n = self.world.config.n_balls
        return [e.as_dict(n) for e in self.episodes]
