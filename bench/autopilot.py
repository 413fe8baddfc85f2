"""``qnav bench autopilot``: drive a real autopilot SITL (ArduPilot Rover or PX4 SIH rover) with a model
beside ``qnav sim --perception``, over scenarios across the map, and tabulate every drive.

One autopilot process serves all drives (its EKF takes ~45 s to converge on ArduPilot). Per drive:

1. a control link (the autopilot's spare port) drives the vehicle to the drive's start with plain GUIDED /
   OFFBOARD position targets (the world is virtual, so it crosses the polygons freely), holds and disarms it;
2. a perception component starts around the vehicle with the drive's scenario (six balls; static, or moving
   at κ = 5 — the trained ratio, one ball step per B of travel);
3. the runtime (``qnav run``'s loop, in this process) connects to the perception, checks the model against
   it, engages (GUIDED or OFFBOARD, arm) and drives until an outcome;
4. the control link watches the vehicle for :data:`SETTLE_S` after the end: how far it still moved.

The same scenarios then run in ``qnav sim`` lockstep (the point robot of training), and the outcome
agreement between the two is reported. Results go to ``OUT/drives.json`` and ``OUT/drives.md``.
Nothing of the autopilot is in this repository: pass its binary (docs/runtime.md has the build notes).
"""


from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from qnav.bench.autopilot_oa import add_oa_arguments, drive_oa_all, oa_label, oa_params
from qnav.bench.autopilot_report import plot_drives, report, write_drives
from qnav.bench.autopilot_sitl import (
    AUTOPILOTS,
    GOTO_TOLERANCE_M,
    MAX_INSTANCE,
    PX4_SPEED_LIM_MS,
    ROVER_WP_SPEED_MS,
    SETTLE_S,
    Autopilot,
    AutopilotError,
    Control,
    Px4Sih,
    reposition,
    scenario_of,
)
from qnav.bench.autopilot_sitl import STILL_M as STILL_M  # re-exported: tests/test_autopilot_sitl.py
from qnav.bench.bounds import BENCH, CORE, RUNTIME, SIM
from qnav.core.cliargs import add_out_dir, add_quiet
from qnav.core.errors import QnavError
from qnav.core.fileio import atomic_write_text, machine_description, make_folder, remove_stale_temps
from qnav.core.frames import MapFrame
from qnav.core.shipped import SHIPPED_MODEL, shipped_model_path

#: Scenarios whose start is closer than this (m) to a polygon, wall or ball are redrawn by default: a car's
#: footprint. Repositioning may miss the start by up to GOTO_TOLERANCE_M: the drive starts where it stopped.
START_CLEARANCE_M = 1.0
#: Map px of the autopilot's home (its EKF origin, LOCAL_NED 0, 0): the centre of the default map.
HOME_PX = (300.0, 300.0)


@dataclass
class Drive:
    """One drive's scenario and what happened."""

    index: int
    kind: str  # "static" | "moving"
    seed: int
    start_px: list[float]
    goal_px: list[float]
    balls_px: list[list[float]]
    kappa: float
    outcome: str = ""
    world_outcome: str = ""
    steps: int = 0
    time_s: float = 0.0
    latency_p50_us: float | None = None
    latency_p99_us: float | None = None
    over_budget: int = 0
    #: Where the drive really began (repositioning stops within GOTO_TOLERANCE_M of the start).
    actual_start_px: list[float] | None = None
    moved_after_end_m: float | None = None
    #: Metres moved in the last second of the settle window: ≈ 0 for a vehicle that stopped.
    moved_last_second_m: float | None = None
    mode_after_end: str = ""
    lockstep_outcome: str = ""
    #: The same scenario in ``qnav sim --dynamics rover`` lockstep with the autopilot's fitted parameters, from
    #: where the drive really started.
    rover_lockstep_outcome: str = ""
    world_steps: int = 0
    reports: int = 0
    #: Metres the vehicle travelled while the world ran (world steps × 3 m, give or take one step).
    travelled_m: float = 0.0
    #: The perception's link to the vehicle (a connection string).
    perception_url: str = ""
    notes: list[str] = field(default_factory=list)
    #: The vehicle's reported positions while the world ran (px, 0.1 px), as the perception saw them.
    path_px: list[list[float]] = field(default_factory=list)
    #: Who planned: "qnav" (the model through the runtime) or "ardupilot-oa" (ArduPilot's object avoidance).
    planner: str = "qnav"
    #: What a collision hit: "ball", "polygon" or "wall" (the perception's label).
    collision_kind: str = ""
    #: The least distance (m) to any obstacle along the path up to the outcome (0: contact), and its parts.
    min_clearance_m: float | None = None
    min_static_clearance_m: float | None = None
    min_ball_clearance_m: float | None = None
    #: Path length (m) from the actual start until the goal ball was entered, the exact shortest path (m)
    #: of the scenario from there (balls where they began), and their ratio.
    path_m: float | None = None
    exact_m: float | None = None
    path_ratio: float | None = None
    #: Seconds of vehicle time from engagement to the last report, and to the goal (goal drives).
    driven_s: float | None = None
    time_to_goal_s: float | None = None
    #: CPU s per s of driving: the SITL process (all of ArduPilot and its simulated vehicle), and the planner's
    #: own — qnav: the runtime's inference (mean × steps); OA: ArduPilot's "avoidance" thread.
    sitl_cpu_s_per_s: float | None = None
    planner_cpu_s_per_s: float | None = None
    #: OA drives: the fence uploaded and read back, the parameters read back before the drive.
    oa: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ scenarios
def drive_scenarios(n_static: int, n_moving: int, obstacles: int, seed: int, kappa: float,
                    start_clearance_px: float = 0.0) -> list[Drive]:
    """Starts, goals and balls as training draws them, across the map, from seed ``seed`` on; a draw whose
    start lies closer than ``start_clearance_px`` to a polygon, a wall or a ball's edge is skipped (its seed
    with it), so that a car-like vehicle has room to turn, and so is one whose start the repositioning
    tolerance could leave inside the goal ball (it would count as a goal without a drive)."""
    from qnav.sim.clearance import static_clearance
    from qnav.sim.environment import SimEnvironment
    from qnav.sim.scenario import Scenario

    drives: list[Drive] = []
    s = seed
    while len(drives) < n_static + n_moving:
        moving = len(drives) >= n_static
        env = SimEnvironment(Scenario(map="default", seed=s, obstacles=obstacles, kappa=0.0), record=False)
        w = env.world
        clear = float(static_clearance(env.pos[None], w.polys, w.map.width, w.map.height)[0])
        if len(env.balls):
            clear = min(clear, float(np.linalg.norm(env.balls - env.pos, axis=1).min()) - w.config.ball_radius)
        far = float(np.linalg.norm(env.goal - env.pos)) >= w.config.goal_radius + GOTO_TOLERANCE_M / 0.1
        if clear >= start_clearance_px and far:  # a start the repositioning could leave inside the goal: redrawn
            drives.append(Drive(len(drives), "moving" if moving else "static", s, env.pos.tolist(),
                                env.goal.tolist(), env.balls.tolist(), kappa if moving else 0.0))
        s += 1
    return drives


def lockstep_outcome(policy, d: Drive, rover=None, max_steps: int = 300, guard: dict | None = None) -> str:
    """The same scenario in ``qnav sim`` lockstep: the point robot of training, or (``rover``, a
    :class:`~qnav.core.kinematics.RoverParams`) the fitted rover from where the drive really started, with the
    drive's runtime step limit ``max_steps`` and its planner options ``guard`` (the vehicle guard)."""
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive
    from qnav.sim.sitl import SimConfig, VehicleSim

    scenario = scenario_of(d).with_overrides(max_steps=300)
    options = RunOptions(connect_timeout_s=20)
    if rover is not None:
        start = d.actual_start_px or d.start_px
        scenario = scenario.with_overrides(max_steps=0, start=tuple(start))
        options = RunOptions(connect_timeout_s=20, max_steps=max_steps, **(guard or {}))
    sim = VehicleSim(SimConfig(scenario=scenario, mavlink="udpin:127.0.0.1:0", lockstep=True, lockstep_timeout_s=0.0,
                               rover=rover)).start()
    try:
        summary = drive(policy, f"udpout:127.0.0.1:{sim.endpoint.rsplit(':', 1)[1]}", options)
    finally:
        sim.stop()
    return str(summary["outcome"])


# ------------------------------------------------------------------------------------------ one drive
def run_drive(
    policy, autopilot: Autopilot, control: Control, d: Drive, origin_ned, max_steps: int, progress=None,
    guard: dict | None = None, tlog: Path | None = None,
) -> dict:
    """Reposition, drive ``d`` and watch the vehicle after; fills ``d`` and returns the run summary.
    ``guard``: RunOptions fields other than qnav run's defaults (the guard's margins, the waypoint radius);
    ``tlog``: the runtime's tlog of the drive (what ``qnav rover fit`` reads)."""
    from qnav.bench.autopilot_score import cpu_per_second, process_cpu_s, score_drive
    from qnav.runtime.options import RunOptions
    from qnav.runtime.run_cli import drive
    from qnav.sim.perception import PerceptionConfig, PerceptionSim

    d.actual_start_px = reposition(control, d.start_px, d.goal_px)
    perception = PerceptionSim(PerceptionConfig(
        scenario=scenario_of(d), vehicle=autopilot.perception_url, mavlink="udpin:127.0.0.1:0",
        map_origin_ned=origin_ned,
    )).start()
    t0 = time.monotonic()
    cpu0 = process_cpu_s(autopilot.proc.pid) if autopilot.proc is not None else None
    try:
        url = f"udpout:127.0.0.1:{perception.endpoint.rsplit(':', 1)[1]}"
        summary = drive(policy, url, RunOptions(map_origin_ned=origin_ned, arm_timeout_s=120.0, connect_timeout_s=60.0,
                                                max_steps=max_steps, progress=progress,
                                                **(guard or {})), tlog_path=tlog)
        d.time_s = round(time.monotonic() - t0, 2)
        end_ms = perception.snapshot()["time_ms"]
        if autopilot.proc is not None:
            d.sitl_cpu_s_per_s = cpu_per_second(cpu0, process_cpu_s(autopilot.proc.pid), d.time_s)
        moved, still, d.mode_after_end = control.watch(SETTLE_S)
        d.moved_after_end_m, d.moved_last_second_m = round(moved, 3), round(still, 3)
    finally:
        snap, path = perception.snapshot(), perception.path()
        perception.stop()
    d.outcome, d.steps = str(summary["outcome"]), int(summary["steps"])
    d.world_outcome, d.world_steps, d.reports = str(snap["outcome"]), int(snap["world_steps"]), int(snap["reports"])
    d.travelled_m = round(float(snap["travelled_px"]) * control.frame.scale, 2)
    d.path_px = [[round(x, 1), round(y, 1)] for x, y in path]
    d.perception_url = autopilot.perception_url
    lat = summary["latency_us"]["telemetry_in_to_setpoint_out"]
    d.latency_p50_us, d.latency_p99_us = lat["p50"], lat["p99"]
    d.over_budget = int(summary["misses"]["hold_over_budget"])
    if summary.get("outcome_detail"):
        d.notes.append(str(summary["outcome_detail"]))
    score_drive(d, perception, control.frame.scale, end_ms)
    inference = summary["latency_us"]["inference"]["mean"]
    if inference is not None and d.driven_s:
        d.planner_cpu_s_per_s = round(inference * 1e-6 * d.steps / d.driven_s, 6)
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--autopilot", choices=sorted(AUTOPILOTS), required=True,
                   help="which SITL the binary is (qnav-sim: `qnav sim --no-world` stands in, no binary; it checks "
                        "the harness, not an autopilot)")
    p.add_argument("--binary", metavar="PATH",
                   help="the SITL binary (ArduPilot build/sitl/bin/ardurover, PX4 build/px4_sitl_default/bin/px4)")
    p.add_argument("--model", metavar="FILE", help="model to drive with (default: the shipped one)")
    p.add_argument("--static", type=BENCH.arg("drives"), default=20, metavar="N", help="static drives (default 20)")
    p.add_argument("--moving", type=BENCH.arg("drives"), default=10, metavar="N", help="moving drives (default 10)")
    p.add_argument("--kappa", type=SIM.arg("kappa"), default=5.0, help="ball step of the moving drives, px (default 5)")
    p.add_argument("--obstacles", type=SIM.arg("obstacles"), default=6, metavar="K", help="balls per drive (default 6)")
    p.add_argument("--seed", type=CORE.arg("seed"), default=1000, help="first scenario seed (default 1000)")
    p.add_argument("--max-steps", type=RUNTIME.arg("max_steps"), default=900, help="runtime step limit (default 900)")
    p.add_argument("--start-clearance", type=BENCH.arg("start_clearance_m"), default=START_CLEARANCE_M, metavar="M",
                   help=f"skip drawn scenarios whose start is closer than M metres to a polygon, wall or ball "
                        f"(default {START_CLEARANCE_M:g}: a car needs room to turn; 0 keeps every draw)")
    p.add_argument("--perception-link", choices=("udpin", "udpout"), default="udpin",
                   help="PX4 only: the perception listens for PX4's onboard link (udpin:127.0.0.1:14540, "
                        "default) or sends to it (udpout:127.0.0.1:14580)")
    p.add_argument("--guard-margin", type=RUNTIME.arg("guard_margin_px"), metavar="PX",
                   help="the runtime's --guard-margin (default: qnav run's)")
    p.add_argument("--ball-margin", type=RUNTIME.arg("ball_margin_px"), metavar="PX",
                   help="the runtime's --ball-margin (default: qnav run's)")
    p.add_argument("--waypoint-radius", type=RUNTIME.arg("waypoint_radius_px"), metavar="PX",
                   help="the runtime's --waypoint-radius (default: qnav run's, 0)")
    p.add_argument("--speed", type=CORE.arg("cruise_speed_ms"), metavar="M/S",
                   help=f"the vehicle's cruise speed (PX4 RO_SPEED_LIM, default {PX4_SPEED_LIM_MS:g}; ArduPilot "
                        f"WP_SPEED, default {ROVER_WP_SPEED_MS:g})")
    p.add_argument("--instance", type=BENCH.arg("instance"), default=0, metavar="N",
                   help=f"autopilot instance 0..{MAX_INSTANCE}: its own ports, so that two benches run side by side "
                        "(ArduPilot -I N: tcp 5762/5763 + 10 N; PX4 -i N: udp 14540 + N, GCS 18570 + N)")
    p.add_argument("--rover", metavar="NAME|FILE",
                   help="rover parameters of the `qnav sim --dynamics rover` lockstep beside each drive "
                        "(default: the autopilot's fitted set, docs/vehicle.md)")
    p.add_argument("--vehicle-guard", action=argparse.BooleanOptionalAction, default=None,
                   help="drive with the runtime's vehicle guard on the --rover set (runtime/vehicle_guard.py; default: "
                        "on where the autopilot has a fitted set, docs/vehicle.md); --no-vehicle-guard: the bare "
                        "network's carrots with the loop guard")
    p.add_argument("--tlogs", action=argparse.BooleanOptionalAction, default=True,
                   help="keep the runtime's tlog of every drive in OUT/tlogs/ (default on: `qnav rover fit` reads "
                        "them)")
    p.add_argument("--lockstep-only", action="store_true",
                   help="drive nothing: run the lockstep comparisons again for the drives OUT/drives.json holds "
                        "(e.g. with a newly fitted --rover) and rewrite drives.json and drives.md")
    p.add_argument("--drives", metavar="I,J,...", type=parse_indices,
                   help="drive only these drive indices of the scenario list (default: all)")
    p.add_argument("--resume", action="store_true",
                   help="keep the drives OUT/drives.json already holds (same scenarios), drive the rest")
    add_oa_arguments(p)
    add_out_dir(p, "runs/autopilot", "drives.json, drives.md and the autopilot's log")
    add_quiet(p, "progress lines")


def parse_indices(text: str) -> list[int]:
    """``--drives``: comma-separated non-negative integers."""
    try:
        out = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        out = []
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected drive indices like 0,11,18, got {text!r}")
    return out


def session_frame(origin: tuple[float, float] | None = None) -> tuple[MapFrame, tuple[float, float]]:
    """The map frame of a session: the autopilot's home (EKF origin) at map px :data:`HOME_PX`, or (``origin``)
    the map's bottom-left corner at that LOCAL_NED (north, east)."""
    scale = MapFrame.for_map(600).scale
    if origin is None:
        origin = (-(600.0 - HOME_PX[1]) * scale, -HOME_PX[0] * scale)
    return MapFrame.for_map(600, offset_ne=origin), origin


def _finished_drives(path: Path, drives: list[Drive]) -> dict[int, dict]:
    """The drives a previous run finished on the same scenarios (index here → its fields), from its
    drives.json; a drive is matched by its scenario, whatever its index there."""
    try:
        old = json.loads(path.read_text())["drives"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    scenario = ("kind", "seed", "start_px", "goal_px", "balls_px", "kappa", "planner")
    done = {}
    for rec in old:
        if not isinstance(rec, dict) or rec.get("outcome") in (None, "", "error", "interrupted"):
            continue
        rec = {"planner": "qnav", **rec}  # drives.json written before there was a choice of planner
        for d in drives:
            if d.index not in done and all(rec.get(k) == getattr(d, k) for k in scenario):
                done[d.index] = {k: v for k, v in rec.items() if k in vars(d) and k != "index"}
                break
    return done


def _rover_set(args: argparse.Namespace) -> str | None:
    """``--rover``, else the autopilot's fitted set where there is one (None: no set to use)."""
    from qnav.core.kinematics import builtin_rover_names

    return args.rover or (args.autopilot if args.autopilot in builtin_rover_names() else None)


def _rover_for(args: argparse.Namespace, speed_ms: float):
    """The lockstep's rover parameters at the drives' cruise speed (None when no set is there to use)."""
    from qnav.core.kinematics import load_rover_params

    name = _rover_set(args)
    return None if name is None else load_rover_params(name).with_speed(speed_ms)


def _vehicle_guard_set(args: argparse.Namespace) -> str | None:
    """The rover set the runtime's vehicle guard drives with (``--vehicle-guard``: by default the lockstep's
    set where there is one), or None: the network's own carrots."""
    name = _rover_set(args)
    if args.vehicle_guard and name is None:
        raise AutopilotError("--vehicle-guard needs a rover set: pass --rover NAME|FILE")
    return name if args.vehicle_guard is not False else None


def run(args: argparse.Namespace) -> int:
    from qnav.core.fileio import file_sha256
    from qnav.runtime.run_cli import load_onnx_policy

    out = make_folder(args.out_dir)
    remove_stale_temps(out)  # what a killed bench's last atomic write left
    oa = args.planner == "ardupilot-oa"
    if oa and (args.autopilot != "ardupilot" or args.lockstep_only):
        raise AutopilotError("--planner ardupilot-oa drives --autopilot ardupilot only, and has no --lockstep-only")
    model = args.model or shipped_model_path()
    if model is None and not oa:
        raise AutopilotError(f"no model: pass --model FILE (no shipped {SHIPPED_MODEL} here)")
    policy = None if oa else load_onnx_policy(str(model))
    if args.binary is None and args.autopilot != "qnav-sim":
        raise AutopilotError(f"--autopilot {args.autopilot} needs --binary PATH (its SITL binary)")
    autopilot = AUTOPILOTS[args.autopilot](None if args.binary is None else Path(args.binary), out / "sitl",
                                           args.instance)
    frame, origin = session_frame(autopilot.map_origin_ned)
    drives = drive_scenarios(args.static, args.moving, args.obstacles, args.seed, args.kappa,
                             args.start_clearance / frame.scale)
    for d in drives:
        d.planner = args.planner
    speed = args.speed if args.speed is not None else (
        PX4_SPEED_LIM_MS if isinstance(autopilot, Px4Sih) else ROVER_WP_SPEED_MS)
    rover = _rover_for(args, speed)
    if args.perception_link == "udpout":
        if not isinstance(autopilot, Px4Sih):
            raise AutopilotError("--perception-link udpout: PX4 only (ArduPilot's perception link is TCP)")
        autopilot.perception_url = autopilot.perception_udpout
    done = _finished_drives(out / "drives.json", drives) if args.resume or args.lockstep_only else {}
    for d in drives:
        if d.index in done:
            vars(d).update(done[d.index])
    guard = {k: v for k, v in (("guard_margin_px", args.guard_margin), ("ball_margin_px", args.ball_margin),
                               ("waypoint_radius_px", args.waypoint_radius)) if v is not None}
    vehicle = None if oa else _vehicle_guard_set(args)
    if vehicle is not None:
        guard.update(vehicle_guard=vehicle, vehicle_speed_ms=speed)
    todo = [d for d in drives if d.index not in done and (args.drives is None or d.index in args.drives)]
    header = {"autopilot": autopilot.name, "machine": machine_description(load=True), "speed_ms": speed,
              "planner": oa_label(args) if oa else "qnav",
              "model": None if oa else {"file": Path(model).name, "sha256": file_sha256(Path(model))},
              "lockstep_rover": None if rover is None or oa else rover.as_dict(), "instance": args.instance,
              "start_clearance_m": args.start_clearance, "max_steps": args.max_steps, "vehicle_guard": vehicle}
    if oa:
        header["oa"] = {"oa_type": args.oa_type, "params": oa_params(args), "arena_fence": args.oa_arena_fence}
    if args.lockstep_only:
        if not done:
            raise AutopilotError(f"--lockstep-only: no finished drives of these scenarios in {out / 'drives.json'}")
        _lockstep_again(args, policy, [d for d in drives if d.index in done], drives, rover, header, out, guard)
    elif oa:
        drive_oa_all(args, autopilot, frame, origin, todo, drives, header, out)
    else:
        _drive_all(args, policy, autopilot, frame, origin, todo, drives, guard, rover, header, out)
    shown = [d for d in drives if d.outcome]
    text = report(shown, f"{autopilot.name}, {header['planner']}", header["machine"], speed)
    atomic_write_text(out / "drives.md", text)
    if shown:
        plot_drives(shown, out / "drives.png", f"{autopilot.name}, {header['planner']}, at {speed:g} m/s: "
                    f"{sum(d.outcome == 'goal' for d in shown)} / {len(shown)} reached the goal "
                    "(blue: the vehicle's path; x: collision)")
    if not args.quiet:
        print(text)
    return 0


def _planner_of(guard: dict) -> dict:
    """The drive options that make the planner (the vehicle guard) for its rover lockstep."""
    return {k: v for k, v in guard.items() if k in ("vehicle_guard", "vehicle_speed_ms")}


def _lockstep_again(args, policy, finished: list[Drive], drives: list[Drive], rover, header: dict, out: Path,
                    guard: dict) -> None:
    """The lockstep outcomes of drives already driven, with this run's rover parameters."""
    old = json.loads((out / "drives.json").read_text())
    header = {**header, "machine": old.get("machine", header["machine"]), "speed_ms": old.get("speed_ms"),
              "model": old.get("model", header["model"])}
    for d in finished:
        d.lockstep_outcome = lockstep_outcome(policy, d)
        d.rover_lockstep_outcome = ("" if rover is None else
                                    lockstep_outcome(policy, d, rover, args.max_steps, _planner_of(guard)))
    write_drives(out, header, drives)


def _drive_all(args, policy, autopilot: Autopilot, frame: MapFrame, origin, todo: list[Drive], drives: list[Drive],
               guard: dict, rover, header: dict, out: Path) -> None:
    """Start the autopilot, drive every drive of ``todo`` (each followed by its lockstep runs), write
    drives.json after each one; stop the autopilot whatever happens."""
    if not todo:
        return
    control = None
    autopilot.start()
    try:
        control = Control(autopilot.control_url, frame, speed_ms=header["speed_ms"], tune=autopilot.tunes_parameters)
        for d in todo:
            autopilot.recover(control)
            tlog = out / "tlogs" / f"drive-{d.index:03d}.tlog" if args.tlogs else None
            if tlog is not None:
                tlog.parent.mkdir(parents=True, exist_ok=True)
            try:
                run_drive(policy, autopilot, control, d, origin, args.max_steps, guard=guard, tlog=tlog)
            except QnavError as exc:
                d.outcome, d.notes = "error", [str(exc)]
            d.lockstep_outcome = lockstep_outcome(policy, d)
            if rover is not None:
                d.rover_lockstep_outcome = lockstep_outcome(policy, d, rover, args.max_steps, _planner_of(guard))
            if not args.quiet:
                print(f"drive {d.index} ({d.kind}): {d.outcome} in {d.steps} steps, {d.time_s:.1f} s; lockstep "
                      f"point {d.lockstep_outcome}, rover {d.rover_lockstep_outcome or '-'}; moved "
                      f"{d.moved_after_end_m} m after", flush=True)
            write_drives(out, header, drives)
    finally:
        if control is not None:
            control.close()
        autopilot.stop()
