"""Data-parallel training over the devices of one host (or of several processes), with `jax.sharding`.

A 1-D mesh of N devices (axis ``devices``) splits one batch axis of the training state:

* the **seed axis**, where ``train.num_seeds`` divides by N: each device trains S / N whole seeds
  (their parameters, optimiser and normaliser states, envs, rollouts and trees); seeds are
  independent, so nothing crosses devices but the logged metrics;
* else the **env axis**: each device steps its E / N envs of every seed, expands their trees and
  stores their rollouts; parameters, optimiser state, normaliser, reset pool and keys are
  replicated.

The jitted functions stay those of one device (a global view of the whole batch): their inputs and
outputs carry `NamedSharding`s and, with the envs split, sharding constraints inside (PPO's
``shard_envs`` hook, `Sharder.constrain`) pin the env axis of the rollout, of the shuffled
minibatches and of the evaluation episodes; XLA's sharding propagation partitions the rest and
inserts the collectives. Every reduction stays global: the loss and its gradient are means over the
whole minibatch (the gradient is averaged across devices), the normaliser's statistics are those of
all envs, and minibatches are drawn by one permutation of the global batch (the rollout is gathered
once per iteration for it, so each device holds the whole batch while it updates). N devices
therefore compute the training of one device with the same total envs, up to the order of
floating-point sums.

Checkpoints hold host arrays of the whole state (`stmax_mjx.checkpoint`), the same for every N: a
run resumes on any device count that divides its seeds or its envs.

Over several processes (`stmax_mjx.distributed`) the mesh spans ``train.devices / P`` devices of
each of the P processes (`mesh_devices`), split by the same rules; each process holds and steps
its own shards only.

With N = 1 nothing here is used: the functions compile exactly as without this module.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stmax_mjx.config import ConfigError

AXIS = "devices"


class DeviceError(ConfigError):
    """The devices asked for cannot train this config (too many, or envs not divisible)."""


def resolve(cfg: Any, visible: int | None = None) -> int:
    """Number of devices ``cfg`` trains on (``train.devices``; 0: every visible device), checked
    against the devices JAX sees and the seed and env counts, before anything compiles."""
    visible = jax.device_count() if visible is None else visible
    asked = cfg.train.devices
    n = asked or visible
    if asked < 0:
        raise DeviceError(f"train.devices={asked}: must be >= 0 (0: every visible device)")
    if asked > visible:
        raise DeviceError(f"train.devices={asked}, but JAX sees only {visible} "
                          f"{jax.default_backend()} device(s); use at most --devices {visible}")
    procs = jax.process_count()
    if procs > 1 and (n % procs or n // procs > jax.local_device_count()):
        raise DeviceError(f"train.devices={n} over {procs} processes: give a multiple of {procs} "
                          f"(each process trains on train.devices / {procs} of its "
                          f"{jax.local_device_count()} devices; 0: every device of every process)")
    envs, seeds = cfg.env.num_envs, cfg.train.num_seeds
    if envs % n and seeds % n:
        how = f"train.devices={n}" if asked else f"the {n} visible devices (train.devices=0: all)"
        fits = max(d for d in range(1, visible + 1) if envs % d == 0 or seeds % d == 0)
        raise DeviceError(f"env.num_envs={envs} is not divisible by {how} (nor is "
                          f"train.num_seeds={seeds}); use a device count dividing either "
                          f"(e.g. --devices {fits}) or a multiple of {n} envs")
    return n


def axis_of(cfg: Any, n: int) -> str:
    """The axis split over ``n`` devices: ``seeds`` where they divide by n (the seeds then train
    apart, no communication at all), else ``envs``."""
    return "seeds" if cfg.train.num_seeds % n == 0 else "envs"


def mesh_devices(n: int) -> list[Any]:
    """The ``n`` devices of the mesh: the first n; over P processes (`stmax_mjx.distributed`), the
    first n / P of each process, process by process."""
    procs = jax.process_count()
    if procs == 1:
        return jax.devices()[:n]
    return [d for p in range(procs)
            for d in [d for d in jax.devices() if d.process_index == p][:n // procs]]


class Sharder:
    """Shardings of the training state over the first ``n`` devices, split on ``axis``
    (`axis_of`)."""

    def __init__(self, n: int, axis: str):
        self.n, self.axis = n, axis
        self.mesh = Mesh(np.array(mesh_devices(n)), (AXIS,))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())
        self.seeds = NamedSharding(self.mesh, PartitionSpec(AXIS)) if axis == "seeds" else self.replicated

    def spec(self, axis: int) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec(*([None] * axis + [AXIS])))

    def constrain(self, tree: Any, axis: int = 0) -> Any:
        """``tree`` with axis ``axis`` of every leaf split over the devices (inside jit; under
        ``vmap`` the mapped axes stay whole). Leaves whose axis does not divide by N are left to
        the propagation. Only where the envs are split (PPO's ``shard_envs`` hook)."""

        def one(x):
            if x.ndim <= axis or x.shape[axis] % self.n:
                return x
            return jax.lax.with_sharding_constraint(x, self.spec(axis))

        return jax.tree.map(one, tree)

    def state(self, template: Any) -> Any:
        """Shardings of a `TrainState` of all seeds (leaves (S, ...)): split on the seed axis 0
        (every leaf), or on the env axis 1 of the envs' states and episode returns (everything
        else replicated)."""
        if self.axis == "seeds":
            return jax.tree.map(lambda _: self.seeds, template)
        shardings = jax.tree.map(lambda _: self.replicated, template)
        envs = self.spec(1)
        return shardings.replace(
            env=shardings.env.replace(env=jax.tree.map(lambda _: envs, template.env.env)),
            episode_return=envs)
