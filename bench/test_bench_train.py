"""Learner throughput (updates/s, collection steps/s) and the fast preset's time to 95 % static success.

Run: ``pytest bench/test_bench_train.py --benchmark-enable -s``. Ratios are against a baseline measured
in the same run (one forward pass of the same batch). The time to 95 % comes from a full ``qnav train``
run: set ``QNAV_BENCH_TRAIN=1`` to run it here (~30 min), otherwise the figure recorded in the shipped
model card (made by ``make model`` on this kind of machine) is reported.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from qnav.train import dqn  # noqa: E402
from qnav.train.config import TrainConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MACHINE = dqn.machine_description()


@pytest.fixture(scope="module")
def trainer(tmp_path_factory):
    cfg = TrainConfig.load(REPO / "train" / "configs" / "fast.toml")
    cfg = dataclasses.replace(cfg, learning_starts=cfg.batch_size * 4, buffer_size=50_000)
    tr = dqn.Trainer(cfg, tmp_path_factory.mktemp("bench"))
    while tr.replay.size < 5000:
        tr.collect()
    return tr


def test_learner_update(benchmark, trainer):
    obs = torch.from_numpy(trainer.replay.obs[: trainer.cfg.batch_size])

    def forward():
        with torch.no_grad():
            trainer.net(obs)

    import timeit

    fwd = min(timeit.repeat(forward, number=20, repeat=5)) / 20
    benchmark(trainer.update)
    upd = benchmark.stats.stats.median
    benchmark.extra_info.update(machine=MACHINE, updates_per_s=round(1 / upd, 1), batch=trainer.cfg.batch_size,
                                update_over_forward=round(upd / fwd, 2))
    print(f"\nlearner: {1 / upd:.1f} updates/s (batch {trainer.cfg.batch_size}), "
          f"{upd / fwd:.2f}x one forward; {MACHINE}")


def test_collection_step(benchmark, trainer):
    benchmark(trainer.collect)
    step = benchmark.stats.stats.median
    benchmark.extra_info.update(machine=MACHINE, env_steps_per_s=round(trainer.cfg.n_envs / step))
    print(f"\ncollection: {trainer.cfg.n_envs / step:.0f} env-steps/s with {trainer.cfg.n_envs} envs; {MACHINE}")


def test_time_to_95_percent(benchmark, tmp_path):
    if os.environ.get("QNAV_BENCH_TRAIN") == "1":
        cfg = TrainConfig.load(REPO / "train" / "configs" / "fast.toml")
        result = benchmark.pedantic(dqn.train, args=(cfg, tmp_path / "run"), kwargs={"progress": False},
                                    rounds=1, iterations=1)
        t95 = result["counters"]["time_to_95"]
        source = "measured in this run"
    else:
        card = REPO / "models" / "qnav-default.json"
        if not card.is_file():
            pytest.skip("no model card; run `make model` or set QNAV_BENCH_TRAIN=1")
        data = json.loads(card.read_text())
        t95 = data.get("time_to_95_static_success_s")
        source = f"model card ({data['machine']})"
        benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    benchmark.extra_info.update(time_to_95_s=t95, source=source, target_s=1800)
    print(f"\ntime to 95 % static success: {t95} s ({source}); target ≤ 1800 s")
