"""``qnav demo``: the whole system in one command.

Starts ``qnav sim`` (default map and scenario, real time) as a subprocess on a free loopback UDP port,
drives it with the runtime (``qnav run``'s loop, in this process) and the shipped model, prints
progress, and leaves in the output folder (default ``runs/demo/``)::

    path.png       the map, the balls' tracks and the robot's path (from the sim's episode record)
    sim.tlog       the simulator's MAVLink log      sim.json   its episode summary
    run.tlog       the runtime's MAVLink log        summary.json   the run summary (latency, misses, ...)

This module only declares arguments at import time.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

from qnav.core.cliargs import add_out_dir, add_quiet, add_switch
from qnav.core.errors import QnavError
from qnav.core.shipped import SHIPPED_MODEL, shipped_model_path

DEFAULT_OUT = Path("runs") / "demo"
_ENDPOINT = re.compile(r"on (udpin:127\.0\.0\.1:(\d+))")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``qnav demo`` flags."""
    p.add_argument("--model", metavar="FILE", help=f"model to run (default: the shipped {SHIPPED_MODEL})")
    add_out_dir(p, str(DEFAULT_OUT), "the demo's pictures, logs and summary")
    p.add_argument("--scenario", metavar="FILE", help="sim scenario (default: the built-in default scenario)")
    p.add_argument("--seed", type=int, help="world seed of the scenario")
    p.add_argument(
        "--speedup", type=float, default=1.0, metavar="X", help="sim real-time speed-up (default 1)"
    )
    add_switch(p, "lockstep", False, "run the sim in lockstep, as fast as possible (default off: real time)")
    p.add_argument("--max-steps", type=int, default=300, metavar="N", help="runtime step limit (default 300)")
    add_quiet(p, "progress lines")


# ----------------------------------------------------------------------------------------- the sim
def _start_sim(args: argparse.Namespace, log_dir: Path) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "qnav.cli", "sim", "--mavlink", "udpin:127.0.0.1:0", "--log", str(log_dir)]
    if args.scenario:
        cmd += ["--scenario", args.scenario]
    if args.seed is not None:
        cmd += ["--seed", str(args.seed)]
    if args.lockstep:
        cmd += ["--lockstep"]
    else:
        cmd += ["--speedup", str(args.speedup)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            m = _ENDPOINT.search(line)
            if m:
                return proc, int(m.group(2))
        if proc.poll() is not None:
            break
    _stop(proc)
    err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
    raise QnavError(f"`qnav sim` did not start: {err[-1] if err else 'no endpoint announced'}")


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


# ------------------------------------------------------------------------------------- the picture
_WHITE, _POLYGON, _BALL_TRACK, _BALL = (255, 255, 255), (120, 120, 130), (250, 190, 190), (215, 60, 60)
_PATH, _START, _GOAL, _OLD_GOAL = (30, 90, 200), (30, 160, 60), (230, 140, 0), (200, 200, 120)


def _stamp_points(img, points, radius: float, color) -> None:
    """Paint discs of ``radius`` px around points (K, 2) (x, y)."""
    import numpy as np

    if len(points) == 0:
        return
    r = int(np.ceil(radius))
    oy, ox = np.mgrid[-r : r + 1, -r : r + 1]
    keep = ox * ox + oy * oy <= radius * radius
    ox, oy = ox[keep], oy[keep]
    p = np.rint(np.asarray(points, dtype=np.float64)).astype(np.int64)
    xs = (p[:, 0:1] + ox[None]).ravel()
    ys = (p[:, 1:2] + oy[None]).ravel()
    h, w = img.shape[:2]
    ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    img[ys[ok], xs[ok]] = color


def _polyline(img, points, width: float, color) -> None:
    import numpy as np

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 1:
        _stamp_points(img, pts, width, color)
        return
    samples = []
    for a, b in itertools.pairwise(pts):
        n = max(2, int(np.hypot(*(b - a)) * 2) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        samples.append(a + t * (b - a))
    if samples:
        _stamp_points(img, np.concatenate(samples), width, color)


def _ring(img, centre, radius: float, width: float, color) -> None:
    import numpy as np

    n = max(16, int(2 * np.pi * radius * 2))
    ang = np.linspace(0, 2 * np.pi, n)
    pts = np.asarray(centre, dtype=np.float64) + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    _stamp_points(img, pts, width, color)


def render_path_png(sim_summary: dict, world_map, path: Path, episode: int = -1) -> None:
    """Draw one episode of a sim summary on its map and write a PNG (atomically)."""
    import numpy as np
    from qnav.core import model
    from qnav.link.tlog import atomic_write_bytes
    from qnav.sim import clearance, geometry

    ep = sim_summary["episodes"][episode]
    w, h = round(world_map.width), round(world_map.height)
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = _WHITE
    ys, xs = np.mgrid[0:h, 0:w]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    polys = geometry.PolygonSet.from_map(world_map)
    if polys.n_polygons:
        inside = (clearance.point_polygon_distance(centres, polys) <= 0.0).any(axis=1)
        img.reshape(-1, 3)[inside] = _POLYGON
    radius = model.BALL_RADIUS
    for track in ep.get("obstacle_tracks", []):
        pts = track["track"]
        if pts:
            _polyline(img, pts, 1.0, _BALL_TRACK)
            _ring(img, pts[-1], radius, 1.2, _BALL)
    goals = ep.get("goals") or [[0, *ep["goal"]]]
    goal_radius = model.GOAL_RADIUS
    for k, g in enumerate(goals):
        _ring(img, g[1:3], goal_radius, 1.5, _GOAL if k == len(goals) - 1 else _OLD_GOAL)
        _stamp_points(img, [g[1:3]], 3.0, _GOAL if k == len(goals) - 1 else _OLD_GOAL)
    traj = [row[2:4] for row in ep.get("trajectory", [])]
    if traj:
        _polyline(img, traj, 1.6, _PATH)
        _stamp_points(img, traj, 2.5, _PATH)
        _stamp_points(img, [traj[0]], 6.0, _START)
    atomic_write_bytes(path, encode_png(img))


def encode_png(rgb) -> bytes:
    """A minimal PNG encoder: 8-bit RGB, no interlace, filter 0 (numpy array (H, W, 3) uint8)."""
    import struct

    import numpy as np

    h, w = rgb.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), np.ascontiguousarray(rgb).reshape(h, -1)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9))
        + chunk(b"IEND", b"")
    )


# ------------------------------------------------------------------------------------------ handler
def run(args: argparse.Namespace) -> int:
    """Handler of ``qnav demo``: 0 when the robot reached the goal."""
    from qnav.link.tlog import prepare_log_dir
    from qnav.runtime.run_cli import drive, format_result, load_onnx_policy, progress_printer
    from qnav.sim.scenario import load_scenario

    model = Path(args.model) if args.model else shipped_model_path()
    if model is None:
        raise QnavError(
            f"the shipped model {SHIPPED_MODEL} is missing: build it (`qnav card`) or pass --model FILE"
        )
    if not (args.speedup > 0):
        raise QnavError(f"--speedup must be > 0, got {args.speedup!r}")
    policy = load_onnx_policy(str(model))
    scenario = load_scenario(args.scenario)
    world_map = scenario.with_overrides(seed=args.seed).load_map()
    policy.metadata.check_fits(map_hash=world_map.hash, source=str(model))
    out = prepare_log_dir(args.out_dir)
    work = Path(tempfile.mkdtemp(prefix=".demo-", dir=out))
    try:
        return _demo(args, policy, model, world_map, out, work, drive, format_result, progress_printer)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _demo(
    args, policy, model, world_map, out: Path, work: Path, drive, format_result, progress_printer
) -> int:
    from qnav.runtime.run_cli import options_from_args

    quiet = args.quiet
    sim_dir = work / "sim"
    proc, port = _start_sim(args, sim_dir)
    if not quiet:
        print(
            f"qnav demo: `qnav sim` on udpin:127.0.0.1:{port} "
            f"({'lockstep' if args.lockstep else 'real time'}), "
            f"model {model}",
            flush=True,
        )
    run_args = argparse.Namespace(
        goal=None,
        budget_ms=10.0,
        max_steps=args.max_steps,
        telemetry_timeout=0.5,
        heartbeat_timeout=3.0,
        connect_timeout=15.0,
        arm_timeout=10.0,
        resend_hz=20.0,
        lockstep=None,
        no_loop_guard=False,
        map_origin_ned=(0.0, 0.0),
    )
    options = options_from_args(run_args, None if quiet else progress_printer())
    options.arena_px = (float(world_map.width), float(world_map.height))
    try:
        summary = drive(
            policy,
            f"udpout:127.0.0.1:{port}",
            options,
            tlog_path=work / "run.tlog",
            summary_path=work / "run.json",
        )
    finally:
        _stop(proc)
    sim_files = sorted(sim_dir.glob("qnav-sim-*"))
    tlogs = [f for f in sim_files if f.suffix == ".tlog"]
    jsons = [f for f in sim_files if f.suffix == ".json"]
    if not tlogs or not jsons:
        raise QnavError(f"`qnav sim` wrote no logs into {sim_dir} (exit code {proc.returncode})")
    targets = {
        "sim.tlog": tlogs[-1],
        "sim.json": jsons[-1],
        "run.tlog": work / "run.tlog",
        "summary.json": work / "run.json",
    }
    for name, src in targets.items():
        os.replace(src, out / name)
    sim_summary = json.loads((out / "sim.json").read_text())
    render_path_png(sim_summary, world_map, out / "path.png")
    print(format_result(summary), flush=True)
    print(
        f"qnav demo: results in {out}/\n"
        f"  path on the map  {out / 'path.png'}\n"
        f"  tlogs            {out / 'sim.tlog'} (sim), {out / 'run.tlog'} (runtime)\n"
        f"  summaries        {out / 'summary.json'} (runtime), {out / 'sim.json'} (sim)",
        flush=True,
    )
    with contextlib.suppress(OSError):
        sim_dir.rmdir()
    return 0 if summary["outcome"] == "goal" else 1
