"""Planner speed (pytest-benchmark): our planners against OMPL, and a DQN-sized network step against both.

Run with ``pytest bench/test_bench_planners.py --benchmark-enable``. Every benchmark measures its own
baseline in the same run and stores the ratio, the absolute times and the machine in ``extra_info``;
no test asserts a time. Times are CPU seconds of this process (``time.process_time``), one thread.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from qnav.planners import (  # noqa: E402
    CCRRTStar,
    FMTStar,
    NoiseModel,
    Problem,
    RRTStar,
    RTRRTStar,
    Termination,
    compute_clock,
    goal_cost,
    visibility_graph_shortest_path,
)
from qnav.sim.world import BatchWorld, WorldConfig  # noqa: E402

ITERATIONS = 1000
SAMPLES = 2000


def machine() -> str:
    from qnav.core.fileio import machine_description

    return machine_description(load=True)


@pytest.fixture(scope="module")
def problem() -> Problem:
    world = BatchWorld(1, WorldConfig(), seed=2024)
    return Problem.from_world(world, 0)


def timed(fn) -> tuple[float, object]:
    t0 = compute_clock()
    out = fn()
    return compute_clock() - t0, out


def _vs_ompl(benchmark, ours, theirs, problem: Problem) -> None:
    base_time, base = timed(theirs)
    res = benchmark.pedantic(ours, rounds=3, iterations=1)
    mean = benchmark.stats.stats.mean if benchmark.stats else base_time
    benchmark.extra_info.update(
        {
            "machine": machine(),
            "ours_s": mean,
            "ompl_s": base_time,
            "ours_over_ompl_time": mean / base_time,
            "ours_over_ompl_cost": goal_cost(res.path, problem.goal, problem.goal_radius)
            / goal_cost(base.path, problem.goal, problem.goal_radius),
        }
    )
    assert res.solved and base.solved


def test_rrt_star_vs_ompl(benchmark, problem: Problem):
    ompl = pytest.importorskip("qnav.planners.ompl_planners")
    if not ompl.OMPL_AVAILABLE:
        pytest.skip("ompl not installed")
    _vs_ompl(
        benchmark,
        lambda: RRTStar(seed=1).setup(problem).solve(Termination(iterations=ITERATIONS)),
        lambda: ompl.OMPLRRTStar(seed=1).setup(problem).solve(Termination(iterations=ITERATIONS)),
        problem,
    )


def test_fmt_star_vs_ompl(benchmark, problem: Problem):
    ompl = pytest.importorskip("qnav.planners.ompl_planners")
    if not ompl.OMPL_AVAILABLE:
        pytest.skip("ompl not installed")
    _vs_ompl(
        benchmark,
        lambda: FMTStar(seed=1, n_samples=SAMPLES).setup(problem).solve(Termination(iterations=10**9)),
        lambda: ompl.OMPLFMTStar(seed=1, n_samples=SAMPLES).setup(problem).solve(),
        problem,
    )


def _mlp_session():
    """onnxruntime session of a network the paper's size (24 → 512 → 512 → dueling 8), random weights."""
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    shapes = [(24, 512), (512, 512), (512, 8)]
    inits, nodes, x = [], [], "state"
    for i, (a, b) in enumerate(shapes):
        w = numpy_helper.from_array((rng.standard_normal((a, b)) / np.sqrt(a)).astype(np.float32), f"w{i}")
        bias = numpy_helper.from_array(np.zeros(b, dtype=np.float32), f"b{i}")
        inits += [w, bias]
        nodes.append(helper.make_node("Gemm", [x, f"w{i}", f"b{i}"], [f"h{i}"]))
        x = f"h{i}"
        if i < len(shapes) - 1:
            nodes.append(helper.make_node("Relu", [x], [f"r{i}"]))
            x = f"r{i}"
    nodes.append(helper.make_node("Identity", [x], ["q"]))
    graph = helper.make_graph(
        nodes,
        "mlp",
        [helper.make_tensor_value_info("state", TensorProto.FLOAT, [None, 24])],
        [helper.make_tensor_value_info("q", TensorProto.FLOAT, [None, 8])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def test_dqn_sized_step_vs_planners(benchmark, problem: Problem):
    """One greedy decision of a paper-sized network, against one plan of each planner (same run)."""
    session = _mlp_session()
    state = np.zeros((1, 24), dtype=np.float32)

    def step() -> int:
        return int(np.argmax(session.run(None, {"state": state})[0], axis=1)[0])

    noisy = problem.with_changes(noise=NoiseModel())
    baselines = {
        "rrt_star_s": timed(lambda: RRTStar(seed=1).setup(problem).solve(Termination(iterations=ITERATIONS)))[0],
        "fmt_star_s": timed(
            lambda: FMTStar(seed=1, n_samples=SAMPLES).setup(problem).solve(Termination(iterations=10**9))
        )[0],
        "cc_rrt_star_s": timed(lambda: CCRRTStar(seed=1).setup(noisy).solve(Termination(iterations=ITERATIONS)))[0],
        "rt_rrt_star_round_s": timed(lambda: RTRRTStar(seed=1).setup(problem).solve(Termination(iterations=100)))[0],
        "visibility_graph_s": timed(lambda: visibility_graph_shortest_path(problem))[0],
    }
    benchmark(step)
    dqn = benchmark.stats.stats.mean if benchmark.stats else timed(step)[0]
    benchmark.extra_info.update({"machine": machine(), "dqn_step_s": dqn, **baselines})
    benchmark.extra_info.update({f"{k[:-2]}_over_dqn_step": v / dqn for k, v in baselines.items()})
