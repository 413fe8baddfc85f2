"""``qnav bench autopilot-table RUN…``: the side-by-side table of ``qnav bench autopilot`` runs — per planner
and autopilot speed: success, collisions by kind, timeouts, path length against the exact shortest path,
time to the goal, minimum clearance, CPU per second of driving — and where one planner beat another on the
same scenario.

Each RUN is a run's folder (its drives.json) or a drives.json. Outcomes are the perception component's (the
same scoring for every planner): ``goal`` and ``collision`` as it reported them; a drive it never saw end is a
timeout when the planner ran out of time (qnav: the runtime's ``max_steps``; ArduPilot's OA: the harness's
``timeout``) and "other" otherwise (the outcome is named).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from qnav.core.errors import QnavError
from qnav.core.fileio import atomic_write_text

#: The first line of the table file (docs/ treats files that begin so as generated output).
HEADER = "# qnav planner comparison: autopilot drives"
TIMEOUTS = ("max_steps", "timeout")
SCENARIO_KEYS = ("kind", "seed", "start_px", "goal_px", "balls_px", "kappa")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="run folders of `qnav bench autopilot` (or drives.json files); the first is set against the "
                        "rest")
    p.add_argument("--drives", metavar="I,J,...", type=_indices,
                   help="only these drive indices of each run (e.g. the drives a sweep shared)")
    p.add_argument("--out", metavar="FILE",
                   help="write the table here too (Markdown), e.g. docs/autopilot/comparison.md")


def _indices(text: str) -> set[int]:
    from qnav.bench.autopilot import parse_indices

    return set(parse_indices(text))


def load_run(path: Path) -> dict:
    file = path / "drives.json" if path.is_dir() else path
    try:
        data = json.loads(file.read_text())
        drives = data["drives"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise QnavError(f"{file}: not a drives.json of `qnav bench autopilot` ({exc})") from None
    data["drives"] = [d for d in drives if isinstance(d, dict) and d.get("outcome") not in (None, "", "error")]
    data["source"] = str(file)
    return data


def classify(d: dict) -> str:
    """goal, collision, timeout or other — the perception's verdict first."""
    world = d.get("world_outcome") or ""
    if world in ("goal", "collision"):
        return world
    if d.get("outcome") in ("goal", "collision"):
        return str(d["outcome"])
    return "timeout" if d.get("outcome") in TIMEOUTS else "other"


def _median(values) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return statistics.median(vals) if vals else None


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "–" if v is None else format(v, spec)


def summarize(drives: list[dict]) -> dict:
    """The row of one set of drives."""
    kinds = [classify(d) for d in drives]
    goals = [d for d, k in zip(drives, kinds, strict=True) if k == "goal"]
    hits = [d.get("collision_kind") or "?" for d, k in zip(drives, kinds, strict=True) if k == "collision"]
    clear = [d.get("min_clearance_m") for d in goals if d.get("min_clearance_m") is not None]
    cpu = _median(d.get("planner_cpu_s_per_s") for d in drives)
    return {
        "n": len(drives), "goal": len(goals), "timeout": kinds.count("timeout"),
        "collisions": {k: hits.count(k) for k in ("ball", "polygon", "wall", "?") if hits.count(k)},
        "other": sorted({str(d.get("outcome")) for d, k in zip(drives, kinds, strict=True) if k == "other"}),
        "ratio": _median(d.get("path_ratio") for d in goals),
        "time": _median(d.get("time_to_goal_s") for d in goals),
        "clear_median": _median(clear), "clear_least": min(clear) if clear else None,
        "planner_cpu_ms": None if cpu is None else cpu * 1000.0,
        "sitl_cpu": _median(d.get("sitl_cpu_s_per_s") for d in drives),
    }


def _row(label: str, run: dict, s: dict) -> str:
    hits = ", ".join(f"{k} {v}" for k, v in s["collisions"].items()) or "0"
    other = f" ({', '.join(s['other'])})" if s["other"] else ""
    n_other = s["n"] - s["goal"] - s["timeout"] - sum(s["collisions"].values())
    return (f"| {label} | {run.get('speed_ms', '–')} | **{s['goal']} / {s['n']}** | {hits} | {s['timeout']} "
            f"| {n_other}{other} | {_fmt(s['ratio'], '.3f')} | {_fmt(s['time'], '.1f')} "
            f"| {_fmt(s['clear_median'])} / {_fmt(s['clear_least'])} | {_fmt(s['planner_cpu_ms'], '.3f')} "
            f"| {_fmt(s['sitl_cpu'], '.3f')} |")


def _key(d: dict) -> str:
    return json.dumps([d.get(k) for k in SCENARIO_KEYS])


def head_to_head(a: dict, b: dict) -> str | None:
    """One line: on the scenarios both runs drove, who reached the goal alone, and who was shorter/faster."""
    da, db = {_key(d): d for d in a["drives"]}, {_key(d): d for d in b["drives"]}
    common = sorted(set(da) & set(db))
    if not common:
        return None
    ga = {k for k in common if classify(da[k]) == "goal"}
    gb = {k for k in common if classify(db[k]) == "goal"}
    both = ga & gb

    def fewer(field: str) -> int:
        return sum(1 for k in both if da[k].get(field) is not None and db[k].get(field) is not None
                   and da[k][field] < db[k][field])

    return (f"{a['label']} vs {b['label']}, {len(common)} common scenarios: both reached the goal in {len(both)}, "
            f"only the first in {len(ga - gb)}, only the second in {len(gb - ga)}; of those both reached, the "
            f"first's path was shorter in {fewer('path_m')}, it arrived sooner in {fewer('time_to_goal_s')} "
            f"and passed nearer an obstacle in {fewer('min_clearance_m')}.")


def table(runs: list[dict]) -> str:
    cols = ("| planner | speed m/s | reached goal | collisions (kind) | timeouts | other | path / exact (median) "
            "| time to goal s (median) | min clearance m (median / least) | planner CPU ms per s | SITL CPU s per s |")
    rule = "|---|---|---|---|---|---|---|---|---|---|---|"
    lines = [HEADER, "", "Written by `qnav bench autopilot-table`; per-drive figures are in each run's drives.json. "
             "Outcomes are the perception component's; path, time and clearance are over the drives that reached "
             "the goal. Planner CPU: qnav — the runtime's inference time per second of driving; ArduPilot's OA — "
             "CPU of its \"avoidance\" thread per second. SITL CPU: the whole ArduPilot process (its simulated "
             "vehicle, EKF and controllers included) per second.", "", "## All drives", "", cols, rule]
    for run in runs:
        lines.append(_row(run["label"], run, summarize(run["drives"])))
    lines += ["", "## By kind of drive", "", cols.replace("| planner |", "| planner, kind |"), rule]
    for run in runs:
        for kind in ("static", "moving"):
            group = [d for d in run["drives"] if d.get("kind") == kind]
            if group:
                lines.append(_row(f"{run['label']}, {kind}", run, summarize(group)))
    pairs = [head_to_head(runs[0], other) for other in runs[1:]]
    if any(pairs):
        lines += ["", "## Head to head", "", *[f"- {p}" for p in pairs if p]]
    lines += ["", "## Runs", ""]
    lines += [f"- {r['label']}: {r['source']} — {r.get('autopilot', '?')}, machine: {r.get('machine', '?')}"
              for r in runs]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    runs = [load_run(Path(p)) for p in args.runs]
    for r in runs:
        if getattr(args, "drives", None):
            r["drives"] = [d for d in r["drives"] if d.get("index") in args.drives]
        r["label"] = str(r.get("planner") or "qnav")
        model = r.get("model") if r["label"] == "qnav" else None
        if isinstance(model, dict) and model.get("file"):
            guard = f" + vehicle guard ({r['vehicle_guard']})" if r.get("vehicle_guard") else ""
            r["label"] = f"qnav ({model['file']}{guard})"
    text = table(runs)
    if args.out:
        atomic_write_text(Path(args.out), text)
    print(text, end="")
    return 0
