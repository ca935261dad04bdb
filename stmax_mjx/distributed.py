"""Training across processes (hosts) with JAX's multi-controller runtime, `jax.distributed`.

Every process runs the same ``stmax train`` (started by SLURM's ``srun``, Kubernetes, or an ``ssh``
loop: no launcher of ours) and calls `initialize` before JAX creates its backend. JAX then sees the
devices of every process (``jax.devices()``); the training mesh spans ``train.devices`` of them,
the same number from each process (`stmax_mjx.sharding`), split by today's rules (the seeds where
they divide, else the envs). Each process steps only its own shard; the jitted functions are those
of one process with several devices, their collectives now crossing processes (NCCL on GPUs, gloo
on CPUs).

Only process 0 (`is_main`) touches the run directory: it writes config.yaml, metrics.jsonl, the
checkpoints and summary.json, and on resume it reads the config and the checkpoint, which it sends
to the others (`from_main`, `broadcast`). A checkpoint holds whole host arrays gathered from every
process (`gather`): it is the checkpoint of one process, so a run resumes on any number of
processes and devices.

Faults end every process with one line:

* a coordinator that cannot be reached, or processes that do not all join within
  ``timeout`` seconds: a watchdog thread prints ``stmax train: error: ...`` and exits with code 2
  before JAX's own connection deadline (set later) aborts the process with a stack trace;
* processes whose code, JAX version or resolved config differ (`check_same`, right after
  initialize, before anything is written or compiled): every process raises `DistributedError`;
* a process that dies (or freezes whole) mid-run: each process runs a watchdog (`_Watchdog`, two daemon
  threads started by `initialize`) that heartbeats every few seconds through JAX's coordination
  key-value store and watches the others' beats; when a process has not beaten for ``timeout``
  seconds (or, seen from processes other than 0, the store itself stopped answering: process 0
  serves it), every other process prints one line (`stopped_line`) and exits with code 2, before
  JAX's own heartbeat deadline (set 60 s later) aborts it with a stack trace. The line names the
  newest checkpoint (`note_checkpoint`). A collective that fails because its peer died (gloo's
  ``Connection reset by peer``) waits for the watchdog's verdict (`peers_checked`);
* process 0 itself dies: JAX's client in every other process sees its coordination service gone
  at once and aborts the process (``Terminating process because the JAX distributed service
  detected fatal errors``, SIGABRT) before any watchdog can speak (this JAX version lets Python
  replace that abort only through the client's ``missed_heartbeat_callback``, which
  jax.distributed.initialize does not expose and which fails to convert its status,
  ``std::bad_cast``, when given directly). The ``stmax`` command therefore runs each process of
  a multi-process run under a parent (`stmax_mjx.supervise`) that replaces JAX's dying output
  with one line (the run directory and newest checkpoint from the child's status file, which
  `_start_watchdog` and `note_checkpoint` keep) and exits with code 2. Checkpoints are
  written atomically (`stmax_mjx.checkpoint.save`): a process ended mid-save leaves only a
  temporary file that `stmax_mjx.checkpoint.list_checkpoints` ignores, never a half-written one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from stmax_mjx import supervise
from stmax_mjx.config import ConfigError

DEFAULT_TIMEOUT = 120  # seconds: joining, heartbeats, shutdown
JOIN_EXIT_CODE = 2
EXIT_CODE = supervise.EXIT_CODE  # every fault of a multi-process run
JAX_GRACE = 60  # seconds JAX's own deadlines (join, heartbeat, shutdown) come after ours
_KV = "stmax_mjx/"  # our keys in JAX's coordination key-value store


class DistributedError(ConfigError):
    """The processes of a multi-process run cannot train together (mismatch, bad arguments)."""


def process_count() -> int:
    import jax

    return jax.process_count()


def is_main() -> bool:
    """Whether this process writes the run directory (process 0; always true in one process)."""
    import jax

    return jax.process_index() == 0


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, auto: bool = False,
               timeout: float = DEFAULT_TIMEOUT) -> None:
    """Join a multi-process run (`jax.distributed.initialize`), before anything creates JAX's backend.

    Either ``coordinator`` (``HOST:PORT`` of process 0), ``num_processes`` and ``process_id``, or
    ``auto``: JAX's cluster detection (SLURM, Open MPI, Kubernetes, Cloud TPU) from the
    environment. ``timeout``: seconds to wait for every process to join (then one line on stderr
    and exit code 2, from every process that waits), and the heartbeat and shutdown timeouts."""
    import jax
    from jax._src import xla_bridge

    given = (coordinator, num_processes, process_id)
    if auto and any(v is not None for v in given):
        raise DistributedError("--distributed auto detects the coordinator, process count and id "
                               "from the cluster: give none of --coordinator, --num-processes, "
                               "--process-id with it")
    if not auto and None in given:
        raise DistributedError("a multi-process run needs all of --coordinator HOST:PORT, "
                               "--num-processes N and --process-id I (or --distributed auto)")
    if not auto:
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise DistributedError(f"--process-id {process_id} must be in 0..{num_processes - 1} "
                                   f"(--num-processes {num_processes})")
        if ":" not in coordinator:
            raise DistributedError(f"--coordinator {coordinator}: give HOST:PORT")
    if timeout <= 0:
        raise DistributedError(f"--distributed-timeout {timeout}: must be > 0 seconds")
    if xla_bridge.backends_are_initialized():
        raise DistributedError("jax.distributed must be initialised before JAX creates its backend "
                               "(call stmax_mjx.distributed.initialize first)")
    # CPU collectives across processes (JAX's default since 0.5; explicit for older versions; GPUs
    # use NCCL whatever this says)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    who = ("(cluster auto-detection)" if auto else
           f"at {coordinator} (process {process_id} of {num_processes})")

    def give_up() -> None:
        print(f"stmax train: error: the multi-process run {who} did not start within {timeout:g} s: "
              "the coordinator (process 0) is unreachable from here, or not every process was "
              "started", file=sys.stderr, flush=True)
        os._exit(JOIN_EXIT_CODE)

    watchdog = threading.Timer(timeout, give_up)
    watchdog.daemon = True
    watchdog.start()
    try:
        kwargs: dict[str, Any] = {} if auto else {
            "coordinator_address": coordinator, "num_processes": num_processes,
            "process_id": process_id}
        # JAX's own deadlines later than our watchdogs': their expiry aborts with a stack trace
        late = int(timeout) + 1 + JAX_GRACE
        jax.distributed.initialize(**kwargs, initialization_timeout=late,
                                   heartbeat_timeout_seconds=late, shutdown_timeout_seconds=late)
    except (ValueError, TypeError, RuntimeError) as e:  # e.g. auto-detection found no cluster
        raise DistributedError(f"jax.distributed.initialize {who}: {e}") from None
    finally:
        watchdog.cancel()
    if jax.process_count() > 1:
        _start_watchdog(timeout)
    # Uncommitted arrays (MJX's model data, `jnp.asarray`) go to this process's first device, not
    # to the first device of the run (process 0's, which this process cannot address).
    jax.config.update("jax_default_device", jax.local_devices()[0])


def watch_interval(timeout: float) -> float:
    """Seconds between heartbeats (and checks) of the watchdog of a run of ``timeout``: a few."""
    return min(5.0, max(0.5, timeout / 5))


def stopped_line(stopped: list[int], index: int, count: int, timeout: float,
                 run: tuple[str, int | None] | None) -> str:
    """The one line of a process (``index`` of ``count``) that ends because processes ``stopped``
    have not beaten for ``timeout`` seconds; ``run``: the run directory and its newest checkpoint's
    iteration (None: none yet), where known."""
    who = (f"process {stopped[0]}" if len(stopped) == 1 else
           f"processes {', '.join(map(str, stopped))}")
    if 0 in stopped and index != 0:
        who += " (the coordinator)"
    return (f"stmax train: error: {who} of {count} stopped answering (no heartbeat for "
            f"{timeout:g} s); ending this process ({index} of {count})"
            + supervise.checkpoint_clause(run))


class _Watchdog:
    """Heartbeats of this process through JAX's coordination key-value store, and the watch over
    the others' (two daemon threads, so that neither a blocked store call nor a main thread blocked
    in a collective, which releases the GIL, keeps the watch from ending the process).

    ``_beat`` writes ``stmax_mjx/beat/<index>`` (a counter) every ``interval`` seconds and reads
    every key under ``stmax_mjx/``; ``_watch`` ends the process (`stopped_line`, exit code 2) when
    a peer's counter has not changed for ``timeout`` seconds by this process's clock (no clocks are
    compared across hosts), or when the store has not answered for as long (process 0, which
    serves it, is gone). A process that announced it is exiting (``stmax_mjx/done/<index>``, from
    `atexit`) is no longer watched, and one that is exiting itself ignores a store that stopped."""

    def __init__(self, client: Any, index: int, count: int, timeout: float):
        self.client, self.index, self.count, self.timeout = client, index, count, timeout
        self.interval = watch_interval(timeout)
        now = time.monotonic()
        self.last: dict[int, tuple[str | None, float]] = {
            p: (None, now) for p in range(count) if p != index}
        self.answered = now  # the store's last answer
        self.done: set[int] = set()
        self.exiting = False
        self.run: tuple[str, int | None] | None = None
        self.lock = threading.Lock()

    def start(self) -> None:
        for fn in (self._beat, self._watch):
            threading.Thread(target=fn, name=f"stmax-watchdog{fn.__name__}", daemon=True).start()

    def _beat(self) -> None:
        n = 0
        while True:
            n += 1
            try:
                self.client.key_value_set(f"{_KV}beat/{self.index}", str(n), allow_overwrite=True)
                got = dict(self.client.key_value_dir_get(_KV))
            except Exception:  # the store is unreachable: `_watch` counts the silence
                time.sleep(self.interval)
                continue
            now = time.monotonic()
            with self.lock:
                self.answered = now
                for key, value in got.items():
                    kind, _, p = key.removeprefix("/").removeprefix(_KV).partition("/")
                    if kind == "beat" and p.isdigit() and int(p) in self.last:
                        if self.last[int(p)][0] != value:
                            self.last[int(p)] = (value, now)
                    elif kind == "done" and p.isdigit():
                        self.done.add(int(p))
                    elif kind == "checkpoint" and self.index != 0:
                        directory, it = json.loads(value)
                        if self.run != (directory, it):
                            supervise.write_status(run=[directory, it])
                        self.run = (directory, it)
            time.sleep(self.interval)

    def _watch(self) -> None:
        while True:
            time.sleep(self.interval)
            now = time.monotonic()
            with self.lock:
                stopped = sorted(p for p, (_, t) in self.last.items()
                                 if now - t > self.timeout and p not in self.done)
                if (self.index != 0 and now - self.answered > self.timeout and 0 not in self.done
                        and not self.exiting):
                    stopped = sorted({0, *stopped})
                run = self.run
            if stopped:
                self.end(stopped_line(stopped, self.index, self.count, self.timeout, run))

    def end(self, line: str) -> None:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        print(line, file=sys.stderr, flush=True)
        os._exit(EXIT_CODE)

    def hold(self) -> None:
        """Called where the main thread fails with an error that a peer's death can cause (a
        collective whose connection was reset): wait for the verdict. Returns (the error is then
        raised) once every watched peer has beaten twice since (alive: a dead one beats at most
        once more, written before it died), or after ``timeout`` and two intervals; `_watch` ends
        the process first where a peer stopped."""
        def beats() -> dict[int, int]:
            with self.lock:
                return {p: int(v or 0) for p, (v, _) in self.last.items() if p not in self.done}

        before = beats()
        deadline = time.monotonic() + self.timeout + 2 * self.interval
        while time.monotonic() < deadline:
            time.sleep(self.interval / 2)
            now = beats()
            if all(now.get(p, 0) >= n + 2 for p, n in before.items() if p in now):
                return

    def note_checkpoint(self, directory: str, iteration: int | None) -> None:
        with self.lock:
            if self.index != 0 and self.run is not None and self.run[1] is not None and (
                    iteration is None or iteration < self.run[1]):
                return  # the store told of a newer one already
            self.run = (directory, iteration)
        supervise.write_status(run=[directory, iteration])
        if self.index == 0:  # the others learn process 0's (`_beat`)
            with contextlib.suppress(Exception):
                self.client.key_value_set(f"{_KV}checkpoint", json.dumps([directory, iteration]),
                                          allow_overwrite=True)

    def exit(self) -> None:
        """At interpreter exit: tell the others, keep beating and watching them while JAX shuts
        down (its barrier waits for every process), but no longer count a silent store (process 0
        may have left first)."""
        with self.lock:
            self.exiting = True
        with contextlib.suppress(Exception):
            self.client.key_value_set(f"{_KV}done/{self.index}", "1", allow_overwrite=True)


_watchdog: _Watchdog | None = None


def _start_watchdog(timeout: float) -> None:
    import atexit

    import jax
    from jax._src import distributed as jax_distributed

    global _watchdog
    _watchdog = _Watchdog(jax_distributed.global_state.client, jax.process_index(),
                          jax.process_count(), timeout)
    _watchdog.start()
    atexit.register(_watchdog.exit)
    supervise.write_status(index=jax.process_index(), count=jax.process_count(), timeout=timeout)


@contextlib.contextmanager
def peers_checked() -> Iterator[None]:
    """Around the work of a multi-process run (`stmax_mjx.train.train`): an error other than ours
    (`ConfigError`, `RunError`, `CheckpointError`), e.g. gloo's ``Connection reset by peer`` from a
    collective whose peer died, waits for the watchdog's verdict (`_Watchdog.hold`): where a
    process stopped, this one ends with the watchdog's line instead of a traceback; else the error
    is raised (after every peer beat twice: a few seconds). Nothing in one process."""
    try:
        yield
    except Exception as e:
        from stmax_mjx.checkpoint import CheckpointError
        from stmax_mjx.runs import RunError

        if _watchdog is not None and not isinstance(e, ConfigError | RunError | CheckpointError):
            _watchdog.hold()
        raise


def note_checkpoint(directory: pathlib.Path | str, iteration: int | None) -> None:
    """The run directory and its newest checkpoint's iteration (None: none yet), for the line of a
    process that ends because another stopped (process 0's is sent to every process)."""
    if _watchdog is not None:
        _watchdog.note_checkpoint(str(directory), iteration)


def _code_digest() -> str:
    """A digest of this checkout's Python sources (stmax_mjx/ and tasks/)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in ("stmax_mjx", "tasks"):
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def fingerprint(cfg: Any) -> dict[str, str]:
    """What must be equal on every process: the resolved config, the JAX version, the code."""
    import jax

    from stmax_mjx import config

    return {"config": hashlib.sha256(config.dump(cfg).encode()).hexdigest(),
            "JAX version": jax.__version__, "code": _code_digest()}


def check_same(cfg: Any) -> None:
    """Raise `DistributedError`, in every process alike, where the processes' `fingerprint`s
    differ (one tiny allgather; nothing in one process)."""
    if process_count() == 1:
        return
    from jax.experimental import multihost_utils

    mine = fingerprint(cfg)
    digest = np.frombuffer(b"".join(hashlib.sha256(v.encode()).digest() for v in mine.values()),
                           np.uint8).astype(np.int32)
    every = np.asarray(multihost_utils.process_allgather(digest)).reshape(-1, len(mine), 32)
    for j, what in enumerate(mine):
        differ = [p for p in range(every.shape[0]) if not np.array_equal(every[p, j], every[0, j])]
        if differ:
            hint = {"config": "start every process with the same task, --config, --set, --seeds "
                              "and --devices",
                    "JAX version": "install the same jax and jaxlib on every host",
                    "code": "check out the same commit of stmax-mjx on every host"}[what]
            raise DistributedError(f"the {what} of process{'es' if len(differ) > 1 else ''} "
                                   f"{', '.join(map(str, differ))} differs from process 0's "
                                   f"(this is process {_index()} of {every.shape[0]}): {hint}")


def _index() -> int:
    import jax

    return jax.process_index()


def broadcast_text(text: str | None) -> str:
    """Process 0's ``text`` in every process (the others pass None)."""
    from jax.experimental import multihost_utils

    data = np.frombuffer((text or "").encode(), np.uint8) if is_main() else np.zeros(0, np.uint8)
    n = int(multihost_utils.broadcast_one_to_all(np.int32(data.size)))
    buf = np.zeros(n, np.int32)
    if is_main():
        buf[:] = data
    out = np.asarray(multihost_utils.broadcast_one_to_all(buf)).astype(np.uint8)
    return out.tobytes().decode()


_ERRORS: dict[str, type[Exception]] = {}


def from_main(fn: Callable[[], Any]) -> Any:
    """``fn()`` run by process 0 alone (it reads or writes the run directory), its JSON-ready
    result sent to every process; an error it raises (a `ConfigError`, `RunError` or
    `CheckpointError`) is raised in every process. In one process: ``fn()``."""
    if process_count() == 1:
        return fn()
    from stmax_mjx.checkpoint import CheckpointError
    from stmax_mjx.runs import RunError

    kinds = {c.__name__: c for c in (ConfigError, DistributedError, RunError, CheckpointError)}
    text = None
    if is_main():
        try:
            text = json.dumps({"value": fn()})
        except tuple(kinds.values()) as e:
            text = json.dumps({"error": type(e).__name__, "message": str(e)})
    got = json.loads(broadcast_text(text))
    if "error" in got:
        raise kinds.get(got["error"], DistributedError)(got["message"])
    return got["value"]


def _host(leaf: Any) -> Any:
    import jax

    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return leaf


def gather(tree: Any) -> Any:
    """Whole host arrays of a state sharded over every process (keys as their key data; every
    process calls it, each gets the whole state)."""
    import jax
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(_host(x), tiled=True)),
                        tree)


def broadcast(tree: Any, template: Any) -> Any:
    """Process 0's host state ``tree`` (from a checkpoint) in every process; the others pass None
    and get arrays of ``template``'s structure (keys as key data: `place` wraps them)."""
    import jax
    from jax.experimental import multihost_utils

    if is_main():
        host = jax.tree.map(lambda x: np.asarray(_host(x)), tree)
    else:
        host = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype),
                            jax.tree.map(lambda t: jax.eval_shape(_host, t), template))
    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(host))


def place(tree: Any, shardings: Any, template: Any) -> Any:
    """Global arrays of the whole host ``tree`` (every process holds it) with ``shardings``: each
    process puts only its own shards on its devices. Leaves that ``template`` types as keys (given
    as key data or keys) are wrapped back into keys."""
    import jax

    def one(x, sharding, ref):
        is_key = jax.dtypes.issubdtype(ref.dtype, jax.dtypes.prng_key)
        host = np.asarray(_host(x) if hasattr(x, "dtype") and jax.dtypes.issubdtype(
            x.dtype, jax.dtypes.prng_key) else x)
        arr = jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])
        return jax.random.wrap_key_data(arr) if is_key else arr  # the default impl (checkpoint.load)

    return jax.tree.map(one, tree, shardings, template)


def fetch(tree: Any) -> Any:
    """Host copies of replicated outputs (metrics, evaluation returns): each process reads its own
    replica, with no communication (`jax.device_get` of a global array of several processes
    fails)."""
    import jax

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.is_fully_replicated:
                raise ValueError(f"fetch: an output of sharding {x.sharding} is not replicated")
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)

    return jax.tree.map(one, tree)
