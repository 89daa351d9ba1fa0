"""uavedge: the shared kernel (wire format, model, clock sync, missions, CLI).

Nothing in this package imports CasADi or a service package at import time.
"""

__version__ = "0.1.0"
