"""Batch-world throughput in env-steps/s, against N single Gymnasium envs stepped in a Python loop.

Run with ``pytest bench --benchmark-enable`` (the project's default options disable benchmarks; disabled,
each case runs once as a smoke test and reports nothing). Random actions on the default map with 4 moving
balls (κ = 5) and noise: with random actions most episodes end within a few steps, so about one env in
eight auto-resets every step, which makes this a worst case for the episode sampler.

Issue 2's target, on a 2-core machine: ≥ 200 000 env-steps/s at N = 1024 and ≥ 20x the Python loop. The
numbers are recorded in ``benchmark.extra_info`` (and so in ``--benchmark-json``) and printed; they are
reported, not asserted (the machine is shared, timings are not test outcomes).
"""

from __future__ import annotations

import os
import platform
import time

import gymnasium as gym
import numpy as np
import pytest
import qnav.sim.gym_env as gym_env
from qnav.sim.world import BatchWorld, WorldConfig

OPTIONS = {"map": "default", "kappa": 5.0, "obstacles": 4, "noise": True}
#: Batch steps per timed round, per N (about 0.1–0.3 s a round).
BATCH_STEPS = {1: 300, 64: 60, 1024: 20}
#: Loop steps of the baseline (N single envs each), per N.
LOOP_STEPS = {1: 300, 64: 10, 1024: 2}
TARGET_STEPS_PER_S = 200_000
TARGET_RATIO = 20.0


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def loop_env_steps_per_s(n: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """Step n single Gymnasium envs in a Python loop (reset on episode end), as a user without the batch
    world would; env-steps per second of wall-clock and of this process's CPU time."""
    envs = [gym.make(gym_env.ENV_ID, **OPTIONS) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    actions = np.random.default_rng(seed).integers(0, 8, (steps, n))
    start, cpu = time.perf_counter(), time.process_time()
    for row in actions:
        for env, action in zip(envs, row, strict=True):
            _, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                env.reset()
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    for env in envs:
        env.close()
    return n * steps / elapsed, n * steps / cpu


@pytest.mark.parametrize("n", [1, 64, 1024])
def test_batch_world_throughput(benchmark, n: int, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = WorldConfig(map=OPTIONS["map"], kappa=OPTIONS["kappa"], n_balls=OPTIONS["obstacles"], noise=True)
    world = BatchWorld(n, cfg, seed=0)
    steps = BATCH_STEPS[n]
    actions = np.random.default_rng(1).integers(0, 8, (steps, n))
    resets = [0]

    def run() -> None:
        for row in actions:
            r = world.step(row)
            resets[0] += int(np.count_nonzero(r.terminated | r.truncated))

    benchmark.pedantic(run, rounds=5, iterations=1, warmup_rounds=1)
    if benchmark.stats is None:  # --benchmark-disable: ran once as a smoke test
        return
    seconds = benchmark.stats.stats.median
    batch_rate = n * steps / seconds
    # The same work timed in CPU seconds of this process: on a shared machine this is what the world
    # costs; wall-clock also counts the time other processes held the cores.
    cpu = time.process_time()
    run()
    batch_cpu_rate = n * steps / (time.process_time() - cpu)
    loop_rate, loop_cpu_rate = loop_env_steps_per_s(n, LOOP_STEPS[n])
    ratio = batch_rate / loop_rate
    rounds = benchmark.stats.stats.rounds + 2  # + the warm-up and the CPU-timed rounds
    info = {
        "machine": machine(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "n_envs": n,
        "env_steps_per_s": round(batch_rate),
        "loop_env_steps_per_s": round(loop_rate),
        "ratio_vs_loop": round(ratio, 1),
        "cpu_env_steps_per_s": round(batch_cpu_rate),
        "cpu_loop_env_steps_per_s": round(loop_cpu_rate),
        "cpu_ratio_vs_loop": round(batch_cpu_rate / loop_cpu_rate, 1),
        "resets_per_step": round(resets[0] / (rounds * steps * n), 3),
        "target_env_steps_per_s": TARGET_STEPS_PER_S if n == 1024 else None,
        "target_ratio": TARGET_RATIO if n == 1024 else None,
    }
    benchmark.extra_info.update(info)
    with capsys.disabled():
        print(
            f"\n[bench_world] N={n:5d}: batch {batch_rate:9.0f} env-steps/s (CPU time {batch_cpu_rate:9.0f}), "
            f"loop of single Gymnasium envs {loop_rate:7.0f} (CPU {loop_cpu_rate:7.0f}), "
            f"ratio {ratio:6.1f}x; {info['resets_per_step']:.3f} resets per env-step; {info['machine']}, "
            f"load {info['load_average_1min']}"
        )
