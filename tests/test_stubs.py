"""The hand-written stub python/ilqg_rs/_core.pyi agrees with the compiled binding, and the
Python layer type-checks against it (mypy's settings: ``[tool.mypy]`` in pyproject.toml)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_stubtest_is_clean() -> None:
    result = run("-m", "mypy.stubtest", "ilqg_rs._core", "--allowlist", ".mypy-stubtest-allowlist")
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_python_layer_type_checks_against_the_stub() -> None:
    result = run("-m", "mypy")
    assert result.returncode == 0, result.stdout + result.stderr
