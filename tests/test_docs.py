"""Every Python and shell block of the README and the docs pages runs as written.

A page's Python blocks run in order in one namespace (as a reader pastes them into one
session), as ``__main__``, in a fresh working directory, with matplotlib drawing off screen; a
block of pytest tests (a top-level ``def test_...``) is saved as a test file and run by pytest,
with this package's fixtures.
Shell blocks run their commands: ``pip install`` of this checkout is checked against the
package's extras instead of installed (the environment under test has them), ``python -m
ilqg_rs arm`` talks to the fake KST server on loopback instead of the host it names, and every
other command runs as written. A block that fails names its page and line.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import tomllib
except ImportError:  # Python 3.10: the backport
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)


def blocks(page: Path, language: str) -> list[tuple[int, str]]:
    """The ``(line, code)`` of each fenced block in ``language`` on ``page``."""
    text = page.read_text(encoding="utf-8")
    return [
        (text.count("\n", 0, found.start()) + 1, found.group(2))
        for found in FENCE.finditer(text)
        if found.group(1) == language
    ]


def name(page: Path) -> str:
    return str(page.relative_to(ROOT))


PYTHON_PAGES = [page for page in PAGES if blocks(page, "python")]
SHELL_BLOCKS = [(page, line, code) for page in PAGES for line, code in blocks(page, "bash")]


def test_the_runner_finds_the_blocks():
    """A check of the checker: the README has the quick start's shell blocks and a Python one,
    the guides theirs."""
    assert [code.strip() for _, code in blocks(ROOT / "README.md", "bash")][:2] == [
        "pip install . && python -m ilqg_rs demo",
        'pip install ".[test]" && python -m pytest',
    ]
    assert len(blocks(ROOT / "README.md", "python")) >= 1
    assert sum(len(blocks(page, "python")) for page in PAGES) >= 10


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=name)
def test_the_python_blocks_of_a_page_run_in_order(page, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__main__"}
    for line, code in blocks(page, "python"):
        if re.search(r"^def test_", code, flags=re.MULTILINE):
            (tmp_path / "test_block.py").write_text(code, encoding="utf-8")
            command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_block.py"]
            done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, f"{name(page)} line {line}: pytest fails on the block:\n{done.stdout[-2000:]}"
            continue
        try:
            exec(compile(code, f"{name(page)}:{line}", "exec"), namespace)
        except Exception as exc:
            raise AssertionError(f"{name(page)} line {line}: the block fails as written: {exc!r}") from exc
        finally:
            plt.close("all")


def _extras() -> set[str]:
    with open(ROOT / "pyproject.toml", "rb") as handle:
        return set(tomllib.load(handle)["project"]["optional-dependencies"])


def _check_install(arguments: list[str]) -> None:
    """``pip install`` of this checkout, with extras the package has."""
    specs = [a for a in arguments if not a.startswith("-")]
    assert specs, f"pip install of nothing: {arguments}"
    for spec in specs:
        found = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", spec)
        assert found, f"pip install {spec!r}: the docs install this checkout ('.' or '.[extras]')"
        unknown = set(filter(None, (found.group(1) or "").split(","))) - _extras()
        assert not unknown, f"pip install {spec!r}: no such extras {sorted(unknown)} in pyproject.toml"


@pytest.mark.parametrize(("page", "line", "code"), SHELL_BLOCKS, ids=[f"{name(p)}:{n}" for p, n, _ in SHELL_BLOCKS])
def test_the_shell_blocks_run(page, line, code, tmp_path):
    from ilqg_rs.arm import FakeKstServer
    from ilqg_rs.envs import IiwaPositioning

    for command in filter(None, (c.strip() for c in re.split(r"&&|\n", code))):
        arguments = shlex.split(command)
        if arguments[:2] == ["pip", "install"]:
            _check_install(arguments[2:])
            continue
        if arguments[:2] == ["python", "-m"] and arguments[2:3] == ["pytest"]:
            # The README's test command: this very suite (running it again here would recurse).
            continue
        if arguments[:4] == ["python", "-m", "ilqg_rs", "arm"]:
            host = arguments.index("--host")
            env = IiwaPositioning(
                np.array([-600.0, 400.0, 750.0]), x0=np.array([140.0, 0, 0, 0, 0, 0, 0]), mode="physics", n_threads=1
            )
            with FakeKstServer(env) as server:
                arguments[host : host + 2] = ["--host", "127.0.0.1", "--port", str(server.port)]
                done = subprocess.run(
                    [sys.executable, *arguments[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=600
                )
        else:
            if arguments[0] == "python":
                arguments[0] = sys.executable
            done = subprocess.run(
                arguments,
                cwd=tmp_path,
                capture_output=True,
                text=True,
                timeout=600,
                env={**os.environ, "MPLBACKEND": "Agg"},
            )
        assert done.returncode == 0, (
            f"{name(page)} line {line}: {command!r} exited {done.returncode}:\n{done.stderr[-2000:]}"
        )


def test_the_citation_names_this_version():
    import ilqg_rs

    citation = (ROOT / "CITATION.cff").read_text(encoding="utf-8")
    assert re.search(r'^version: "([^"]+)"$', citation, flags=re.MULTILINE).group(1) == ilqg_rs.__version__
