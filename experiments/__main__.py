"""``python -m experiments``: the ``uavedge`` command line."""

from experiments.cli import main

main()
