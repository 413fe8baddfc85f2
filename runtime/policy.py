"""Policies the runtime, evaluation and planners can run: ONNX (torch-free) or a torch checkpoint.

``load_policy(path)`` picks by suffix: ``.onnx`` → :class:`OnnxPolicy` (onnxruntime, CPU, one thread,
full graph optimisation, metadata validated); ``.pt`` → the training side's torch policy (needs torch).
Every policy has ``q_values(states (N, 24)) -> (N, 8)`` and ``act(states) -> (N,)``.

A distilled model whose metadata names a fallback (its teacher, an ONNX file beside it) is loaded with it:
where the student's best two Q-values are within ``min_gap_q`` of each other, the teacher's Q-values are
used (core/fallback.py), in batches and in the runtime's single step alike.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from qnav.core import state as S
from qnav.core.errors import QnavError
from qnav.core.fallback import gated_q, is_unsure
from qnav.core.fileio import file_sha256
from qnav.core.model_metadata import (
    INPUT_NAME,
    METADATA_KEY,
    Q_OUTPUT,
    ModelMetadata,
    ModelMetadataError,
)
from qnav.runtime.onnx_prune import OnnxFormatError, prune_outputs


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


def files_beside(path: str | Path) -> list[Path]:
    """The files a model needs in its folder to load: an ONNX model's fallback, if its metadata names one."""
    p = Path(path)
    if p.suffix != ".onnx":
        return []
    policy = OnnxPolicy(p)
    return [] if policy.fallback is None else [policy.fallback.path]


def _graph_to_run(path: Path) -> bytes | str:
    """The model's bytes with only the ``q`` output and the nodes it needs (runtime/onnx_prune.py: onnxruntime
    would run the export's ArgMax at every call); the path itself where the file cannot be pruned."""
    data = path.read_bytes()
    try:
        return prune_outputs(data, [Q_OUTPUT])
    except OnnxFormatError:  # not a graph with a q output: loading the file names the problem
        return str(path)


class OnnxPolicy:
    """An exported qnav model run by onnxruntime on the CPU (with its fallback, if its metadata names one and
    ``fallback`` is true; :attr:`fallback` is then that model's policy, else None)."""

    def __init__(self, path: str | Path, intra_threads: int = 1, optimized_path: str | None = None,
                 fallback: bool = True):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelLoadError(f"model not found: {self.path}")
        options = session_options(intra_threads, optimized_path)
        try:
            source = _graph_to_run(self.path)
            try:
                self.session = ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
            except Exception:
                if isinstance(source, str):
                    raise
                # e.g. weights in external files, which a model given as bytes cannot find: the file as it is
                self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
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
        self._q_only = [Q_OUTPUT]
        #: One RunOptions for every call: without one, onnxruntime builds a default per call (≈ 2 µs).
        self.run_options = ort.RunOptions()
        self.fallback: OnnxPolicy | None = None
        self.min_gap_q = 0.0
        if fallback and self.metadata.fallback:
            self.fallback, self.min_gap_q = self._load_fallback(intra_threads)

    def _load_fallback(self, intra_threads: int) -> tuple[OnnxPolicy, float]:
        fb = self.metadata.fallback
        path = self.path.parent / fb["file"]
        if not path.is_file():
            raise ModelLoadError(f"{self.path} needs its fallback model {fb['file']} beside it: {path} not found")
        if file_sha256(path) != fb["sha256"]:
            raise ModelLoadError(f"{path}: not the fallback {self.path.name} was made with (sha256 differs)")
        teacher = OnnxPolicy(path, intra_threads, fallback=False)
        mine, theirs = self.metadata, teacher.metadata
        if (theirs.map_hash, theirs.actions, theirs.px_to_m, theirs.b_px) != (
                mine.map_hash, mine.actions, mine.px_to_m, mine.b_px):
            raise ModelMetadataError(f"{path}: the fallback's map, actions or scale differ from {self.path.name}'s")
        return teacher, float(fb["min_gap_q"])

    def fallback_summary(self) -> dict | None:
        """The fallback as summaries name it (``file``, ``min_gap_q``); None for a model without one."""
        return None if self.fallback is None else {"file": self.fallback.path.name, "min_gap_q": self.min_gap_q}

    def q_values_alone(self, x: np.ndarray) -> np.ndarray:
        """This network's own Q-values of states (N, 24) float32, C-contiguous, without its fallback."""
        return self.session.run(self._q_only, {INPUT_NAME: x}, self.run_options)[0]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(states, dtype=np.float32).reshape(-1, S.STATE_DIM)
        if self.fallback is None:
            return self.q_values_alone(x)
        return gated_q(x, self.q_values_alone, self.fallback.q_values_alone, self.min_gap_q)[0]

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.q_values(states).argmax(axis=1)

    __call__ = act

    def single_state_runner(self) -> SingleStateRunner:
        """A preallocated one-state fast path for the runtime's step (see :class:`SingleStateRunner`)."""
        return SingleStateRunner(self)


class SingleStateRunner:
    """One state in, its Q-values out, through buffers bound once (onnxruntime IOBinding).

    Write the state into :attr:`state` (24,) float32, call :meth:`run`, read :attr:`q` (8,) float32. No
    array is allocated per call; only the ``q`` output is computed (the session runs the graph pruned to
    it, :func:`_graph_to_run`), with one RunOptions bound once. Same Q-values as :meth:`OnnxPolicy.q_values`
    of the same state (a test proves it).
    A policy with a fallback binds the fallback's session to the same two buffers: where the student is
    unsure, the teacher runs on the same state and overwrites :attr:`q` (:attr:`fallback_runs` counts it).
    """

    def __init__(self, policy: OnnxPolicy):
        self.policy = policy
        self._input = np.zeros((1, S.STATE_DIM), dtype=np.float32)
        self._output = np.zeros((1, 8), dtype=np.float32)
        self.state = self._input[0]
        self.q = self._output[0]
        self.runs = 0
        self.fallback_runs = 0
        # The C++ session's method directly: InferenceSession.run_with_iobinding is a thin Python wrapper.
        self._options = policy.run_options
        self._run, self._native_binding, self._binding = self._bind(policy.session)
        self._fallback = None
        self._teacher_q = np.zeros(8, dtype=np.float32)  # run_both's copy of the teacher's values
        if policy.fallback is not None:
            run, native, binding = self._bind(policy.fallback.session)
            self._fallback = (run, native, binding, policy.min_gap_q)

    def _bind(self, session):
        binding = session.io_binding()
        binding.bind_cpu_input(INPUT_NAME, self._input)
        binding.bind_output(Q_OUTPUT, "cpu", 0, np.float32, list(self._output.shape), self._output.ctypes.data)
        return session._sess.run_with_iobinding, binding._iobinding, binding

    def run(self) -> np.ndarray:
        """Q-values (8,) of :attr:`state`, written into :attr:`q` (returned)."""
        self._run(self._native_binding, self._options)
        self.runs += 1
        fallback = self._fallback
        if fallback is not None and is_unsure(self.q, fallback[3]):
            fallback[0](fallback[1], self._options)
            self.fallback_runs += 1
        return self.q

    def run_both(self) -> np.ndarray:
        """:meth:`run`'s Q-values, with the fallback's network run too whatever the gate says, and nothing
        counted: the runtime's cache warm-up before a step, which brings both networks' weights back into the
        caches — the teacher's first, so that the student's, needed at every step, are the most recent."""
        fallback = self._fallback
        if fallback is None:
            self._run(self._native_binding, self._options)
            return self.q
        fallback[0](fallback[1], self._options)
        np.copyto(self._teacher_q, self.q)
        self._run(self._native_binding, self._options)
        if is_unsure(self.q, fallback[3]):
            np.copyto(self.q, self._teacher_q)
        return self.q

    def run_student(self) -> np.ndarray:
        """The model's own network (a fallback's student) on :attr:`state`, into :attr:`q`, nothing counted and
        no fallback: the spin's re-warm between steps."""
        self._run(self._native_binding, self._options)
        return self.q

    def warm_up(self, states: np.ndarray | None = None, rounds: int = 200) -> None:
        """Run the session on representative states so that the first real step is not the slow one."""
        rows = np.asarray(states, dtype=np.float32).reshape(-1, S.STATE_DIM) if states is not None else None
        for i in range(rounds):
            if rows is not None:
                self.state[:] = rows[i % len(rows)]
            self.run_both()
        self.state[:] = 0.0
        self.runs = self.fallback_runs = 0
