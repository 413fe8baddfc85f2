"""``qnav plot policy``, ``episodes`` and ``training``: real PNGs; bad input is one line."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_cli_basic import assert_one_line_error, run_qnav

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "qnav-default.onnx"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

pytestmark = [
    pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),
]


@pytest.mark.parametrize(
    "args",
    [
        ["policy", "--goal", "500,120", "--spacing", "40"],
        ["episodes", "--episodes", "5"],
        ["episodes", "--episodes", "2", "--noise", "--kappa", "5"],
    ],
)
def test_plots_are_written(tmp_path: Path, args: list[str]) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "sub" / "plot.png"
    proc = run_qnav("plot", *args, "--model", str(MODEL), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert not [p for p in out.parent.iterdir() if p.name != "plot.png"]  # no temp file left


def test_plot_bad_input(tmp_path: Path) -> None:
    assert_one_line_error(
        run_qnav("plot", "episodes", "--model", str(MODEL), "--episodes", "0", "--out", str(tmp_path / "x.png")),
        "--episodes",
    )
    assert_one_line_error(
        run_qnav("plot", "policy", "--model", str(tmp_path / "missing.onnx"), "--out", str(tmp_path / "x.png")),
        "missing.onnx",
    )
    assert not (tmp_path / "x.png").exists()


def test_training_curve_of_a_run(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    import json

    run = tmp_path / "run"
    run.mkdir()
    evals = [{"env_steps": 125_000 * (k + 1), "wall_time": 20.0 * (k + 1), "success": s, "episodes": 1000,
              "mean_path_cost_success": 400.0 - 5 * k} for k, s in enumerate([0.7, 0.9, 0.96, 0.99])]
    (run / "eval.json").write_text(json.dumps(evals))
    (run / "config.toml").write_text("n_balls = 6\n")
    proc = run_qnav("plot", "training", "--run", str(run))
    assert proc.returncode == 0, proc.stderr
    assert (run / "training.png").read_bytes()[:8] == PNG_MAGIC
    assert_one_line_error(run_qnav("plot", "training", "--run", str(tmp_path / "nowhere")), "no eval.json")
    (run / "eval.json").write_text("[{\"wall_time\": 1}]")
    bad = run_qnav("plot", "training", "--run", str(run), "--out", str(tmp_path / "x.png"))
    assert_one_line_error(bad, "eval history")
