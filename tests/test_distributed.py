"""Training across processes (`stmax_mjx.distributed`), as child processes on localhost (2
processes, CPU, gloo collectives, a free port, a timeout each).

* Faults that need no training: every process ends with one clear error line and writes nothing.
* A process that dies mid-run (tests/distributed_runs.py ``cli``): the other ends within the
  timeout with one line naming it and the newest checkpoint; every listed checkpoint reads. A
  process killed mid-save leaves no checkpoint half-written.
* Training (`tests/distributed_runs.py`, the tiny config of tests/multidevice_runs.py): 2 processes
  x 2 simulated devices train what 1 process x 4 devices trains (the ``d0-n4`` run of the
  ``multidevice`` fixture, tests/conftest.py; every record and the final checkpoint to float
  tolerance, as tests/test_sharding.py compares), and a run resumes across process counts (2 -> 1
  and 1 -> 2). The children share the test run's persistent compilation cache (tests/conftest.py);
  the faults of dying processes come after the training tests, so that their 2-process training
  loads what the training tests compiled.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from stmax_mjx import train
from tests.multidevice_runs import DEPTH0
from tests.test_sharding import assert_same_training

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT),
           "STMAX_TEST_JAX_CACHE": str(jax.config.jax_compilation_cache_dir or "")}
    env.pop("XLA_FLAGS", None)
    return env


def _train(out, port, pid, *extra, n=2, timeout_s=3):
    return subprocess.Popen(
        [sys.executable, "-m", "stmax_mjx.cli", "train", "cartpole-balance", "--out", str(out),
         "--preset", "none", "--no-progress", "--coordinator", f"localhost:{port}",
         "--num-processes", str(n), "--process-id", str(pid), "--distributed-timeout",
         str(timeout_s), "--set", *DEPTH0, *extra],
        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("stmax train: error:")]


def test_unreachable_coordinator(tmp_path):
    """Process 1 of 2 pointed at a port where no coordinator listens: after --distributed-timeout
    (3 s) one line, exit code 2, no run directory."""
    t0 = time.perf_counter()
    p = _train(tmp_path / "run", _free_port(), 1)
    _, err = p.communicate(timeout=90)
    errors = _errors(err)
    assert p.returncode == 2, err[-2000:]
    assert len(errors) == 1 and "did not start within 3 s" in errors[0], err[-2000:]
    assert "process 1 of 2" in errors[0]
    assert not (tmp_path / "run").exists()
    assert time.perf_counter() - t0 < 60


def test_unknown_task_is_said_before_joining(tmp_path):
    """An unknown task with multi-process flags: the one-line error at once (exit code 2), not
    after --distributed-timeout (60 s) spent waiting for a coordinator."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "stmax_mjx.cli", "train", "no-such-task", "--out",
                        str(tmp_path / "run"), "--coordinator", f"localhost:{_free_port()}",
                        "--num-processes", "2", "--process-id", "1", "--distributed-timeout", "60"],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    assert _errors(p.stderr) == [line for line in p.stderr.splitlines() if line.strip()]
    assert "unknown task 'no-such-task'" in p.stderr and time.perf_counter() - t0 < 50
    assert not (tmp_path / "run").exists()


def test_mismatched_configs(tmp_path):
    """Two processes whose configs differ (ppo.gamma): both stop with one line naming the config
    and the process that differs, before anything is written or compiled."""
    port = _free_port()
    procs = [_train(tmp_path / "run", port, 0, "ppo.gamma=0.99", timeout_s=60),
             _train(tmp_path / "run", port, 1, "ppo.gamma=0.9", timeout_s=60)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        errors = _errors(err)
        assert p.returncode == 2, err[-2000:]
        assert len(errors) == 1, err[-2000:]
        assert "the config of process 1 differs from process 0's" in errors[0], errors
    assert not (tmp_path / "run").exists()


def _run_children(argvs, timeout_s):
    """Start ``python -m tests.distributed_runs ARGV`` for every ARGV at once; wait for each (a
    timeout each); on any failure kill the others and fail with their stderr."""
    procs = [subprocess.Popen([sys.executable, "-m", "tests.distributed_runs", *argv], cwd=ROOT,
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for argv in argvs]
    errs = []
    try:
        for p in procs:
            try:
                _, err = p.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
                err += f"\n(timed out after {timeout_s} s)"
            errs.append(err)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    for argv, p, err in zip(argvs, procs, errs, strict=True):
        assert p.returncode == 0, f"{' '.join(argv)}: exit code {p.returncode}\n{err[-4000:]}"


@pytest.fixture(scope="module")
def runs(multidevice):
    """In the folder of tests/multidevice_runs.py's runs (its ``d0-n4``: 1 process x 4 devices; its
    ``c``: 2 iterations of it): 2 processes x 2 devices (``a``, ``b`` for 2 iterations, ``c``
    resumed: 1 process -> 2), then ``b`` resumed in 1 process (2 -> 1): tests/distributed_runs.py."""
    out, _ = multidevice
    port = str(_free_port())
    _run_children([["mp", str(out), port, "0"], ["mp", str(out), port, "1"]], timeout_s=900)
    _run_children([["resume", str(out), "b"]], timeout_s=600)
    return out


def test_two_processes_train_as_one(runs):
    """2 processes x 2 devices (the envs split over 4 devices of 2 processes, evaluated on them)
    train what 1 process x 4 devices trains: every record and the final checkpoint; process 1
    writes nothing and returns process 0's summary."""
    s0, s1 = (json.loads((runs / f"mp-{p}.json").read_text())["a"] for p in (0, 1))
    assert s0["complete"] and (s0["processes"], s0["devices"], s0["sharded_axis"]) == (2, 4, "envs")
    assert s1["processes"] == 2 and s1["iterations"] == s0["iterations"]
    assert not (runs / "p1-never").exists()
    assert_same_training(runs / "d0-n4", runs / "a")


@pytest.mark.parametrize("name", ["b", "c"])
def test_resume_across_process_counts(runs, name):
    """2 iterations in 2 processes resumed in 1 (``b``), and in 1 resumed in 2 (``c``): the
    uninterrupted run of 1 process x 4 devices."""
    assert [r["iteration"] for r in train.read_metrics(runs / name) if r["kind"] == "train"] == [1, 2, 3, 4]
    s = json.loads((runs / ("resume-0.json" if name == "b" else "mp-0.json")).read_text())[name]
    assert s["complete"] and s["processes"] == (1 if name == "b" else 2)
    assert_same_training(runs / "d0-n4", runs / name)


@pytest.mark.parametrize("dies", [1, 0])
def test_process_dies_mid_run(tmp_path, dies):
    """One process of 2 ends itself (``os._exit(9)``) right after a gather of the state for a
    checkpoint (tests/distributed_runs.py), the other ends within --distributed-timeout (10 s) + a
    margin of its death with exit code 2 and one last line naming the process that died and the
    newest checkpoint (no traceback, nothing of JAX's after it); every checkpoint listed in the
    run directory loads.

    * process 1 dies at its first gather (iteration 1): process 0, whose next collective fails
      ("connection reset by peer"), ends through its watchdog (`distributed.stopped_line`);
    * process 0, the coordinator, dies at its second gather (iteration 2, after writing
      checkpoint 1): JAX aborts process 1 at once (its coordination service is gone); its
      supervising parent (`stmax_mjx.supervise`) prints the line instead of JAX's."""
    from stmax_mjx import checkpoint, distributed, supervise

    port, run, timeout_s = _free_port(), tmp_path / "run", 10
    lives = 1 - dies
    argv = ["train", "cartpole-balance", "--out", str(run), "--preset", "none", "--no-progress",
            "--coordinator", f"localhost:{port}", "--num-processes", "2", "--distributed-timeout",
            str(timeout_s), "--set", *DEPTH0, "eval.every=0", "train.checkpoint_every=1",
            "train.devices=4"]
    procs = [subprocess.Popen([sys.executable, "-m", "tests.distributed_runs", "cli", *argv,
                               "--process-id", str(pid)], cwd=ROOT,
                              env={**_env(), "STMAX_TEST_DIE_AFTER_GATHER":
                                   str(2 - pid if pid == dies else 0)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for pid in (0, 1)]
    try:
        _, err_dead = procs[dies].communicate(timeout=900)
        died = time.perf_counter()
        _, err = procs[lives].communicate(timeout=timeout_s + 60)
        ended = time.perf_counter()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert procs[dies].returncode == 9, err_dead[-3000:]
    assert procs[lives].returncode == distributed.EXIT_CODE, err[-3000:]
    assert ended - died < timeout_s + 30, (ended - died, err[-3000:])
    lines = [line for line in err.splitlines() if line.strip()]
    print(f"process {lives} ended {ended - died:.1f} s after process {dies} died; its last lines:",
          *lines[-3:], sep="\n")
    if dies == 1:
        want = distributed.stopped_line([1], 0, 2, timeout_s, (str(run), 1))
    else:
        want = supervise.coordinator_gone_line({"index": 1, "count": 2, "run": [str(run), 1]})
    assert lines[-1] == want, err[-3000:]
    before = "\n".join(lines[:-1])  # JAX's own lines, where they leaked through
    for jax_line in ("Traceback", "Terminating process", "Check failure", "coordination service"):
        assert jax_line not in before, err[-3000:]
    found = checkpoint.list_checkpoints(run / "checkpoints")
    assert [int(p.name[5:13]) for p in found] == [1], found
    for path in found:
        checkpoint.read_meta(path)  # every listed checkpoint reads whole


def test_killed_mid_save(tmp_path):
    """A process ended (``os._exit``) in the middle of `checkpoint.save` (after writing, before the
    rename) leaves only its temporary file: the listing shows the earlier checkpoint alone, which
    loads."""
    from stmax_mjx import checkpoint

    code = ("import os, sys, numpy as np\n"
            "from stmax_mjx import checkpoint\n"
            "d = sys.argv[1]\n"
            "checkpoint.save(d, 1, {'w': np.arange(3.0)}, {'task': 't'})\n"
            "os.fsync = lambda fd: os._exit(9)\n"
            "checkpoint.save(d, 2, {'w': np.arange(1e6)}, {'task': 't'})\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 9, p.stderr[-2000:]
    assert any(f.name.startswith(".ckpt_00000002.msgpack.tmp-") for f in tmp_path.iterdir())
    found = checkpoint.list_checkpoints(tmp_path)
    assert [f.name for f in found] == ["ckpt_00000001.msgpack"]
    state, meta = checkpoint.load(found[0], {"w": np.zeros(3)}, expect={"task": "t"})
    assert meta["iteration"] == 1 and np.array_equal(np.asarray(state["w"]), np.arange(3.0))
