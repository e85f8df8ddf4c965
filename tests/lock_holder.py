"""A second process that holds a run log's lock, for the tests of one writer at a time."""

import contextlib
import subprocess
import sys

_HOLD = (
    "import sys; from ilqg_rs.runlog import RunLog; log = RunLog(sys.argv[1], write=True); "
    "print('locked', flush=True); sys.stdin.readline(); log.close()"
)


@contextlib.contextmanager
def lock_held_by_another_process(path):
    """Inside the block another process holds the lock of the run log at ``path``."""
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield
    finally:
        holder.communicate("\n", timeout=30)
