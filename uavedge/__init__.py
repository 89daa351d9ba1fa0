"""uavedge: the kernel every side shares, and nothing else: the model of Eq. 1 and every constant of the paper
(``model``, ``params``), missions, the wire format and keys, clock sync, the telemetry contract, the config
checks and their JSON (``configs``), the services' event lines, and one runtime helper.

It imports no service, no orchestration and no CasADi (the import contracts in pyproject.toml say so). The
command line is the orchestration's (:mod:`experiments.cli`).
"""

__version__ = "0.1.0"
