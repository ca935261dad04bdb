"""Training across processes (`stmax_mjx.distributed`): the faults that need no training.

Each case starts `stmax train` as child processes on localhost (2 processes, CPU, gloo collectives)
with a free port and a timeout, and checks that every process ends with one clear error line and
writes nothing. (Training 2 processes x 2 simulated devices against 1 process x 4 devices is
`tests/distributed_runs.py`; see docs/distributed.md for its status.)
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys
import time

import jax

from tests.multidevice_runs import DEPTH0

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
