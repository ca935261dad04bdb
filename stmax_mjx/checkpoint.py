"""Checkpoints: the whole `TrainState` (all seeds) with flax's msgpack serialisation, atomically.

A checkpoint is ``<run>/checkpoints/ckpt_<iteration:08d>.msgpack``: metadata (format, task,
iteration, env steps) and the state's leaves. It is written to a temporary file in the same folder,
flushed, fsynced and renamed over the final name, so a run killed at any moment leaves every
complete checkpoint loadable and never a partial one under a checkpoint's name.
"""

from __future__ import annotations

import os
import pathlib
import re
import sys
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

FORMAT = "stmax-mjx/1"
_NAME = re.compile(r"^ckpt_(\d{8})\.msgpack$")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not belong to this run; ``reason``: why a file is
    unreadable (where it is)."""

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        self.reason = reason


def _to_host(leaf: Any) -> np.ndarray:
    if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)


def save(directory: pathlib.Path | str, iteration: int, state: Any, meta: dict[str, Any],
         keep: int | None = None) -> pathlib.Path:
    """Write ``state`` as checkpoint ``iteration`` in ``directory``; keep the newest ``keep``."""
    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    leaves = jax.tree.leaves(state)
    payload = {
        "meta": {**meta, "format": FORMAT, "iteration": int(iteration), "num_leaves": len(leaves)},
        "leaves": {str(i): _to_host(leaf) for i, leaf in enumerate(leaves)},
    }
    blob = serialization.msgpack_serialize(payload)
    path = directory / f"ckpt_{iteration:08d}.msgpack"
    tmp = directory / f".{path.name}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(blob)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    if keep:
        for old in list_checkpoints(directory)[:-keep]:
            old.unlink(missing_ok=True)
    return path


def list_checkpoints(directory: pathlib.Path | str) -> list[pathlib.Path]:
    """Complete checkpoints in ``directory``, oldest first."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if _NAME.match(p.name))


def find(directory: pathlib.Path | str, iteration: int | None = None) -> pathlib.Path:
    """The checkpoint of ``iteration`` (default: the newest) in ``directory``."""
    found = list_checkpoints(directory)
    if not found:
        raise CheckpointError(f"no checkpoint in {directory}")
    if iteration is None:
        return found[-1]
    for p in found:
        if int(_NAME.match(p.name).group(1)) == iteration:
            return p
    have = ", ".join(str(int(_NAME.match(p.name).group(1))) for p in found)
    raise CheckpointError(f"no checkpoint of iteration {iteration} in {directory} (have: {have})")


def _stderr_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def find_readable(directory: pathlib.Path | str, iteration: int | None = None,
                  warn: Callable[[str], None] | None = None) -> pathlib.Path:
    """`find`, but without ``iteration`` the newest checkpoint that reads (a newer one that is
    corrupt, e.g. a disk that filled up, is skipped with one ``warn`` line naming it and the one
    used; default: ``warning: ...`` on stderr). Only when none reads, the newest one's
    `CheckpointError`. An explicit ``iteration`` is that checkpoint or an error (`load` says
    whether it reads)."""
    if iteration is not None:
        return find(directory, iteration)
    found = list_checkpoints(directory)
    if not found:
        raise CheckpointError(f"no checkpoint in {directory}")
    bad: list[tuple[pathlib.Path, CheckpointError]] = []
    for path in reversed(found):
        try:
            _read(path)
        except CheckpointError as e:
            bad.append((path, e))
            continue
        if bad:
            what = "; ".join(f"{p} ({e.reason or e})" for p, e in bad)
            (warn or _stderr_warning)(
                f"checkpoint{'s' if len(bad) > 1 else ''} {what} "
                f"{'are' if len(bad) > 1 else 'is'} unreadable; using {path}")
        return path
    raise bad[0][1]


def read_meta(path: pathlib.Path | str) -> dict[str, Any]:
    return _read(path)["meta"]


def _read(path: pathlib.Path | str) -> dict[str, Any]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
        meta = payload["meta"]
        if meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format')!r}")
        if len(payload["leaves"]) != meta["num_leaves"]:
            raise ValueError("leaf count")
    except Exception as e:  # msgpack raises many types on garbage
        reason = f"{type(e).__name__}: {e}"
        raise CheckpointError(f"checkpoint {path} is corrupt or not a stmax-mjx checkpoint "
                              f"({reason})", reason=reason) from None
    return payload


def load(path: pathlib.Path | str, template: Any, expect: dict[str, Any] | None = None
         ) -> tuple[Any, dict[str, Any]]:
    """Restore a checkpoint into the structure of ``template`` (same shapes and dtypes).

    ``expect``: metadata entries that must match (e.g. the task), else `CheckpointError`.
    """
    payload = _read(path)
    meta = payload["meta"]
    for k, v in (expect or {}).items():
        if meta.get(k) != v:
            raise CheckpointError(f"checkpoint {path} has {k}={meta.get(k)!r}, expected {v!r}")
    leaves, treedef = jax.tree.flatten(template)
    if len(leaves) != meta["num_leaves"]:
        raise CheckpointError(f"checkpoint {path} holds {meta['num_leaves']} arrays; this run's "
                              f"state has {len(leaves)} (different config?)")
    restored = []
    for i, ref in enumerate(leaves):
        arr = payload["leaves"][str(i)]
        is_key = jnp.issubdtype(ref.dtype, jax.dtypes.prng_key)
        want = jax.eval_shape(jax.random.key_data, ref) if is_key else ref
        if arr.shape != want.shape or arr.dtype != want.dtype:
            raise CheckpointError(f"checkpoint {path}: array {i} is {arr.dtype}{arr.shape}, this "
                                  f"run expects {want.dtype}{want.shape} (different config?)")
        restored.append(jax.random.wrap_key_data(arr) if is_key else jnp.asarray(arr))
    return jax.tree.unflatten(treedef, restored), meta
