"""`qnav bench tables --quick` with the shipped DQN model: what CI runs to print all three tables."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "qnav-default.onnx"


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model")
def test_quick_tables_with_the_shipped_model(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "qnav.cli.main", "bench", "tables", "--quick", "--model", str(MODEL),
         "--out-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    for table in ("Table 1", "Table 2", "Table 3"):
        assert table in proc.stdout
    data = json.loads((tmp_path / "tables.json").read_text())
    assert data["summary"]
    # Both lower bounds hold for every successful static DQN trial (cost measured to the ball's edge).
    for key in ("dqn_cost_over_visibility_graph", "dqn_cost_over_lattice"):
        assert data["ratios"][key]["min"] >= 1 - 1e-9, key
    for name in ("tables.md", "tables.csv", "records.csv", "fig2_paths.png", "fig2_quiver.png"):
        assert (tmp_path / name).is_file(), name
    print(proc.stdout)
