"""`python -m fedrc_edge.cli ...` is `fedrc ...`."""

from . import run

run()
