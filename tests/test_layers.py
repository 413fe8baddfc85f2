"""The rooms of qnav and the arrows between them (README, "Layout"): every import, at module level or inside a
function, points down. A forbidden import fails here with the file, line and the arrow it draws."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Each room and the rooms it may import (itself always).
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "link": {"core"},
    "sim": {"link", "core"},
    "runtime": {"link", "core"},
    "cluster": {"core"},
    "planners": {"sim", "link", "core"},
    "train": {"cluster", "sim", "runtime", "link", "core"},
    "export": {"train", "cluster", "sim", "runtime", "link", "core"},
    "bench": {"planners", "export", "train", "cluster", "sim", "runtime", "link", "core"},
    "cli": {"bench", "planners", "export", "train", "cluster", "sim", "runtime", "link", "core"},
}
#: Third-party packages a room may not import at all (torch stays out of the deployable rooms).
FORBIDDEN_PACKAGES = {"core": {"torch", "matplotlib", "scipy", "ompl", "ray", "gymnasium"},
                      "link": {"torch", "matplotlib", "scipy", "ompl", "ray", "gymnasium"},
                      "runtime": {"torch", "matplotlib", "scipy", "ompl", "ray", "gymnasium"}}


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement in a file."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def violations(root: Path = REPO) -> list[str]:
    bad = []
    for room, allowed in ALLOWED.items():
        for path in sorted((root / room).rglob("*.py")):
            if path.name.startswith("test_"):  # bench's pytest-benchmark suites import freely
                continue
            for line, module in imports_of(path):
                parts = module.split(".")
                if parts[0] == "qnav" and len(parts) > 1:
                    target = parts[1]
                    if target != room and target not in allowed:
                        bad.append(f"{path.relative_to(root)}:{line}: {room} -> {target} ({module})")
                elif parts[0] in FORBIDDEN_PACKAGES.get(room, ()):
                    bad.append(f"{path.relative_to(root)}:{line}: {room} imports {parts[0]}")
    return bad


def test_every_import_points_down() -> None:
    assert violations() == []


def test_a_forbidden_import_is_caught(tmp_path: Path) -> None:
    for room in ALLOWED:
        (tmp_path / room).mkdir()
    (tmp_path / "runtime" / "x.py").write_text("def f():\n    from qnav.sim import world\n    import torch\n")
    (tmp_path / "link" / "y.py").write_text("from qnav.runtime.policy import OnnxPolicy\n")
    assert violations(tmp_path) == [
        "link/y.py:1: link -> runtime (qnav.runtime.policy)",
        "runtime/x.py:2: runtime -> sim (qnav.sim)",
        "runtime/x.py:3: runtime imports torch",
    ]


@pytest.mark.parametrize("command", ["run", "sim", "demo"])
def test_help_of_the_vehicle_commands_loads_no_training_planning_or_bench_code(command: str) -> None:
    code = (
        "import sys\nfrom qnav.cli.main import main\n"
        f"try:\n    main(['{command}', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in sys.modules if m.split('.')[:2] in "
        "(['qnav', 'train'], ['qnav', 'bench'], ['qnav', 'planners'], ['qnav', 'export']) or m == 'torch'))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"
