import sys

from ilqg_rs.cli import main

sys.exit(main(prog="python -m ilqg_rs"))
