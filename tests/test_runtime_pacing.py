"""When the runtime steps: waypoint mode, and the warm-up before a step that must leave no trace."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from _runtime_helpers import model_path
from qnav.link.link import MavlinkLink
from qnav.link.packers import SetpointPacker
from qnav.link.protocol import RUNTIME_COMPONENT_ID
from qnav.runtime.companion import Companion
from qnav.runtime.options import RunOptions
from qnav.runtime.run_cli import load_onnx_policy
from qnav.runtime.step import StepPlanner


@pytest.fixture
def companion_of():
    made = []

    def make(**options) -> Companion:
        link = MavlinkLink("udpin:127.0.0.1:0", 1, RUNTIME_COMPONENT_ID)
        made.append(link)
        return Companion(load_onnx_policy(str(model_path())), link, RunOptions(**options).validate())

    yield make
    for link in made:
        link.close()


def test_waypoint_mode_steps_only_near_the_last_target_or_after_its_timeout(companion_of):
    c = companion_of(waypoint_radius_px=10.0, waypoint_timeout_s=1e6)
    tel, stepper, wp = c.telemetry, c.stepper, c.stepper.waypoint
    assert stepper.due()  # no target yet: the first position gets a step
    wp.target, wp.origin, wp.sent_wall = (100.0, 100.0), (70.0, 100.0), time.monotonic()
    tel.x, tel.y = 85.0, 100.0  # half way
    assert not stepper.due()
    tel.x, tel.y = 80.0, 115.0  # beside the move, not as far along it
    assert not stepper.due()
    tel.x, tel.y = 106.0, 107.0  # 9.2 px away
    assert stepper.due()
    tel.x, tel.y = 91.0, 125.0  # 25 px beside the target but past the line 10 px before it
    assert stepper.due()
    tel.x, tel.y = 60.0, 100.0
    wp.sent_wall = -math.inf  # sent long ago: the timeout steps anyway, and counts
    assert stepper.due() and wp.timeouts == 1
    wp.target = None  # after a hold: the next position gets a step
    assert stepper.due()


def test_without_waypoint_mode_or_in_lockstep_every_position_gets_a_step(companion_of):
    off = companion_of()
    off.stepper.waypoint.target, off.stepper.waypoint.sent_wall = (100.0, 100.0), time.monotonic()
    off.telemetry.x, off.telemetry.y = 300.0, 300.0
    assert off.stepper.due()
    lockstep = companion_of(waypoint_radius_px=10.0, lockstep=True)
    lockstep.stepper.waypoint.target, lockstep.stepper.waypoint.sent_wall = (100.0, 100.0), time.monotonic()
    lockstep.telemetry.x, lockstep.telemetry.y = 300.0, 300.0
    assert lockstep.stepper.due()


@pytest.mark.parametrize("flag", ["guard_margin_px", "ball_margin_px", "warm_lead_ms", "spin_ms", "waypoint_radius_px"])
def test_pacing_and_margin_options_refuse_negative_or_non_finite_values(flag):
    from qnav.core.errors import QnavError

    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(QnavError, match=r"must be a finite number in \[0, "):
            RunOptions(**{flag: bad}).validate()


def test_the_warm_up_leaves_the_plan_of_every_step_unchanged(companion_of):
    """Two planners on the same episode, one warmed up (on the last telemetry) before every step: the same
    targets and actions, the same guard memory, and the warm-up sends nothing."""
    plain, warmed = companion_of(), companion_of()
    rng = np.random.default_rng(3)
    p_plain, p_warm = (
        StepPlanner(c.runner, c.guard, c.moves, c.telemetry.fast, SetpointPacker(c.link.encoder, 1, 1), 10**12)
        for c in (plain, warmed)
    )
    x, y = 60.0, 80.0
    ranges = [150.0] * 8
    obstacles = [(300.0, 300.0), (200.0, 120.0)]
    goal = (540.0, 520.0)
    frames_before = warmed.link.stats.frames_out
    for _ in range(60):
        p_warm.warm(x, y, ranges, obstacles, *goal)
        a = p_plain.plan(x, y, ranges, obstacles, *goal, time.perf_counter_ns())
        b = p_warm.plan(x, y, ranges, obstacles, *goal, time.perf_counter_ns())
        assert a == b
        # a vehicle that lands near, not on, the target (the margin guard's uncertain world)
        x = min(max(a[0] + rng.normal(0.0, 2.0), 0.0), 600.0)
        y = min(max(a[1] + rng.normal(0.0, 2.0), 0.0), 600.0)
        obstacles = [(ox + 5.0, oy) for ox, oy in obstacles]
    one_plain, one_warmed = plain.guard.one_episode(), warmed.guard.one_episode()
    assert len(one_plain.history) == plain.guard.horizon
    assert one_plain.history == one_warmed.history and one_plain.last == one_warmed.last
    assert one_plain.uncertain == one_warmed.uncertain
    assert warmed.link.stats.frames_out == frames_before


def test_the_links_warm_up_delivers_counts_and_logs_nothing(tmp_path):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from qnav.runtime.options import WANTED

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    datagram = b"".join(m.pack(mav) for m in (
        mav.local_position_ned_encode(5, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0),
        mav.distance_sensor_encode(5, 10, 3000, 200, 0, 0, 0, 0),
        mav.vfr_hud_encode(0.0, 0.0, 0, 0, 0.0, 0.0),
    ))
    tlog = tmp_path / "run.tlog"
    link = MavlinkLink("udpin:127.0.0.1:0", 1, RUNTIME_COMPONENT_ID, tlog=tlog, wanted=WANTED, fast_decode=True)
    try:
        assert len(link.decode(datagram)) == 2  # VFR_HUD is not wanted by the runtime's link
        before = link.stats.as_dict()
        for _ in range(3):
            link.warm()
        assert link.stats.as_dict() == before
    finally:
        link.close()
    assert len(tlog.read_bytes()) == len(datagram) + 8 * 3  # the three frames once, each with its timestamp


def test_the_warm_ups_period_is_the_median_of_the_last_position_intervals(companion_of):
    """The period is measured on every position, engaged or not: the short first interval (telemetry heard
    before arming) and one late datagram do not move it, and a gap starts it again."""
    pacing = companion_of().stepper.pacing
    t = 100.0
    pacing.time_position(t)
    assert pacing.period_s is None  # one position: no interval yet
    for dt in (0.046, 0.1, 0.1004, 0.0993, 0.1, 0.13, 0.0998):
        t += dt
        pacing.time_position(t)
    assert pacing.period_s == pytest.approx(0.1)
    pacing.schedule(t, lockstep=False)
    assert pacing.warm_due == pytest.approx(t + 0.1 - pacing.lead_ms / 1000.0)
    pacing.schedule(t, lockstep=True)  # never in lockstep
    assert pacing.warm_due == math.inf
    pacing.time_position(t + 5.0)  # a gap: measured again, and no warm-up until then
    assert pacing.period_s is None
    pacing.schedule(t + 5.0, lockstep=False)
    assert pacing.warm_due == math.inf


def test_a_real_time_run_warms_up_and_spins_before_its_steps():
    """Real time (speed-up 4): the period is measured, a warm-up runs before the steps and the spin hands
    over to the step when the telemetry comes; the run ends as runs do and nothing is counted as failed."""
    from _runtime_helpers import runtime_url, start_sim
    from qnav.runtime.run_cli import drive
    from qnav.sim.scenario import Scenario

    sim = start_sim(Scenario(seed=11, obstacles=6, kappa=0.0, max_steps=60), lockstep=False, speedup=4.0)
    try:
        s = drive(load_onnx_policy(str(model_path())), runtime_url(sim),
                  RunOptions(warm_lead_ms=1.0, spin_ms=2.0, connect_timeout_s=20.0))
    finally:
        sim.stop()
    assert s["outcome"] in ("goal", "collision", "max_steps", "timeout") and s["steps"] >= 3
    assert s["warmups"] >= 1 and s["misses"]["hold_inference_failed"] == 0
