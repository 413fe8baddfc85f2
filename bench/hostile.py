"""``qnav bench hostile``: hostile and broken links against ``qnav sim`` and ``qnav run``, measured.

Four measurements (all on loopback, bounded in count and time):

* ``fuzz``: N fuzzed datagrams (random bytes, truncated and bit-flipped frames, unknown ids, bad flags,
  64 KB ``FE 00`` floods, valid-CRC frames with hostile values, frames signed with a wrong key) at the sim
  while a genuine client drives it in lockstep, and at the runtime while it drives episodes. Counted:
  crashes (handler errors, exceptions), non-finite values out, state changes from invalid input (the
  sim's trajectory and balls equal a clean run's; its mode, arming and parameters untouched).
* ``flood``: the genuine telemetry rate of a real-time sim, clean and under 4 × 64 KB of ``FE 00`` per
  second, and a real-time ``qnav run``'s over-budget holds with the flood at its own port.
* ``obstacles``: 65 536 OBSTACLE_DISTANCE_3D with fresh ids stamped 0xFFFFFFFF at the runtime during a
  drive: the step's latency percentiles against its budget.
* ``soak``: episodes in real time (sim speed-up 4) with a fuzzer process beside the genuine traffic:
  the success rate beside ``qnav eval``'s on the same episodes, lost setpoints, and the process RSS.

Results: one JSON line per measurement on stdout and ``OUT/hostile-<what>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from pathlib import Path

import numpy as np
from qnav.bench.bounds import BENCH
from qnav.bench.hostile_input import (
    FLOOD_DATAGRAM,
    GENUINE_KEY,
    companion_goals,
    hostile_datagrams,
    templates,
    vehicle_lookalikes,
)
from qnav.bench.hostile_notices import NoticeCount
from qnav.bench.hostile_senders import Flooder, start_fuzzer
from qnav.core.cliargs import add_out_dir
from qnav.core.errors import QnavError
from qnav.core.fileio import atomic_write_json, machine_description, make_folder
from qnav.link import protocol
from qnav.link.protocol import mavlink


def _finite_telemetry(msgs: list) -> bool:
    """Every float field of every message finite (what the sim sends must never carry NaN or inf)."""
    for m in msgs:
        for name in m.get_fieldnames():
            v = getattr(m, name)
            values = v if isinstance(v, list | tuple) else [v]
            if any(isinstance(x, float) and not math.isfinite(x) for x in values):
                return False
    return True


# ------------------------------------------------------------------------------------------ fuzz: sim
def fuzz_sim(n: int, per_step: int = 100, flood_every: int = 1000, seed: int = 1234) -> dict:
    """``n`` fuzzed datagrams at a lockstep sim, ``per_step`` before each genuine step: half at a signed sim (the
    fuzz forges signatures: everything must be refused unread), half at an unsigned one (its hostile values under
    the vehicle's name reach the handlers, which refuse them with rate-limited notices). Each half is compared
    with a clean run of the same seed and setpoints; the genuine client counts the STATUSTEXTs it received."""
    from qnav.sim.scenario import Scenario

    scenario = Scenario(map="default", obstacles=6, kappa=5.0, noise=True, seed=21)
    notices = NoticeCount()
    halves, t0 = {}, time.monotonic()
    for signed, half in ((True, n - n // 2), (False, n // 2)):
        steps = max(1, half // per_step)
        clean = _sim_drive(scenario, steps, signed, None, per_step, flood_every)
        fuzzed = _sim_drive(scenario, steps, signed, np.random.default_rng(seed), per_step, flood_every)
        notices.add_instance(fuzzed["texts"])
        halves["signed" if signed else "unsigned"] = {"clean": clean, "fuzzed": fuzzed}
    runs = list(halves.values())
    fuzzed_runs = [h["fuzzed"] for h in runs]
    return {
        "what": "fuzz-sim", "datagrams": sum(f["sent"] for f in fuzzed_runs),
        "flood_datagrams": sum(f["floods"] for f in fuzzed_runs), "steps": sum(f["steps"] for f in fuzzed_runs),
        "wall_s": round(time.monotonic() - t0, 1),
        "crashes": sum(f["handler_errors"] for f in fuzzed_runs),
        "non_finite_out": not all(f["finite"] for f in fuzzed_runs),
        "trajectory_equal": all(np.array_equal(h["fuzzed"]["traj"], h["clean"]["traj"]) for h in runs),
        "balls_equal": all(np.array_equal(h["fuzzed"]["balls"], h["clean"]["balls"]) for h in runs),
        # The state a peer can set (parameters, mode, armed) at the end, against the clean run's at its end.
        "state_unchanged": all(h["fuzzed"]["state"] == h["clean"]["state"] for h in runs),
        "state_differences": [f"{name}: {d}" for name, h in halves.items()
                              for d in _differences(h["clean"]["state"], h["fuzzed"]["state"])],
        "state_changed_in_clean_run": [f"{name}: {d}" for name, h in halves.items()
                                       for d in _differences(h["clean"]["state_before"], h["clean"]["state"])],
        "complete_steps": sum(f["complete"] for f in fuzzed_runs),
        "notices": notices.report(),
        "link": {name: h["fuzzed"]["link"] for name, h in halves.items()},
    }


def _sim_drive(scenario, steps: int, signed: bool, rng, per_step: int, flood_every: int) -> dict:
    """One lockstep drive of ``steps`` genuine steps; with ``rng``, ``per_step`` fuzzed datagrams before each."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _sim_client import SimClient  # the tests' independent pymavlink client
    from qnav.sim.sitl import SimConfig, VehicleSim

    key = GENUINE_KEY if signed else None  # the forged frames use another
    sim = VehicleSim(SimConfig(scenario=scenario, mavlink="udpin:127.0.0.1:0", lockstep=True,
                               lockstep_timeout_s=0.0, failsafe_timeout_s=0.0, signing_key=key)).start()
    port = int(sim.endpoint.rsplit(":", 1)[1])
    client = SimClient(port, key=key, receive_times=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    # Unsigned, the forged frames are valid commands of a peer (a disarm, a setpoint): not hostile input there.
    frames = templates(forged=signed)
    sent = floods = 0
    finite, texts = True, []

    def take_history() -> bool:
        texts.extend((m._received, m.text) for m in client.history if m.get_type() == "STATUSTEXT")
        ok = _finite_telemetry(client.history)
        client.history.clear()
        return ok

    try:
        client.heartbeat()
        first = client.collect_step(after_ms=-1)
        client.arm()
        client.guided()
        before = sim.snapshot()
        targets = np.random.default_rng(5).uniform(-3.0, 3.0, (steps, 2))
        traj, balls, complete = [], [], 0
        for k in range(steps):
            if rng is not None:
                for d in hostile_datagrams(rng, per_step, frames, flood_every):
                    sock.sendto(d, ("127.0.0.1", port))
                    floods += d is FLOOD_DATAGRAM
                sent += per_step
            s = client.step_to(first.ne[0] + targets[k, 0], first.ne[1] + targets[k, 1], timeout=60.0)
            complete += len(s.ranges_cm) == 8 and len(s.obstacles) == 6 and s.goal is not None
            traj.append((s.lpn.x, s.lpn.y))
            balls.append([s.obstacles[j] for j in range(6)])
            if k % 100 == 0:
                finite &= take_history()
        client.sync()  # the replies to the last datagrams are in
        finite &= take_history()
        snap = sim.snapshot()
        return {
            "traj": np.array(traj), "balls": np.array(balls), "complete": complete, "sent": sent, "floods": floods,
            "steps": steps, "finite": finite, "handler_errors": snap["handler_errors"], "link": snap["link"],
            "state": {"params": snap["params"], "mode": snap["mode"], "armed": snap["armed"]},
            "state_before": {"params": before["params"], "mode": before["mode"], "armed": before["armed"]},
            "texts": texts,
        }
    finally:
        client.close()
        sock.close()
        sim.stop()


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The keys (dotted) whose values differ between two nested dicts, with both values."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out


# ------------------------------------------------------------------------------------------ fuzz: runtime
def fuzz_runtime(n: int, per_step: int = 50, flood_every: int = 1000, seed: int = 99) -> dict:
    """``n`` fuzzed datagrams at the runtime's own socket, ``per_step`` per step, over lockstep episodes of the
    held-out eval seeds. Odd episodes run signed (sim and runtime share a key): everything of the fuzzer,
    forged signatures included, must be refused. Even ones run unsigned: there a valid frame with the
    vehicle's identity *is* the vehicle (a spoofed HEARTBEAT saying HOLD ends the run as a takeover, which is
    right), so the unsigned fuzzer sends only invalid input under the vehicle's name — NaN and out-of-range
    values, garbage, broken frames — and valid frames of other senders. Both send goals a ground station must
    not set (outside the map, non-finite, another frame) to the runtime; the sim's tlog of each fuzzed episode
    gives the STATUSTEXTs the runtime sent it, with the times it received them."""
    import tempfile

    from qnav.agent import evaluate as ev
    from qnav.core.shipped import shipped_model_path
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive, load_onnx_policy
    from qnav.sim.scenario import Scenario
    from qnav.sim.sitl import SimConfig, VehicleSim

    policy = load_onnx_policy(str(shipped_model_path()))
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    unsigned_frames = templates(senders=((255, 190), (42, 7))) + vehicle_lookalikes(forger) + companion_goals()
    signed_frames = templates(forged=True) + vehicle_lookalikes(forger) + companion_goals()
    key = GENUINE_KEY
    rng = np.random.default_rng(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
    counts = {"sent": 0, "floods": 0, "crashes": 0, "non_finite_setpoints": 0}
    notices = NoticeCount()
    logs = tempfile.TemporaryDirectory(prefix="qnav-fuzz-runtime-")

    def episode(index: int, fuzz: bool) -> tuple[str, list]:
        signed = index % 2 == 1
        frames = signed_frames if signed else unsigned_frames
        sc = Scenario(seed=ev.EVAL_SEED + index, obstacles=6, kappa=5.0, noise=True, max_steps=300)
        sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0,
                                   signing_key=key if signed else None, log_dir=logs.name if fuzz else None)).start()

        def at_step(p) -> None:
            peers = sim.link.transport.peers
            if fuzz and peers and counts["sent"] < n:
                for d in hostile_datagrams(rng, per_step, frames, flood_every):
                    sock.sendto(d, peers[0])
                    counts["floods"] += d is FLOOD_DATAGRAM
                counts["sent"] += per_step

        try:
            drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}",
                  RunOptions(progress=at_step, budget_ms=1000.0, telemetry_timeout_s=5.0, heartbeat_timeout_s=10.0,
                             connect_timeout_s=20.0), signing_key=key if signed else None)
        except Exception:  # a crash of the runtime: counted, the measurement goes on
            counts["crashes"] += 1
        finally:
            counts["non_finite_setpoints"] += sum(v for k, v in sim.vehicle.setpoints_rejected.items() if "finite" in k)
            sim.stop()
        if fuzz:
            notices.add_instance(_texts_received(sim, protocol.RUNTIME_COMPONENT_ID))
        return sim.env.current.outcome, sim.env.current.trajectory

    t0 = time.monotonic()
    episodes, same, outcomes = 0, 0, {}
    while counts["sent"] < n:
        _, clean = episode(episodes, fuzz=False)
        outcome, fuzzed = episode(episodes, fuzz=True)
        same += [row[2:] for row in clean] == [row[2:] for row in fuzzed]  # positions, not receive times
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        episodes += 1
    sock.close()
    logs.cleanup()
    return {"what": "fuzz-runtime", "datagrams": counts["sent"], "flood_datagrams": counts["floods"],
            "episodes": episodes, "outcomes": outcomes,
            "crashes": counts["crashes"], "non_finite_setpoints": counts["non_finite_setpoints"],
            "trajectories_as_clean": same, "notices": notices.report(), "wall_s": round(time.monotonic() - t0, 1)}


def _texts_received(sim, component: int) -> list[tuple[float, bytes]]:
    """(time received, text) of the STATUSTEXTs ``component`` sent a stopped sim, from its tlog (which it then
    removes, with its summary)."""
    from qnav.link.tlog import read_tlog

    parser = mavlink.MAVLink(None)
    out = []
    for t, frame in read_tlog(sim.tlog_path):
        for m in parser.parse_buffer(frame) or []:
            if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == component:
                out.append((t, m.text))
    for path in (sim.tlog_path, sim.summary_path):
        path.unlink(missing_ok=True)
    return out


# ------------------------------------------------------------------------------------------ flood
def flood(seconds: float = 10.0, per_second: int = 4) -> dict:
    """Genuine LOCAL_POSITION_NED rate of a real-time sim, clean and under ``per_second`` × 64 KB of FE 00;
    then a real-time run's over-budget holds with the flood at its socket, against a clean run."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from _sim_client import SimClient
    from qnav.sim.scenario import Scenario
    from qnav.sim.sitl import SimConfig, VehicleSim

    def positions(with_flood: bool) -> int:
        sim = VehicleSim(SimConfig(scenario=Scenario(obstacles=6, kappa=5.0), mavlink="udpin:127.0.0.1:0")).start()
        port = int(sim.endpoint.rsplit(":", 1)[1])
        client = SimClient(port)
        flooder = None
        try:
            client.heartbeat()
            client.collect_step(after_ms=-1)
            if with_flood:
                flooder = Flooder(per_second)
                flooder.aim(("127.0.0.1", port))
            client.drain(0.2)
            t_end = time.monotonic() + seconds
            count = 0
            while time.monotonic() < t_end:
                count += sum(m.get_type() == "LOCAL_POSITION_NED" for m in client._read(t_end - time.monotonic()))
            if flooder:
                flooder.stop()
                if not flooder.sent:
                    raise QnavError(f"the flood was never sent ({flooder.errors} send errors)")
            return count
        finally:
            if flooder and flooder.proc.poll() is None:
                flooder.proc.kill()
            client.close()
            sim.stop()

    clean, flooded = positions(False), positions(True)
    run_clean, run_flooded = _run_holds(None, per_second), _run_holds(True, per_second)
    return {"what": "flood", "seconds": seconds, "flood": f"{per_second} x 64 KB/s FE 00",
            "positions_clean": clean, "positions_flooded": flooded, "ratio": round(flooded / max(1, clean), 3),
            "run_clean": run_clean, "run_flooded": run_flooded,
            "holds_from_flood": run_flooded["holds_in_flood_steps"],
            "holds_from_the_machine": run_flooded["over_budget"] - run_flooded["holds_in_flood_steps"]}


#: A flood datagram sent this long before a step's telemetry arrived can still be in the runtime's way (ms).
FLOOD_WINDOW_MS = 20.0


def _run_holds(with_flood, per_second: int, episodes: int = 5) -> dict:
    """Over-budget holds and stale holds of real-time runs (sim speed-up 1), with or without the flood at the
    runtime's socket. A hold is the flood's when a flood datagram was sent during its step (from the
    telemetry's receipt to the hold setpoint, plus :data:`FLOOD_WINDOW_MS` before it); the others are the
    machine's (another process had the CPU) and counted apart."""
    from qnav.agent import evaluate as ev
    from qnav.core.shipped import shipped_model_path
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive, load_onnx_policy
    from qnav.sim.scenario import Scenario
    from qnav.sim.sitl import SimConfig, VehicleSim

    policy = load_onnx_policy(str(shipped_model_path()))
    total = {"steps": 0, "over_budget": 0, "stale": 0, "goals": 0, "flood_datagrams": 0, "holds_in_flood_steps": 0,
             "holds": []}
    for i in range(episodes):
        sc = Scenario(seed=ev.EVAL_SEED + i, obstacles=6, kappa=5.0, max_steps=300)
        sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0")).start()
        flooders = [Flooder(per_second)] if with_flood else []
        holds_ns: list[tuple[int, float]] = []

        def at_step(p, sim=sim, flooders=flooders, holds_ns=holds_ns, i=i) -> None:
            if p.action < 0:
                holds_ns.append((time.perf_counter_ns(), p.latency_us))
                total["holds"].append([i, p.step, round(p.latency_us)])
            if flooders and not flooders[0].aimed and sim.link.transport.peers:
                flooders[0].aim(sim.link.transport.peers[0])

        try:
            s = drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}",
                      RunOptions(progress=at_step, connect_timeout_s=20.0))
        finally:
            for f in flooders:
                f.stop()
            sim.stop()
        total["steps"] += s["steps"]
        total["over_budget"] += s["misses"]["hold_over_budget"]
        total["stale"] += s["failsafes"]["stale_holds"]
        total["goals"] += s["outcome"] == "goal"
        total["flood_datagrams"] += sum(f.sent for f in flooders)
        sent_ns = [t for f in flooders for t in f.sent_ns]
        total["holds_in_flood_steps"] += sum(
            any(t - (lat_us * 1e3 + FLOOD_WINDOW_MS * 1e6) <= u <= t for u in sent_ns) for t, lat_us in holds_ns)
    if with_flood and not total["flood_datagrams"]:
        raise QnavError("the flood was never sent at the runtime")
    return total


# ------------------------------------------------------------------------------------------ obstacles
def hostile_obstacles(count: int = 65_536) -> dict:
    """``count`` OBSTACLE_DISTANCE_3D with fresh ids stamped 0xFFFFFFFF at the runtime during a real-time drive;
    the step latency it measured, against its budget."""
    from qnav.agent import evaluate as ev
    from qnav.core.shipped import shipped_model_path
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive, load_onnx_policy
    from qnav.sim.scenario import Scenario
    from qnav.sim.sitl import SimConfig, VehicleSim

    policy = load_onnx_policy(str(shipped_model_path()))
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [forger.obstacle_distance_3d_encode(0xFFFFFFFF, 0, mavlink.MAV_FRAME_LOCAL_NED, i % 65_536,
                                                 1.0 + (i % 50), 2.0, 0.0, 0.0, 80.0).pack(forger)
              for i in range(count)]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    per_step = 64 * 48  # 48 datagrams of 64 frames a step: all of them within ~22 steps
    runs = []
    try:
        while sent < count:  # episodes of the held-out seeds until every message is sent
            sc = Scenario(seed=ev.EVAL_SEED + len(runs), obstacles=6, kappa=5.0, max_steps=300)
            sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0")).start()

            def at_step(p, sim=sim) -> None:
                nonlocal sent
                peers = sim.link.transport.peers
                if peers and sent < count:
                    batch = frames[sent : sent + per_step]
                    for j in range(0, len(batch), 64):
                        sock.sendto(b"".join(batch[j : j + 64]), peers[0])
                    sent += len(batch)

            try:
                runs.append(drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}",
                                  RunOptions(progress=at_step, connect_timeout_s=20.0)))
            finally:
                sim.stop()
    finally:
        sock.close()
    lat = [s["latency_us"]["telemetry_in_to_setpoint_out"] for s in runs]
    return {"what": "obstacles", "sent": sent, "episodes": len(runs), "budget_ms": runs[0]["budget_ms"],
            "steps": sum(s["steps"] for s in runs), "outcomes": [s["outcome"] for s in runs],
            "step_p50_us": max(x["p50"] for x in lat), "step_p99_us": max(x["p99"] for x in lat),
            "step_max_us": max(x["max"] for x in lat),
            "over_budget": sum(s["misses"]["hold_over_budget"] for s in runs),
            "max_tracked": max(s["obstacles"]["max_tracked"] for s in runs),
            "evicted": sum(s["sanitised"].get("obstacle_track_evicted", 0) for s in runs)}


# ------------------------------------------------------------------------------------------ soak
def soak(episodes: int = 1000, speedup: float = 4.0, fuzz_per_second: int = 200) -> dict:
    """``episodes`` real-time episodes (fresh sim per held-out eval seed, speed-up ``speedup``) with a fuzzer
    process sending ``fuzz_per_second`` hostile datagrams a second at the sim and the runtime; success beside
    ``qnav eval``'s on the same episodes, lost setpoints, and this process's RSS. As in
    :func:`fuzz_runtime`, odd episodes run signed (everything of the fuzzer, forged signatures and valid frames
    under the vehicle's name included, must be refused) and even ones unsigned (where a valid frame with the
    vehicle's identity *is* the vehicle, so the fuzzer sends only invalid input under its name)."""
    from qnav.agent import evaluate as ev
    from qnav.core.shipped import shipped_model_path
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive, load_onnx_policy
    from qnav.sim.scenario import Scenario
    from qnav.sim.sitl import SimConfig, VehicleSim
    from qnav.sim.world import WorldConfig

    policy = load_onnx_policy(str(shipped_model_path()))
    config = WorldConfig(n_balls=6, kappa=5.0)
    eval_summary, records = ev.evaluate(ev.guarded(policy, episodes).act, config, episodes, seed=ev.EVAL_SEED)
    fuzzer = start_fuzzer(fuzz_per_second)
    outcomes, agree, lost, rss, differing = [], 0, 0, [], []
    t0 = time.monotonic()
    try:
        for i in range(episodes):
            signed = i % 2 == 1
            sc = Scenario(seed=ev.EVAL_SEED + i, obstacles=6, kappa=5.0, max_steps=config.max_steps)
            sim = VehicleSim(SimConfig(scenario=sc, mavlink="udpin:127.0.0.1:0", speedup=speedup,
                                       signing_key=GENUINE_KEY if signed else None)).start()
            told = []

            def at_step(p, sim=sim, told=told, signed=signed) -> None:
                if not told and sim.link.transport.peers:
                    _host, port = sim.link.transport.peers[0][:2]
                    mode = "signed" if signed else "unsigned"
                    fuzzer.stdin.write(f"{sim.endpoint.rsplit(':', 1)[1]} {port} {mode}\n")
                    fuzzer.stdin.flush()
                    told.append(port)

            try:
                s = drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}",
                          RunOptions(progress=at_step, connect_timeout_s=20.0),
                          signing_key=GENUINE_KEY if signed else None)
            finally:
                sim.stop()
            outcome = sim.env.current.outcome
            if outcome != records[i].outcome:
                differing.append([i, "signed" if signed else "unsigned", outcome, records[i].outcome,
                                  s["outcome"], s.get("outcome_detail", "")])
            outcomes.append(outcome)
            agree += (outcome == "goal") == (records[i].outcome == "goal")
            lost += s["misses"]["hold_over_budget"] + s["misses"]["hold_inference_failed"]
            if i % 50 == 0 or i == episodes - 1:
                rss.append((i, _rss_kib()))
    finally:
        fuzzer.stdin.close()
        fuzzer.wait(10)
    success = sum(o == "goal" for o in outcomes) / len(outcomes)
    base = rss[1][1] if len(rss) > 1 else rss[0][1]  # after warm-up (episode 50)
    return {"what": "soak", "episodes": len(outcomes), "speedup": speedup, "fuzz_per_second": fuzz_per_second,
            "success": round(success, 4), "eval_success": round(float(eval_summary["success"]), 4),
            "per_episode_agreement": agree, "differing_episodes": differing[:50], "lost_setpoints": lost,
            "rss_kib": rss,
            "rss_growth": round(rss[-1][1] / base - 1.0, 4), "wall_s": round(time.monotonic() - t0, 1)}


def _rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


# ------------------------------------------------------------------------------------------ CLI
MEASUREMENTS = ("fuzz-sim", "fuzz-runtime", "flood", "obstacles", "soak")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=MEASUREMENTS, help="which measurement")
    p.add_argument("--datagrams", type=BENCH.arg("datagrams"), default=1_000_000, help="fuzz: datagrams (default 10⁶)")
    p.add_argument("--episodes", type=BENCH.arg("soak_episodes"), default=1000, help="soak: episodes (default 1000)")
    add_out_dir(p, "runs/hostile", "hostile-<what>.json")


def run(args: argparse.Namespace) -> int:
    fn = {"fuzz-sim": lambda: fuzz_sim(args.datagrams), "fuzz-runtime": lambda: fuzz_runtime(args.datagrams),
          "flood": flood, "obstacles": hostile_obstacles, "soak": lambda: soak(args.episodes)}[args.what]
    result = dict(fn(), machine=machine_description(load=True))
    atomic_write_json(make_folder(args.out_dir) / f"hostile-{args.what}.json", result)
    print(json.dumps(result), flush=True)
    return 0
