"""A sweep's finished runs, one JSON line each, written as each run ends: a sweep that is stopped (SIGTERM, a
crash, the end of a working day) loses only the runs in flight, and ``--resume`` flies only what is missing.

``runs.jsonl`` in the sweep's folder: a header line ``{"runlog": 1, "code": FINGERPRINT}``, then one line per
run, ``{"key": KEY, "run": ROW}``. KEY is the run's whole description (its :class:`RunConfig` as JSON: policy and
options, profile, mission, seed, plant, solve time, every flag); FINGERPRINT hashes the source of the five
packages (their ``.py``, profile ``.toml``, ``.c`` and ``.h`` files). The lab is deterministic to the bit, so a
run flown again by the same code gives the same row: a log is resumed only by the code that wrote it (a run
whose code changed is a different run). A torn last line (the process killed mid-write) is skipped and counted;
a run that failed is flown again (its failure may have been the machine's).
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from experiments.config import RunConfig

LOG_NAME = "runs.jsonl"
PACKAGES = ("uavedge", "edge_service", "uav_agent", "netem_profiles", "experiments")
SOURCE_SUFFIXES = (".py", ".toml", ".c", ".h")
VERSION = 1


class RunLogError(ValueError):
    """A log that cannot be resumed: another code's, or not a run log."""


@functools.cache
def code_fingerprint() -> str:
    """16 hex digits of SHA-256 over the packages' source files (relative path and bytes, in path order)."""
    import importlib

    return fingerprint({name: Path(importlib.import_module(name).__file__ or "").parent for name in PACKAGES})


def fingerprint(roots: dict[str, Path]) -> str:
    """:func:`code_fingerprint` of these package folders (name -> folder)."""
    h = hashlib.sha256()
    for name, root in roots.items():
        files = sorted(
            p for p in root.rglob("*") if p.suffix in SOURCE_SUFFIXES and "__pycache__" not in p.parts and p.is_file()
        )
        for p in files:
            h.update(f"{name}/{p.relative_to(root).as_posix()}\0".encode())
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()[:16]


def run_key(cfg: RunConfig) -> str:
    """The run's whole description, as one canonical JSON string."""
    return json.dumps(cfg.to_json(), sort_keys=True, separators=(",", ":"))


@dataclass
class RunLog:
    """The log of one sweep folder: the runs it already holds (``done``, by key) and an append handle."""

    path: Path
    code: str
    done: dict[str, dict[str, Any]] = field(default_factory=dict)
    torn: int = 0  # unreadable lines skipped (a write cut short)
    _fh: IO[str] | None = None

    @classmethod
    def open(cls, folder: Path, resume: bool, code: str | None = None) -> RunLog:
        """The log in ``folder`` (created), resumed (its runs kept; refused if another code wrote it) or started
        afresh (an old log there is replaced). Held with an exclusive lock until :meth:`close`: a second sweep
        on the same folder is refused, not interleaved."""
        code = code or code_fingerprint()
        folder.mkdir(parents=True, exist_ok=True)
        log = cls(folder / LOG_NAME, code)
        fh = open(log.path, "a+", encoding="utf-8")  # noqa: SIM115 (kept for the sweep: close())
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise RunLogError(f"{log.path} is being written by another sweep (it holds the log's lock)") from None
        log._fh = fh
        try:
            if resume and fh.tell() > 0:
                log._read()
                if log.path.read_bytes()[-1:] != b"\n":
                    fh.write("\n")  # end a torn last line: the next run starts a line of its own
            else:
                fh.truncate(0)
                log._write({"runlog": VERSION, "code": code})
        except BaseException:
            log.close()
            raise
        return log

    def _read(self) -> None:
        with open(self.path, encoding="utf-8") as fh:
            lines = fh.read().split("\n")
        try:
            head = json.loads(lines[0])
        except (json.JSONDecodeError, IndexError):
            raise RunLogError(f"{self.path} is not a sweep's run log (no header line)") from None
        if not isinstance(head, dict) or head.get("runlog") != VERSION:
            raise RunLogError(f"{self.path} is not a version-{VERSION} sweep run log")
        if head.get("code") != self.code:
            raise RunLogError(
                f"{self.path} was written by other code ({head.get('code')}; this is {self.code}): its runs would "
                "not be this code's (fly a new sweep, or resume with the code that wrote it)"
            )
        for line in lines[1:]:
            if not line.strip():
                continue
            try:
                entry = json.loads(line)
                key, run = entry["key"], entry["run"]
            except (json.JSONDecodeError, KeyError, TypeError):
                self.torn += 1
                continue
            if run.get("error") is None:
                self.done[key] = run
            else:
                self.done.pop(key, None)  # a failed run is flown again

    def _write(self, obj: dict[str, Any]) -> None:
        assert self._fh is not None
        self._fh.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def add(self, key: str, run: dict[str, Any]) -> None:
        """Append one finished run (flushed and synced before this returns)."""
        self._write({"key": key, "run": run})
        if run.get("error") is None:
            self.done[key] = run

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
