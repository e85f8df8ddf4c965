"""The getting-started example (examples/toy_linear.py) runs and learns the toy system."""

import itertools
import pathlib
import subprocess
import sys

EXAMPLE = pathlib.Path(__file__).resolve().parent.parent / "examples" / "toy_linear.py"


def test_the_readme_example_learns_the_toy_system():
    done = subprocess.run([sys.executable, str(EXAMPLE)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    costs = [float(line.split()[-1]) for line in done.stdout.splitlines()]
    assert len(costs) == 10
    assert costs[-1] < 1e-10 < costs[0]  # a distance of 1e-5 at the end of the horizon
    assert all(later <= earlier for earlier, later in itertools.pairwise(costs))
