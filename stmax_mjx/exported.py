"""A trained proposal as a stand-alone controller: the file `stmax export` writes, and its loader.

    from stmax_mjx import exported

    policy = exported.load("policy.npz")
    action = policy.act(obs)            # the proposal's squashed mean: deterministic
    action = policy.act(obs, key)       # a sample of the proposal (key: a jax.random key)

``obs`` is the task's raw observation (``obs_size``,) or a batch (N, ``obs_size``), as the MJX task
and dm-control's ``flatten_observation`` lay it out; the action is inside [``action_low``,
``action_high``]. The policy is the run's Gaussian proposal alone (no tree, no simulator), the one
``stmax eval RUN --policy proposal`` runs: ``act`` reproduces its actions.

This module imports numpy and JAX only (no config, task, Flax or run directory). `act_fn` is the
same computation as a pure function ``(params, obs, key=None) -> action`` of `params`, for use inside
``jax.jit`` / ``vmap`` / ``lax.scan``.

The file (format ``stmax-policy``, `VERSION`) is an ``.npz`` archive, readable without pickle:

    header                  uint8 bytes of a UTF-8 JSON object: format, version, task, obs_size,
                            action_size, activation, layers, state_dependent_std, min_std,
                            std_offset, normalize_obs, obs_clip, obs_eps, and where the
                            parameters came from (run_dir, checkpoint, iteration, env_steps,
                            seed_index, depth)
    obs_mean, obs_var       (obs_size,) the run's observation normaliser
    action_low, action_high (action_size,) the action box
    layer<i>/kernel, layer<i>/bias   the actor MLP's dense layers, in order
    std_param               (action_size,) only when the std is not state-dependent

The actor computes, with ``x = clip((obs - obs_mean) / sqrt(obs_var + obs_eps), -obs_clip,
obs_clip)`` (``x = obs`` without ``normalize_obs``), the hidden layers ``x <- act(x W + b)``, the
output layer ``y = x W + b``; the mean is ``y[:A]`` and the std ``softplus(y[A:] + std_offset) +
min_std`` (``softplus(std_param + std_offset) + min_std`` when not state-dependent). The action is
``low + (tanh(u) + 1) / 2 (high - low)`` with ``u`` the mean, or ``mean + std * normal(key)``.
"""

from __future__ import annotations

import json
import os
import pathlib
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = "stmax-policy"
VERSION = 1
ACTIVATIONS = {"swish": jax.nn.swish, "tanh": jnp.tanh, "relu": jax.nn.relu, "elu": jax.nn.elu}
_BOX = ("action_low", "action_high")
_HEADER_KEYS = ("task", "obs_size", "action_size", "activation", "layers", "state_dependent_std",
                "min_std", "std_offset", "normalize_obs", "obs_clip", "obs_eps")


class ExportError(ValueError):
    """A policy file cannot be written or read as asked (reported as a one-line error)."""


def act_fn(params: dict[str, Any], obs: jax.Array, key: jax.Array | None = None, *,
           header: dict[str, Any], low: jax.Array, high: jax.Array) -> jax.Array:
    """The action at raw ``obs`` (D,) or (N, D): the squashed mean, or with ``key`` a sample.
    ``params``: the file's arrays but the box; ``low``, ``high``: the action box, constants of the
    traced function (as the training code's box is: XLA simplifies the squash around them)."""
    single = obs.ndim == 1
    x = obs[None] if single else obs
    if header["normalize_obs"]:
        x = jnp.clip((x - params["obs_mean"]) / jnp.sqrt(params["obs_var"] + header["obs_eps"]),
                     -header["obs_clip"], header["obs_clip"])
    act, n = ACTIVATIONS[header["activation"]], header["layers"]
    for i in range(n):
        x = x @ params[f"layer{i}/kernel"] + params[f"layer{i}/bias"]
        if i < n - 1:
            x = act(x)
    a = header["action_size"]
    if header["state_dependent_std"]:
        mean, raw = x[..., :a], x[..., a:]
    else:
        mean, raw = x, jnp.broadcast_to(params["std_param"], x.shape)
    if key is None:
        u = mean
    else:
        std = jax.nn.softplus(raw + header["std_offset"]) + header["min_std"]
        u = mean + std * jax.random.normal(key, mean.shape)
    action = low + (jnp.tanh(u) + 1) * 0.5 * (high - low)
    return action[0] if single else action


class ExportedPolicy:
    """A loaded policy file: `act` (jitted, NumPy in and out), `act_fn` and `params` (pure JAX),
    the action box and the file's ``header`` (``task``, ``obs_size``, ``action_size``, provenance)."""

    def __init__(self, header: dict[str, Any], arrays: dict[str, np.ndarray]):
        self.header = header
        self.params = {k: jnp.asarray(v) for k, v in arrays.items() if k not in _BOX}
        self._low, self._high = jnp.asarray(arrays["action_low"]), jnp.asarray(arrays["action_high"])
        self._mean = jax.jit(lambda p, o: self.act_fn(p, o))
        self._sample = jax.jit(lambda p, o, k: self.act_fn(p, o, k))

    task = property(lambda self: self.header["task"])
    obs_size = property(lambda self: self.header["obs_size"])
    action_size = property(lambda self: self.header["action_size"])
    action_low = property(lambda self: np.asarray(self._low))
    action_high = property(lambda self: np.asarray(self._high))

    def act_fn(self, params: dict[str, Any], obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """Pure, traceable `act_fn` with this file's header."""
        return act_fn(params, obs, key, header=self.header, low=self._low, high=self._high)

    def act(self, obs: Any, key: jax.Array | None = None) -> np.ndarray:
        """The action (``action_size``,) or (N, ``action_size``) at raw ``obs``: the proposal's
        squashed mean, or with ``key`` a sample of it."""
        obs = np.asarray(obs, np.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_size:
            raise ExportError(f"obs of shape {obs.shape}: expected ({self.obs_size},) or "
                              f"(N, {self.obs_size}) for {self.task}")
        out = self._mean(self.params, obs) if key is None else self._sample(self.params, obs, key)
        return np.asarray(out)


def check_out(path: pathlib.Path | str, force: bool = False) -> pathlib.Path:
    """``path`` as a place to write a policy file: not a folder, in a folder that exists, and new
    unless ``force``."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise ExportError(f"--out {path} is a directory; give a file name")
    if path.exists() and not force:
        raise ExportError(f"--out {path} exists; pass --force to overwrite it")
    if not path.parent.is_dir():
        raise ExportError(f"--out {path}: folder {path.parent} does not exist")
    return path


def save(path: pathlib.Path | str, header: dict[str, Any], arrays: dict[str, np.ndarray],
         force: bool = False) -> pathlib.Path:
    """Write a policy file (atomically: a temporary file renamed into place). ``header`` gets
    ``format`` and ``version``; refuses an existing ``path`` unless ``force`` (`check_out`)."""
    path = check_out(path, force)
    head = {"format": FORMAT, "version": VERSION, **header}
    data = {"header": np.frombuffer(json.dumps(head).encode(), np.uint8),
            **{k: np.asarray(v) for k, v in arrays.items()}}
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **data)
        tmp.replace(path)
    except OSError as e:
        raise ExportError(f"--out {path}: cannot write ({e.strerror or e})") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load(path: pathlib.Path | str) -> ExportedPolicy:
    """The policy in a file written by `stmax export`; a missing, corrupt or foreign file, or one
    of another format version, raises `ExportError` saying which."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    what = f"{path} is not a stmax policy file"
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ExportError(f"{what} (a single .npy array, not an .npz archive)")
        with z:
            if "header" not in z.files:
                raise ExportError(f"{what} (an .npz archive without a header)")
            head = json.loads(z["header"].tobytes().decode())
            if not isinstance(head, dict) or head.get("format") != FORMAT:
                raise ExportError(f"{what} (its header names format {_get(head, 'format')!r})")
            if head.get("version") != VERSION:
                raise ExportError(f"{path}: format version {head.get('version')!r}; this loader "
                                  f"reads version {VERSION} (export the run again)")
            missing = [k for k in _HEADER_KEYS if k not in head]
            if missing:
                raise ExportError(f"{path}: corrupt header (no {missing[0]!r})")
            arrays = {k: z[k] for k in z.files if k != "header"}
    except ExportError:
        raise
    except (zipfile.BadZipFile, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ExportError(f"{what} or is corrupt ({type(e).__name__}: {e})") from None
    except ValueError as e:  # np.load: neither .npy nor .npz, or an object array (pickle)
        raise ExportError(f"{what} or is corrupt ({e})") from None
    except OSError as e:
        raise ExportError(f"{path}: cannot read ({e.strerror or e})") from None
    _check_arrays(path, head, arrays)
    return ExportedPolicy(head, arrays)


def _get(head: Any, key: str) -> Any:
    return head.get(key) if isinstance(head, dict) else None


def _check_arrays(path: pathlib.Path, head: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    d, a, n = head["obs_size"], head["action_size"], head["layers"]
    if head["activation"] not in ACTIVATIONS:
        raise ExportError(f"{path}: corrupt header (activation {head['activation']!r})")
    want = {"obs_mean": (d,), "obs_var": (d,), "action_low": (a,), "action_high": (a,)}
    width = d
    for i in range(n):
        kernel = arrays.get(f"layer{i}/kernel")
        out = kernel.shape[-1] if kernel is not None and kernel.ndim == 2 else -1
        want[f"layer{i}/kernel"], want[f"layer{i}/bias"] = (width, out), (out,)
        width = out
    last = 2 * a if head["state_dependent_std"] else a
    if width != last:
        raise ExportError(f"{path}: corrupt (the actor's output has {width} entries, expected {last})")
    if not head["state_dependent_std"]:
        want["std_param"] = (a,)
    for k, shape in want.items():
        if k not in arrays:
            raise ExportError(f"{path}: corrupt (no array {k!r})")
        x = arrays[k]
        if x.shape != shape or x.dtype != np.float32:
            raise ExportError(f"{path}: corrupt (array {k!r} is {x.dtype} {x.shape}, expected "
                              f"float32 {shape})")


__all__ = ["FORMAT", "VERSION", "ExportError", "ExportedPolicy", "act_fn", "check_out", "load", "save"]
