"""Rejection notices under a fuzz: at most one STATUSTEXT per kind and second, at the sim and at the runtime.

The notices are counted where they arrive — the sim's genuine client, the sim the runtime talks to — over real
loopback sockets, classified by their text (:mod:`qnav.bench.hostile_notices`), and judged on the clock the
sender's limiter runs on, so that no load of the machine can move them: the sim's limiter runs on the
simulated clock here, which a lockstep sim advances one step per genuine setpoint and which the client reads
off the stream (a notice comes after the step whose time it was sent at); the runtime's is frozen, so that
a whole run is one window and may carry one notice per kind. (Both run on the wall clock in use.)
"""

from __future__ import annotations

import socket

import numpy as np
import pytest
from _runtime_helpers import model_path
from _sim_client import SimClient
from qnav.agent import evaluate as ev
from qnav.bench.hostile_input import companion_goals, hostile_datagrams, templates, vehicle_lookalikes
from qnav.bench.hostile_notices import NoticeCount, max_in_window, notice_kind
from qnav.link.notices import NoticeLimiter
from qnav.link.protocol import RUNTIME_COMPONENT_ID, mavlink
from qnav.link.tlog import read_tlog
from qnav.runtime.options import RunOptions
from qnav.runtime.run_cli import drive, load_onnx_policy
from qnav.sim.scenario import Scenario
from qnav.sim.sitl import SimConfig, VehicleSim

DATAGRAMS = 20_000


def test_the_window_is_half_open_and_slides():
    assert max_in_window([]) == 0
    assert max_in_window([0.0, 1.0, 2.0, 3.0]) == 1  # exactly the interval apart: never in one window
    assert max_in_window([0.0, 1.5, 2.4, 5.0]) == 2
    assert max_in_window([1999, 3, 0, 999, 1000], window=1000) == 3  # 0, 3, 999


def test_the_limiter_counts_its_interval_from_the_send():
    now = [0.0]
    limiter = NoticeLimiter(clock=lambda: now[0])
    assert limiter.due("mode") and not limiter.due("mode") and limiter.due("arm")
    now[0] = 0.5  # the send took until 0.5: the next notice of these kinds only from 1.5
    limiter.settle()
    now[0] = 1.25
    assert not limiter.due("mode")
    now[0] = 1.5
    assert limiter.due("mode") and limiter.due("arm")
    assert limiter.suppressed == 2 and limiter.sent == {"mode": 2, "arm": 2}


@pytest.mark.timeout(300)
def test_a_fuzz_at_the_sim_gives_at_most_one_notice_per_kind_and_second():
    """2·10⁴ fuzzed datagrams at an unsigned lockstep sim, 100 before each genuine step (20 s of sim time): every
    kind the fuzz provokes arrives at the genuine client at most once in any second of the limiter's clock, and
    again each second while it is provoked; every notice the limiter let through arrived."""
    sc = Scenario(map="default", obstacles=6, kappa=5.0, noise=True, seed=21)
    sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0,
                               failsafe_timeout_s=0.0))
    sim.notices = NoticeLimiter(clock=lambda: sim.clock.seconds)
    sim.start()
    port = int(sim.endpoint.rsplit(":", 1)[1])
    client = SimClient(port)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng, frames = np.random.default_rng(1234), templates()
    try:
        client.heartbeat()
        first = client.collect_step(after_ms=-1)
        client.arm()
        client.guided()
        targets = np.random.default_rng(5).uniform(-3.0, 3.0, (DATAGRAMS // 100, 2))
        for k in range(DATAGRAMS // 100):
            for d in hostile_datagrams(rng, 100, frames, 1000):
                sock.sendto(d, ("127.0.0.1", port))
            client.step_to(first.ne[0] + targets[k, 0], first.ne[1] + targets[k, 1], timeout=60.0)
        client.sync()
        assert sim.snapshot()["handler_errors"] == 0, sim.first_handler_error
    finally:
        client.close()
        sock.close()
        sim.stop()
    at_ms: dict[str, list[int]] = {}
    step_ms = 0
    for m in client.history:  # in the order received: a notice after the telemetry of the step it was sent in
        if m.get_type() == "LOCAL_POSITION_NED":
            step_ms = m.time_boot_ms
        elif m.get_type() == "STATUSTEXT":
            kind, is_notice = notice_kind(m.text)
            if is_notice:
                at_ms.setdefault(kind, []).append(step_ms)
    assert step_ms == 100 * DATAGRAMS // 100
    assert {k: max_in_window(t, window=1000) for k, t in at_ms.items()} == dict.fromkeys(at_ms, 1)
    assert len(at_ms) >= 5, at_ms
    assert sum(len(t) >= 15 for t in at_ms.values()) >= 5, at_ms  # re-sent each second while provoked
    assert sim.notices.suppressed > 3 * sum(map(len, at_ms.values()))
    assert sum(map(len, at_ms.values())) == sum(sim.notices.sent.values())


@pytest.mark.timeout(300)
def test_a_fuzz_at_the_runtime_gives_at_most_one_notice_per_kind_and_second(tmp_path):
    """2·10⁴ fuzzed datagrams at `qnav run`'s socket over unsigned lockstep episodes, goals outside the map for
    the companion among them: each run (its limiter's clock frozen: one window) sends the sim at most one notice
    of each kind, however many goals it refused."""
    policy = load_onnx_policy(str(model_path()))
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = templates(senders=((255, 190), (42, 7))) + vehicle_lookalikes(forger) + companion_goals()
    rng = np.random.default_rng(99)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent, refused, runs, counts = 0, 0, 0, NoticeCount()
    while sent < DATAGRAMS:
        sc = Scenario(seed=ev.EVAL_SEED + runs, obstacles=6, kappa=5.0, noise=True, max_steps=300)
        sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0,
                                   log_dir=tmp_path / str(runs))).start()

        def at_step(p, sim=sim) -> None:
            nonlocal sent
            if sim.link.transport.peers and sent < DATAGRAMS:
                for d in hostile_datagrams(rng, 50, frames, 1000):
                    sock.sendto(d, sim.link.transport.peers[0])
                sent += 50

        try:
            s = drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}",
                      RunOptions(progress=at_step, budget_ms=10_000.0, telemetry_timeout_s=30.0,
                                 heartbeat_timeout_s=30.0, connect_timeout_s=30.0, notice_clock=lambda: 0.0))
        finally:
            sim.stop()
        refused += s["sanitised"].get("goal_message_outside_arena", 0)
        parser = mavlink.MAVLink(None)
        counts.add_instance([(0.0, m.text) for _, f in read_tlog(sim.tlog_path) for m in parser.parse_buffer(f) or []
                             if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == RUNTIME_COMPONENT_ID])
        runs += 1
    sock.close()
    report = counts.report()
    assert report["kinds"]["goal outside the map"]["count"] >= runs // 2, report
    assert report["max_per_kind_per_1s"] == 1, report
    assert refused > 5 * report["total"], (refused, report)
