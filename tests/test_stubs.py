"""The hand-written stub python/ilqg_rs/_core.pyi agrees with the compiled binding."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_stubtest_is_clean() -> None:
    pytest.importorskip("mypy")
    result = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "ilqg_rs._core", "--allowlist", str(ROOT / ".mypy-stubtest-allowlist")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_python_layer_type_checks_against_the_stub() -> None:
    pytest.importorskip("mypy")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            str(ROOT / "python" / "ilqg_rs"),
            "--ignore-missing-imports",
            "--no-incremental",
            "--cache-dir",
            "/dev/null",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
