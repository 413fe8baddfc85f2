"""The vehicle guard (runtime/vehicle_guard.py): its clearance field, its two one-vehicle twins and the batch
they equal, what it does for a car in the rover world, and `qnav run --vehicle-guard` over real MAVLink."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _runtime_helpers import model_path, qnav, runtime_url, start_sim
from qnav.agent import evaluate as ev
from qnav.core.clearance_field import ClearanceField, exact_clearance
from qnav.core.kinematics import PxParams, RoverState, follow_step, follow_step_one, load_rover_params
from qnav.core.maps import load_map
from qnav.runtime import vehicle_guard as vg
from qnav.runtime.options import RunOptions
from qnav.runtime.policy import OnnxPolicy
from qnav.runtime.run_cli import drive, load_onnx_policy
from qnav.sim.clearance import static_clearance
from qnav.sim.rover_world import RoverWorld, RoverWorldConfig
from qnav.sim.scenario import Scenario
from qnav.sim.world import WorldConfig

ROVER = load_rover_params("ardupilot")
#: Held-out six-ball static episodes (eval seeds 2⁴¹ + i) where the bare paper-sized network, one episode at a
#: time, drives the fitted ArduPilot rover into a ball or a polygon.
BARE_CRASHES = (5, 32, 40, 51, 52)


@pytest.fixture(scope="module")
def field():
    return ClearanceField(load_map("default"))


@pytest.fixture(scope="module")
def guard(field):
    return vg.VehicleGuard(field, ROVER)


@pytest.fixture(scope="module")
def policy():
    return OnnxPolicy(model_path())


def test_the_field_bounds_the_exact_clearance_from_below_within_a_cell(field):
    m = load_map("default")
    points = np.random.default_rng(0).uniform(0.5, 599.5, (4000, 2))
    exact = exact_clearance(points, m)
    world = RoverWorld(1, WorldConfig(map="default"))
    assert np.allclose(exact, static_clearance(points, world.polys, 600.0, 600.0), atol=1e-9)
    bound = field.at(points)
    assert np.all(bound <= exact + 1e-9)
    assert np.all(bound >= exact - field.cell * math.sqrt(2.0) - 1e-9)
    assert [field.at_xy(*p) for p in points[:200]] == bound[:200].tolist()
    assert field.at(np.array([[-1.0, 5.0], [600.0, 3.0]])).tolist() == [-1.0, -1.0]


def test_one_vehicle_follow_step_is_the_batch_step():
    p = PxParams.of(ROVER)
    rng = np.random.default_rng(1)
    s = RoverState(rng.uniform(50, 550, (300, 2)), rng.uniform(-3, 3, 300), rng.uniform(0, 20, 300),
                   rng.uniform(-1, 1, 300))
    carrot = s.pos + rng.uniform(-40, 40, (300, 2))
    one = [follow_step_one(*s.pos[i], s.psi[i], s.v[i], s.w[i], *carrot[i], p, 0.05) for i in range(300)]
    follow_step(s, carrot, p, 0.05)
    got = np.array(one)
    assert np.allclose(got[:, 0], s.pos[:, 0], atol=1e-9) and np.allclose(got[:, 1], s.pos[:, 1], atol=1e-9)
    assert np.allclose(got[:, 3], s.v, atol=1e-9) and np.allclose(got[:, 4], s.w, atol=1e-9)


def _cases(policy, n=48, rounds=8):
    """(q, state, x, y, psi, v, w) of vehicles in the rover world, half of them with a random motion."""
    world = RoverWorld(n, WorldConfig(n_balls=6), RoverWorldConfig(params=ROVER), seed=11)
    rng = np.random.default_rng(2)
    cases = []
    for r in range(rounds):
        obs, veh = world.obs, world.vehicle
        if r % 2:
            veh.v[:], veh.w[:], veh.psi[:] = rng.uniform(0, 20, n), rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
        q = policy.q_values(obs)
        cases += [(q[i].copy(), obs[i].copy(), *map(float, veh.pos[i]), float(veh.psi[i]), float(veh.v[i]),
                   float(veh.w[i])) for i in range(n)]
        world.step(q.argmax(axis=1))
    return cases


@pytest.mark.parametrize("twin", [pytest.param(vg.VehicleGuardPy, id="python"),
                                  pytest.param(vg.VehicleGuardNative, id="native", marks=pytest.mark.skipif(
                                      vg.NATIVE is None, reason="the compiled module is not loaded"))])
def test_both_twins_choose_as_the_batch_does(twin, guard, policy):
    one = twin(guard)
    cases = _cases(policy)
    batch = [], []
    for k in range(0, len(cases), 48):
        chunk = cases[k:k + 48]
        vehicle = RoverState(np.array([c[2:4] for c in chunk]), np.array([c[4] for c in chunk]),
                             np.array([c[5] for c in chunk]), np.array([c[6] for c in chunk]))
        carrots = guard.choose(np.array([c[0] for c in chunk]), np.array([c[1] for c in chunk]), vehicle)
        batch[0].extend(carrots.tolist())
        batch[1].extend(guard.last_index.tolist())
    chosen = [one.choose(*c) for c in cases]
    assert [k for _, _, k in chosen] == batch[1]
    assert np.allclose([c[:2] for c in chosen], batch[0], atol=1e-9)
    assert len(set(batch[1])) > 2  # the cases reach past the network's first choice


@pytest.mark.skipif(vg.NATIVE is None, reason="the compiled module is not loaded")
def test_the_compiled_choice_is_the_python_choice_bit_for_bit(guard, policy):
    py, native = vg.VehicleGuardPy(guard), vg.VehicleGuardNative(guard)
    for case in _cases(policy, rounds=4):
        assert native.choose(*case) == py.choose(*case)


def test_a_vehicle_at_rest_never_brakes_for_good(guard, policy):
    """A car stopped in front of a polygon: braking would stand it there for good, so the guard turns it out."""
    world = RoverWorld(1, WorldConfig(n_balls=6), RoverWorldConfig(params=ROVER), seeds=[ev.EVAL_SEED + 82],
                       autoreset=False)
    q = policy.q_values(world.obs)
    x, y = world.pos[0]
    _, _, index = guard.choose_one(q[0], world.obs[0], x, y, float(world.vehicle.psi[0]), 0.0, 0.0)
    assert index != guard.n_candidates - 1


def test_the_guard_drives_the_car_home_where_the_bare_network_crashes(guard, policy):
    rover = RoverWorldConfig(params=ROVER)
    wc = WorldConfig(n_balls=6)
    for seed in BARE_CRASHES:
        bare, _, _ = ev.run_episodes(policy.act, wc, 1, seed=ev.EVAL_SEED + seed, rover=rover)
        assert bare[0].outcome in ("ball", "polygon")
    guarded = ev.VehicleGuardedPolicy(policy, guard)
    for seed in BARE_CRASHES:
        records, _, _ = ev.run_episodes(policy.act, wc, 1, seed=ev.EVAL_SEED + seed, rover=rover,
                                        carrots=guarded.carrots)
        assert records[0].outcome == "goal", seed
    assert 0 < guarded.overridden < guarded.reports


def test_qnav_run_drives_the_simulated_rover_with_the_guard():
    """`qnav run --vehicle-guard` over real MAVLink, lockstep, against `qnav sim --dynamics rover`: the run
    reaches the goal and its summary names the set; the loop guard is off."""
    scenario = Scenario(seed=1000 + 40, obstacles=6, kappa=0.0, start=(80.0, 520.0), goal=(520.0, 80.0),
                        max_steps=0)
    sim = start_sim(scenario, rover=ROVER)
    try:
        summary = drive(load_onnx_policy(str(model_path())), runtime_url(sim),
                        RunOptions(connect_timeout_s=10.0, budget_ms=10_000.0, max_steps=900,
                                   vehicle_guard="ardupilot", vehicle_speed_ms=2.0))
    finally:
        sim.stop()
    assert summary["outcome"] == "goal"
    assert summary["vehicle_guard"]["rover"]["name"] == "ardupilot"
    assert summary["loop_guard"] is False


@pytest.mark.parametrize("flags, says", [
    (["--vehicle-guard", "no-such-rover"], "no-such-rover"),
    (["--vehicle-guard", "ardupilot", "--vehicle-speed", "nan"], "--vehicle-speed"),
])
def test_bad_vehicle_guard_options_are_one_line_errors(flags, says):
    r = qnav("run", "--connect", "udpin:127.0.0.1:0", "--goal", "300,300", "--connect-timeout", "0.5", *flags)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert says in r.stderr.strip().splitlines()[-1]


def test_eval_reports_the_guard():
    r = qnav("eval", "--model", str(model_path()), "--dynamics", "rover", "--episodes", "6", "--no-lattice")
    assert r.returncode == 0, r.stderr
    assert "vehicle_guard=on" in r.stdout
