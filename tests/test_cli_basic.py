"""The ``qnav`` command: help, version, maps, and one-line errors without tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from qnav.cli import main as cli
from qnav.core.maps import load_map


def run_qnav(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "qnav.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *words: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_help_lists_subcommands() -> None:
    proc = run_qnav("--help")
    assert proc.returncode == 0
    assert "version" in proc.stdout and "maps" in proc.stdout


def test_version() -> None:
    proc = run_qnav("version")
    assert proc.returncode == 0
    assert proc.stdout.startswith("qnav ")
    assert proc.stdout.strip() == f"qnav {cli.qnav_version()}"


def test_console_script_is_installed() -> None:
    script = Path(sys.executable).with_name("qnav")
    if not script.exists():
        pytest.skip("qnav is not installed as a console script in this environment")
    proc = subprocess.run([str(script), "version"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.startswith("qnav ")


def test_maps_lists_builtin_maps_with_hashes() -> None:
    proc = run_qnav("maps")
    assert proc.returncode == 0
    for name in ("default", "corridor", "empty"):
        assert name in proc.stdout
        assert load_map(name).short_hash in proc.stdout


def test_maps_checks_a_file(tmp_path: Path) -> None:
    path = tmp_path / "ok.json"
    path.write_text(
        json.dumps(
            {
                "arena": {"width": 100, "height": 100},
                "polygons": [{"vertices": [[10, 10], [50, 10], [30, 40]]}],
            }
        )
    )
    proc = run_qnav("maps", str(path))
    assert proc.returncode == 0
    assert "1 polygons" in proc.stdout and "100x100" in proc.stdout


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ('{"arena": {"width": 600, "height": 600}, "polygons": [', ("malformed JSON",)),
        (
            json.dumps(
                {
                    "arena": {"width": 600, "height": 600},
                    "polygons": [{"vertices": [[100, 100], [200, 100], [150, 120], [200, 200], [100, 200]]}],
                }
            ),
            ("not convex",),
        ),
        (
            json.dumps(
                {
                    "arena": {"width": 600, "height": 600},
                    "polygons": [{"vertices": [[300, 100], [390, 380], [150, 200], [450, 200], [210, 380]]}],
                }
            ),
            ("self-intersecting",),
        ),
        (
            json.dumps(
                {
                    "arena": {"width": 600, "height": 600},
                    "polygons": [{"vertices": [[500, 500], [700, 500], [600, 550]]}],
                }
            ),
            ("inside",),
        ),
        (
            json.dumps(
                {
                    "arena": {"width": 600, "height": 600},
                    "polygons": [{"vertices": [[10, 10], [20, 10], [30, 10]]}],
                }
            ),
            ("degenerate",),
        ),
    ],
    ids=["malformed", "non-convex", "self-intersecting", "out-of-arena", "degenerate"],
)
def test_bad_map_file_is_one_line_error(tmp_path: Path, content: str, words: tuple[str, ...]) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    proc = run_qnav("maps", str(path))
    assert_one_line_error(proc, "qnav maps: error:", "bad.json", *words)


def test_unknown_map_name_is_one_line_error() -> None:
    assert_one_line_error(run_qnav("maps", "atlantis"), "unknown map 'atlantis'")


def test_missing_map_file_is_one_line_error(tmp_path: Path) -> None:
    assert_one_line_error(run_qnav("maps", str(tmp_path / "gone.json")), "not found")


def test_unknown_subcommand_and_no_subcommand() -> None:
    assert_one_line_error(run_qnav("fly"), "qnav: error:")
    proc = run_qnav()
    assert proc.returncode != 0 and "Traceback" not in proc.stderr


def test_main_returns_exit_codes_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["maps"]) == 0
    assert cli.main(["maps", "atlantis"]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown map" in err


def test_version_subcommand_is_a_deprecated_alias(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["version"]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == f"qnav {cli.qnav_version()}"
    assert "deprecated" in err and "qnav --version" in err


@pytest.mark.parametrize(("balls", "noted"), [(10, True), (6, False)])
def test_eval_says_when_the_world_has_more_balls_than_trained(tmp_path: Path, balls: int, noted: bool) -> None:
    model = Path(__file__).resolve().parents[1] / "models" / "qnav-default.onnx"
    out = tmp_path / "eval.json"
    proc = run_qnav("eval", "--model", str(model), "--obstacles", str(balls), "--episodes", "4", "--no-lattice",
                    "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(out.read_text())
    trained = summary["max_trained_balls"]
    assert summary["n_balls"] == balls and summary["more_balls_than_trained"] is (balls > trained)
    notes = [line for line in proc.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == (1 if balls > trained else 0)
    if noted:
        assert f"the world has {balls} balls, the model was trained with at most {trained}" in notes[0]


def _all_options(parser, prefix=("qnav",)):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _all_options(sub, (*prefix, name))
        elif action.dest != "help" and action.help != argparse.SUPPRESS:
            yield " ".join(prefix), action


def test_every_option_of_every_subcommand_has_help_text() -> None:
    missing = [f"{where} {a.option_strings or a.dest}" for where, a in _all_options(cli.build_parser()) if not a.help]
    assert missing == []


def test_switches_follow_one_spelling() -> None:
    """Every on/off option is --X / --no-X (README, "The command"); none is a bare --no-X flag."""
    for where, a in _all_options(cli.build_parser()):
        for s in a.option_strings:
            if s.startswith("--no-") and s != "--no-progress":
                assert f"--{s[5:]}" in a.option_strings, f"{where}: {s} has no positive form"


def test_deprecated_spellings_still_work_and_say_so(capsys: pytest.CaptureFixture[str]) -> None:
    args = cli.build_parser(["train"]).parse_args(
        ["train", "--config", "c.toml", "--out", "runs/x", "--no-progress"])
    assert args.out_dir == "runs/x" and args.quiet is True
    err = capsys.readouterr().err
    assert "--out is deprecated, use --out-dir" in err and "--no-progress is deprecated, use --quiet" in err
    from qnav.core.cliargs import take_positional

    args = cli.build_parser(["card"]).parse_args(["card", "runs/default"])
    take_positional(args, "run")
    assert args.run == "runs/default"
    assert "positional RUN is deprecated, use --run runs/default" in capsys.readouterr().err
