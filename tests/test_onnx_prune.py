"""The runtime's ONNX output pruning (runtime/onnx_prune.py) against the onnx package's reading of the same bytes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper
from qnav.core.shipped import DISTILLED_MODEL, PAPER_MODEL
from qnav.runtime.onnx_prune import OnnxFormatError, graph_outputs, prune_outputs
from qnav.runtime.policy import OnnxPolicy

ROOT = Path(__file__).resolve().parents[1]


def _session(model: bytes) -> ort.InferenceSession:
    return ort.InferenceSession(model, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", [DISTILLED_MODEL, PAPER_MODEL])
def test_shipped_models_lose_only_the_argmax(name):
    data = (ROOT / name).read_bytes()
    assert graph_outputs(data) == ["q", "action"]
    pruned = prune_outputs(data, ["q"])
    before, after = onnx.load_from_string(data), onnx.load_from_string(pruned)
    onnx.checker.check_model(after)
    assert [n.op_type for n in after.graph.node] == [n.op_type for n in before.graph.node if n.op_type != "ArgMax"]
    assert [o.name for o in after.graph.output] == ["q"]
    assert list(after.graph.initializer) == list(before.graph.initializer)
    assert list(after.metadata_props) == list(before.metadata_props)
    assert list(after.opset_import) == list(before.opset_import)
    x = (np.random.default_rng(0).random((500, 24)) * 600).astype(np.float32)
    np.testing.assert_array_equal(_session(pruned).run(["q"], {"state": x})[0],
                                  _session(data).run(["q"], {"state": x})[0])
    assert prune_outputs(pruned, ["q"]) is pruned  # nothing left to remove: the same bytes


def _branching_model() -> bytes:
    """x ─Relu─ a ─Neg─ y (kept); a ─Abs─ b ─Exp─ z (pruned); x ─Sigmoid─ w (pruned), with value_info."""
    nodes = [
        helper.make_node("Relu", ["x"], ["a"], name="relu"),
        helper.make_node("Abs", ["a"], ["b"], name="abs"),
        helper.make_node("Sigmoid", ["x"], ["w"], name="sigmoid"),
        helper.make_node("Neg", ["a"], ["y"], name="neg"),
        helper.make_node("Exp", ["b"], ["z"], name="exp"),
    ]
    vi = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4])  # noqa: E731
    graph = helper.make_graph(nodes, "g", [vi("x")], [vi("y"), vi("z"), vi("w")], value_info=[vi("a"), vi("b")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    helper.set_model_props(model, {"k": "v"})
    return model.SerializeToString()


def test_a_branching_graph_keeps_exactly_what_the_outputs_need():
    data = _branching_model()
    x = np.array([[-1.0, 0.5, 2.0, -3.0]], dtype=np.float32)
    for keep, nodes, value_info in [
        (["y"], ["relu", "neg"], ["a"]),
        (["z"], ["relu", "abs", "exp"], ["a", "b"]),
        (["w"], ["sigmoid"], []),
        (["y", "w"], ["relu", "sigmoid", "neg"], ["a"]),
    ]:
        pruned = onnx.load_from_string(prune_outputs(data, keep))
        onnx.checker.check_model(pruned)
        assert [n.name for n in pruned.graph.node] == nodes
        assert [o.name for o in pruned.graph.output] == [o for o in ["y", "z", "w"] if o in keep]
        assert [v.name for v in pruned.graph.value_info] == value_info
        assert [(p.key, p.value) for p in pruned.metadata_props] == [("k", "v")]
        got = _session(pruned.SerializeToString()).run(keep, {"x": x})
        want = _session(data).run(keep, {"x": x})
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)


def test_control_flow_graphs_are_left_alone():
    vi = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [1])  # noqa: E731
    branch = helper.make_graph([helper.make_node("Neg", ["x"], ["o"])], "b", [], [vi("o")])
    cond = numpy_helper.from_array(np.array(True), "c")
    nodes = [helper.make_node("If", ["c"], ["y"], then_branch=branch, else_branch=branch),
             helper.make_node("Abs", ["x"], ["z"])]
    graph = helper.make_graph(nodes, "g", [vi("x")], [vi("y"), vi("z")], [cond])
    data = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()
    assert prune_outputs(data, ["y"]) is data


def test_a_missing_output_or_broken_bytes_is_a_format_error():
    data = _branching_model()
    with pytest.raises(OnnxFormatError, match="no output 'q'"):
        prune_outputs(data, ["q"])
    with pytest.raises(OnnxFormatError):
        prune_outputs(data[:-3], ["y"])
    with pytest.raises(OnnxFormatError):
        prune_outputs(b"not an onnx model at all", ["y"])


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_damaged_models_raise_only_the_format_error(data):
    model = bytearray(_branching_model())
    for _ in range(data.draw(st.integers(1, 4))):
        model[data.draw(st.integers(0, len(model) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(model)))
    try:
        out = prune_outputs(bytes(model[:cut]), ["y"])
    except OnnxFormatError:
        return
    assert isinstance(out, bytes)


def test_the_runtime_session_runs_the_pruned_graph_with_the_files_q_values():
    policy = OnnxPolicy(ROOT / PAPER_MODEL)
    assert [o.name for o in policy.session.get_outputs()] == ["q"]
    runner = policy.single_state_runner()
    file_session = _session((ROOT / PAPER_MODEL).read_bytes())
    rng = np.random.default_rng(1)
    for _ in range(20):
        runner.state[:] = (rng.random(24) * 600).astype(np.float32)
        want = file_session.run(["q"], {"state": runner.state[None]})[0][0]
        np.testing.assert_array_equal(runner.run(), want)


def test_a_model_with_external_weights_still_loads(tmp_path):
    model = onnx.load(str(ROOT / PAPER_MODEL))
    path = tmp_path / "external.onnx"
    onnx.save_model(model, str(path), save_as_external_data=True, location="external.data", size_threshold=0)
    assert (tmp_path / "external.data").is_file()
    policy = OnnxPolicy(path, fallback=False)
    x = (np.random.default_rng(2).random((50, 24)) * 600).astype(np.float32)
    np.testing.assert_array_equal(policy.q_values(x), OnnxPolicy(ROOT / PAPER_MODEL).q_values(x))
