"""Robustness: 100 000 random and mutated datagrams at the sim change nothing a genuine client can see.

A genuine client drives 1000 lockstep steps; before every step a separate hostile socket sends 100
datagrams (random bytes, truncated frames, bad CRCs, wrong target systems, unknown message ids, bad
header flags, NaN fields addressed to the vehicle, junk around valid frames). The trajectory and the ball
tracks must equal those of a clean run with the same seed and setpoints, every step's telemetry must
arrive complete, and the vehicle's state and parameters must be untouched.
"""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest
from _sim_client import SimClient
from qnav.link.protocol import mavlink
from qnav.sim.scenario import Scenario
from qnav.sim.sitl import SimConfig, VehicleSim

STEPS = 1000
PER_STEP = 100
SCENARIO = Scenario(map="default", obstacles=4, kappa=5.0, noise=True, seed=21)


def _templates() -> list[bytes]:
    """Valid frames to mutate: ours, other targets, other senders, NaN fields, MAVLink 1."""
    out = []
    for sysid, compid in ((255, 190), (1, 1), (42, 7), (0, 0)):
        m = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        out += [
            m.heartbeat_encode(6, 8, 0, 0, 0).pack(m),
            m.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(m),
            m.command_long_encode(1, 9, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0).pack(m),
            m.set_position_target_local_ned_encode(
                0, 3, 1, 1, 0x0DF8, 5.0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            ).pack(m),
            m.param_set_encode(2, 1, b"SIM_KAPPA", 0.0, 9).pack(m),
        ]
    nan = math.nan
    m = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    out += [  # addressed to the vehicle, but with NaN fields: must be refused
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DF8, nan, 5.0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(
            m
        ),
        m.set_position_target_local_ned_encode(
            0, 1, 1, 1, 0x0DF8, 5.0, math.inf, 0, 0, 0, 0, 0, 0, 0, 0, 0
        ).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.command_int_encode(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, nan, nan, 0, 0, 0, 0, 0).pack(m),
        m.param_set_encode(1, 1, b"SIM_KAPPA", nan, 9).pack(m),
        m.param_set_encode(1, 1, b"GUID_TIMEOUT", -math.inf, 9).pack(m),
    ]
    v1 = mavlink.MAVLink(None, srcSystem=9, srcComponent=9)
    out.append(v1.heartbeat_encode(6, 8, 0, 0, 0).pack(v1, force_mavlink1=True))
    return out


def _unknown_id(rng: np.random.Generator) -> bytes:
    payload = rng.bytes(int(rng.integers(0, 40)))
    msgid = int(rng.integers(60000, 1 << 24))
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, 0, 255, 190) + msgid.to_bytes(3, "little")
    return header + payload + rng.bytes(2)


def hostile_datagrams(rng: np.random.Generator, n: int, templates: list[bytes]) -> list[bytes]:
    out = []
    for _ in range(n):
        kind = int(rng.integers(0, 10))
        t = templates[int(rng.integers(0, len(templates)))]
        if kind == 0:  # random bytes
            d = rng.bytes(int(rng.integers(1, 300)))
        elif kind == 1:  # truncated frame
            d = t[: int(rng.integers(1, len(t)))]
        elif kind == 2:  # bad CRC / flipped bits
            b = bytearray(t)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
            d = bytes(b)
        elif kind == 3:  # unknown message id
            d = _unknown_id(rng)
        elif kind == 4:  # bad incompatibility flags / absurd length
            b = bytearray(t)
            if b[0] == 0xFD:
                b[2] = int(rng.integers(2, 256))
            b[1] = 255
            d = bytes(b)
        elif kind == 5:  # junk around a valid frame, several frames per datagram
            d = rng.bytes(int(rng.integers(0, 30))) + t + b"\xfd" + rng.bytes(5) + t[: len(t) // 2]
        elif kind == 6:  # oversized datagram, now and then
            d = rng.bytes(int(rng.integers(1000, 4000)))
        else:  # valid frames of other systems, or NaN fields for ours
            d = t
        out.append(d)
    return out


def _drive(with_garbage: bool) -> tuple[np.ndarray, np.ndarray, dict, VehicleSim]:
    sim = VehicleSim(
        SimConfig(scenario=SCENARIO, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0)
    ).start()
    port = int(sim.endpoint.rsplit(":", 1)[1])
    client = SimClient(port)
    hostile = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hostile.bind(("127.0.0.1", 0))
    rng = np.random.default_rng(1234)
    templates = _templates()
    try:
        client.heartbeat()
        first = client.collect_step(after_ms=-1)
        assert client.arm().result == 0 and client.guided().result == 0
        params_before = sim.snapshot()["params"]
        targets = np.random.default_rng(5).uniform(-3.0, 3.0, (STEPS, 2))
        traj, balls, complete = [], [], 0
        sent = 0
        for k in range(STEPS):
            if with_garbage:
                for d in hostile_datagrams(rng, PER_STEP, templates):
                    hostile.sendto(d, ("127.0.0.1", port))
                sent += PER_STEP
            s = client.step_to(first.ne[0] + targets[k, 0], first.ne[1] + targets[k, 1], timeout=30.0)
            assert s.time_ms == 100 * (k + 1)  # exactly one step per genuine setpoint
            complete += len(s.ranges_cm) == 8 and len(s.obstacles) == 4 and s.goal is not None
            traj.append((s.lpn.x, s.lpn.y))
            balls.append([s.obstacles[j] for j in range(4)])
        assert complete == STEPS
        snap = sim.snapshot()
        assert snap["handler_errors"] == 0, sim.first_handler_error
        assert snap["params"] == params_before
        assert snap["mode"] == 15 or snap["crashed"]
        hb = client.wait(lambda m: m.get_type() == "HEARTBEAT", 3.0)
        assert hb.get_srcSystem() == 1
        stats = dict(snap["link"], sent=sent)
        return np.array(traj), np.array(balls), stats, sim
    finally:
        client.close()
        hostile.close()
        sim.stop()


@pytest.mark.timeout(300)
def test_hundred_thousand_hostile_datagrams_change_nothing():
    clean_traj, clean_balls, _, _ = _drive(with_garbage=False)
    traj, balls, stats, sim = _drive(with_garbage=True)
    assert stats["sent"] == STEPS * PER_STEP == 100_000
    np.testing.assert_array_equal(traj, clean_traj)
    np.testing.assert_array_equal(balls, clean_balls)
    # The junk was seen and classified, not silently lost by the kernel.
    assert stats["datagrams"] >= 0.99 * 100_000
    assert stats["bad_frames"] > 1000 and stats["unknown_ids"] > 1000 and stats["truncated"] > 1000
    assert stats["junk_bytes"] > 1_000_000
    # Refused NaN setpoints were counted, never applied.
    assert sum(v for k, v in sim.vehicle.setpoints_rejected.items() if "finite" in k) > 1000
