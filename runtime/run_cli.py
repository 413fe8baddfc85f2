"""``qnav run``: the companion-computer runtime (torch-free: numpy, onnxruntime, pymavlink).

This module only declares arguments at import time; the handler imports the loop when it runs.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import time
from pathlib import Path

from qnav.core.bounds import CORE
from qnav.core.cliargs import add_switch
from qnav.core.errors import QnavError
from qnav.core.shipped import PAPER_MODEL, SHIPPED_MODEL
from qnav.link.signing import add_signing_arguments
from qnav.runtime.bounds import RUNTIME

DEFAULT_BUDGET_MS = 10.0


def parse_goal(text: str) -> tuple[float, float]:
    """``"X,Y"`` in map px → (x, y)."""
    parts = str(text).replace(" ", "").split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be X,Y in map px (e.g. 500,80), got {text!r}") from None
    bound = CORE["position_px"]
    if not (bound.contains(x) and bound.contains(y)):
        raise argparse.ArgumentTypeError(f"must be X,Y in map px, each {bound.describe()}, got {text!r}")
    return x, y


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``qnav run`` flags."""
    from qnav.runtime.loop_guard import DEFAULT_BALL_MARGIN, DEFAULT_MARGIN
    from qnav.runtime.options import DEFAULT_SPIN_MS, DEFAULT_WARM_LEAD_MS, REWARM_MS

    p.add_argument(
        "--model", metavar="FILE",
        help=f"exported model (.onnx, from `qnav export`; default: the shipped {SHIPPED_MODEL}, the "
        f"paper-sized one is {PAPER_MODEL})",
    )
    p.add_argument(
        "--connect",
        required=True,
        metavar="URL",
        help="vehicle connection: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
        "or a serial device /dev/ttyUSB0[,BAUD]",
    )
    p.add_argument(
        "--goal",
        metavar="X,Y",
        type=parse_goal,
        help="goal in map px (default: the goal the vehicle publishes, qnav sim's DEBUG_VECT GOAL)",
    )
    p.add_argument(
        "--budget-ms",
        type=RUNTIME.arg("budget_ms"),
        default=DEFAULT_BUDGET_MS,
        metavar="B",
        help=f"latency budget per step, telemetry in to setpoint out (default {DEFAULT_BUDGET_MS:g} ms): "
        "a step over it sends a hold setpoint",
    )
    add_signing_arguments(p, "")
    p.add_argument("--log", metavar="DIR", help="write a .tlog of the link and the run summary JSON into DIR")
    p.add_argument("--max-steps", type=RUNTIME.arg("max_steps"), metavar="N", help="stop (HOLD) after N steps")
    p.add_argument(
        "--map", metavar="NAME|FILE", help="the vehicle's map: refuse a model trained on another one"
    )
    p.add_argument(
        "--map-origin-ned",
        type=CORE.arg("map_origin_ned_m"),
        nargs=2,
        metavar=("NORTH", "EAST"),
        default=(0.0, 0.0),
        help="LOCAL_NED position (m) of the map's bottom-left corner (default 0 0)",
    )
    _timeout_arguments(p)
    add_switch(p, "loop-guard", True, "the deployed planner's guard (runtime/loop_guard.py; default on); "
               "--no-loop-guard drives with the bare network")
    p.add_argument("--guard-margin", type=RUNTIME.arg("guard_margin_px"), default=DEFAULT_MARGIN, metavar="PX",
                   help=f"once the world is uncertain, a move needs PX beyond its length free along its range "
                        f"sensor (default {DEFAULT_MARGIN:g}; docs/runtime.md: a car needs more)")
    p.add_argument("--ball-margin", type=RUNTIME.arg("ball_margin_px"), default=DEFAULT_BALL_MARGIN, metavar="PX",
                   help=f"once the world is uncertain, a move's end keeps PX from a ball's edge "
                        f"(default {DEFAULT_BALL_MARGIN:g})")
    p.add_argument("--vehicle-guard", metavar="ROVER",
                   help="check every carrot against the rover's predicted path (runtime/vehicle_guard.py): "
                        "ardupilot, px4 (fitted sets, docs/vehicle.md) or a JSON file; for a car, not a point")
    p.add_argument("--vehicle-speed", type=CORE.arg("cruise_speed_ms"), metavar="M/S",
                   help="with --vehicle-guard: the autopilot's cruise speed (default: the set's)")
    p.add_argument("--waypoint-radius", type=RUNTIME.arg("waypoint_radius_px"), default=0.0, metavar="PX",
                   help="waypoint mode: plan the next move only when the vehicle is within PX of the last target "
                        "(default 0: on every position; a car: docs/runtime.md, 'A real autopilot')")
    p.add_argument("--waypoint-timeout", type=RUNTIME.arg("waypoint_timeout_s"), default=5.0, metavar="S",
                   help="waypoint mode: plan anyway when the last target is S seconds old (default 5)")
    p.add_argument("--warm-lead", type=RUNTIME.arg("warm_lead_ms"), default=DEFAULT_WARM_LEAD_MS, metavar="MS",
                   help="run the step once without effect MS before the next telemetry is due, so that it meets "
                        f"warm caches (default {DEFAULT_WARM_LEAD_MS:g}; 0 off; never in lockstep)")
    p.add_argument("--spin", type=RUNTIME.arg("spin_ms"), default=DEFAULT_SPIN_MS, metavar="MS",
                   help="after the warm-up, poll without sleeping for up to MS until the telemetry comes, re-running "
                        f"the network every {REWARM_MS:g} ms: the core and its caches stay warm, at the cost of up to "
                        f"MS of CPU a step (default {DEFAULT_SPIN_MS:g}; 0: sleep)")
    p.add_argument(
        "--sysid", type=CORE.arg("system_id"), default=1, metavar="N",
        help="own MAVLink system id (default 1, the vehicle's)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def _timeout_arguments(p: argparse.ArgumentParser) -> None:
    """The time-outs, the abnormal end, the re-send rate and lockstep of ``qnav run``."""
    p.add_argument(
        "--telemetry-timeout",
        type=RUNTIME.arg("telemetry_timeout_s"),
        default=0.5,
        metavar="S",
        help="hold when the newest position is older than S wall seconds (default 0.5)",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=RUNTIME.arg("heartbeat_timeout_s"),
        default=3.0,
        metavar="S",
        help="stop when the vehicle's heartbeat is gone for S seconds (default 3)",
    )
    p.add_argument(
        "--world-timeout",
        type=RUNTIME.arg("world_timeout_s"),
        default=3.0,
        metavar="S",
        help="end the run (world_lost) when the range sensors are gone for S seconds while the vehicle still "
        "reports positions (default 3)",
    )
    p.add_argument(
        "--abnormal-end",
        choices=("hold", "leave"),
        default="hold",
        help="after a collision, a lost world or link, a timeout or an error: command HOLD (PX4: AUTO.LOITER) "
        "before stopping (hold, the default) or only stop sending setpoints (leave)",
    )
    p.add_argument(
        "--connect-timeout",
        type=RUNTIME.arg("connect_timeout_s"),
        default=10.0,
        metavar="S",
        help="wait at most S seconds for the vehicle and its telemetry (default 10)",
    )
    p.add_argument(
        "--arm-timeout",
        type=RUNTIME.arg("arm_timeout_s"),
        default=30.0,
        metavar="S",
        help="keep trying to arm for S seconds while the autopilot is not ready (default 30)",
    )
    p.add_argument(
        "--resend-hz",
        type=RUNTIME.arg("resend_hz"),
        default=20.0,
        metavar="HZ",
        help="re-send the current setpoint at HZ between steps (default 20; 0 off; never in lockstep)",
    )
    p.add_argument(
        "--lockstep",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="one setpoint per step, no re-sends (default: ask the vehicle, qnav sim's SIM_LOCKSTEP)",
    )


def _stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime())


def load_onnx_policy(path: str):
    """The model for the runtime: an exported .onnx file (a .pt checkpoint would need torch)."""
    from qnav.runtime.policy import OnnxPolicy

    p = Path(path)
    if p.suffix == ".pt":
        raise QnavError(f"{p}: `qnav run` takes an exported .onnx model (make one with `qnav export {p}`)")
    return OnnxPolicy(p)


def options_from_args(args: argparse.Namespace, progress=None):
    from qnav.runtime.options import RunOptions

    return RunOptions(
        goal_px=args.goal,
        budget_ms=args.budget_ms,
        max_steps=args.max_steps,
        telemetry_timeout_s=args.telemetry_timeout,
        heartbeat_timeout_s=args.heartbeat_timeout,
        world_timeout_s=args.world_timeout,
        abnormal_end=args.abnormal_end,
        connect_timeout_s=args.connect_timeout,
        arm_timeout_s=args.arm_timeout,
        resend_hz=args.resend_hz,
        lockstep=args.lockstep,
        loop_guard=args.loop_guard,
        guard_margin_px=args.guard_margin,
        ball_margin_px=args.ball_margin,
        warm_lead_ms=args.warm_lead,
        spin_ms=args.spin,
        waypoint_radius_px=args.waypoint_radius,
        waypoint_timeout_s=args.waypoint_timeout,
        map_origin_ned=tuple(args.map_origin_ned),
        vehicle_guard=args.vehicle_guard,
        vehicle_speed_ms=args.vehicle_speed,
        progress=progress,
        notice=print_notice,
    ).validate()


def print_notice(line: str) -> None:
    """A run's one-line notices go to stderr, beside the progress lines."""
    print(f"qnav run: {line}", file=sys.stderr, flush=True)


def check_map(policy, map_spec: str | None, options) -> None:
    """``--map``: the model must have been trained on this map; its arena size sets the frame."""
    if map_spec is None:
        return
    from qnav.core.maps import load_map

    world_map = load_map(map_spec)
    policy.metadata.check_fits(map_hash=world_map.hash, source=str(policy.path))
    options.map_hash = world_map.hash
    options.map_spec = map_spec
    options.arena_px = (float(world_map.width), float(world_map.height))


@contextlib.contextmanager
def signals_end_the_run():
    """SIGINT and SIGTERM end the run like Ctrl-C (outcome ``interrupted``, HOLD, logs and summary), in the main
    thread, whatever the process inherited: a background job of a non-interactive shell starts with SIGINT
    ignored, and Python then never raises KeyboardInterrupt on its own. The first signal raises it in the loop;
    later ones are ignored while the run ends (a HOLD's ack is waited for at most
    :data:`qnav.runtime.ends.INTERRUPT_HOLD_WAIT_S`, then the logs are closed and the summary written)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signalled = []

    def handler(signum, frame):
        if not signalled:
            signalled.append(signum)
            raise KeyboardInterrupt

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def drive(
    policy,
    url: str,
    options,
    signing_key: bytes | None = None,
    signing_link_id: int = 0,
    sysid: int = 1,
    tlog_path: str | Path | None = None,
    summary_path: str | Path | None = None,
) -> dict:
    """Open the link, run one :class:`~qnav.runtime.companion.Companion`, close, write the summary JSON."""
    from qnav.core.fileio import atomic_write_json
    from qnav.link.link import MavlinkLink
    from qnav.link.protocol import RUNTIME_COMPONENT_ID
    from qnav.link.signing import check_link_id
    from qnav.runtime.companion import Companion
    from qnav.runtime.options import WANTED
    from qnav.runtime.steplog import StepLog, steps_path_for

    check_link_id(signing_link_id)
    CORE.check("system_id", sysid, "--sysid")
    link = MavlinkLink(url, sysid, RUNTIME_COMPONENT_ID, signing_key, signing_link_id, tlog_path, wanted=WANTED,
                       fast_decode=True)
    steps = StepLog(None if tlog_path is None else steps_path_for(tlog_path))
    with signals_end_the_run():
        try:
            companion = Companion(policy, link, options, steps)
            summary = companion.run()
        finally:
            link.close()
            steps.close()
        if summary_path is not None:
            summary["summary"] = Path(summary_path).name
            summary["steps_log"] = steps.path.name if steps.path is not None and steps.rows else None
            atomic_write_json(summary_path, summary)
    return summary


def format_result(summary: dict) -> str:
    """The closing lines of ``qnav run``."""
    lat = summary["latency_us"]

    def ms(d: dict, key: str) -> str:
        v = d.get(key)
        return "-" if v is None else f"{v / 1000:.3f}"

    step, inf = lat["telemetry_in_to_setpoint_out"], lat["inference"]
    misses = summary["misses"]
    detail = f" ({summary['outcome_detail']})" if summary.get("outcome_detail") else ""
    return (
        f"qnav run: {summary['outcome']}{detail} after {summary['steps']} steps"
        f"{' [lockstep]' if summary.get('lockstep') else ''}\n"
        f"  step latency ms  p50 {ms(step, 'p50')}  p99 {ms(step, 'p99')}  p99.9 {ms(step, 'p99.9')}  "
        f"max {ms(step, 'max')}   inference p50 {ms(inf, 'p50')}  max {ms(inf, 'max')}\n"
        f"  budget {summary['budget_ms']:g} ms: {misses['hold_over_budget']} over-budget holds, "
        f"{misses['hold_inference_failed']} failed inferences, "
        f"{misses['setpoint_after_budget']} late setpoints; "
        f"{summary['failsafes']['stale_holds']} stale-telemetry holds; "
        f"{sum(summary['sanitised'].values())} sanitised values"
        + _fallback_line(summary["model"].get("fallback"))
    )


def _fallback_line(fb: dict | None) -> str:
    if not fb:
        return ""
    return (f"\n  fallback {fb['file']} (the student's best two Q within {fb['min_gap_q']:g}): ran on "
            f"{fb['teacher_ran']} of {fb['inferences']} inferences")


def progress_printer(stream=None, every: int = 10):
    """A progress callback printing one line every ``every`` steps."""
    out = stream or sys.stdout

    def show(p) -> None:
        if p.step == 1 or p.step % every == 0:
            print(
                f"  step {p.step:4d}  at ({p.position_px[0]:6.1f}, {p.position_px[1]:6.1f}) px  "
                f"{p.distance_px:6.1f} px to goal  {p.latency_us / 1000:.2f} ms",
                file=out,
                flush=True,
            )

    return show


def run(args: argparse.Namespace) -> int:
    """Handler of ``qnav run``: 0 when the goal was reached, 1 for any other end, 2 for a usage error."""
    from qnav.link.signing import signing_from_args
    from qnav.link.tlog import prepare_log_dir

    if args.model is None:
        from qnav.core.shipped import shipped_model_path

        found = shipped_model_path()
        if found is None:
            raise QnavError(f"the shipped model {SHIPPED_MODEL} is missing: pass --model FILE")
        args.model = str(found)
    policy = load_onnx_policy(args.model)
    options = options_from_args(args, None if args.quiet else progress_printer())
    check_map(policy, args.map, options)
    key, link_id = signing_from_args(args)
    tlog_path = summary_path = None
    if args.log:
        folder = prepare_log_dir(args.log)
        base = f"qnav-run-{_stamp()}"
        tlog_path, summary_path = folder / f"{base}.tlog", folder / f"{base}.json"
    summary = drive(
        policy, args.connect, options, key, link_id, args.sysid, tlog_path, summary_path
    )
    print(format_result(summary), flush=True)
    if summary_path is not None:
        print(f"  logs: {tlog_path}, {summary_path}", flush=True)
    return 0 if summary["outcome"] == "goal" else 1
