"""`python -m fedrc_edge ...` is `fedrc ...`."""

from .cli import run

run()
