"""Greedy evaluation of any policy on seeded episodes of the batch world (torch-free).

A policy is anything with ``act(states (N, 24) float32) -> actions (N,) int``. Episode i of an
evaluation uses env seed ``seed + i`` (episode 0 of its stream), so evaluations are reproducible and the
same episodes can be replayed through the SITL and the runtime.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from qnav.core.episode import EpisodeRecord
from qnav.core.model import Outcome
from qnav.sim import lattice
from qnav.sim.rover_world import RoverWorldConfig, make_world
from qnav.sim.world import BatchWorld, WorldConfig

#: Default seed base of `qnav eval`: far from the training seeds (seed·2²⁰ + env) and the periodic
#: evaluation seeds (2⁴⁰ + i).
EVAL_SEED = 2**41
#: Seeds of the fixed held-out episodes used for periodic evaluation during training.
PERIODIC_EVAL_SEED = 2**40
#: The model card's three scenarios (world options beside the ball count): static, noise, moving + noise.
SCENARIOS = {
    "static": {"noise": False, "kappa": 0.0},
    "noise": {"noise": True, "kappa": 0.0},
    "moving_noise": {"noise": True, "kappa": 5.0},
}

ActFn = Callable[[np.ndarray], np.ndarray]
#: ``carrots(states (N, 24), vehicle) -> carrots (N, 2) px``: a rover-world planner that sets its carrots itself
#: (the vehicle guard, :class:`VehicleGuardedPolicy`) instead of the actions' ``q + B·a``.
CarrotFn = Callable[[np.ndarray, object], np.ndarray]
#: ``exact(world, env, path) -> (path cost to the goal ball, exact optimum)`` of one successful episode:
#: the exact shortest path is a planner (``qnav.planners.bounds.against_exact``), handed in by the caller.
ExactFn = Callable[[BatchWorld, int, np.ndarray], tuple[float, float]]


def load_policy(path: str | Path):
    """Load an ``.onnx`` model (torch-free) or a ``.pt`` checkpoint (needs the train extra)."""
    from qnav.runtime.policy import ModelLoadError, OnnxPolicy

    p = Path(path)
    if p.suffix == ".onnx":
        return OnnxPolicy(p)
    if p.suffix == ".pt":
        try:
            from qnav.agent.torch_policy import load_torch_policy
        except ImportError:
            raise ModelLoadError(f"{p}: torch checkpoints need the train extra (pip install 'qnav[train]')") from None
        return load_torch_policy(p)[0]
    if not p.exists():
        raise ModelLoadError(f"model not found: {p}")
    raise ModelLoadError(f"{p}: unknown model type (expected .onnx or .pt)")


def guarded(policy, n: int):
    """The deployed planner for n parallel episodes: ``policy``'s Q-values with the loop guard."""
    from qnav.core import model
    from qnav.runtime.loop_guard import GuardedPolicy

    return GuardedPolicy(policy, n, model.ACTIONS, model.B_GAIN)


class VehicleGuardedPolicy:
    """The deployed planner of a rover: ``policy``'s Q-values, the carrot the vehicle guard
    (runtime/vehicle_guard.py) picks for the vehicle's predicted path."""

    def __init__(self, policy, guard):
        self.policy, self.guard = policy, guard
        self.reports = 0
        self.overridden = 0
        self.brakes = 0

    def carrots(self, states: np.ndarray, vehicle) -> np.ndarray:
        carrots = self.guard.choose(self.policy.q_values(states), states, vehicle)
        index = self.guard.last_index
        self.reports += len(index)
        self.overridden += int(np.count_nonzero(index))
        self.brakes += int(np.count_nonzero(index == self.guard.n_candidates - 1))
        return carrots

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.policy.act(states)


def vehicle_guarded(policy, world_config: WorldConfig, rover: RoverWorldConfig) -> VehicleGuardedPolicy:
    """``policy`` with the vehicle guard of ``rover``'s vehicle on ``world_config``'s map."""
    from qnav.core.clearance_field import ClearanceField
    from qnav.core.maps import load_map
    from qnav.runtime.vehicle_guard import VehicleGuard, VehicleGuardConfig

    config = VehicleGuardConfig(report_period_s=rover.report_period_s)
    return VehicleGuardedPolicy(policy, VehicleGuard(ClearanceField(load_map(world_config.map)), rover.params, config))




def run_episodes(
    act: ActFn, config: WorldConfig, episodes: int, seed: int = EVAL_SEED, record_paths: bool = False,
    rover: RoverWorldConfig | None = None, carrots: CarrotFn | None = None,
) -> tuple[list[EpisodeRecord], list[np.ndarray] | None, BatchWorld]:
    """Roll ``act`` out greedily on ``episodes`` seeded episodes (all in one batch world): the point world, or
    with ``rover`` the rover world (one decision per report; steps count reports), where ``carrots``, if
    given, sets the carrots instead of ``act``."""
    world = make_world(episodes, config, rover, seeds=[seed + i for i in range(episodes)], autoreset=False)
    start, goal, balls0 = world.pos.copy(), world.goal.copy(), world.balls.copy()
    active = np.ones(episodes, dtype=bool)
    outcome = np.full(episodes, Outcome.RUNNING, dtype=np.int8)
    steps = np.zeros(episodes, dtype=np.int64)
    cost = np.zeros(episodes)
    paths = [[p.copy()] for p in start] if record_paths else None
    obs = world.obs
    while active.any():
        if carrots is not None and rover is not None:
            r = world.step_carrots(carrots(obs, world.vehicle))
        else:
            r = world.step(np.asarray(act(obs), dtype=np.int64))
        cost[active] += r.moved[active]
        steps[active] += 1
        finished = active & (r.terminated | r.truncated)
        outcome[finished] = r.outcome[finished]
        if paths is not None:
            for i in np.flatnonzero(active):
                paths[i].append(world.pos[i].copy())
        active &= ~finished
        obs = r.obs
    records = [
        EpisodeRecord(start[i].tolist(), goal[i].tolist(), seed=seed + i, outcome=Outcome(int(outcome[i])).label,
                      steps=int(steps[i]), cost=float(cost[i]))
        for i in range(episodes)
    ]
    world.balls = balls0  # restore the t = 0 balls for lattice comparisons
    world.pos, world.goal = start, goal
    return records, ([np.array(p) for p in paths] if paths is not None else None), world


def summarize(records: list[EpisodeRecord]) -> dict:
    n = len(records)
    count = {o.label: sum(r.outcome == o.label for r in records) for o in Outcome}
    success = [r for r in records if r.outcome == "goal"]
    compared = [r for r in success if r.lattice_cost and math.isfinite(r.lattice_cost)]
    ratios = [r.cost / r.lattice_cost for r in compared]
    return {
        "episodes": n,
        "success": count["goal"] / n,
        "collision": (count["ball"] + count["polygon"] + count["wall"]) / n,
        "collision_ball": count["ball"] / n,
        "collision_polygon": count["polygon"] / n,
        "collision_wall": count["wall"] / n,
        "timeout": count["timeout"] / n,
        "mean_steps": float(np.mean([r.steps for r in records])),
        "mean_steps_success": float(np.mean([r.steps for r in success])) if success else None,
        "mean_path_cost_success": float(np.mean([r.cost for r in success])) if success else None,
        "mean_cost_over_lattice": float(np.mean(ratios)) if ratios else None,
        # mean path cost / mean lattice optimum over the same episodes (the literal "mean path cost ≤ k ×
        # the lattice optimum"); the line above is the stricter mean of per-episode ratios.
        "cost_ratio_of_means": (float(np.mean([r.cost for r in compared]) / np.mean([r.lattice_cost for r in compared]))
                                if compared else None),
        "lattice_compared": len(ratios),
        **_exact_summary(success),
    }


def _exact_summary(success: list[EpisodeRecord]) -> dict:
    pairs = [(r.edge_cost, r.exact_cost) for r in success
             if r.exact_cost and r.edge_cost is not None and math.isfinite(r.exact_cost)]
    if not pairs:
        return {}
    ratios = [a / b for a, b in pairs]
    return {"mean_cost_over_exact": float(np.mean(ratios)), "min_cost_over_exact": float(np.min(ratios)),
            "exact_compared": len(ratios)}


def evaluate(
    act: ActFn,
    config: WorldConfig,
    episodes: int = 1000,
    seed: int = EVAL_SEED,
    with_lattice: bool = False,
    exact: ExactFn | None = None,
    rover: RoverWorldConfig | None = None,
    carrots: CarrotFn | None = None,
) -> tuple[dict, list[EpisodeRecord]]:
    """Success / collision / timeout rates, steps and path cost; optionally against the lattice optimum
    and (``exact``) the exact shortest path; ``rover``: in the rover world."""
    records, paths, world = run_episodes(act, config, episodes, seed, record_paths=exact is not None, rover=rover,
                                         carrots=carrots)
    if exact is not None and paths is not None:
        for i, rec in enumerate(records):
            if rec.outcome == "goal":
                rec.edge_cost, rec.exact_cost = exact(world, i, paths[i])
    if with_lattice:
        for i, rec in enumerate(records):
            if rec.outcome == "goal":
                best = lattice.lattice_shortest_path(
                    world.pos[i], world.goal[i], world.polys, *world.size, world.active_balls(i),
                    config.ball_radius, config.goal_radius,
                )
                rec.lattice_cost = best.cost
    return summarize(records), records
