"""The rows of ``qnav bench latency`` (bench/latency.py says what each measures), built ready to time: each a
:class:`Case`, a call and what runs untimed after it. Shared with the pytest-benchmark suite
``bench/test_bench_runtime.py``."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from qnav.bench.runners import (
    GatedRunner,
    NoInference,
    NumpyRunner,
    TorchRunner,
    folded_layers,
    torch_sequential,
    width_variant,
)
from qnav.bench.tape import TAPE_EPISODES, Scene, TapeCursor, TapeScene, make_scene, record_tape
from qnav.runtime.options import DEFAULT_WARM_LEAD_MS

RRT_ITERATIONS = 20
#: The live loop's step rate for the cadence rows, and their timed calls (5 s a row).
CADENCE_HZ = 10.0
CADENCE_CALLS = 50


@dataclass
class Case:
    """One row: ``fn`` is timed; ``after`` (untimed) runs after each call."""

    name: str
    fn: Callable[[], object]
    after: Callable[[], object] | None = None
    calls: int | None = None  # fewer calls for slow rows


class _Rows:
    """The rows of one model, built in the table's order: what they share is the model, its tape and the
    runtime's frame and moves."""

    def __init__(self, model_path: str | Path):
        import numpy as np
        from qnav.core.frames import MapFrame
        from qnav.runtime.policy import OnnxPolicy
        from qnav.runtime.telemetry import ScalarFrame

        self.model_path = model_path
        self.policy = policy = OnnxPolicy(model_path)
        self.meta = meta = policy.metadata
        self.scene = make_scene()
        self.frame = ScalarFrame.of(MapFrame.for_map(float(meta.architecture.get("height", 600.0)),
                                                     scale=meta.px_to_m))
        self.moves = (meta.b_px * np.asarray(meta.actions, dtype=np.float64)).tolist()
        self.tape: list[TapeScene] = []

    def record(self) -> None:
        """The tape of the model's own episodes, which the inference and step rows play."""
        self.tape = record_tape(self.policy.q_values)

    def state_rows(self) -> list[Case]:
        import numpy as np
        from qnav.core import state as S

        x, y, ranges, obstacles, (gx, gy) = (self.scene.x, self.scene.y, self.scene.ranges, self.scene.obstacles,
                                             self.scene.goal)
        out = np.zeros(S.STATE_DIM, dtype=np.float32)
        robot, r_arr, o_arr, g_arr = np.array([x, y]), np.array(ranges), np.array(obstacles), np.array([gx, gy])
        return [
            Case("state: fill_state (runtime)", lambda: S.fill_state(out, x, y, ranges, obstacles, gx, gy)),
            Case("state: build_state (reference)", lambda: S.build_state(robot, r_arr, o_arr, g_arr)),
        ]

    def inference(self, name: str, runner) -> Case:
        """An inference row: ``runner`` on the tape."""
        return Case(name, runner.run, TapeCursor(self.tape, runner).advance)

    def inference_rows(self, torch: bool) -> tuple[list[Case], dict[str, object]]:
        """The inference rows, and the runners the step rows plug in, by label."""
        from qnav.core import state as S

        policy, tape, sc = self.policy, self.tape, self.scene
        ort_runner = policy.single_state_runner()
        S.fill_state(ort_runner.state, sc.x, sc.y, sc.ranges, sc.obstacles, sc.goal[0], sc.goal[1])
        batch = ort_runner.state.reshape(1, -1).copy()
        batch_cursor = TapeCursor(tape)

        def session_run():
            batch[0] = batch_cursor.scene.state
            return policy.q_values(batch)

        cases = [self.inference("inference: onnxruntime IOBinding (runtime)", ort_runner),
                 Case("inference: onnxruntime session.run", session_run, batch_cursor.advance)]
        runners: dict[str, object] = {"onnxruntime (runtime)": ort_runner}
        try:
            layers = folded_layers(self.model_path)  # needs the onnx package (train extra)
        except ImportError:
            layers = None
        teacher_layers = folded_layers(policy.fallback.path) if self.gap and layers is not None else None
        if torch and layers is not None:
            import torch as th

            th.set_num_threads(1)
            torch_runner = self.gated(lambda ls, inp: TorchRunner(torch_sequential(ls), inp), layers, teacher_layers)
            runners["torch eager"] = torch_runner
            cases += [self.inference("inference: torch eager", torch_runner),
                      self.inference("inference: torch eager, training module", self.training_module())]
        if layers is not None:
            numpy_runner = self.gated(NumpyRunner, layers, teacher_layers)
            runners["numpy"] = numpy_runner
            cases.append(self.inference("inference: numpy matmul", numpy_runner))
        if policy.fallback is not None:
            cases += self.student_alone_rows(runners, layers)
        return cases, runners

    @property
    def gap(self) -> float:
        """The model's fallback threshold (0: no fallback)."""
        return self.policy.min_gap_q if self.policy.fallback is not None else 0.0

    def gated(self, make, student_layers, teacher_layers):
        """A baseline runner of the model: ``make(layers, input)``; with its teacher (``teacher_layers``) as
        fallback if it has one."""
        student = make(student_layers, None)
        if teacher_layers is None:
            return student
        return GatedRunner(student, make(teacher_layers, student._input), self.gap)

    def training_module(self):
        """torch eager of the training module (``DuelingQNet``) of the model's architecture, random weights."""
        from qnav.agent.network import DuelingQNet

        arch, meta = self.meta.architecture, self.meta
        return TorchRunner(DuelingQNet(int(arch.get("hidden", 512)), float(arch.get("width", 600.0)),
                                       float(arch.get("height", 600.0)), float(meta.d_max),
                                       bool(arch.get("relative_features", False)), int(arch.get("depth", 2))))

    def student_alone_rows(self, runners: dict[str, object], layers) -> list[Case]:
        """A model with a fallback: the student's inference alone (onnxruntime, and torch eager as its baseline)."""
        from qnav.runtime.policy import OnnxPolicy

        alone = OnnxPolicy(self.model_path, fallback=False).single_state_runner()
        cases = [self.inference("fallback: inference, student alone, onnxruntime IOBinding", alone)]
        runners["student alone, onnxruntime"] = alone
        if "torch eager" in runners:
            torch_alone = TorchRunner(torch_sequential(layers))
            cases.append(self.inference("fallback: inference, student alone, torch eager", torch_alone))
            runners["student alone, torch eager"] = torch_alone
        return cases

    def step_of(self, runner):
        """The runtime's whole step (StepPlanner: state, inference, guard, setpoint) with ``runner`` on the
        tape; its ``warm`` attribute is the runtime's warm-up of the same planner on the same scene."""
        import numpy as np
        from qnav.runtime.loop_guard import LoopGuard

        meta = self.meta
        guard = LoopGuard(1, np.asarray(meta.actions, dtype=np.float64), meta.b_px)
        planner = self._planner(runner, guard)
        cursor = TapeCursor(self.tape, guard=guard)

        def step() -> bytes:
            sc = cursor.scene
            tx, ty, _ = planner.plan(sc.x, sc.y, sc.ranges, sc.obstacles, sc.goal[0], sc.goal[1],
                                     time.perf_counter_ns())
            return planner.setpoint(1000, tx, ty, 0.0)

        def warm() -> None:
            sc = cursor.scene
            planner.warm(sc.x, sc.y, sc.ranges, sc.obstacles, sc.goal[0], sc.goal[1])

        step.warm = warm  # type: ignore[attr-defined]
        step.rewarm = planner.rewarm  # type: ignore[attr-defined]
        step.advance = cursor.advance  # type: ignore[attr-defined]
        return step

    def _planner(self, runner, guard):
        """The runtime's StepPlanner of ``runner`` and the loop ``guard`` (None: none), no budget to hold on."""
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
        from qnav.link.packers import SetpointPacker
        from qnav.runtime.step import StepPlanner

        packer = SetpointPacker(mavlink.MAVLink(None, srcSystem=1, srcComponent=191), 1, 1)
        return StepPlanner(runner, guard, self.moves, self.frame, packer, budget_ns=10**12)

    def vehicle_step_of(self, runner, rover: str = "ardupilot"):
        """The runtime's step with the vehicle guard (runtime/vehicle_guard.py) of the fitted ``rover`` set:
        :meth:`step_of`'s plan, then the guard's carrot for a car heading for its goal at its cruise speed."""
        import math

        from qnav.core.clearance_field import ClearanceField
        from qnav.core.kinematics import PxParams, load_rover_params
        from qnav.core.maps import load_map
        from qnav.runtime.vehicle_guard import VehicleGuard

        meta, params = self.meta, load_rover_params(rover)
        guard = VehicleGuard(ClearanceField(load_map(meta.map_name)), params, scale=meta.px_to_m)
        cruise = PxParams.of(params, meta.px_to_m).max_speed * 0.7  # ≈ the speed a 3 m carrot gives
        planner = self._planner(runner, None)
        cursor = TapeCursor(self.tape)
        psi = [math.atan2(sc.goal[1] - sc.y, sc.goal[0] - sc.x) for sc in self.tape]

        def step() -> bytes:
            sc = cursor.scene
            tx, ty, _ = planner.plan(sc.x, sc.y, sc.ranges, sc.obstacles, sc.goal[0], sc.goal[1],
                                     time.perf_counter_ns())
            tx, ty, _ = guard.choose_one(runner.q, runner.state, sc.x, sc.y, psi[cursor.i], cruise, 0.0)
            return planner.setpoint(1000, tx, ty, 0.0)

        step.advance = cursor.advance  # type: ignore[attr-defined]
        return step

    def step_rows(self, runners: dict[str, object], cadence: bool) -> list[Case]:
        """The step with every runner (hot, and with ``cadence`` at the live loop's rate), then the overhead row."""
        import numpy as np

        cases = []
        for label, runner in runners.items():
            step = self.step_of(runner)
            name = f"fallback: step, {label}" if label.startswith("student alone") else f"step: {label}"
            cases.append(Case(name, step, step.advance))
            if cadence and not label.startswith("student alone"):
                cases += cadence_rows(f"cadence: step, {label}", step)
        vehicle = self.vehicle_step_of(runners["onnxruntime (runtime)"])
        cases.append(Case("vehicle: step with the vehicle guard (ardupilot rover), onnxruntime (runtime)", vehicle,
                          vehicle.advance))
        nothing = NoInference(self.policy.q_values_alone(self.tape[0].state[None].astype(np.float32))[0])
        own = self.step_of(nothing)
        cases.append(Case("overhead: the step around its inference (a runner that does nothing)", own, own.advance))
        return cases

    def paper_rows(self, paper_model: str | Path, cadence: bool) -> list[Case]:
        """The paper-sized model's inference and runtime step, hot and (``cadence``) at 10 Hz."""
        from qnav.runtime.policy import OnnxPolicy

        paper = OnnxPolicy(paper_model).single_state_runner()
        step = self.step_of(paper)
        cases = [self.inference("paper-sized: inference, onnxruntime IOBinding", paper),
                 Case("paper-sized: step, onnxruntime (runtime)", step, step.advance)]
        if cadence:
            cases += cadence_rows("paper-sized: cadence, step, onnxruntime", step)
        return cases

    def width_rows(self, widths: list[int] | tuple[int, ...]) -> list[Case]:
        """Inference and the step of the model's graph at each hidden width (random weights)."""
        import tempfile

        from qnav.runtime.policy import OnnxPolicy

        cases = []
        with tempfile.TemporaryDirectory(prefix="qnav-widths-") as tmp:
            for hidden in widths:
                path = width_variant(self.model_path, hidden, Path(tmp))
                runner = OnnxPolicy(path, fallback=False).single_state_runner()
                cases.append(self.inference(f"width {hidden}: inference (random weights)", runner))
                step = self.step_of(runner)
                cases.append(Case(f"width {hidden}: step (random weights)", step, step.advance))
        return cases


def cadence_rows(label: str, step) -> list[Case]:
    """The step at the live loop's rate: the thread sleeps between calls as the runtime does between
    telemetry steps (caches, TLBs and branch predictors go cold), without and with the runtime's warm-up
    ``DEFAULT_WARM_LEAD_MS`` before the call and its spin's re-warms until the call."""
    period = 1.0 / CADENCE_HZ
    return [
        Case(f"{label}, {CADENCE_HZ:g} Hz", step, _then(step.advance, _sleeper(period)), calls=CADENCE_CALLS),
        Case(f"{label}, {CADENCE_HZ:g} Hz, warm-up {DEFAULT_WARM_LEAD_MS:g} ms before", step,
             _then(step.advance, _warm_spinner(period, step.warm, step.rewarm, DEFAULT_WARM_LEAD_MS / 1000.0)),
             calls=CADENCE_CALLS),
    ]


def build_cases(
    model_path: str | Path,
    torch: bool = True,
    rrt: bool = True,
    rrt_iterations: int = RRT_ITERATIONS,
    cadence: bool = False,
    widths: list[int] | tuple[int, ...] = (),
    paper_model: str | Path | None = None,
    info: dict | None = None,
) -> list[Case]:
    """Every row of the table, ready to time (``paper_model``: also the paper-sized model's rows); ``info``
    gets the tape's length and, for a model with a fallback, the share of its steps that run the teacher."""
    rows = _Rows(model_path)
    cases = rows.state_rows()
    rows.record()
    inference, runners = rows.inference_rows(torch)
    cases += inference
    tape_share = _fallback_share(rows.tape, rows.policy)
    cases += rows.step_rows(runners, cadence)
    if paper_model is not None:
        cases += rows.paper_rows(paper_model, cadence)
    if info is not None:
        info.update(tape_steps=len(rows.tape), tape_episodes=3 * TAPE_EPISODES, fallback_share=tape_share,
                    fallback_min_gap_q=rows.gap or None)
    if widths:
        cases += rows.width_rows(widths)
    cases += _decode_cases()
    if rrt:
        cases.append(_rrt_case(rows.scene, rrt_iterations))
    return cases


def _fallback_share(tape: list[TapeScene], policy) -> float | None:
    """The share of the tape's scenes on which a model with a fallback runs its teacher (None: no fallback)."""
    import numpy as np
    from qnav.core.fallback import unsure

    if policy.fallback is None:
        return None
    states = np.stack([sc.state for sc in tape])
    return float(unsure(policy.q_values_alone(states), policy.min_gap_q).mean())


def _then(first: Callable[[], object], second: Callable[[], object]) -> Callable[[], None]:
    def both() -> None:
        first()
        second()

    return both


def _sleeper(seconds: float) -> Callable[[], None]:
    return lambda: time.sleep(seconds)


def _warm_spinner(seconds: float, warm: Callable[[], None], rewarm: Callable[[], None],
                  lead: float) -> Callable[[], None]:
    """Wait ``seconds`` as the runtime's loop does: asleep until the warm-up ``lead`` s before the end, then
    awake, the student network re-run every ``REWARM_MS``."""
    from qnav.runtime.options import REWARM_MS

    def wait() -> None:
        end = time.perf_counter() + seconds
        time.sleep(seconds - lead)
        warm()
        warmed = time.perf_counter()
        while (now := time.perf_counter()) < end:
            if now - warmed >= REWARM_MS / 1000.0:
                rewarm()
                warmed = time.perf_counter()

    return wait


def _decode_cases() -> list[Case]:
    """One step's telemetry datagram, decoded by the runtime link (a real loopback socket, never read), and by
    the same link decoding everything through pymavlink: the decode's baseline."""
    import numpy as np
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    from qnav.core import model
    from qnav.core.frames import MapFrame
    from qnav.link import protocol
    from qnav.link.link import MavlinkLink
    from qnav.runtime.options import WANTED

    frame = MapFrame.for_map(600.0)
    scene = make_scene()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sample = protocol.WorldSample(
        1000, np.array(scene.ranges), np.array(scene.obstacles), np.array(scene.goal), model.GOAL_RADIUS
    )
    msgs = protocol.encode_world_set(mav, sample, frame, model.D_MAX, 600 * 2**0.5)
    ne = frame.to_ned(np.array([scene.x, scene.y]))
    msgs.append(mav.local_position_ned_encode(1000, float(ne[0]), float(ne[1]), 0.0, 0.0, 0.0, 0.0))
    datagram = b""
    for m in msgs:
        datagram += m.pack(mav)
        mav.seq = (mav.seq + 1) % 256
    fast = MavlinkLink("udpin:127.0.0.1:0", 1, protocol.RUNTIME_COMPONENT_ID, wanted=WANTED, fast_decode=True)
    slow = MavlinkLink("udpin:127.0.0.1:0", 1, protocol.RUNTIME_COMPONENT_ID, wanted=WANTED)
    return [
        Case(f"decode: one step's telemetry ({len(msgs)} frames, runtime)", lambda: fast.decode(datagram)),
        Case(f"decode: one step's telemetry ({len(msgs)} frames), pymavlink", lambda: slow.decode(datagram)),
    ]


def _rrt_case(scene: Scene, iterations: int) -> Case:
    from qnav.planners.problem import Termination
    from qnav.planners.rollout import RTRRTAgent

    world = scene.world
    agent = RTRRTAgent(Termination(iterations=iterations), seed=0)
    agent.reset(world)
    state = {"move": None, "steps": 0}

    def decide() -> None:
        state["move"] = agent.decide(world)

    def advance() -> None:
        if state["move"] is None:
            return
        r = world.step_moves(state["move"].reshape(1, 2))
        state["steps"] += 1
        if r.terminated[0] or r.truncated[0] or state["steps"] >= 60:
            state["steps"] = 0
            agent.reset(world)

    return Case(f"rt-rrt*: replanning step ({iterations} expansions)", decide, advance, calls=100)
