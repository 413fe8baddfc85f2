"""Every source file outside tests/ is at most 600 lines and every function in it at most 80 (README, "Layout"):
a file or function past that is split along its seams. Offenders named in :data:`KNOWN_OFFENDERS` are let
through until they are split; the list only shrinks, so an entry that no longer offends fails here too."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80
#: Files and functions (``path:Qualified.name``) over the limits today, each waiting for its split. This list
#: must shrink to empty: remove an entry when its file or function is split.
KNOWN_OFFENDERS: set[str] = set()
#: Folders that hold no source of the project (tests, build output, virtual environments, caches).
SKIPPED = {"tests", "build", "dist", "node_modules"}


def source_files(root: Path = REPO) -> list[Path]:
    return sorted(p for p in root.rglob("*.py")
                  if not any(part in SKIPPED or part.startswith(".") or part.endswith(".egg-info")
                             for part in p.relative_to(root).parts[:-1]))


def functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines) of every function and method, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield prefix + node.name, node.end_lineno - node.lineno + 1
            yield from functions(node, f"{prefix}{node.name}.")
        elif isinstance(node, ast.ClassDef):
            yield from functions(node, f"{prefix}{node.name}.")


def oversized(root: Path = REPO) -> dict[str, int]:
    """Every file over :data:`MAX_FILE_LINES` and function over :data:`MAX_FUNCTION_LINES`, with its lines."""
    found = {}
    for path in source_files(root):
        rel = path.relative_to(root).as_posix()
        text = path.read_text()
        if (n := len(text.splitlines())) > MAX_FILE_LINES:
            found[rel] = n
        for name, n in functions(ast.parse(text, rel)):
            if n > MAX_FUNCTION_LINES:
                found[f"{rel}:{name}"] = n
    return found


def test_no_file_or_function_is_too_long_but_the_known_offenders() -> None:
    found = oversized()
    assert {k: n for k, n in found.items() if k not in KNOWN_OFFENDERS} == {}


def test_every_known_offender_still_offends() -> None:
    """An offender that was split leaves the list (it must shrink to empty)."""
    assert sorted(KNOWN_OFFENDERS - set(oversized())) == []


def test_a_long_file_and_a_long_method_are_found(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    body = "".join(f"        x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))  # 80 lines and the def: 81
    (tmp_path / "pkg" / "a.py").write_text(f"class C:\n    def long(self):\n{body}\n\ndef short():\n    pass\n")
    (tmp_path / "pkg" / "b.py").write_text("x = 1\n" * (MAX_FILE_LINES + 1))
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "c.py").write_text("x = 1\n" * (MAX_FILE_LINES + 1))  # tests are not held to it
    assert oversized(tmp_path) == {"pkg/a.py:C.long": MAX_FUNCTION_LINES + 1, "pkg/b.py": MAX_FILE_LINES + 1}
