"""``qnav bench tables``: the paper's comparison tables, measured on this machine in one run.

* Table 1 — static balls, no noise: RRT*, FMT*, RT-RRT*, DQN (+ OMPL's RRT* / FMT* as references, and
  the two lower bounds: the exact visibility-graph optimum and the best 8-action lattice path).
* Table 2 — static balls, process noise P_w = 5 I: CC-RRT*, Robust-FMT*, DQN, with maximum and
  accumulated risk (:mod:`qnav.planners.risk`, the same computation for everyone).
* Table 3 — moving balls (κ = 5 px/step) with noise: DQN, RT-RRT*, CC-RRT* re-planned every step —
  success, collisions, path cost and per-step compute.

Environments (start, goal, six balls by default) are sampled by :class:`qnav.sim.world.BatchWorld` from seeds; every
planner sees the same environments, and trial t of every planner uses the same trial seed (which also
drives the world's noise and ball motion). Path cost is the length until the path first enters the goal
ball. Compute time is CPU time of this process (``time.process_time``); numpy/BLAS/onnxruntime are
limited to one thread, and with ``--jobs J`` environments run in J single-threaded processes.

This module's top level imports only the standard library, so that registering the CLI stays light.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from qnav.core.errors import QnavError
from qnav.core.fileio import atomic_write_bytes

DEFAULT_MODEL = "models/qnav-default.onnx"
#: The paper's run: 100 environments × 50 trials.
FULL_ENVS, FULL_TRIALS = 100, 50
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "ORT_NUM_THREADS",
)


class TablesError(QnavError):
    """A bad option or missing input for ``qnav bench tables``."""


@dataclass(frozen=True)
class TablesConfig:
    """Everything that defines a tables run (recorded in the JSON output)."""

    map: str = "default"
    envs: int = FULL_ENVS
    trials: int = FULL_TRIALS
    jobs: int = 1
    seed: int = 0
    n_balls: int = 6
    rrt_iterations: int = 5000
    fmt_samples: int = 5000
    cc_iterations: int = 5000
    ompl_trials: int = 2
    ompl: bool = True
    step_budget_s: float = 0.05
    replan_iterations: int = 1000
    risk_budget: float = 0.05
    kappa: float = 5.0
    ball_clearance: float = 11.0
    """Margin (px) around the balls for the re-planning planners: two ball steps (2κ) + 1 px, since they
    see only where the balls are now."""
    model: str = DEFAULT_MODEL
    oracle: bool = False
    figures: bool = True
    quick: bool = False

    def validate(self) -> None:
        for name in (
            "envs",
            "trials",
            "jobs",
            "rrt_iterations",
            "fmt_samples",
            "cc_iterations",
            "replan_iterations",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise TablesError(f"--{name.replace('_', '-')} must be a positive integer, got {value!r}")
        if self.ompl_trials < 0:
            raise TablesError(f"--ompl-trials must be ≥ 0, got {self.ompl_trials}")
        if not (self.step_budget_s > 0 and math.isfinite(self.step_budget_s)):
            raise TablesError(f"--step-budget-ms must be positive, got {self.step_budget_s * 1000:g}")
        if not 0 < self.risk_budget < 1:
            raise TablesError(f"--risk-budget must be in (0, 1), got {self.risk_budget}")

    def env_seed(self, env: int) -> int:
        return 1_000_003 * (self.seed + 1) + env

    def trial_seed(self, env: int, trial: int) -> int:
        return 7_919 * self.env_seed(env) + trial + 1


def quick_config(**overrides: object) -> TablesConfig:
    """The CI-sized run (about a minute on 2 cores)."""
    base = TablesConfig(
        envs=3,
        trials=2,
        rrt_iterations=800,
        fmt_samples=1000,
        cc_iterations=800,
        ompl_trials=1,
        step_budget_s=0.02,
        replan_iterations=200,
        quick=True,
    )
    return replace(base, **overrides)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- CLI
def add_tables_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``qnav bench tables``."""
    parser.add_argument("--quick", action="store_true", help="CI-sized run: 3 envs x 2 trials, small budgets")
    parser.add_argument("--envs", type=int, help=f"number of environments (default {FULL_ENVS})")
    parser.add_argument("--trials", type=int, help=f"trials per environment and planner (default {FULL_TRIALS})")
    parser.add_argument("--jobs", type=int, default=1, help="parallel single-threaded worker processes")
    parser.add_argument("--model", default=DEFAULT_MODEL, help="trained DQN (ONNX) for the DQN rows")
    parser.add_argument(
        "--oracle",
        action="store_true",
        help="use the lattice-following stand-in policy instead of a trained model",
    )
    parser.add_argument("--map", default="default", help="map name or file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the environment and trial streams")
    parser.add_argument("--balls", type=int, help="balls per environment (default 6, the paper's)")
    parser.add_argument("--out", default="runs/tables", help="output folder (markdown, CSV, JSON, PNG)")
    parser.add_argument("--rrt-iterations", type=int, help="RRT* iterations (default 5000)")
    parser.add_argument("--fmt-samples", type=int, help="FMT* / Robust-FMT* samples (default 5000)")
    parser.add_argument("--cc-iterations", type=int, help="CC-RRT* iterations (default 5000)")
    parser.add_argument("--ompl-trials", type=int, help="OMPL reference trials per environment (default 2)")
    parser.add_argument("--no-ompl", action="store_true", help="skip the OMPL reference rows")
    parser.add_argument(
        "--step-budget-ms",
        type=float,
        help="per-step compute budget of RT-RRT* and re-planning CC-RRT* (default 50)",
    )
    parser.add_argument("--risk-budget", type=float, help="per-step risk budget of the chance-constrained planners")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="reuse the environments a run with the same options already finished (OUT/partial/)",
    )


def config_from_args(args: argparse.Namespace) -> TablesConfig:
    base = quick_config() if args.quick else TablesConfig()
    changes: dict = {
        "jobs": args.jobs,
        "model": args.model,
        "oracle": args.oracle,
        "map": args.map,
        "seed": args.seed,
        "figures": not args.no_figures,
        "ompl": not args.no_ompl,
    }
    if args.balls is not None:
        changes["n_balls"] = args.balls
    for name in (
        "envs",
        "trials",
        "rrt_iterations",
        "fmt_samples",
        "cc_iterations",
        "ompl_trials",
        "risk_budget",
    ):
        value = getattr(args, name)
        if value is not None:
            changes[name] = value
    if args.step_budget_ms is not None:
        changes["step_budget_s"] = args.step_budget_ms / 1000.0
    cfg = replace(base, **changes)
    cfg.validate()
    return cfg


def limit_threads() -> None:
    """One thread for every numeric library (inherited by the worker processes)."""
    for var in THREAD_VARS:
        os.environ[var] = "1"


def run_tables(args: argparse.Namespace) -> int:
    """Handler of ``qnav bench tables``."""
    limit_threads()
    cfg = config_from_args(args)
    if not cfg.oracle and not Path(cfg.model).is_file():
        raise TablesError(
            f"model file not found: {cfg.model} (train and export one first, pass --model PATH, "
            "or use --oracle for the lattice stand-in policy)"
        )
    out = Path(args.out)
    # numpy is already imported by the CLI, so its thread limit only applies in fresh worker processes.
    report = measure(
        cfg,
        progress=lambda msg: print(msg, file=sys.stderr, flush=True),
        isolate=True,
        partial=PartialResults(out / "partial", cfg, resume=args.resume),
    )
    written = write_outputs(report, out, cfg)
    print(report["markdown"])
    print(f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------- policy
def make_act(cfg: TablesConfig):
    """The DQN's ``act`` (or the lattice stand-in with ``oracle``), plus an optional Q-value function."""
    if cfg.oracle:
        from qnav.planners.rollout import LatticePolicy

        policy = LatticePolicy(cfg.map)
        return policy.act, None, "DQN stand-in (lattice oracle)"
    try:
        from qnav.train.evaluate import load_policy  # type: ignore[import-not-found]
    except ImportError as exc:
        raise TablesError(f"cannot load the DQN: qnav.runtime.policy is not available ({exc})") from None
    import inspect

    kwargs = {}
    try:
        params = inspect.signature(load_policy).parameters
        for name in ("threads", "intra_op_threads", "num_threads"):
            if name in params:
                kwargs[name] = 1
    except (TypeError, ValueError):
        pass
    policy = load_policy(cfg.model, **kwargs)
    meta = getattr(policy, "metadata", None)
    if meta is not None and hasattr(meta, "check_fits"):
        from qnav.core.maps import load_map

        meta.check_fits(map_hash=load_map(cfg.map).hash, source=str(cfg.model))  # a model is tied to its map
    q_fn = getattr(policy, "q_values", None) or getattr(policy, "q", None)
    return policy.act, q_fn if callable(q_fn) else None, "DQN"


# ---------------------------------------------------------------------- one environment
def sample_environments(cfg: TablesConfig) -> list[dict]:
    """Start, goal and balls of every environment, from BatchWorld seeds (env e ≡ a world seeded e)."""
    import numpy as np
    from qnav.sim.world import BatchWorld, WorldConfig

    world = BatchWorld(
        cfg.envs,
        WorldConfig(map=cfg.map, n_balls=cfg.n_balls),
        seeds=[cfg.env_seed(e) for e in range(cfg.envs)],
    )
    return [
        {
            "env": e,
            "start": np.array(world.pos[e]),
            "goal": np.array(world.goal[e]),
            "balls": np.array(world.balls[e]),
        }
        for e in range(cfg.envs)
    ]


@dataclass
class _Rec:
    table: str
    planner: str
    env: int
    trial: int
    solved: bool
    cost: float = math.inf
    time: float = math.nan
    step_time: float = math.nan
    steps: int = 0
    collided: bool = False
    max_risk: float = math.nan
    acc_risk: float = math.nan
    valid: bool = True
    extra: dict = field(default_factory=dict)


def run_environment(cfg: TablesConfig, env: dict, want_paths: bool = False) -> dict:
    """All planners on one environment: records, lower bounds, and (optionally) paths for the figure."""
    import numpy as np
    from qnav.planners import (
        CCRRTStar,
        FMTStar,
        NoiseModel,
        Problem,
        RobustFMTStar,
        RRTStar,
        Termination,
        goal_cost,
        lattice_bound,
        visibility_graph_shortest_path,
    )
    from qnav.planners.risk import RiskModel
    from qnav.planners.rollout import ReplanAgent, RTRRTAgent, online_rollouts, policy_rollouts
    from qnav.sim.world import WorldConfig

    act, _, _ = make_act(cfg)
    e = env["env"]
    start, goal, balls = env["start"], env["goal"], env["balls"]
    seeds = [cfg.trial_seed(e, t) for t in range(cfg.trials)]
    recs: list[_Rec] = []
    paths: dict[str, object] = {}
    problem = Problem(cfg.map, start, goal, balls)
    noisy = problem.with_changes(noise=NoiseModel(), risk_budget=cfg.risk_budget)
    risk = RiskModel(noisy)

    vg = visibility_graph_shortest_path(problem)
    lat = lattice_bound(problem)
    bounds = {
        "env": e,
        "visibility_graph": vg.cost,
        "lattice": lat.cost,
        "lattice_to_inside": lat.info.get("to_inside_cost", math.inf),
    }
    if want_paths:
        paths["Visibility graph (exact)"] = vg.path
        paths["Lattice (8 actions)"] = lat.path

    def one_shot(table: str, name: str, planner, term, prob, n_trials: int, with_risk: bool = False) -> None:
        for t in range(n_trials):
            pl = planner(seeds[t])
            res = pl.setup(prob).solve(term)
            valid = (not res.solved) or prob.path_free(res.path)
            rec = _Rec(table, name, e, t, bool(res.solved and valid), time=res.compute_time, valid=valid)
            if rec.solved:
                rec.cost = goal_cost(res.path, prob.goal, prob.goal_radius)
                if with_risk:
                    rep = risk.path_risk(res.path)
                    rec.max_risk, rec.acc_risk, rec.steps = rep.maximum, rep.accumulated, rep.n_steps
                if want_paths and t == 0:
                    paths[f"{table}:{name}"] = res.path
            recs.append(rec)

    def episodes(table: str, name: str, eps, with_risk: bool = False) -> None:
        for t, ep in enumerate(eps):
            rec = _Rec(
                table,
                name,
                e,
                t,
                ep.success,
                cost=ep.cost,
                time=ep.total_compute,
                step_time=ep.mean_step_compute,
                steps=ep.steps,
                collided=ep.collided,
            )
            rec.extra["outcome"] = int(ep.outcome)
            if with_risk and ep.success:
                rep = risk.steps_risk(ep.points)
                rec.max_risk, rec.acc_risk = rep.maximum, rep.accumulated
            if want_paths and t == 0:
                paths[f"{table}:{name}"] = ep.points
            recs.append(rec)

    per_step = Termination(time_s=cfg.step_budget_s)
    replan_term = Termination(time_s=cfg.step_budget_s, iterations=cfg.replan_iterations)

    # Table 1: static, no noise.
    static = WorldConfig(map=cfg.map, n_balls=len(balls), kappa=0.0, noise=False)
    one_shot(
        "1",
        "RRT*",
        lambda s: RRTStar(seed=s),
        Termination(iterations=cfg.rrt_iterations),
        problem,
        cfg.trials,
    )
    one_shot(
        "1",
        "FMT*",
        lambda s: FMTStar(seed=s, n_samples=cfg.fmt_samples),
        Termination(iterations=10**9),
        problem,
        cfg.trials,
    )
    if cfg.ompl and cfg.ompl_trials:
        from qnav.planners.ompl_planners import OMPL_AVAILABLE, OMPLFMTStar, OMPLRRTStar

        if OMPL_AVAILABLE:
            n_ompl = min(cfg.ompl_trials, cfg.trials)
            one_shot(
                "1",
                "RRT* (OMPL)",
                lambda s: OMPLRRTStar(seed=s),
                Termination(iterations=cfg.rrt_iterations),
                problem,
                n_ompl,
            )
            one_shot(
                "1",
                "FMT* (OMPL)",
                lambda s: OMPLFMTStar(seed=s, n_samples=cfg.fmt_samples),
                Termination(time_s=3600.0),
                problem,
                n_ompl,
            )
    episodes(
        "1",
        "RT-RRT*",
        online_rollouts(lambda s: RTRRTAgent(per_step, seed=s), static, start, goal, balls, seeds),
    )
    episodes("1", "DQN", policy_rollouts(act, static, start, goal, balls, seeds))

    # Table 2: noise, static balls.
    noise_cfg = static.replace(noise=True)
    one_shot(
        "2",
        "CC-RRT*",
        lambda s: CCRRTStar(seed=s),
        Termination(iterations=cfg.cc_iterations),
        noisy,
        cfg.trials,
        with_risk=True,
    )
    one_shot(
        "2",
        "Robust-FMT*",
        lambda s: RobustFMTStar(seed=s, n_samples=cfg.fmt_samples),
        Termination(iterations=10**9),
        noisy,
        cfg.trials,
        with_risk=True,
    )
    episodes("2", "DQN", policy_rollouts(act, noise_cfg, start, goal, balls, seeds), with_risk=True)

    # Table 3: moving balls with noise, re-planning every step.
    moving = static.replace(noise=True, kappa=cfg.kappa)
    episodes("3", "DQN", policy_rollouts(act, moving, start, goal, balls, seeds))
    episodes(
        "3",
        "RT-RRT*",
        online_rollouts(
            lambda s: RTRRTAgent(per_step, seed=s, ball_clearance=cfg.ball_clearance),
            moving,
            start,
            goal,
            balls,
            seeds,
        ),
    )
    episodes(
        "3",
        "CC-RRT* (re-plan)",
        online_rollouts(
            lambda s: ReplanAgent(
                lambda k: CCRRTStar(seed=k),
                replan_term,
                seed=s,
                ball_clearance=cfg.ball_clearance,
                risk_budget=cfg.risk_budget,
                name="CC-RRT* (re-plan)",
            ),
            moving,
            start,
            goal,
            balls,
            seeds,
        ),
    )
    out = {"records": [asdict(r) for r in recs], "bounds": bounds}
    if want_paths:
        out["paths"] = {k: np.asarray(v).tolist() for k, v in paths.items()}
        out["env"] = {"start": start.tolist(), "goal": goal.tolist(), "balls": balls.tolist()}
        out["env_index"] = e
    return out


def _run_env_job(payload: tuple[dict, dict, bool, dict]) -> dict:
    cfg_dict, env, want_paths, snapshot = payload
    limit_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_environment(TablesConfig(**cfg_dict), env, want_paths)
    res["env_index"] = env["env"]
    res["code"] = loaded_code(snapshot)
    res["env_wall_s"] = time.perf_counter() - t0
    res["env_cpu_s"] = time.process_time() - c0
    return res


class PartialResults:
    """Each finished environment's results, saved atomically as ``DIR/env-NNNN.json``, so that a long run
    stopped at any point (a session's end, Ctrl-C, a crash) continues with ``--resume`` where it stopped.

    ``DIR/run.json`` records what defines the results (every option but ``--jobs`` and ``--no-figures``,
    and the model file's SHA-256); resuming with other options or another model is refused, and a run
    without ``--resume`` starts afresh. Each environment's file also records the qnav modules that computed
    it and a SHA-256 of the source they were loaded from (the source as it was when the run started; a
    result of a module edited during the run gets none): an environment whose code has changed since is run
    again, so the tables never mix two versions of a planner.
    """

    def __init__(self, folder: Path, cfg: TablesConfig, resume: bool):
        self.folder, self.cfg = Path(folder), cfg
        self.identity = _json_safe(
            {k: v for k, v in asdict(cfg).items() if k not in ("jobs", "figures")}
            | {"model_sha256": _model_hash(cfg)}
        )
        run_file = self.folder / "run.json"
        if resume and run_file.is_file():
            try:
                recorded = json.loads(run_file.read_text())
            except (OSError, ValueError) as exc:
                raise TablesError(f"cannot resume: unreadable {run_file} ({exc})") from None
            if recorded != self.identity:
                keys = set(recorded) | set(self.identity)
                changed = sorted(k for k in keys if recorded.get(k) != self.identity.get(k))
                raise TablesError(
                    f"cannot resume {self.folder}: it holds a run with other options ({', '.join(changed)}); "
                    "drop --resume to start afresh"
                )
        else:
            if self.folder.is_dir():
                for old in self.folder.glob("env-*.json"):
                    old.unlink()
            _atomic_write(run_file, json.dumps(self.identity, indent=1).encode())

    def _path(self, env: int) -> Path:
        return self.folder / f"env-{env:04d}.json"

    def load(self, env: int) -> dict | None:
        path = self._path(env)
        if not path.is_file():
            return None
        try:
            res = json.loads(path.read_text())  # Infinity and NaN round-trip (allow_nan)
        except (OSError, ValueError):
            return None  # a damaged file is run again
        if res.get("env_index") != env:
            return None
        code = res.get("code") or {}
        if code.get("sha256") is None or code_digest(code.get("modules", [])) != code["sha256"]:
            return None  # computed by code that has changed since: run it again
        return res

    def save(self, res: dict) -> None:
        _atomic_write(self._path(int(res["env_index"])), json.dumps(_json_safe(res, lossless=True)).encode())


#: The packages whose modules a run can load (all of qnav's).
_SOURCE_PACKAGES = ("qnav.bench", "qnav.export", "qnav.planners", "qnav.runtime", "qnav.sim", "qnav.train")


def source_snapshot() -> dict[str, list]:
    """(SHA-256, mtime in ns, size) of every qnav module's source file, taken when a run starts."""
    import importlib.util

    snap: dict[str, list] = {}
    for package in _SOURCE_PACKAGES:
        spec = importlib.util.find_spec(package)
        for folder in (spec.submodule_search_locations or []) if spec else []:
            for path in sorted(Path(folder).glob("*.py")):
                name = package if path.stem == "__init__" else f"{package}.{path.stem}"
                snap[name] = _file_state(path)
    return snap


def _file_state(path: Path) -> list | None:
    import hashlib

    try:
        st = path.stat()
        return [hashlib.sha256(path.read_bytes()).hexdigest(), st.st_mtime_ns, st.st_size]
    except OSError:
        return None


def loaded_code(snapshot: dict[str, list]) -> dict:
    """The qnav modules loaded in this process and a SHA-256 of the source they were loaded from.

    The source is the one of ``snapshot`` (taken when the run started). A module whose file is not as it
    was then (edited during the run, even if changed back: its mtime differs) may have been imported from
    other source than the snapshot says, so such a result gets no digest and is run again on resume.
    """
    names = sorted(m for m, mod in sys.modules.items() if m.startswith("qnav.") and getattr(mod, "__file__", None))
    changed = [m for m in names if snapshot.get(m) is None or _file_state(Path(sys.modules[m].__file__)) != snapshot[m]]
    digest = None if changed else _digest((m, snapshot[m][0]) for m in names)
    return {"modules": names, "sha256": digest, "changed_during_run": changed}


def code_digest(modules: list[str]) -> str | None:
    """The digest :func:`loaded_code` gives the named modules' current source (None if one is missing)."""
    import importlib.util

    hashes = []
    for name in modules:
        try:
            spec = importlib.util.find_spec(name)
            state = _file_state(Path(spec.origin)) if spec and spec.origin else None
        except (ImportError, ValueError):
            state = None
        if state is None:
            return None
        hashes.append((name, state[0]))
    return _digest(hashes)


def _digest(name_hashes) -> str:
    import hashlib

    h = hashlib.sha256()
    for name, sha in name_hashes:
        h.update(f"{name}\0{sha}\n".encode())
    return h.hexdigest()


def _model_hash(cfg: TablesConfig) -> str | None:
    import hashlib

    if cfg.oracle:
        return None
    try:
        return hashlib.sha256(Path(cfg.model).read_bytes()).hexdigest()
    except OSError:
        return None


# ---------------------------------------------------------------------- whole run
def measure(cfg: TablesConfig, progress=None, isolate: bool = False, partial: PartialResults | None = None) -> dict:
    """Run every environment (in ``cfg.jobs`` processes) and build the report (tables, ratios, JSON).

    With ``isolate`` even a single job runs in a fresh worker process, so the one-thread limits of
    :func:`limit_threads` hold for libraries that the calling process had already imported. With
    ``partial`` every finished environment is saved at once, and environments it already holds are not
    run again.
    """
    import numpy as np

    cfg.validate()
    _, _, dqn_label = make_act(cfg)  # fail early on a bad model, before any worker starts
    envs = sample_environments(cfg)
    t_start = time.perf_counter()
    # The figure shows the environment with the longest start–goal distance (the most to look at).
    fig_env = max(envs, key=lambda env: float(np.hypot(*(env["goal"] - env["start"]))))["env"]
    done: dict[int, dict] = {}
    if partial is not None:
        for env in envs:
            res = partial.load(env["env"])
            if res is not None and (env["env"] != fig_env or "paths" in res):
                done[env["env"]] = res
        if done and progress is not None:
            progress(f"resuming: {len(done)} of {len(envs)} environments already done")
    snapshot = source_snapshot()
    payloads = [(asdict(cfg), env, env["env"] == fig_env, snapshot) for env in envs if env["env"] not in done]
    finished = resumed = len(done)

    def collect(res: dict) -> None:
        nonlocal finished
        changed = res["code"].get("changed_during_run")
        if changed and progress is not None:
            progress(
                f"environment {res['env_index']}: qnav source changed during the run ({', '.join(changed)}); "
                "it is run again on --resume"
            )
        if partial is not None:
            partial.save(res)
        done[int(res["env_index"])] = res
        finished += 1
        _progress(progress, finished, len(envs), t_start, resumed)

    if cfg.jobs == 1 and not isolate:
        for p in payloads:
            collect(_run_env_job(p))
    elif payloads:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=cfg.jobs, mp_context=mp.get_context("spawn")) as pool:
            # Saved as each finishes (not in order), so that a stop loses only the environments in flight.
            for future in as_completed([pool.submit(_run_env_job, p) for p in payloads]):
                collect(future.result())
    results = [done[env["env"]] for env in envs]
    wall = time.perf_counter() - t_start
    records = [r for res in results for r in res["records"]]
    bounds = [res["bounds"] for res in results]
    report = summarise(records, bounds, cfg, dqn_label)
    report["wall_time_s"] = wall
    # Summed over the environments (a resumed run's chunks included): what the whole run cost.
    report["env_wall_s_total"] = float(sum(res.get("env_wall_s", 0.0) for res in results))
    report["env_cpu_s_total"] = float(sum(res.get("env_cpu_s", 0.0) for res in results))
    report["resumed_envs"] = len(envs) - len(payloads)
    report["machine"] = machine_info()
    report["config"] = asdict(cfg)
    report["figure_env"] = next((res for res in results if "paths" in res), None)
    report["markdown"] = render_markdown(report, cfg)
    report["records"] = records
    report["bounds"] = bounds
    return report


def _progress(progress, done: int, total: int, t_start: float, resumed: int = 0) -> None:
    """``done`` of ``total`` environments finished, ``resumed`` of them read back (they took no time now)."""
    if progress is None:
        return
    elapsed = time.perf_counter() - t_start
    eta = elapsed / (done - resumed) * (total - done)
    progress(f"environment {done}/{total} done ({elapsed:.0f} s elapsed, about {eta:.0f} s left)")


def _stats(values: list[float]) -> dict:
    import numpy as np

    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": math.nan, "sd": math.nan, "min": math.nan, "max": math.nan}
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "min": float(v.min()),
        "max": float(v.max()),
    }


def summarise(records: list[dict], bounds: list[dict], cfg: TablesConfig, dqn_label: str) -> dict:
    """Per table and planner: success, collisions, and mean/SD/min/max of cost, time, risk."""
    import numpy as np

    tables: dict[str, dict[str, dict]] = {}
    for rec in records:
        tables.setdefault(rec["table"], {}).setdefault(rec["planner"], []).append(rec)  # type: ignore[arg-type]
    summary: dict[str, dict[str, dict]] = {}
    for table, planners in tables.items():
        summary[table] = {}
        for name, recs in planners.items():
            ok = [r for r in recs if r["solved"]]
            summary[table][name] = {
                "trials": len(recs),
                "success_rate": len(ok) / len(recs),
                "collision_rate": sum(r["collided"] for r in recs) / len(recs),
                "invalid_paths": sum(not r["valid"] for r in recs),
                "cost": _stats([r["cost"] for r in ok]),
                "time_ms": _stats([1000 * r["time"] for r in recs]),
                "step_time_ms": _stats([1000 * r["step_time"] for r in recs]),
                "max_risk": _stats([r["max_risk"] for r in ok]),
                "acc_risk": _stats([r["acc_risk"] for r in ok]),
            }
    vg = {b["env"]: b["visibility_graph"] for b in bounds}
    lat = {b["env"]: b["lattice"] for b in bounds}
    summary.setdefault("1", {})
    summary["1"]["Visibility graph (exact)"] = {"trials": len(bounds), "cost": _stats(list(vg.values()))}
    summary["1"]["Lattice (8 actions)"] = {"trials": len(bounds), "cost": _stats(list(lat.values()))}

    def cost_ratio(table: str, planner: str, ref: dict[int, float]) -> dict:
        r = [
            rec["cost"] / ref[rec["env"]]
            for rec in tables.get(table, {}).get(planner, [])
            if rec["solved"] and np.isfinite(ref.get(rec["env"], math.inf)) and ref[rec["env"]] > 0
        ]
        return _stats(r)

    def paired_mean_ratio(table: str, a: str, b: str, key: str) -> float:
        """Mean of a's values over mean of b's, on the environments where both have successful trials."""

        def per_env(planner: str) -> dict[int, list[float]]:
            out: dict[int, list[float]] = {}
            for rec in tables.get(table, {}).get(planner, []):
                if key != "cost" or rec["solved"]:
                    out.setdefault(rec["env"], []).append(rec[key])
            return out

        ea, eb = per_env(a), per_env(b)
        common = sorted(set(ea) & set(eb))
        if not common:
            return math.nan
        ma = np.mean([np.mean(ea[e]) for e in common])
        mb = np.mean([np.mean(eb[e]) for e in common])
        return float(ma / mb) if mb > 0 else math.nan

    ratios: dict[str, object] = {
        "dqn_cost_over_visibility_graph": cost_ratio("1", "DQN", vg),
        "dqn_cost_over_lattice": cost_ratio("1", "DQN", lat),
        "lattice_over_visibility_graph": _stats(
            [lat[e] / vg[e] for e in vg if np.isfinite(lat[e]) and np.isfinite(vg[e]) and vg[e] > 0]
        ),
    }
    for table, others in (
        ("1", ("RRT*", "FMT*", "RT-RRT*", "RRT* (OMPL)", "FMT* (OMPL)")),
        ("2", ("CC-RRT*", "Robust-FMT*")),
        ("3", ("RT-RRT*", "CC-RRT* (re-plan)")),
    ):
        for other in others:
            if other not in tables.get(table, {}):
                continue
            ratios[f"table{table}: DQN cost / {other} cost"] = paired_mean_ratio(table, "DQN", other, "cost")
            key = "step_time" if table == "3" else "time"
            ratios[f"table{table}: {other} compute / DQN compute"] = paired_mean_ratio(table, other, "DQN", key)
    agreement = {}
    for ours, ref in (("RRT*", "RRT* (OMPL)"), ("FMT*", "FMT* (OMPL)")):
        if ref in tables.get("1", {}):
            # Same problems, same trial seeds (first ompl_trials trials of every environment).
            ref_trials = {(r["env"], r["trial"]) for r in tables["1"][ref]}
            mine = [r for r in tables["1"][ours] if (r["env"], r["trial"]) in ref_trials]
            theirs = tables["1"][ref]
            c_ours = _stats([r["cost"] for r in mine if r["solved"]])["mean"]
            c_ref = _stats([r["cost"] for r in theirs if r["solved"]])["mean"]
            t_ours = _stats([r["time"] for r in mine])["mean"]
            t_ref = _stats([r["time"] for r in theirs])["mean"]
            agreement[ours] = {
                "cost_ratio": c_ours / c_ref if c_ref else math.nan,
                "time_ratio": t_ours / t_ref if t_ref else math.nan,
                "problems": len(theirs),
            }
    return {"summary": summary, "ratios": ratios, "ompl_agreement": agreement, "dqn_label": dqn_label}


def machine_info() -> dict:
    """What the numbers were measured on."""
    from qnav.core.fileio import cpu_model

    cpu = cpu_model()
    import numpy as np

    info = {
        "host": platform.node(),
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "clock": "time.process_time (CPU time of the process), numeric libraries limited to 1 thread",
    }
    try:
        from importlib import metadata

        import ompl  # noqa: F401

        info["ompl"] = metadata.version("ompl")
    except Exception:
        info["ompl"] = None
    return info


# ---------------------------------------------------------------------- rendering
def _cell(s: dict, digits: int = 1) -> str:
    if not s or s.get("n", 0) == 0:
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['sd']:.{digits}f} [{s['min']:.{digits}f}, {s['max']:.{digits}f}]"


def _risk_cell(s: dict) -> str:
    if not s or s.get("n", 0) == 0:
        return "–"
    return f"{s['mean']:.2e} ± {s['sd']:.1e} [{s['min']:.1e}, {s['max']:.1e}]"


def render_markdown(report: dict, cfg: TablesConfig) -> str:
    """The three tables and the ratios as markdown (cells: mean ± SD [min, max])."""
    summ = report["summary"]
    dqn = report["dqn_label"]
    m = report.get("machine") or machine_info()
    head = (
        f"Measured on {m['cpu']} ({m['logical_cpus']} logical CPUs, host {m['host']}), one thread per "
        f"process, {cfg.jobs} process(es); {cfg.envs} environments × {cfg.trials} trials on map "
        f"'{cfg.map}'{' (quick run)' if cfg.quick else ''}. Cells: mean ± SD [min, max]; path cost in px "
        "until the goal ball is entered, over successful trials; compute in ms of CPU time."
    )
    if report.get("env_cpu_s_total"):
        resumed = report.get("resumed_envs")
        head += f" The run took {report['env_cpu_s_total'] / 3600:.2f} CPU-hours over its environments" + (
            f" ({resumed} of them from earlier, resumed chunks)." if resumed else "."
        )
    lines = ["# qnav planner comparison", "", head, ""]
    label = lambda name: dqn if name == "DQN" else name  # noqa: E731

    lines += [
        f"## Table 1 — static obstacles ({cfg.n_balls} balls), no noise",
        "",
        "| Planner | Success | Path cost (px) | Compute per plan (ms) |",
        "|---|---|---|---|",
    ]
    order1 = [
        "RRT*",
        "FMT*",
        "RT-RRT*",
        "DQN",
        "RRT* (OMPL)",
        "FMT* (OMPL)",
        "Visibility graph (exact)",
        "Lattice (8 actions)",
    ]
    for name in order1:
        s = summ.get("1", {}).get(name)
        if not s:
            continue
        succ = f"{100 * s['success_rate']:.0f} %" if "success_rate" in s else "bound"
        time_cell = _cell(s.get("time_ms", {}), 2) if "time_ms" in s else "–"
        lines.append(f"| {label(name)} | {succ} | {_cell(s['cost'])} | {time_cell} |")
    lines += ["", "RT-RRT* and DQN: compute summed over the executed episode (one decision per step).", ""]

    lines += [
        f"## Table 2 — process noise (P_w = 5 I), static obstacles ({cfg.n_balls} balls)",
        "",
        f"Per-step risk budget of the chance-constrained planners: {cfg.risk_budget:g}.",
        "",
        "| Planner | Success | Path cost (px) | Compute (ms) | Maximum risk | Accumulated risk |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("CC-RRT*", "Robust-FMT*", "DQN"):
        s = summ.get("2", {}).get(name)
        if s:
            lines.append(
                f"| {label(name)} | {100 * s['success_rate']:.0f} % | {_cell(s['cost'])} | "
                f"{_cell(s['time_ms'], 2)} | {_risk_cell(s['max_risk'])} | {_risk_cell(s['acc_risk'])} |"
            )
    lines += [
        "",
        "Risk: per-step union bound over obstacles of the tightest-face Gaussian bound, Σ[t] = t·P_w "
        "along the path (DQN: its executed steps).",
        "",
    ]

    lines += [
        f"## Table 3 — moving obstacles ({cfg.n_balls} balls, κ = {cfg.kappa:g} px/step) with noise, "
        "re-planning every step",
        "",
        f"Per-step compute budget of RT-RRT* and CC-RRT*: {1000 * cfg.step_budget_s:g} ms.",
        "",
        "| Planner | Success | Collisions | Path cost (px) | Compute per step (ms) |",
        "|---|---|---|---|---|",
    ]
    for name in ("DQN", "RT-RRT*", "CC-RRT* (re-plan)"):
        s = summ.get("3", {}).get(name)
        if s:
            lines.append(
                f"| {label(name)} | {100 * s['success_rate']:.0f} % | {100 * s['collision_rate']:.0f} % | "
                f"{_cell(s['cost'])} | {_cell(s['step_time_ms'], 3)} |"
            )
    lines += ["", "## Ratios", ""]
    r = report["ratios"]
    for key in ("dqn_cost_over_visibility_graph", "dqn_cost_over_lattice", "lattice_over_visibility_graph"):
        s = r.get(key, {})
        if s and s.get("n"):
            lines.append(
                f"- {key.replace('_', ' ')}: {s['mean']:.3f} (SD {s['sd']:.3f}, min {s['min']:.3f}, "
                f"max {s['max']:.3f}, n = {s['n']})"
            )
    for key, value in r.items():
        if key.startswith("table") and isinstance(value, float) and math.isfinite(value):
            lines.append(f"- {key.replace('DQN', dqn)}: {value:.3g}")
    agr = report.get("ompl_agreement") or {}
    if agr:
        lines += ["", "## Agreement with OMPL (same problems and trial seeds)", ""]
        for ours, a in agr.items():
            lines.append(
                f"- {ours}: mean cost ours / OMPL = {a['cost_ratio']:.4f}; run time ours / OMPL = "
                f"{a['time_ratio']:.3f} ({a['problems']} problems; OMPL calls our exact checks from Python)"
            )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- files
def _atomic_write(path: Path, data: bytes) -> None:
    """The runtime's atomic write (temp file, fsync, rename), creating the output folder first."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TablesError(f"cannot create {path.parent}: {exc.strerror or exc}") from None
    atomic_write_bytes(path, data)


def _json_safe(obj: object, lossless: bool = False) -> object:
    """Plain JSON types; ±inf and NaN become null, or stay (JSON's Infinity / NaN) with ``lossless`` for
    data that is read back."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _json_safe(v, lossless) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v, lossless) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist(), lossless)
    if isinstance(obj, np.generic):
        return _json_safe(obj.item(), lossless)
    if isinstance(obj, float) and not math.isfinite(obj) and not lossless:
        return None
    return obj


def summary_csv(report: dict) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    cols = ["table", "planner", "trials", "success_rate", "collision_rate"]
    metrics = ["cost", "time_ms", "step_time_ms", "max_risk", "acc_risk"]
    w.writerow(cols + [f"{m}_{s}" for m in metrics for s in ("mean", "sd", "min", "max")])
    for table, planners in sorted(report["summary"].items()):
        for name, s in planners.items():
            row = [table, name, s.get("trials"), s.get("success_rate", ""), s.get("collision_rate", "")]
            for m in metrics:
                st = s.get(m, {})
                row += [st.get(k, "") if st.get("n") else "" for k in ("mean", "sd", "min", "max")]
            w.writerow(row)
    return buf.getvalue()


def records_csv(records: list[dict]) -> str:
    import csv
    import io

    buf = io.StringIO()
    keys = [
        "table",
        "planner",
        "env",
        "trial",
        "solved",
        "cost",
        "time",
        "step_time",
        "steps",
        "collided",
        "max_risk",
        "acc_risk",
        "valid",
    ]
    w = csv.writer(buf)
    w.writerow(keys)
    for r in records:
        w.writerow([r[k] for k in keys])
    return buf.getvalue()


def write_outputs(report: dict, out: Path, cfg: TablesConfig) -> list[Path]:
    """tables.md, tables.csv (summary), records.csv, tables.json and the Fig. 2-style PNGs."""
    written = []
    files = {
        "tables.md": report["markdown"].encode(),
        "tables.csv": summary_csv(report).encode(),
        "records.csv": records_csv(report["records"]).encode(),
        "tables.json": json.dumps(_json_safe({k: v for k, v in report.items() if k != "markdown"}), indent=1).encode(),
    }
    for name, data in files.items():
        _atomic_write(out / name, data)
        written.append(out / name)
    if cfg.figures and report.get("figure_env"):
        written += draw_figures(report, out, cfg)
    return written


# ---------------------------------------------------------------------- figures
def _draw_world(ax, world_map, env: dict, ball_radius: float, goal_radius: float) -> None:
    from matplotlib.patches import Circle, Polygon

    for verts in world_map.polygons:
        ax.add_patch(Polygon(verts, closed=True, facecolor="0.6", edgecolor="0.3"))
    for c in env["balls"]:
        ax.add_patch(Circle(c, ball_radius, facecolor="tab:orange", alpha=0.5, edgecolor="tab:orange"))
    ax.add_patch(Circle(env["goal"], goal_radius, facecolor="none", edgecolor="tab:green", linewidth=1.5))
    ax.plot(*env["start"], "o", color="tab:blue", markersize=5)
    ax.plot(*env["goal"], "*", color="tab:green", markersize=9)
    ax.set_xlim(0, world_map.width)
    ax.set_ylim(world_map.height, 0)  # map y points down
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _save_png(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _atomic_write(path, buf.getvalue())


def draw_figures(report: dict, out: Path, cfg: TablesConfig) -> list[Path]:
    """Fig. 2 style: every planner's path on one environment, and the DQN's greedy-action quiver."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from qnav.core import model
    from qnav.core.maps import load_map

    fig_env = report["figure_env"]
    env = {k: np.asarray(v) for k, v in fig_env["env"].items()}
    world_map = load_map(cfg.map)
    dqn = report["dqn_label"]
    panels = [(k, np.asarray(v)) for k, v in fig_env["paths"].items() if len(v)]
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, (key, path) in zip(axes.flat, panels, strict=False):
        ax.set_visible(True)
        _draw_world(ax, world_map, env, model.BALL_RADIUS, model.GOAL_RADIUS)
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:red", linewidth=1.5)
        table, _, name = key.partition(":")
        title = (name or table).replace("DQN", dqn)
        ax.set_title(f"T{table} {title}" if name else title, fontsize=8)
    fig.suptitle(
        f"Paths on environment {fig_env['env_index']} (T1: static, T2: noise, T3: moving balls + noise; "
        "balls drawn at t = 0)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    written = [out / "fig2_paths.png"]
    _save_png(fig, written[0])
    plt.close(fig)
    written.append(out / "fig2_quiver.png")
    _save_png(_quiver_figure(cfg, env, world_map, dqn), written[-1])
    return written


def _quiver_figure(cfg: TablesConfig, env: dict, world_map, dqn_label: str):
    """Greedy action of the policy at grid points (goal and balls of the figure environment); colour = max Q
    when the policy has ``q_values``."""
    import matplotlib.pyplot as plt
    import numpy as np
    from qnav.core import model
    from qnav.core import state as state_layout
    from qnav.sim import geometry, raycast

    act, q_fn, _ = make_act(cfg)
    xs = np.arange(15.0, world_map.width, 30.0)
    ys = np.arange(15.0, world_map.height, 30.0)
    grid = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).reshape(-1, 2)
    polys = geometry.PolygonSet.from_map(world_map)
    balls = np.asarray(env["balls"], dtype=np.float64)
    free = ~geometry.segments_hit_static(grid, grid, polys, world_map.width, world_map.height, balls, model.BALL_RADIUS)
    pts = grid[free]
    caster = raycast.RayCaster(polys, world_map.width, world_map.height, model.SENSOR_DIRECTIONS, model.D_MAX)
    ball_rep = np.broadcast_to(balls, (len(pts), *balls.shape))
    ranges = caster.cast(pts, ball_rep, model.BALL_RADIUS)
    goals = np.broadcast_to(np.asarray(env["goal"], dtype=np.float64), pts.shape)
    states = state_layout.build_states(pts, ranges, ball_rep, goals)
    actions = np.asarray(act(states)).reshape(-1)
    colour = None
    if q_fn is not None:
        colour = np.asarray(q_fn(states)).max(axis=1)
    d = model.ACTIONS[actions] / np.linalg.norm(model.ACTIONS[actions], axis=1, keepdims=True)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    _draw_world(ax, world_map, env, model.BALL_RADIUS, model.GOAL_RADIUS)
    if colour is not None:
        qv = ax.quiver(
            pts[:, 0],
            pts[:, 1],
            d[:, 0],
            d[:, 1],
            colour,
            cmap="viridis",
            angles="xy",
            scale_units="xy",
            scale=0.05,
            width=0.004,
        )
        fig.colorbar(qv, ax=ax, shrink=0.7, label="max Q")
    else:
        ax.quiver(
            pts[:, 0],
            pts[:, 1],
            d[:, 0],
            d[:, 1],
            color="tab:blue",
            angles="xy",
            scale_units="xy",
            scale=0.05,
            width=0.004,
        )
    ax.set_title(f"{dqn_label}: greedy action per position (figure environment)", fontsize=9)
    return fig
