"""Imports point down the stack only: server -> fusion -> colde_core; exporters -> colde_core.
torch lives only in colde_core.train; no web framework below server/. No exceptions are listed."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("colde_core", "fusion", "exporters", "server")
# package -> top-level modules it must not import
FORBIDDEN = {
    "colde_core": {"fusion", "exporters", "server", "fastapi", "uvicorn", "starlette", "torch"},
    "fusion": {"server", "exporters", "fastapi", "uvicorn", "starlette", "torch"},
    "exporters": {"fusion", "server", "fastapi", "uvicorn", "starlette", "torch"},
    "server": {"torch"},
}
TORCH_ALLOWED = ("colde_core/train/",)


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def violations(package: str) -> list[str]:
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        forbidden = set(FORBIDDEN[package])
        if rel.startswith(TORCH_ALLOWED):
            forbidden.discard("torch")
        for name in sorted(imported_modules(path) & forbidden):
            found.append(f"{rel} imports {name}")
    # nothing outside training imports the training subpackage
    for path in sorted(ROOT.joinpath(package).rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("colde_core/train/"):
            continue
        if "colde_core.train" in path.read_text() and "import" in path.read_text():
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                mod = node.module if isinstance(node, ast.ImportFrom) else None
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
                if (mod or "").startswith("colde_core.train") or any(n.startswith("colde_core.train") for n in names):
                    found.append(f"{rel} imports colde_core.train")
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_point_down_the_stack(package):
    assert (ROOT / package / "__init__.py").is_file()
    assert violations(package) == []


def test_the_checker_catches_an_upward_import(tmp_path, monkeypatch):
    fake = tmp_path / "colde_core"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "bad.py").write_text("from server.app import x\nimport torch\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert violations("colde_core") == ["colde_core/bad.py imports server", "colde_core/bad.py imports torch"]
