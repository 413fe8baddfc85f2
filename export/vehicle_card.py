"""``qnav vehicle-card``: the card of the vehicle-aware planner — a shipped network with the vehicle guard
(runtime/vehicle_guard.py) — evaluated in the rover world of every fitted parameter set (docs/vehicle.md).

The planner is two files and a setting: the network (``--model``, with its fallback), the rover set the guard
predicts with (``core/vehicles/NAME.json``) and the guard's configuration. The card records all three (file
hashes, parameters, the fit's error), and for each set the rover world's three six-ball scenarios with the
guard, plus the bare network's static ones, 1000 held-out episodes each.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from qnav.agent import evaluate as ev
from qnav.agent.evaluate import SCENARIOS
from qnav.core.bounds import CORE
from qnav.core.errors import QnavError
from qnav.export.model_card import SCENARIO_LABELS, pct

#: The card's scenarios: the model card's three, in the rover world.
_KEEP = ("success", "collision", "collision_ball", "collision_polygon", "collision_wall", "timeout", "mean_steps",
         "mean_path_cost_success")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="models/qnav-distilled.onnx", metavar="FILE",
                   help="the network the guard serves (default: the shipped models/qnav-distilled.onnx)")
    p.add_argument("--rovers", default="ardupilot,px4", metavar="NAMES",
                   help="the fitted parameter sets to evaluate in (default ardupilot,px4)")
    p.add_argument("--speed", type=CORE.arg("cruise_speed_ms"), default=2.0, metavar="M/S",
                   help="the rovers' cruise speed (default 2)")
    p.add_argument("--episodes", type=CORE.arg("episodes"), default=1000, help="episodes per scenario (default 1000)")
    p.add_argument("--out-dir", default="models", help="where NAME.json and NAME.md go (default models)")
    p.add_argument("--name", default="qnav-rover", help="the card's name (default qnav-rover)")


def evaluate_rover(policy, map_name: str, params, episodes: int) -> dict:
    """The three six-ball scenarios with the guard and the bare network's static one, for one rover set."""
    from qnav.core import model as M
    from qnav.sim.rover_world import RoverWorldConfig
    from qnav.sim.world import WorldConfig

    rover = RoverWorldConfig(params=params)
    out: dict = {}
    for name, opts in SCENARIOS.items():
        wc = WorldConfig(map=map_name, n_balls=M.DEFAULT_BALLS, **opts)
        guarded = ev.vehicle_guarded(policy, wc, rover)
        t0 = time.monotonic()
        s, _ = ev.evaluate(policy.act, wc, episodes, rover=rover, carrots=guarded.carrots)
        out[name] = {k: s[k] for k in _KEEP} | {
            "overridden": guarded.overridden / max(guarded.reports, 1),
            "brakes": guarded.brakes / max(guarded.reports, 1), "wall_s": round(time.monotonic() - t0, 1)}
        print(f"{params.name} {name}: success {s['success']:.3f} collision {s['collision']:.3f} "
              f"timeout {s['timeout']:.3f}", flush=True)
    wc = WorldConfig(map=map_name, n_balls=M.DEFAULT_BALLS, **SCENARIOS["static"])
    bare, _ = ev.evaluate(policy.act, wc, episodes, rover=rover)
    out["static_bare"] = {k: bare[k] for k in _KEEP}
    return out


def cmd_vehicle_card(args: argparse.Namespace) -> int:
    from qnav.core.fileio import atomic_write_text, file_sha256, machine_description
    from qnav.core.kinematics import PARAMS_DIR, load_rover_params
    from qnav.core.maps import builtin_map_names
    from qnav.runtime.vehicle_guard import ESCAPE_CLEARANCE_PX, FALLBACK_TIERS, REST_SPEED_PX, VehicleGuardConfig

    model = Path(args.model)
    if model.suffix != ".onnx" or not model.exists():
        raise QnavError(f"--model {model}: needs an exported .onnx model")
    policy = ev.load_policy(model)
    map_name = policy.metadata.map_name
    if map_name not in builtin_map_names():
        raise QnavError(f"{model}: trained on map {map_name!r}, which is not a built-in map")
    t0 = time.monotonic()
    rovers = {}
    for name in [n.strip() for n in args.rovers.split(",") if n.strip()]:
        params = load_rover_params(name).with_speed(args.speed)
        source = PARAMS_DIR / f"{name}.json"
        fit = json.loads(source.read_text()).get("fit", {}) if source.exists() else {}
        rovers[name] = {"params": params.as_dict(), "fit_error_m": fit.get("error_m"), "fit_drives": fit.get("drives"),
                        "eval": evaluate_rover(policy, map_name, params, args.episodes)}
    card = {
        "name": args.name, "planner": "network + vehicle guard (runtime/vehicle_guard.py)",
        "model": {"file": model.name, "sha256": file_sha256(model)},
        "fallback": policy.fallback_summary() if hasattr(policy, "fallback_summary") else None,
        "guard": {**asdict(VehicleGuardConfig()), "fallback_tiers": FALLBACK_TIERS,
                  "escape_clearance_px": ESCAPE_CLEARANCE_PX, "rest_speed_px": REST_SPEED_PX},
        "map": map_name, "speed_ms": args.speed, "episodes": args.episodes, "seed": ev.EVAL_SEED,
        "rovers": rovers, "machine": machine_description(), "wall_s": round(time.monotonic() - t0, 1),
        "command": f"qnav vehicle-card --model {args.model} --rovers {args.rovers} --speed {args.speed:g} "
                   f"--episodes {args.episodes}",
    }
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / f"{args.name}.json", json.dumps(card, indent=1) + "\n")
    atomic_write_text(out / f"{args.name}.md", render(card))
    print(f"wrote {out / args.name}.json and .md", flush=True)
    return 0


def render(card: dict) -> str:
    g = card["guard"]
    lines = [
        f"# Model card: {card['name']} (the vehicle-aware planner)", "",
        f"The vehicle-aware planner: the network `{card['model']['file']}` (sha256 `{card['model']['sha256'][:16]}…`"
        + (f", with its fallback `{card['fallback']['file']}`" if card.get("fallback") else "")
        + ") with the vehicle guard (runtime/vehicle_guard.py, docs/vehicle.md), which checks every carrot against "
        "the rover's predicted path with the fitted parameter set of the autopilot it drives. Produced by "
        f"`{card['command']}`.", "",
        f"- guard: horizon {g['horizon_reports']} reports of {g['report_period_s']:g} s ({g['substeps']} model steps "
        f"each), carrots at {', '.join(f'{v:g}' for v in g['carrot_lengths_px'])} px per direction, margins "
        f"{g['margin_px']:g} px static / {g['ball_margin_px']:g} px ball, then the tiers "
        f"{', '.join(f'{a:g}/{b:g}' for a, b in g['fallback_tiers'])} px, the brake, and the escape over "
        f"{g['escape_reports']} reports",
        f"- world: map `{card['map']}`, six balls, the rover world (sim/rover_world.py) at {card['speed_ms']:g} m/s; "
        f"{card['episodes']} held-out episodes per scenario, seeds {card['seed']} + i",
        f"- machine: {card['machine']}; {card['wall_s']:.0f} s wall for the whole card", "",
        "| rover set | scenario | success | collision (ball / polygon / wall) | timeout | mean reports | "
        "carrot moved by the guard |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in card["rovers"].items():
        for key, label in [*SCENARIO_LABELS.items(), ("static_bare", "static, the bare network")]:
            s = r["eval"][key]
            moved = pct(s["overridden"]) if "overridden" in s else "-"
            lines.append(f"| `{name}` | {label} | {pct(s['success'])} | {pct(s['collision'])} "
                         f"({pct(s['collision_ball'])} / {pct(s['collision_polygon'])} / {pct(s['collision_wall'])}) "
                         f"| {pct(s['timeout'])} | {s['mean_steps']:.0f} | {moved} |")
    lines += ["", "The rover sets (core/vehicles/, fitted to recorded SITL drives: docs/vehicle.md):", ""]
    for name, r in card["rovers"].items():
        e = r.get("fit_error_m") or {}
        err = f"; fit error per world step p50 {e['p50']:.3f} m, p95 {e['p95']:.3f} m" if e else ""
        params = ", ".join(f"{k} {v:.3g}" for k, v in r["params"].items() if k != "name")
        lines.append(f"- `{name}`: {params}{err}")
    return "\n".join(lines) + "\n"
