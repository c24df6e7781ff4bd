"""The repository stands on its own: no file points at material outside it."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / n for n in names if n.endswith((".py", ".md", ".sh", ".toml", ".json", ".js", ".html", ".yml", ".yaml", ".txt")) or "/" not in n]


def test_no_file_refers_to_the_shared_contracts_file():
    needle_a, needle_b = "CONTRACTS" + ".md", "../" + "shared"
    found = [str(p.relative_to(ROOT)) for p in tracked_text_files() if p.is_file() and (needle_a in p.read_text(errors="ignore") or needle_b in p.read_text(errors="ignore"))]
    assert found == []
