"""Arguments and handlers of ``qnav train`` and ``qnav eval`` (torch is imported only where needed)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from qnav.cluster import add_ray_arguments, ray_address
from qnav.core.bounds import CORE
from qnav.core.cliargs import add_dynamics_arguments, add_out_dir, add_quiet, add_switch
from qnav.core.errors import QnavError
from qnav.sim.bounds import SIM
from qnav.train.bounds import DISTILL, TRAIN


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="TOML config (e.g. train/configs/fast.toml)")
    add_out_dir(p, None, "the run into (config, metrics, checkpoints, evaluations), e.g. runs/NAME")
    p.add_argument("--seed", type=CORE.arg("seed"), help="override the config's seed")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--time-limit", type=TRAIN.arg("time_limit_s"), help="override time_limit_s (seconds of wall time)")
    p.add_argument("--steps", type=TRAIN.arg("total_env_steps"), help="override total_env_steps")
    p.add_argument("--map", help="override the map (a built-in name or a map JSON file): train for your own map")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, VALUE in TOML syntax (e.g. --set n_envs=32); repeatable")
    add_quiet(p, "progress bar")


def config_overrides(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs as a dict, each value read as a TOML value."""
    import tomllib

    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise QnavError(f"--set expects KEY=VALUE, got {pair!r}")
        try:
            out[key] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise QnavError(f"--set {key}: {text!r} is not a TOML value (strings need quotes)") from None
    return out


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from qnav.train.config import TrainConfig
    from qnav.train.dqn import train

    if args.out_dir is None:
        raise QnavError("--out-dir is required (the run folder, e.g. runs/NAME)")
    cfg = TrainConfig.load(args.config)
    overrides = config_overrides(args.set)
    if args.map is not None:
        overrides["map"] = args.map
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.time_limit is not None:
        overrides["time_limit_s"] = args.time_limit
    if args.steps is not None:
        overrides["total_env_steps"] = args.steps
    cfg = TrainConfig.from_dict(dataclasses.asdict(cfg) | overrides, "command line")
    result = train(cfg, args.out_dir, resume=args.resume, progress=not args.quiet)
    ev = result["final_eval"]
    print(f"done: {result['counters']['env_steps']} env steps, {result['counters']['updates']} updates, "
          f"{result['wall_time']:.0f} s; greedy success {ev['success']:.3f} on {ev['episodes']} held-out episodes")
    print(f"checkpoints: {Path(args.out_dir) / 'checkpoint.pt'}, {Path(args.out_dir) / 'best.pt'}")
    return 0


#: The committed distillation config (``make distilled``), the default of ``qnav distill --config``.
DISTILL_CONFIG = Path(__file__).resolve().parent / "configs" / "distill.toml"


def add_distill_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("teacher_positional", nargs="?", metavar="TEACHER",
                   help="the teacher: a .pt checkpoint or a training run folder (its best.pt), e.g. "
                        "models/qnav-default.pt")
    p.add_argument("--teacher", metavar="FILE|DIR", help="the teacher, as an option (the same as TEACHER)")
    p.add_argument("--config", default=None,
                   help="distillation config TOML (default: the committed train/configs/distill.toml)")
    p.add_argument("--width", type=DISTILL.arg("width"), help="override the student's hidden width (config key width)")
    p.add_argument("--layers", type=DISTILL.arg("depth"),
                   help="override the student's number of hidden layers (config key depth)")
    add_out_dir(p, None, "the distillation run into (config, metrics, checkpoints, student.pt), e.g. runs/NAME")
    p.add_argument("--seed", type=CORE.arg("seed"), help="override the config's seed")
    p.add_argument("--resume", action="store_true", help="continue the run in --out-dir from its checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, VALUE in TOML syntax (e.g. --set dagger_rounds=2); repeatable")
    add_quiet(p, "progress bar")


def cmd_distill(args: argparse.Namespace) -> int:
    import dataclasses

    from qnav.train.distill import DistillConfig, distill, summary_line

    if args.teacher is not None and args.teacher_positional is not None:
        raise QnavError("give the teacher once (TEACHER or --teacher)")
    teacher = args.teacher if args.teacher is not None else args.teacher_positional
    if teacher is None:
        raise QnavError("the teacher is required: qnav distill TEACHER (a .pt checkpoint or a run folder)")
    if args.out_dir is None:
        raise QnavError("--out-dir is required (the run folder, e.g. runs/NAME)")
    cfg = DistillConfig.load(args.config or DISTILL_CONFIG)
    overrides = config_overrides(args.set)
    for key, value in (("width", args.width), ("depth", args.layers), ("seed", args.seed)):
        if value is not None:
            overrides[key] = value
    cfg = DistillConfig.from_dict(dataclasses.asdict(cfg) | overrides, "command line")
    summary = distill(cfg, teacher, args.out_dir, resume=args.resume, progress=not args.quiet)
    print(summary_line(summary))
    print(f"student: {Path(args.out_dir) / 'student.pt'} (ship it: qnav card --run {args.out_dir} "
          "--checkpoint student.pt --name NAME)")
    return 0


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="a .pt checkpoint or an exported .onnx model")
    p.add_argument("--episodes", type=CORE.arg("episodes"), default=1000, help="episodes to evaluate (default 1000)")
    add_switch(p, "noise", False, "process noise P_w = 5 I (default off)")
    p.add_argument("--kappa", type=SIM.arg("kappa"), default=0.0, help="ball step length κ in px (0: static)")
    p.add_argument("--obstacles", type=SIM.arg("obstacles"), default=None,
                   help="number of balls, 0..6 (default: 6, the paper's; a count above the model's trained "
                        "maximum is reported)")
    p.add_argument("--seed", type=CORE.arg("seed"), default=None, help="seed of episode 0 (episode i uses seed + i)")
    p.add_argument("--map", default=None, help="map (default: the model's)")
    add_switch(p, "lattice", True, "compare static episodes with the lattice optimum (default on)")
    p.add_argument("--exact", action="store_true",
                   help="also compare each successful static episode with the exact shortest path "
                        "(tangent visibility graph; needs scipy)")
    add_switch(p, "loop-guard", True, "the deployed planner's guard (runtime/loop_guard.py; default on); "
               "--no-loop-guard evaluates the bare network")
    add_dynamics_arguments(p, "the rover world")
    add_switch(p, "vehicle-guard", True, "with --dynamics rover: the deployed rover planner, the network with the "
               "vehicle guard (runtime/vehicle_guard.py; default on; the loop guard is for the point robot); "
               "--no-vehicle-guard evaluates the bare network")
    p.add_argument("--json", help="also write the results as JSON to this file")
    p.add_argument("--episodes-json", help="write per-episode records as JSON to this file")
    add_ray_arguments(p, "the episodes in chunks of --chunk-episodes (the same results as here)")
    p.add_argument("--chunk-episodes", type=TRAIN.arg("chunk_episodes"), default=None,
                   help="episodes per Ray task (default: two tasks per CPU of the cluster, at least 100 each)")
    add_quiet(p, "progress lines (with --ray)")


def model_world_defaults(path: str, policy=None) -> dict:
    """Map and obstacle count a model was trained with (from ONNX metadata or the checkpoint).

    ``policy``: the already loaded model of ``path``, if any (an ONNX file is then not opened again).
    """
    p = Path(path)
    if p.suffix == ".onnx":
        from qnav.runtime.policy import OnnxPolicy

        meta = (policy if isinstance(policy, OnnxPolicy) else OnnxPolicy(p)).metadata
        from qnav.core.maps import builtin_map_names, load_map

        name = meta.map_name if meta.map_name in builtin_map_names() else "default"
        if load_map(name).hash != meta.map_hash:
            raise QnavError(f"{p}: trained on map {meta.map_name!r} which is not available here")
        return {"map": name, "max_trained_balls": meta.max_trained_balls}
    from qnav.agent.checkpoint import load_checkpoint, trained_ball_counts

    cfg = load_checkpoint(p).get("config", {})
    return {"map": cfg.get("map", "default"), "max_trained_balls": max(trained_ball_counts(cfg))}


def more_balls_than_trained(n_balls: int, max_trained: int) -> str | None:
    """The one-line notice when a world holds more balls than the model was trained for (else None)."""
    if n_balls <= max_trained:
        return None
    return (f"note: the world has {n_balls} balls, the model was trained with at most {max_trained}: "
            "its obstacle slots beyond that never held a ball in training")


def cmd_eval(args: argparse.Namespace, exact=None) -> int:
    """``exact``: the exact-optimum comparison for ``--exact`` (:data:`qnav.agent.evaluate.ExactFn`, a planner,
    handed in by the CLI)."""
    from qnav.agent import evaluate as ev
    from qnav.agent.evaluate import load_policy
    from qnav.sim.world import WorldConfig

    policy = load_policy(args.model)
    defaults = model_world_defaults(args.model, policy)
    from qnav.core import model as M

    wc = WorldConfig(
        map=args.map or defaults["map"],
        n_balls=M.DEFAULT_BALLS if args.obstacles is None else args.obstacles,
        kappa=args.kappa, noise=args.noise, lam=math.inf,
    )
    wc.validate()
    notice = more_balls_than_trained(wc.n_balls, defaults["max_trained_balls"])
    if notice:
        print(notice, file=sys.stderr)
    seed = ev.EVAL_SEED if args.seed is None else args.seed
    lattice = args.lattice and not args.noise and args.kappa == 0
    act = ev.guarded(policy, args.episodes).act if args.loop_guard else policy.act
    if args.exact and (args.noise or args.kappa):
        raise QnavError("--exact compares static episodes without noise (drop --noise / --kappa)")
    address = ray_address(args.ray)
    rover = _rover_world(args)
    if rover is not None and address is not None:
        raise QnavError("--dynamics rover evaluates here, not on Ray (drop --ray)")
    guarded_rover = ev.vehicle_guarded(policy, wc, rover) if rover is not None and args.vehicle_guard else None
    if rover is not None:
        act, args.loop_guard = policy.act, False  # the loop guard's memory is of B-steps, not of reports
    if address is None:
        summary, records = ev.evaluate(act, wc, args.episodes, seed=seed, with_lattice=lattice, exact=exact,
                                       rover=rover, carrots=None if guarded_rover is None else guarded_rover.carrots)
    else:
        from qnav.train.eval_ray import evaluate_on_ray

        summary, records = evaluate_on_ray(
            address, args.model, wc, args.episodes, seed, lattice, args.loop_guard, exact, args.chunk_episodes,
            None if args.quiet else lambda msg: print(f"qnav eval: {msg}", file=sys.stderr, flush=True))
    summary.update(model=str(args.model), seed=seed, noise=args.noise, kappa=args.kappa, n_balls=wc.n_balls,
                   map=wc.map, loop_guard=args.loop_guard,
                   max_trained_balls=defaults["max_trained_balls"],
                   more_balls_than_trained=notice is not None, fallback=_fallback_of(policy),
                   dynamics=args.dynamics, rover=None if rover is None else rover.params.as_dict(),
                   vehicle_guard=_vehicle_guard_summary(guarded_rover))
    print(format_summary(summary))
    if args.json:
        _write_json(args.json, summary)
    if args.episodes_json:
        _write_json(args.episodes_json, [r.evaluation() for r in records])
    return 0


def _rover_world(args: argparse.Namespace):
    """The rover world's options of ``--dynamics rover`` (None for the point world)."""
    from qnav.core.kinematics import rover_of_options
    from qnav.sim.rover_world import RoverWorldConfig

    params = rover_of_options(args.dynamics, args.rover, args.rover_speed)
    return None if params is None else RoverWorldConfig(params=params)


def _vehicle_guard_summary(guarded) -> dict | None:
    """The vehicle guard's settings and how often it overrode the network (None without it)."""
    if guarded is None:
        return None
    from dataclasses import asdict

    reports = max(guarded.reports, 1)
    return {**asdict(guarded.guard.config), "reports": guarded.reports,
            "overridden": guarded.overridden / reports, "brakes": guarded.brakes / reports}


def _fallback_of(policy) -> dict | None:
    """An ONNX model's fallback (core/fallback.py) as the summary names it; None for none or a torch model."""
    summary = getattr(policy, "fallback_summary", None)
    return None if summary is None else summary()


def format_summary(s: dict) -> str:
    def pct(x: float) -> str:
        return f"{100 * x:6.2f} %"

    rows = [
        ("episodes", str(s["episodes"])),
        ("success", pct(s["success"])),
        ("collision", pct(s["collision"])),
        ("  ball", pct(s["collision_ball"])),
        ("  polygon", pct(s["collision_polygon"])),
        ("  wall", pct(s["collision_wall"])),
        ("timeout", pct(s["timeout"])),
        ("mean steps", f"{s['mean_steps']:.2f}"),
        ("mean path cost (success)",
         "-" if s["mean_path_cost_success"] is None else f"{s['mean_path_cost_success']:.1f} px"),
        ("cost / lattice optimum", "-" if s["mean_cost_over_lattice"] is None
         else f"{s['mean_cost_over_lattice']:.4f} mean of ratios, {s['cost_ratio_of_means']:.4f} ratio of means "
              f"(over {s['lattice_compared']} episodes)"),
    ]
    if s.get("mean_cost_over_exact") is not None:
        rows.append(("cost / exact optimum", f"{s['mean_cost_over_exact']:.4f} mean of ratios, min "
                     f"{s['min_cost_over_exact']:.4f} (to the goal ball's edge, over {s['exact_compared']} episodes)"))
    width = max(len(k) for k, _ in rows)
    head = (f"qnav eval  model={s.get('model')}  map={s.get('map')}  balls={s.get('n_balls')}"
            f"  noise={s.get('noise')}  kappa={s.get('kappa')}"
            f"  loop_guard={s.get('loop_guard')}"
            + (f"  dynamics=rover ({s['rover']['name']}, {s['rover']['max_speed']:g} m/s)" if s.get("rover") else "")
            + (f"  vehicle_guard=on (overrode {100 * s['vehicle_guard']['overridden']:.1f} % of reports, braked "
               f"{100 * s['vehicle_guard']['brakes']:.1f} %)" if s.get("vehicle_guard") else "")
            + (f"  fallback={s['fallback']['file']} (gap {s['fallback']['min_gap_q']:g})" if s.get("fallback") else ""))
    return "\n".join([head] + [f"  {k:<{width}}  {v}" for k, v in rows])


def _write_json(path: str, data) -> None:
    from qnav.core.fileio import atomic_write_json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, data)
