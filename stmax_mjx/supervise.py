"""One ``stmax train`` process of a multi-process run, under a supervising parent.

When process 0 of a multi-process run (the coordinator, which serves JAX's coordination service)
dies, JAX's client in every other process sees the service gone and aborts the process itself
(``Terminating process because the JAX distributed service detected fatal errors``, SIGABRT, a C++
stack trace): no Python code of that process runs again, so it cannot print its own line. The
``stmax`` command therefore runs each process of a multi-process run as a child of a small parent
(`run`) that imports no JAX:

* the parent passes the child's stdout through untouched and its stderr through line by line,
  holding back only JAX's C++ log lines (absl's ``E1221 12:00:00.000000 ...`` form, check-failure
  and stack-trace lines) for `HOLD_S` seconds;
* when the child aborts after such a line names JAX's distributed service (`FATAL_MARKERS`), the
  held lines are dropped and the parent prints one line instead (`coordinator_gone_line`: the
  process, the run directory and its newest checkpoint, which the child keeps in a status file,
  `write_status`) and exits with `EXIT_CODE`;
* every other ending (success, our own one-line errors, a watchdog's verdict, a signal) passes
  through with the child's exit code (128 + N for signal N), its held lines flushed;
* SIGINT and SIGTERM (a terminal, SLURM's ``scancel``) are forwarded to the child, which dies with
  the parent if the parent is killed (``PR_SET_PDEATHSIG`` on Linux).

The child is the same command line (``sys.orig_argv``) with `ENV` set to the status file's path.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

EXIT_CODE = 2  # every fault of a multi-process run (`stmax_mjx.distributed.EXIT_CODE`)
ENV = "STMAX_SUPERVISED"  # set in the child: the path of its status file
HOLD_S = 2.0  # seconds a C++ log line of the child is held before it is shown
FATAL_MARKERS = (b"distributed service detected fatal errors", b"coordination service",
                 b"CoordinationService", b"coordination_service")
_HELD = re.compile(rb"^([IWEF]\d{4} \d\d:\d\d:\d\d\.\d+|\*\*\* |\s+@\s+0x|Terminating process|"
                   rb"\*\*\* Check failure)")
_MAYBE_HELD = re.compile(rb"^([IWEF]\d{0,4}|\*|\s+@?|T)$")  # a line start that may become held


def supervised() -> bool:
    """Whether this process is the supervised child of `run`."""
    return bool(os.environ.get(ENV))


def write_status(**fields: Any) -> None:
    """In the supervised child: merge ``fields`` into its status file (process index, count and
    the run directory with its newest checkpoint's iteration), read by the parent if the child
    aborts. Nothing outside a supervised child."""
    path = os.environ.get(ENV)
    if not path:
        return
    with contextlib.suppress(OSError, ValueError):
        p = pathlib.Path(path)
        held = json.loads(p.read_text()) if p.is_file() and p.stat().st_size else {}
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps({**held, **fields}))
        os.replace(tmp, p)


def checkpoint_clause(run: Sequence[Any] | None) -> str:
    """The end of a fault's line: ``run`` (the run directory, its newest checkpoint's iteration or
    None) as where to resume from; nothing where the run is unknown."""
    if not run:
        return ""
    directory, it = run
    if it is None:
        return f"; {directory} has no checkpoint yet"
    return (f"; the newest checkpoint in {directory} is iteration {it} (continue with stmax train "
            f"--resume {directory})")


def coordinator_gone_line(status: dict[str, Any]) -> str:
    """The one line of a process whose coordinator (process 0) died: JAX ended it."""
    index, count = status.get("index"), status.get("count")
    this = f" ({index} of {count})" if index is not None else ""
    return (f"stmax train: error: process 0 (the coordinator) of {count or 'the run'} stopped: "
            f"JAX's coordination service, which it serves, is gone, and JAX ended this process{this}"
            + checkpoint_clause(status.get("run")))


class _StderrFilter:
    """The child's stderr onto ``out`` (bytes), C++ log lines held for `HOLD_S` seconds."""

    def __init__(self, out: Any):
        self.out = out
        self.partial = b""
        self.held: list[tuple[float, bytes]] = []
        self.fatal = False  # a held line named JAX's distributed service: hold everything after

    def _write(self, data: bytes) -> None:
        self.out.write(data)
        self.out.flush()

    def _release(self, now: float | None) -> None:
        """Write the held lines (all, or with ``now`` those older than `HOLD_S`), unless fatal."""
        if self.fatal:
            return
        while self.held and (now is None or now - self.held[0][0] >= HOLD_S):
            self._write(self.held.pop(0)[1])

    def feed(self, chunk: bytes, now: float) -> None:
        data = self.partial + chunk
        self.partial = b""
        lines = data.split(b"\n")
        tail = lines.pop()
        for line in lines:
            self._line(line + b"\n", now)
        if tail:
            if _MAYBE_HELD.match(tail) or _HELD.match(tail):
                self.partial = tail  # wait for the rest of the line
            else:
                self._line(tail, now)  # e.g. a progress bar redrawn with \r: shown at once
        self._release(now)

    def _line(self, line: bytes, now: float) -> None:
        if self.fatal or _HELD.match(line):
            self.held.append((now, line))
            if any(m in line for m in FATAL_MARKERS):
                self.fatal = True
            return
        self._release(None)
        self._write(line)

    def tick(self, now: float) -> None:
        self._release(now)

    def close(self) -> None:
        if self.partial:
            self._line(self.partial, time.monotonic())
            self.partial = b""


def _die_with_parent() -> None:  # in the child, between fork and exec
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def run(command: list[str] | None = None) -> int:
    """Run ``command`` (default: this process's own command line) as the supervised child; the
    child's exit code, or `EXIT_CODE` with one line where JAX aborted it because the
    coordinator died (see the module docstring)."""
    command = command or [sys.executable, *sys.orig_argv[1:]]
    fd, status_path = tempfile.mkstemp(prefix="stmax-status-", suffix=".json")
    os.close(fd)
    try:
        child = subprocess.Popen(command, env={**os.environ, ENV: status_path},
                                 stderr=subprocess.PIPE, start_new_session=True,
                                 preexec_fn=_die_with_parent if sys.platform == "linux" else None)

        def forward(signum: int, _frame: Any) -> None:
            with contextlib.suppress(ProcessLookupError):
                child.send_signal(signum)

        before = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
        filt = _StderrFilter(sys.stderr.buffer)
        err = child.stderr.fileno()
        try:
            while True:
                ready, _, _ = select.select([err], [], [], 0.5)
                now = time.monotonic()
                if ready:
                    chunk = os.read(err, 65536)
                    if not chunk:
                        break
                    filt.feed(chunk, now)
                else:
                    filt.tick(now)
            rc = child.wait()
        finally:
            for s, h in before.items():
                signal.signal(s, h)
        filt.close()
        if rc == -signal.SIGABRT and filt.fatal:
            try:
                status = json.loads(pathlib.Path(status_path).read_text() or "{}")
            except (OSError, ValueError):
                status = {}
            print(coordinator_gone_line(status), file=sys.stderr, flush=True)
            return EXIT_CODE
        filt.fatal = False
        filt.tick(float("inf"))
        return rc if rc >= 0 else 128 - rc
    finally:
        for p in (status_path, status_path + ".tmp"):
            with contextlib.suppress(OSError):
                os.unlink(p)
