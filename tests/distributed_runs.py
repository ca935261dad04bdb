"""Training runs of several processes on localhost, for tests/test_distributed.py (each a child
process: the device count and `jax.distributed` must be set before JAX creates its backend).

    python -m tests.distributed_runs mp OUT_DIR PORT PID     # process PID of 2, 2 devices each
    python -m tests.distributed_runs resume OUT_DIR NAME     # 1 process, 4 devices: resume NAME
    python -m tests.distributed_runs cli ARGS...             # `stmax ARGS...`, 2 devices

Runs (cartpole-balance, tests/multidevice_runs.py's tiny config, 2 seeds x 8 envs on 4 devices:
the envs split; 4 iterations, checkpoints every 2), in OUT_DIR, the folder of
tests/multidevice_runs.py's runs (its ``d0-n4``, 1 process x 4 devices, is the reference; its ``c``
stopped after 2 iterations):

* ``mp``: ``a`` as ``d0-n4``; ``b`` not evaluated, 2 iterations; then ``c`` resumed to the end
  (1 process -> 2);
* ``resume``: ``b`` resumed to the end (2 processes -> 1).

``cli`` runs the command line as the ``stmax`` program does (`stmax_mjx.cli.entry`: a supervising
parent, which starts no JAX here, whose child re-runs this command); with
``STMAX_TEST_DIE_AFTER_GATHER=N`` (N > 0) in its environment the child ends itself (``os._exit(9)``,
no cleanup) right after its N-th gather of the state for a checkpoint (`distributed.gather`): a
process that dies mid-run (tests only).

Every process writes its compiled programs to the persistent compilation cache
(`cache_from_every_process`). Process 1 is given the run directories under ``OUT_DIR/p1-never/``
(it must write nothing: the test checks that folder never exists). Each process writes
``OUT_DIR/<mode>-<pid>.json``: the summaries.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

from tests.multidevice_runs import _FLAGS as _FLAGS4
from tests.multidevice_runs import DEPTH0, NO_EVAL, start_jax

REF = [*DEPTH0, "train.devices=4"]
SHORT = [*NO_EVAL, "train.devices=4"]


def cache_from_every_process() -> None:
    """Let every process write persistent-cache entries (JAX writes them from process 0 only).

    Process 1's programs have cache keys of their own, so without this it compiles all of them
    again in every multi-process test; with it, the later tests load them. Tests only: on a shared
    filesystem the library keeps JAX's rule."""
    from jax._src import compiler
    from jax._src import distributed as jax_distributed

    write = getattr(compiler, "_cache_write", None)
    if write is None:  # another JAX: process 1 compiles again, as it would without this
        return

    def write_as_process_0(*args, **kwargs):
        pid = jax_distributed.global_state.process_id
        jax_distributed.global_state.process_id = 0
        try:
            return write(*args, **kwargs)
        finally:
            jax_distributed.global_state.process_id = pid

    compiler._cache_write = write_as_process_0


def main(argv: list[str]) -> None:
    mode, out = argv[0], pathlib.Path(argv[1])
    if mode == "cli" and not os.environ.get("STMAX_SUPERVISED"):  # the parent: no JAX
        from stmax_mjx import cli

        sys.exit(cli.entry(argv[1:]))
    flags = _FLAGS4 if mode not in ("mp", "cli") else _FLAGS4.replace("device_count=4",
                                                                       "device_count=2")
    start_jax(flags)
    cache_from_every_process()
    import jax

    from stmax_mjx import config, distributed
    if mode == "cli":
        die_after = int(os.environ.get("STMAX_TEST_DIE_AFTER_GATHER") or 0)
        if die_after:
            gather, gathers = distributed.gather, []

            def gather_then_die(tree):
                whole = gather(tree)
                gathers.append(1)
                if len(gathers) == die_after:
                    print("distributed_runs: this process dies now (os._exit(9))",
                          file=sys.stderr, flush=True)
                    os._exit(9)
                return whole

            distributed.gather = gather_then_die
        from stmax_mjx import cli

        sys.exit(cli.entry(argv[1:]))  # the supervised child
    pid = 0
    if mode == "mp":
        port, pid = argv[2], int(argv[3])
        distributed.initialize(f"localhost:{port}", 2, pid, timeout=60)
        assert jax.process_count() == 2 and jax.local_device_count() == 2, jax.devices()
    from stmax_mjx import train

    where = out if pid == 0 else out / "p1-never"

    def load(overrides):
        return config.load("cartpole-balance", overrides=overrides, preset="none")

    report = {}
    if mode == "mp":
        report["a"] = train.train(load(REF), where / "a", progress=False)
        report["b"] = train.train(load(SHORT), where / "b", progress=False, stop_after=2)
        report["c"] = train.train(None, where / "c", progress=False, resume=True)
    elif mode == "resume":
        report[argv[2]] = train.train(None, where / argv[2], progress=False, resume=True)
    (out / f"{mode}-{pid}.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main(sys.argv[1:])
