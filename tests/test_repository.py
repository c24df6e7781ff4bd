"""The repository stands on its own (no file points at material outside it) and stays readable (sizes, dated pages)."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [
        ROOT / n
        for n in names
        if n.endswith((".py", ".md", ".sh", ".toml", ".json", ".js", ".html", ".yml", ".yaml", ".txt")) or "/" not in n
    ]


def test_no_file_refers_to_the_shared_contracts_file():
    needle_a, needle_b = "CONTRACTS" + ".md", "../" + "shared"
    found = [
        str(p.relative_to(ROOT))
        for p in tracked_text_files()
        if p.is_file() and (needle_a in p.read_text(errors="ignore") or needle_b in p.read_text(errors="ignore"))
    ]
    assert found == []


def source_files() -> list[Path]:
    """The project's Python outside the tests."""
    return [
        p
        for d in ("colde_core", "fusion", "server", "exporters", "benchmarks", "scripts")
        for p in (ROOT / d).rglob("*.py")
    ]


def underscore_reaches(paths) -> list[str]:
    """``x._name`` where x is not self or cls, and ``from m import _name``: reaching into another
    object's or module's private state."""
    import ast

    found = []
    for path in paths:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: .{node.attr}")
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                found += [
                    f"{path.relative_to(ROOT)}:{node.lineno}: import {a.name}"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")
                ]
    return found


def test_no_module_reaches_into_another_modules_underscore_names():
    assert underscore_reaches(source_files()) == []


def test_the_underscore_check_catches_a_reach(tmp_path, monkeypatch):
    import sys

    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    bad = tmp_path / "bad.py"
    bad.write_text("from m import _hidden\nx = obj._state\ny = self._fine\n")
    assert underscore_reaches([bad]) == ["bad.py:1: import _hidden", "bad.py:2: ._state"]


LONGEST = {"function": 80, "class": 300, "module": 900}
"""Lines at most: a function that reads in one screen, a class with one job, a module a newcomer can read."""


def oversized(paths) -> list[str]:
    """Functions, classes and modules over ``LONGEST``, as ``path:line: kind name (lines)``."""
    import ast

    found = []
    for path in paths:
        text = path.read_text()
        rel = path.relative_to(ROOT)
        if len(text.splitlines()) > LONGEST["module"]:
            found.append(f"{rel}:1: module ({len(text.splitlines())})")
        for node in ast.walk(ast.parse(text)):
            kind = (
                "class"
                if isinstance(node, ast.ClassDef)
                else "function"
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                else None
            )
            if kind and node.end_lineno - node.lineno + 1 > LONGEST[kind]:
                found.append(f"{rel}:{node.lineno}: {kind} {node.name} ({node.end_lineno - node.lineno + 1})")
    return found


def test_no_function_class_or_module_outgrows_its_size():
    assert oversized(source_files()) == []


def test_the_size_check_catches_a_long_function(tmp_path, monkeypatch):
    import sys

    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    long = tmp_path / "long.py"
    long.write_text("def f():\n" + "    x = 1\n" * 80 + "\n\ndef g():\n    pass\n")
    assert oversized([long]) == ["long.py:1: function f (81)"]


def test_the_reference_docs_say_how_things_are_not_when_they_were_measured():
    """Dated runs and investigations go to ``docs/experiments/``; a reference page or the README
    may name a date or two (a release, a format's version), not carry a lab notebook."""
    import re

    pages = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]
    dated = {p.name: len(re.findall(r"20\d\d-\d\d-\d\d", p.read_text())) for p in pages}
    assert {name: n for name, n in dated.items() if n > 2} == {}
