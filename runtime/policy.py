"""Policies the runtime, evaluation and planners can run: ONNX (torch-free) or a torch checkpoint.

``load_policy(path)`` picks by suffix: ``.onnx`` → :class:`OnnxPolicy` (onnxruntime, CPU, one thread,
full graph optimisation, metadata validated); ``.pt`` → the training side's torch policy (needs torch).
Every policy has ``q_values(states (N, 24)) -> (N, 8)`` and ``act(states) -> (N,)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from qnav.core import state as S
from qnav.core.errors import QnavError
from qnav.core.model_metadata import (
    ACTION_OUTPUT,
    INPUT_NAME,
    METADATA_KEY,
    Q_OUTPUT,
    ModelMetadata,
    ModelMetadataError,
)


class ModelLoadError(QnavError):
    """A model file that is missing or cannot be loaded."""


def session_options(intra_threads: int = 1, optimized_path: str | None = None):
    """onnxruntime settings for single-step latency: one thread, sequential, full graph optimisation."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = intra_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0" if intra_threads == 1 else "1")
    so.log_severity_level = 3
    if optimized_path:
        so.optimized_model_filepath = str(optimized_path)
    return so


class OnnxPolicy:
    """An exported qnav model run by onnxruntime on the CPU."""

    def __init__(self, path: str | Path, intra_threads: int = 1, optimized_path: str | None = None):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelLoadError(f"model not found: {self.path}")
        try:
            self.session = ort.InferenceSession(
                str(self.path), session_options(intra_threads, optimized_path), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
            raise ModelLoadError(f"cannot load ONNX model {self.path}: {first}") from None
        props = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in props:
            raise ModelMetadataError(f"{self.path}: no qnav metadata (not exported by `qnav export`?)")
        self.metadata = ModelMetadata.from_json(props[METADATA_KEY], str(self.path))
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
            raise ModelMetadataError(f"{self.path}: expected one input named {INPUT_NAME!r}")
        shape = inputs[0].shape
        if len(shape) != 2 or shape[1] != S.STATE_DIM or inputs[0].type != "tensor(float)":
            raise ModelMetadataError(
                f"{self.path}: input must be float32 [N, {S.STATE_DIM}], got {inputs[0].type} {shape}"
            )
        outputs = {o.name: o for o in self.session.get_outputs()}
        if Q_OUTPUT not in outputs or len(outputs[Q_OUTPUT].shape) != 2 or outputs[Q_OUTPUT].shape[1] != 8:
            raise ModelMetadataError(f"{self.path}: expected output {Q_OUTPUT!r} float32 [N, 8]")
        self.has_action = ACTION_OUTPUT in outputs
        self._q_only = [Q_OUTPUT]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(states, dtype=np.float32).reshape(-1, S.STATE_DIM)
        return self.session.run(self._q_only, {INPUT_NAME: x})[0]

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.q_values(states).argmax(axis=1)

    __call__ = act

    def single_state_runner(self) -> SingleStateRunner:
        """A preallocated one-state fast path for the runtime's step (see :class:`SingleStateRunner`)."""
        return SingleStateRunner(self)


class SingleStateRunner:
    """One state in, its Q-values out, through buffers bound once (onnxruntime IOBinding).

    Write the state into :attr:`state` (24,) float32, call :meth:`run`, read :attr:`q` (8,) float32. No
    array is allocated per call; only the ``q`` output is computed (the graph's ``action`` output is
    not requested). Same Q-values as :meth:`OnnxPolicy.q_values` of the same state (a test proves it).
    """

    def __init__(self, policy: OnnxPolicy):
        self.policy = policy
        self._input = np.zeros((1, S.STATE_DIM), dtype=np.float32)
        self._output = np.zeros((1, 8), dtype=np.float32)
        self.state = self._input[0]
        self.q = self._output[0]
        session = policy.session
        self._binding = session.io_binding()
        self._binding.bind_cpu_input(INPUT_NAME, self._input)
        self._binding.bind_output(Q_OUTPUT, "cpu", 0, np.float32, list(self._output.shape),
                                  self._output.ctypes.data)
        # The C++ session's method directly: InferenceSession.run_with_iobinding is a thin Python wrapper.
        self._run = session._sess.run_with_iobinding
        self._native_binding = self._binding._iobinding

    def run(self) -> np.ndarray:
        """Q-values (8,) of :attr:`state`, written into :attr:`q` (returned)."""
        self._run(self._native_binding, None)
        return self.q

    def warm_up(self, states: np.ndarray | None = None, rounds: int = 200) -> None:
        """Run the session on representative states so that the first real step is not the slow one."""
        rows = np.asarray(states, dtype=np.float32).reshape(-1, S.STATE_DIM) if states is not None else None
        for i in range(rounds):
            if rows is not None:
                self.state[:] = rows[i % len(rows)]
            self.run()
        self.state[:] = 0.0
