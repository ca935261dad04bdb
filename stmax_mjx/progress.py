"""What a command shows while it waits for a compile: `CompileStatus`."""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO


class CompileStatus:
    """Says that ``what`` compiles, with the seconds so far, until `stop`.

    With a tqdm ``bar``: its postfix reads ``compiling N s``, updated once per ``interval`` seconds
    by a daemon thread (the bar itself does not move while nothing runs). Without one: a line
    ``compiling WHAT...`` on ``stream`` (default stderr) at `start` and ``compiled WHAT in N s``
    at `stop`. `stop` returns the seconds and may be called more than once (the first counts).
    """

    def __init__(self, what: str, bar: Any = None, stream: TextIO | None = None,
                 interval: float = 1.0):
        self.what, self.bar, self.interval = what, bar, interval
        self.stream = stream
        self._t0: float | None = None
        self._seconds: float | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def _out(self) -> TextIO:
        return self.stream if self.stream is not None else sys.stderr

    def elapsed(self) -> float:
        return 0.0 if self._t0 is None else time.perf_counter() - self._t0

    def text(self) -> str:
        return f"compiling {self.elapsed():.0f} s"

    def start(self) -> CompileStatus:
        self._t0 = time.perf_counter()
        if self.bar is None:
            print(f"compiling {self.what}...", file=self._out(), flush=True)
            return self
        self.bar.set_postfix_str(self.text(), refresh=True)
        self._thread = threading.Thread(target=self._tick, name="stmax-compile-status", daemon=True)
        self._thread.start()
        return self

    def _tick(self) -> None:
        while not self._done.wait(self.interval):
            self.bar.set_postfix_str(self.text(), refresh=True)

    def stop(self) -> float:
        if self._seconds is not None:
            return self._seconds
        self._seconds = self.elapsed()
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self.bar.set_postfix_str("", refresh=False)
        else:
            print(f"compiled {self.what} in {self._seconds:.0f} s", file=self._out(), flush=True)
        return self._seconds
