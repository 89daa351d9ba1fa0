"""uavedge.stats.setup_logging: a stderr that stops taking lines never stops the process that logs."""

import select
import subprocess
import sys
import time

CHILD = r"""
import logging, sys, time
from uavedge.stats import setup_logging
try:
    from uavedge.stats import log_records_dropped
except ImportError:  # (the test run against the code before the fix)
    def log_records_dropped(): return -1
setup_logging("WARNING")
log = logging.getLogger("uavedge.test")
t0 = time.monotonic()
for i in range(50_000):  # ~6 MB of log lines: far beyond a pipe's 64 KiB
    log.warning("record %d %s", i, "x" * 100)
print(f"done {time.monotonic() - t0:.2f} {log_records_dropped()}", flush=True)
"""


def test_a_stderr_nobody_reads_does_not_stop_the_logging_process():
    """The child logs 50,000 warnings into a stderr pipe that is never read: it finishes its loop (the records
    beyond the queue dropped and counted) and exits, where a direct StreamHandler would block at the pipe's
    64 KiB, about 500 records, for ever."""
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )  # stderr: never read
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        line = proc.stdout.readline() if ready else "(no line within 60 s: blocked on its stderr)"
        t0 = time.monotonic()
        rc = proc.wait(timeout=60)  # exits although its queued records never got out
        exit_s = time.monotonic() - t0
    finally:
        proc.kill()
        proc.wait()
    assert line.startswith("done"), line
    dropped = int(line.split()[2])
    assert dropped >= 50_000 - 10_000 - 1_000  # the queue holds 10,000; the pipe took a few hundred
    assert rc == 0 and exit_s < 30


def test_records_reach_stderr_in_order():
    code = (
        "import logging; from uavedge.stats import setup_logging; setup_logging('INFO'); "
        "log = logging.getLogger('t'); [log.info('line %d', i) for i in range(2000)]"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    lines = [x for x in r.stderr.splitlines() if " t INFO line " in x]
    assert [int(x.rsplit(" ", 1)[1]) for x in lines] == list(range(2000))


def test_an_event_line_comes_after_the_log_records_before_it():
    """A service's JSON event lines (ready, stats) go straight to stderr, its log records through the writer
    thread: `write_event` waits for the records logged before it, so a reader never sees `ready` before the
    warnings that preceded it (it did: the edge's log line about its HPIPM came after its ready line)."""
    code = (
        "import logging; from uavedge.stats import setup_logging, write_event; setup_logging('INFO'); "
        "log = logging.getLogger('t'); [log.warning('before %d', i) for i in range(2000)]; "
        "write_event({'event': 'ready'})"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    lines = r.stderr.splitlines()
    assert r.returncode == 0 and len(lines) == 2001 and lines[-1] == '{"event": "ready"}', lines[-3:]
