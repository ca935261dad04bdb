"""Run directories: their layout, their metrics log, their config, and the compile key of a config.

A run directory (`stmax train`, `stmax_mjx.train.train`) holds:

    config.yaml       the resolved config
    metrics.jsonl     one JSON line per record: per iteration ({"kind": "train", ...}), per
                      evaluation ({"kind": "eval", "mode": "mean"|"sample"|"proposal", ...}) and
                      whatever the training hooks add (e.g. {"kind": "variance", ...})
    checkpoints/      ckpt_<iteration>.msgpack (see `stmax_mjx.checkpoint`)
    summary.json      written at the end: final evaluation, env steps, wall time, speed

This module imports no other module of the library but `config` and `sharding` (and JAX), so
that every reader of run directories (training, evaluation, plots, the variance measurement,
the benchmarks) can import it without importing the training loop.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import json
import os
import pathlib
import shutil
from typing import Any

import jax

from stmax_mjx import config, sharding


class RunError(RuntimeError):
    """A run directory cannot be used as asked (exists, missing, incomplete)."""


def default_preset() -> str:
    """``gpu`` when JAX sees an accelerator, else ``cpu``."""
    return "cpu" if jax.default_backend() == "cpu" else "gpu"


def compile_key(cfg: config.Config) -> config.Config:
    """``cfg`` with the keys that only the host loop reads (seed, evaluation and checkpoint
    cadence, the run length) set to their defaults: configs with the same key share one `Trainer`
    and its compiled functions. The seed is an argument of the compiled functions (`seed_keys`,
    `eval_keys` take it from the run's own config)."""
    host = dataclasses.replace(cfg.train, seed=0, checkpoint_every=1, keep_checkpoints=1,
                               variance_every=0, devices=sharding.resolve(cfg), total_env_steps=1)
    return dataclasses.replace(cfg, train=host, eval=dataclasses.replace(cfg.eval, every=0))


class MetricsLog:
    """Appends records (JSON-ready dicts with ``kind`` and ``iteration``) to metrics.jsonl."""

    JSONL = "metrics.jsonl"

    def __init__(self, run_dir: pathlib.Path | str):
        self.dir = pathlib.Path(run_dir)

    def write(self, record: dict[str, Any]) -> None:
        with open(self.dir / self.JSONL, "a") as f:
            f.write(json.dumps(record) + "\n")

    def truncate(self, iteration: int) -> None:
        """Drop records after ``iteration`` and its records other than training's (its evaluation
        and hook records, which come after its checkpoint: a resumed run recomputes them all).
        metrics.jsonl is replaced atomically: a process killed meanwhile keeps every record it had."""
        records = [r for r in read_metrics(self.dir)
                   if r["iteration"] < iteration or (r["iteration"] == iteration and r["kind"] == "train")]
        tmp = self.dir / f".{self.JSONL}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            f.write("".join(json.dumps(r) + "\n" for r in records))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.dir / self.JSONL)


def read_metrics(run_dir: pathlib.Path | str) -> list[dict[str, Any]]:
    """Every record of a run's metrics.jsonl, in order ([] where it has none)."""
    path = pathlib.Path(run_dir) / MetricsLog.JSONL
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def task_steps_per_env_step(cfg: config.Config) -> int:
    """Task steps one env step of training costs: 1 at depth 0; a tree's expansion, edges x edge
    steps (the executed step is the chosen child's, already stepped in the tree)."""
    from stmax_mjx.tree import TreeShape

    t = cfg.tree
    if not t.depth:
        return 1
    return TreeShape(t.shape_branching(), max_width=t.max_width, edge_steps=t.edge_steps).task_steps


def task_steps(row: dict[str, Any], cfg: config.Config) -> int:
    """A metrics row's ``task_steps`` (env steps plus the tree's, per seed); rows of runs that
    predate the field get ``env_steps x task_steps_per_env_step(cfg)``."""
    if "task_steps" in row:
        return int(row["task_steps"])
    return int(row["env_steps"]) * task_steps_per_env_step(cfg)


def load_run_config(run_dir: pathlib.Path | str) -> config.Config:
    """The config of a run directory (its config.yaml)."""
    path = pathlib.Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise RunError(f"{run_dir} is not a run directory (no config.yaml)")
    return config.from_run_dict(config.read_yaml(path))


def prepare_run_dir(out: pathlib.Path, force: bool) -> None:
    """Make ``out`` an empty, writable run directory; one that exists and is not empty is refused
    unless ``force`` (then its contents are removed first; the directory itself stays, so that a
    `RunDirLock` taken on it still holds)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not force:
            raise RunError(f"run directory {out} already exists; choose another --out, "
                           f"continue it with --resume {out}, or pass --force to overwrite it")
        if out.is_dir():
            for child in out.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
        else:
            out.unlink()
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise RunError(f"cannot write to {out}: {e}") from None


class RunDirLock:
    """This process's hold on a run directory while it trains into it, so that a second process
    training into the same directory (``--resume`` or ``--force`` of a run still training, or two
    study drivers on one folder) stops with a `RunError` before it writes anything, instead of
    writing the same files. The lock is the kernel's advisory lock on the directory (``flock``),
    released when the process ends, however it ends; on a file system without such locks nothing
    is held. ``enabled=False`` (processes other than 0 of a multi-process run) holds nothing.

        with RunDirLock(out) as held:   # takes the lock where ``out`` exists already
            prepare_run_dir(out, force)
            held.acquire()              # where ``out`` was only made now
    """

    def __init__(self, out: pathlib.Path | str, enabled: bool = True):
        self.out, self.enabled, self._fd = pathlib.Path(out), enabled, None

    def acquire(self) -> None:
        """Take the lock if it is not held and the directory exists; a `RunError` where another
        process holds it."""
        if not self.enabled or self._fd is not None or not self.out.is_dir():
            return
        fd = os.open(self.out, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise RunError(f"run directory {self.out} is in use: another process is training "
                               "into it; wait for it to end or stop it first") from None
            return  # no advisory locks on this file system
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases its flock
            self._fd = None

    def __enter__(self) -> RunDirLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
