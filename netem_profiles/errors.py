"""The typed errors of outside input (profiles, trace files), in a module of their own.

Every other module of the package imports them from here, so none needs another's import to raise one (no
import cycles); :mod:`netem_profiles.profile` and :mod:`netem_profiles.trace` re-export them.

* :class:`ProfileError`: a bad profile; the message names the file, the phase (or row, or line) and the field.
* :class:`TraceError`: a trace file that cannot be imported or read (uccmisl CSV, Mahimahi trace); the message
  names the file and the line or row.
* :class:`netem_profiles.spec.SpecError` (in ``spec.py``, with the parser): a bad netem string.

All three are :class:`ValueError` subclasses.
"""

from __future__ import annotations


class ProfileError(ValueError):
    """A bad profile; the message names the file, the phase and the field."""


class TraceError(ValueError):
    """A trace file that cannot be imported (the message names the file and the row or line)."""
