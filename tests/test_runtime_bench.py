"""`qnav bench latency` runs and reports every row with its ratios (no timing is asserted)."""

from __future__ import annotations

import json

from _runtime_helpers import model_path, qnav


def test_bench_latency_reports_every_row_and_the_ratios(tmp_path):
    out = tmp_path / "latency.json"
    r = qnav(
        "bench",
        "latency",
        "--model",
        str(model_path()),
        "--steps",
        "100",
        "--warmup",
        "5",
        "--json",
        str(out),
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    names = [row["name"] for row in result["rows"]]
    for prefix in (
        "state: fill_state",
        "inference: onnxruntime IOBinding",
        "inference: torch eager",
        "inference: numpy",
        "step: onnxruntime",
        "step: torch eager",
        "decode:",
        "rt-rrt*",
        "cadence: step, onnxruntime",
        "cadence: step, torch eager",
    ):
        assert any(n.startswith(prefix) for n in names), prefix
    rows = {row["name"]: row for row in result["rows"]}
    step = rows["step: onnxruntime (runtime)"]
    assert step["p50_us"] > 0 and step["p99_us"] >= step["p50_us"] and "x_vs_torch_p50" in step
    assert rows["step: torch eager"]["x_vs_torch_p50"] == 1.0
    assert rows["cadence: step, torch eager, 10 Hz"]["x_vs_torch_p50"] == 1.0  # its own baseline, same cadence
    assert rows["cadence: step, onnxruntime (runtime), 10 Hz"]["x_vs_torch_p50"] > 0
    assert "cores" in result["machine"] and "× p50" in r.stdout


def test_bench_latency_without_a_model_is_a_one_line_error(tmp_path):
    r = qnav("bench", "latency", "--model", str(tmp_path / "missing.onnx"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "model not found" in r.stderr
