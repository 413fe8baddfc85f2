"""``--ray`` on a real Ray: one local head on 127.0.0.1 with two worker CPUs, started by this module through
qnav's own :func:`qnav.cluster.ray_session` and torn down after it. Every command here runs in this process, so
each of them finds Ray connected and uses that session (the commands' ``--ray local`` would otherwise start one
of their own).

The tables' rows planned under a CPU-time budget (RT-RRT*, CC-RRT* re-planned every step) and every measured
time differ between any two runs, Ray or not; everything else of a record is compared exactly.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed (pip install 'qnav[ray]')", allow_module_level=True)

from qnav.bench import tables
from qnav.cli.main import main
from qnav.cluster import ClusterError, ray_address, ray_session
from qnav.train.sweep import parse_grid, parse_seeds, plan_runs

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "qnav-default.onnx"
FAST = REPO / "train" / "configs" / "fast.toml"
#: Rows whose results depend on CPU time (a per-step time budget), and the measured times of every row.
TIME_BUDGETED = {"RT-RRT*", "CC-RRT* (re-plan)"}
MEASURED = {"time", "step_time"}
TABLE_ARGS = ["--envs", "4", "--trials", "1", "--rrt-iterations", "200", "--fmt-samples", "300", "--cc-iterations",
              "200", "--no-ompl", "--step-budget-ms", "4", "--oracle", "--no-figures"]


def table_config() -> tables.TablesConfig:
    """What TABLE_ARGS mean (replan iterations as the CLI's default)."""
    return dataclasses.replace(tables.TablesConfig(), envs=4, trials=1, rrt_iterations=200, fmt_samples=300,
                               cc_iterations=200, ompl=False, step_budget_s=0.004, oracle=True, figures=False)


@pytest.fixture(scope="module")
def ray_pool():
    with ray_session("local", num_cpus=2) as pool:
        yield pool


@pytest.fixture(scope="module")
def reference() -> dict:
    """The tables of TABLE_ARGS by the --jobs path: two spawned worker processes."""
    return tables.measure(dataclasses.replace(table_config(), jobs=2), isolate=True)


def _key(rec: dict) -> tuple:
    return rec["table"], rec["planner"], rec["env"], rec["trial"]


def _same(x: object, y: object) -> bool:
    return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))


def assert_same_results(expected: list[dict], got: list[dict]) -> None:
    """Every record once, and equal in everything that does not depend on CPU time."""
    assert len({_key(r) for r in got}) == len(got), "a record counted twice"
    by_key = {_key(r): r for r in got}
    assert by_key.keys() == {_key(r) for r in expected}
    for rec in expected:
        other = by_key[_key(rec)]
        assert rec.keys() == other.keys()
        if rec["planner"] in TIME_BUDGETED:
            continue
        diff = [k for k in rec if k not in MEASURED and not _same(rec[k], other[k])]
        assert not diff, (_key(rec), diff)


def test_the_local_head_is_on_loopback_with_two_cpus(ray_pool):
    import ray

    assert ray_pool.cpus == 2
    assert {node["NodeManagerAddress"] for node in ray.nodes()} == {"127.0.0.1"}


def test_tables_on_ray_equal_the_jobs_path(ray_pool, reference):
    got = tables.measure(table_config(), ray="local")
    assert_same_results(reference["records"], got["records"])
    assert got["bounds"] == reference["bounds"]


def _descendants_titled(title: str) -> list[int]:
    """PIDs of this process's descendants whose command line (a Ray worker's process title) starts with title."""
    me, found = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            pid = int(entry.name)
            if not cmdline.startswith(title):
                continue
            parent = pid
            while parent > 1:  # walk up to this process: only a worker of our own Ray is touched
                stat = (Path("/proc") / str(parent) / "stat").read_text()
                parent = int(stat.rsplit(")", 1)[1].split()[1])
                if parent == me:
                    found.append(pid)
                    break
        except (OSError, ValueError, IndexError):
            continue
    return found


def test_a_worker_killed_mid_run_loses_nothing_and_counts_nothing_twice(ray_pool, reference, tmp_path, capsys):
    out = tmp_path / "tables"
    partial = out / "partial"
    result: dict = {}
    run = threading.Thread(target=lambda: result.update(rc=main(["bench", "tables", *TABLE_ARGS, "--out-dir",
                                                                 str(out), "--ray", "local"])))
    run.start()
    killed, finished_before = None, {}
    deadline = time.monotonic() + 120
    while run.is_alive() and killed is None and time.monotonic() < deadline:
        done = sorted(partial.glob("env-*.json"))
        workers = _descendants_titled("ray::tables_environment")
        if done and workers:
            finished_before = {p.name: p.read_bytes() for p in done}
            killed = workers[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.01)
    run.join(timeout=180)
    err = capsys.readouterr().err
    assert killed is not None, "no worker was caught mid-environment"
    assert result.get("rc") == 0, err[-2000:]
    assert not Path(f"/proc/{killed}").exists() or "zombie" in Path(f"/proc/{killed}/status").read_text()
    # Nothing finished is lost: the environments saved before the kill are the same files, untouched.
    for name, data in finished_before.items():
        assert (partial / name).read_bytes() == data
    # Every environment once: saved, counted once in the progress, and its records as the --jobs path's.
    assert sorted(p.name for p in partial.glob("env-*.json")) == [f"env-{e:04d}.json" for e in range(4)]
    assert [line.split()[1] for line in err.splitlines() if line.startswith("environment ")] == \
        [f"{k}/4" for k in range(1, 5)]
    records = [r for p in sorted(partial.glob("env-*.json")) for r in json.loads(p.read_text())["records"]]
    assert_same_results(reference["records"], records)
    assert len(json.loads((out / "tables.json").read_text())["records"]) == len(reference["records"])
    # The store is whole: a resumed run finds every environment done and runs nothing.
    assert main(["bench", "tables", *TABLE_ARGS, "--out-dir", str(out), "--ray", "local", "--resume"]) == 0
    assert "resuming: 4 of 4 environments already done" in capsys.readouterr().err


def _sleepy_task(item: int, folder: str) -> tuple[int, int]:
    """A task that says which process runs it (a file per attempt), then works a while."""
    (Path(folder) / f"{item}-{os.getpid()}").write_text("")
    time.sleep(3.0 if item == 0 else 0.1)
    return item, os.getpid()


def test_a_task_whose_worker_is_killed_runs_again_and_returns_once(ray_pool, tmp_path):
    import ray

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    results: list = []
    run = threading.Thread(target=lambda: results.extend(ray_pool.unordered(_sleepy_task, [0, 1], str(tmp_path))))
    run.start()
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob("0-*")) and time.monotonic() < deadline:
        time.sleep(0.01)
    first = int(next(tmp_path.glob("0-*")).name.split("-")[1])
    assert first in _descendants_titled("ray::_sleepy_task")
    os.kill(first, signal.SIGKILL)
    run.join(timeout=120)
    attempts = sorted(int(p.name.split("-")[1]) for p in tmp_path.glob("0-*"))
    assert len(attempts) == 2 and first in attempts  # the killed attempt, and the one that finished it
    assert sorted(i for _, (i, _pid) in results) == [0, 1]  # each item once
    assert dict(results)[0] == (0, next(a for a in attempts if a != first))


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model")
def test_eval_on_ray_equals_local_eval(ray_pool, tmp_path):
    common = ["eval", "--model", str(MODEL), "--episodes", "60", "--quiet"]
    for name, extra in (("local", []), ("ray", ["--ray", "local", "--chunk-episodes", "16"])):
        assert main([*common, "--json", str(tmp_path / f"{name}.json"),
                     "--episodes-json", str(tmp_path / f"{name}-episodes.json"), *extra]) == 0
    assert (tmp_path / "ray.json").read_bytes() == (tmp_path / "local.json").read_bytes()
    assert (tmp_path / "ray-episodes.json").read_bytes() == (tmp_path / "local-episodes.json").read_bytes()
    assert len(json.loads((tmp_path / "ray-episodes.json").read_text())) == 60


TINY_TRAINING = ["--steps", "2048", "--set", "n_envs=16", "--set", "learning_starts=256", "--set",
                 "eval_every_steps=1024", "--set", "eval_episodes=10", "--set", "buffer_size=4096", "--set",
                 "hidden=32", "--set", "checkpoint_every_s=0"]


def test_a_sweep_on_ray_writes_every_run_its_card_and_a_summary(ray_pool, tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--config", str(FAST), "--seeds", "0-1", *TINY_TRAINING, "--card-episodes", "6", "--no-exact",
            "--out-dir", str(out), "--ray", "local"]
    assert main(argv) == 0
    for run in ("seed-0", "seed-1"):
        for name in ("config.toml", "best.pt", "eval.json", "model.pt", "model.onnx", "model.json", "model.md"):
            assert (out / run / name).is_file(), (run, name)
        card = json.loads((out / run / "model.json").read_text())
        assert card["seed"] == int(run[-1]) and card["env_steps"] == 2048 and card["eval"]["episodes"] == 6
        assert card["produced_by"].startswith("qnav sweep: qnav train")
    assert not [p for p in out.iterdir() if p.name.endswith(".partial")]
    (tmp_path / "probe").mkdir()  # a run's folder has the mode of any folder made here
    assert (out / "seed-0").stat().st_mode == (tmp_path / "probe").stat().st_mode
    summary = json.loads((out / "summary.json").read_text())
    assert [r["run"] for r in summary["runs"]] == ["seed-0", "seed-1"] and summary["best"] in ("seed-0", "seed-1")
    best = max(summary["runs"], key=lambda r: r["mean_success"])
    assert best["mean_success"] == next(r for r in summary["runs"] if r["run"] == summary["best"])["mean_success"]
    table = (out / "summary.md").read_text()
    assert "[seed-0](seed-0/model.md)" in table and "**best**" in table
    assert len((out / "summary.csv").read_text().splitlines()) == 3
    # Resumed: both runs are finished, nothing trains again.
    assert main([*argv, "--resume"]) == 0
    assert "resuming: 2 of 2 runs already finished" in capsys.readouterr().err


def test_sweep_plans_every_seed_times_every_combination():
    assert parse_seeds("0-2,5,1") == [0, 1, 2, 5]
    grid = parse_grid(["lr=[1e-4, 2e-4]", "n_step=[1, 3]"])
    runs = plan_runs(str(FAST), {"total_env_steps": 1000}, [0, 7], grid)
    assert len(runs) == 8 and len({r.name for r in runs}) == 8
    assert {(r.seed, r.config["lr"], r.config["n_step"]) for r in runs} == {
        (s, lr, n) for s in (0, 7) for lr in (1e-4, 2e-4) for n in (1, 3)}
    assert all(r.config["total_env_steps"] == 1000 for r in runs)
    assert runs[0].name == "seed-0_lr-0.0001_n_step-1"


@pytest.mark.parametrize(("argv", "message"), [
    (["sweep", "--config", str(FAST), "--seeds", "3-1", "--out-dir", "x"], "--seeds"),
    (["sweep", "--config", str(FAST), "--grid", "lr=1e-4", "--out-dir", "x"], "--grid expects"),
    (["sweep", "--config", str(FAST), "--set", "no_such_key=1", "--out-dir", "x"], "no_such_key"),
    (["eval", "--model", str(MODEL), "--ray", "nowhere"], "expected `local`, `auto` or HOST:PORT"),
])
def test_bad_sweep_and_ray_options_are_one_line_errors(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_the_address_comes_from_the_flag_then_the_environment(monkeypatch):
    monkeypatch.delenv("QNAV_RAY_ADDRESS", raising=False)
    assert ray_address(None) is None and ray_address("") == "auto" and ray_address("local") == "local"
    monkeypatch.setenv("QNAV_RAY_ADDRESS", "127.0.0.1:6379")
    assert ray_address(None) == "127.0.0.1:6379" and ray_address("") == "127.0.0.1:6379"
    assert ray_address(False) is None and ray_address("auto") == "auto"
    with pytest.raises(ClusterError):
        ray_address("127.0.0.1:99999")


def test_an_unreachable_cluster_is_one_line_and_ray_is_not_loaded_without_ray(tmp_path):
    """In fresh processes (this one is connected to Ray): nothing listens on the discard port."""
    env = os.environ | {"RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("QNAV_RAY_ADDRESS", None)
    proc = subprocess.run([sys.executable, "-m", "qnav.cli.main", "bench", "tables", *TABLE_ARGS, "--out-dir",
                           str(tmp_path), "--ray", "127.0.0.1:9"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "qnav bench: error: cannot reach the Ray cluster at 127.0.0.1:9: Connection refused (is `ray start --head` "
        "running there?)"]
    code = ("import sys\nfrom qnav.cli.main import main\n"
            "for argv in (['eval', '--help'], ['sweep', '--help'], ['bench', 'tables', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('ray' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False"
