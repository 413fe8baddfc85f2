"""``qnav card RUN --out models``: turn a finished training run into the shipped model and its card.

Writes ``<name>.pt`` (weights-only checkpoint: network, config, map, counters — no optimizer or replay,
so it stays small), ``<name>.onnx`` (exported and verified), ``<name>.json`` and ``<name>.md`` (the model
card: config, seed, env steps, updates, wall time, machine, time to 95 %, updates/s, and the three
acceptance evaluations of 1000 held-out episodes each).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
from pathlib import Path

SCENARIOS = {
    "static": {"noise": False, "kappa": 0.0},
    "noise": {"noise": True, "kappa": 0.0},
    "moving_noise": {"noise": True, "kappa": 5.0},
}


def add_card_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="training run folder (holds best.pt, config.toml, eval.json)")
    p.add_argument("--out", default="models", help="folder of the shipped model")
    p.add_argument("--name", default="qnav-default", help="file stem of the shipped model")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per evaluation")
    p.add_argument("--checkpoint", default="checkpoint.pt",
                   help="checkpoint of the run to ship (default: the final one; best.pt: the best periodic eval)")


def cmd_card(args: argparse.Namespace) -> int:
    import torch
    from qnav.export.onnx_export import export_checkpoint
    from qnav.runtime.fileio import machine_description
    from qnav.sim.world import WorldConfig
    from qnav.train import evaluate as ev
    from qnav.train.checkpoint import load_checkpoint, save_checkpoint
    from qnav.train.dqn import TorchPolicy, network_from_checkpoint

    run = Path(args.run)
    src = run / args.checkpoint
    ck = load_checkpoint(src)
    net = network_from_checkpoint(ck, str(src))
    cfg = ck["config"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = TorchPolicy(net)
    results = {}
    for name, opts in SCENARIOS.items():
        wc = WorldConfig(map=cfg["map"], n_balls=cfg["n_balls"], lam=math.inf, **opts)
        summary, _ = ev.evaluate(ev.guarded(policy, args.episodes).act, wc, args.episodes, seed=ev.EVAL_SEED,
                                 with_lattice=name == "static")
        plain, _ = ev.evaluate(policy.act, wc, args.episodes, seed=ev.EVAL_SEED, with_lattice=name == "static")
        summary["without_loop_guard"] = {k: plain[k] for k in ("success", "collision", "timeout",
                                                               "mean_cost_over_lattice", "cost_ratio_of_means")}
        results[name] = summary
        print(f"{name:13s} success {summary['success']:.3f} collision {summary['collision']:.3f} "
              f"timeout {summary['timeout']:.3f} cost/lattice {summary['mean_cost_over_lattice']}")
    counters = ck["counters"]
    evals_path = run / "eval.json"
    history = json.loads(evals_path.read_text()) if evals_path.is_file() else []
    wall = float(counters.get("wall_time", 0.0))
    card = {
        "name": args.name,
        "produced_by": (f"make model: qnav train --config train/configs/fast.toml --out {run}; "
                        f"qnav card {run} --checkpoint {args.checkpoint}"),
        "config": cfg,
        "config_hash": ck.get("config_hash"),
        "world_fingerprint": ck.get("world_fingerprint"),
        "seed": cfg["seed"],
        "map": ck.get("map"),
        "checkpoint": args.checkpoint,
        "env_steps": int(counters["env_steps"]),
        "updates": int(counters["updates"]),
        "episodes": int(counters["episodes"]),
        "wall_time_s": round(wall, 1),
        "updates_per_s": round(counters["updates"] / wall, 1) if wall else None,
        "time_to_95_static_success_s": counters.get("time_to_95"),
        "machine": machine_description(),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "eval": {"episodes": args.episodes, "seed": ev.EVAL_SEED, **results},
        "training_evals": history,
    }
    slim = {k: ck[k] for k in ("arch", "model", "config", "config_hash", "map", "counters", "world_fingerprint")}
    slim["last_eval"] = ck.get("last_eval")
    pt = out / f"{args.name}.pt"
    save_checkpoint(pt, slim)
    rep = export_checkpoint(pt, out / f"{args.name}.onnx", card_eval=card["eval"] | {"training_evals": None})
    card["onnx"] = {"file": f"{args.name}.onnx", "max_abs_dq": rep.verification.max_abs_dq,
                    "verified_states": rep.verification.states,
                    "argmax_mismatches": rep.verification.argmax_mismatches}
    _write(out / f"{args.name}.json", json.dumps(card, indent=1, default=str))
    _write(out / f"{args.name}.md", render_markdown(card))
    print(f"wrote {pt}, {out / (args.name + '.onnx')}, {out / (args.name + '.json')}, {out / (args.name + '.md')}")
    return 0


def render_markdown(card: dict) -> str:
    e = card["eval"]

    def row(name: str, label: str) -> str:
        s = e[name]
        lat = s.get("mean_cost_over_lattice")
        rom = s.get("cost_ratio_of_means")
        return (f"| {label} | {100 * s['success']:.1f} % | {100 * s['collision']:.1f} % "
                f"(ball {100 * s['collision_ball']:.1f}, polygon {100 * s['collision_polygon']:.1f}, "
                f"wall {100 * s['collision_wall']:.1f}) | {100 * s['timeout']:.1f} % | {s['mean_steps']:.1f} | "
                f"{'-' if lat is None else f'{lat:.4f} / {rom:.4f}'} |")

    t95 = card.get("time_to_95_static_success_s")
    lines = [
        f"# Model card: {card['name']}",
        "",
        f"Dueling Double DQN planner for map `{card['map']['name']}` (hash `{card['map']['hash'][:16]}`), "
        f"produced by `{card['produced_by']}`.",
        "",
        f"- config hash `{card['config_hash']}`, seed {card['seed']}, checkpoint `{card['checkpoint']}`",
        f"- {card['env_steps']:,} env steps, {card['updates']:,} updates, {card['episodes']:,} episodes, "
        f"{card['wall_time_s']:.0f} s wall time ({card['updates_per_s']} updates/s)",
        f"- time to 95 % static success (periodic eval, {card['config'].get('eval_episodes', 500)} held-out episodes): "
        f"{'not reached' if t95 is None else f'{t95:.0f} s'}",
        f"- machine: {card['machine']}; torch {card['torch']}",
        f"- ONNX: `{card['onnx']['file']}`, max |ΔQ| vs torch {card['onnx']['max_abs_dq']:.1e} over "
        f"{card['onnx']['verified_states']:,} states, {card['onnx']['argmax_mismatches']} argmax mismatches",
        "",
        f"Evaluation: `qnav eval`, {e['episodes']} episodes each, seeds {e['seed']} + i (disjoint from training), "
        "full map (no λ bound).",
        "",
        "| scenario | success | collision | timeout | mean steps | cost / lattice (mean ratio / ratio of means) |",
        "|---|---|---|---|---|---|",
        row("static", "static, no noise"),
        row("noise", "static, noise P_w = 5 I"),
        row("moving_noise", "moving balls (κ = 5), noise"),
        "",
    ]
    return "\n".join(lines)


def _write(path: Path, text: str) -> None:
    from qnav.runtime.fileio import atomic_write_text

    atomic_write_text(path, text)
