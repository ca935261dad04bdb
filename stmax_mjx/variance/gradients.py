"""The measurement of `stmax_mjx.variance`: the per-batch policy gradient (`pg_loss`, by parameter
group), its compiled and vmapped form (`Measurement`), the parameters it starts from (`Source`,
`params_for`), the batches' keys and one configuration's measurement (`measure_config`)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from stmax_mjx import config as config_mod
from stmax_mjx.config import Config
from stmax_mjx.normalize import RunningStats
from stmax_mjx.ppo import PPO, TrainState, gae
from stmax_mjx.variance.statistics import FIGURES, bootstrap_indices, gram, stats_from_gram

GROUPS = ("proposal", "leaf", "log_beta", "all")

# Keys of the measurement's batches: seed s of a run (train.seed + s) uses seed + s + this offset,
# apart from training's and evaluation's streams.
VARIANCE_SEED_OFFSET = 2_000_003
# Bootstrap replicates of an interval (`stmax variance --bootstrap`, and along training).
DEFAULT_BOOTSTRAP = 1000


def pg_loss(policy: Any, params: dict[str, Any], obs: jax.Array, record: Any, advantage: jax.Array
            ) -> jax.Array:
    """``-mean(log pi * A)``: the policy loss whose gradient is PPO's at ratio 1, without value
    loss, entropy or bonus (a log-probability of parts is their sum)."""
    logp = policy.terms(params, obs, record).log_prob
    if logp.ndim == 2:
        logp = jnp.sum(logp, axis=-1)
    return -jnp.mean(logp * jax.lax.stop_gradient(advantage))


def groups_of(cfg: Config) -> tuple[str, ...]:
    """The parameter groups with a policy gradient under ``cfg`` (plus ``all``)."""
    out = ["proposal"]
    if cfg.tree.depth > 0:
        if cfg.tree.leaf in ("learned", "value_pg"):
            out.append("leaf")
        if cfg.tree.learn_beta:
            out.append("log_beta")
    return (*out, "all")


def _group_params(params: dict[str, Any], group: str, cfg: Config) -> Any:
    if group == "proposal":
        return params["actor"]
    if group == "leaf":
        return params["leaf"] if cfg.tree.leaf == "learned" else params["critic"]
    if group == "log_beta":
        return params["log_beta"]
    raise KeyError(group)


class Measurement:
    """The compiled per-batch gradient of one configuration, vmapped over seeds (and over
    ``batches_per_call`` batches per call). ``ppo``: a `PPO` of ``cfg`` (default: built here; a
    test passes one with its own task and policy)."""

    def __init__(self, cfg: Config, ppo: PPO | None = None, warmup: int = 0, batches_per_call: int = 1):
        self.cfg = cfg
        self.ppo = ppo if ppo is not None else PPO(cfg)
        self.policy = self.ppo.policy
        self.groups = groups_of(cfg)
        self.warmup = int(warmup)
        self.per_call = int(batches_per_call)
        one = jax.vmap(self._one, in_axes=(None, None, 0))  # batches of one seed
        self.fn = jax.jit(jax.vmap(one))  # seeds
        self.compile_s: float | None = None

    def _warm(self, params, stats, env, key):
        pol, n = self.policy, self.cfg.env.num_envs
        k_len, k_steps = jax.random.split(key)
        length = jax.random.randint(k_len, (n,), 0, self.warmup + 1)

        def body(env, xs):
            t, k = xs
            action, _, _ = pol.sample_proposal(params, pol.normalize(stats, env.env.obs), k)
            nxt, _ = self.ppo.env.step(env, action)
            active = t < length

            def pick(new, old):
                return jnp.where(active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old)

            return nxt.replace(env=jax.tree.map(pick, nxt.env, env.env)), None

        env, _ = jax.lax.scan(body, env, (jnp.arange(self.warmup), jax.random.split(k_steps, self.warmup)))
        return env

    def visited_stats(self, params: Any, stats: Any, keys: jax.Array, steps: int) -> Any:
        """Per seed (``keys``: one each), the normaliser statistics of the states that the proposal
        (acting with ``stats``) visits in ``steps`` steps from reset, over every env, the reset
        states included: the statistics of the states a batch is measured on (warm-up and the
        batch's T steps), in place of those of reset states alone at initial parameters."""
        pol = self.policy

        def one(p, s, key):
            k_env, k_steps = jax.random.split(key)
            env = self.ppo.env.reset(k_env, stagger=self.cfg.env.stagger)
            acc = RunningStats.create(env.env.obs.shape[-1]).update(env.env.obs)

            def body(carry, k):
                env, acc = carry
                action, _, _ = pol.sample_proposal(p, pol.normalize(s, env.env.obs), k)
                nxt, _ = self.ppo.env.step(env, action)
                return (nxt, acc.update(nxt.env.obs)), None

            (_, acc), _ = jax.lax.scan(body, (env, acc), jax.random.split(k_steps, steps))
            return acc

        return jax.jit(jax.vmap(one))(params, stats, keys)

    def _one(self, params, stats, key) -> dict[str, jax.Array]:
        """One batch: its gradient per group (flat vectors) and the batch's reward statistics."""
        cfg, ppo = self.cfg, self.ppo
        k_env, k_warm, k_roll = jax.random.split(key, 3)
        env = ppo.env.reset(k_env, stagger=cfg.env.stagger)
        if self.warmup:
            env = self._warm(params, stats, env, k_warm)
        ts = TrainState(params=params, opt_state=(), obs_stats=stats, env=env,
                        episode_return=jnp.zeros(cfg.env.num_envs, jnp.float32), key=k_roll,
                        iteration=jnp.zeros((), jnp.int32))
        _, batch, _ = ppo.collect(ts)
        p = cfg.ppo
        adv, _ = gae(batch.reward, batch.value, batch.next_value, batch.terminated, batch.done,
                     p.gamma, p.gae_lambda)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]),
                            {"obs": batch.obs, "record": batch.record, "adv": adv})
        grads = jax.grad(lambda q: pg_loss(self.policy, q, flat["obs"], flat["record"], flat["adv"]))(params)
        out = {g: ravel_pytree(_group_params(grads, g, cfg))[0] for g in self.groups if g != "all"}
        out["all"] = jnp.concatenate([out[g] for g in self.groups if g != "all"])
        out["_reward_mean"] = jnp.mean(batch.reward)
        out["_advantage_std"] = jnp.std(adv)
        return out

    def gradients(self, params: Any, stats: Any, keys: jax.Array,
                  progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
        """``{group: (S, N, P) gradients, "_reward_mean": (S, N), ...}`` of the batches of ``keys``
        (S, N); N is cut into calls of ``batches_per_call`` (the last padded). ``progress(n)`` is
        called after each call with the batches it did."""
        s, n = keys.shape[:2]
        k = max(1, min(self.per_call, n))
        chunks: list[dict[str, np.ndarray]] = []
        for start in range(0, n, k):
            part = keys[:, start:start + k]
            if part.shape[1] < k:  # pad the last call to the compiled width
                part = jnp.concatenate([part, part[:, -1:].repeat(k - part.shape[1], axis=1)], axis=1)
            if self.compile_s is None:
                t0 = time.perf_counter()
                compiled = self.fn.lower(params, stats, part).compile()
                self.compile_s = time.perf_counter() - t0
                self.fn = compiled
            out = jax.device_get(self.fn(params, stats, part))
            take = min(k, n - start)
            chunks.append({g: np.asarray(v)[:, :take] for g, v in out.items()})
            if progress is not None:
                progress(take)
        return {g: np.concatenate([c[g] for c in chunks], axis=1) for g in chunks[0]}


@dataclasses.dataclass
class Source:
    """The parameters a measurement starts from, all seeds stacked (leading axis S).

    Attributes:
      cfg: the config the parameters were made under (the run's, or the task's at init).
      params, obs_stats: the training state's parameters and observation normaliser.
      describe: where they came from (for the JSON): run dir, checkpoint iterations per seed, ...
    """

    cfg: Config
    params: dict[str, Any]
    obs_stats: Any
    describe: dict[str, Any]


def params_for(cfg: Config, src: Source) -> dict[str, Any]:
    """The source's parameters as the policy of ``cfg`` reads them (see the module docstring)."""
    p = {"actor": src.params["actor"], "critic": src.params["critic"]}
    if cfg.tree.depth > 0:
        s = jax.tree.leaves(src.params["actor"])[0].shape[0]
        if cfg.tree.learn_beta and "log_beta" in src.params:
            p["log_beta"] = src.params["log_beta"]
        else:
            p["log_beta"] = jnp.full((s,), math.log(cfg.tree.beta_init), jnp.float32)
        if cfg.tree.leaf == "learned":
            p["leaf"] = src.params["leaf"]
    return p


def batch_keys(cfg: Config, batches: int, salt: int = 0) -> jax.Array:
    """(S, N) keys of the batches: seed s of the run, batch i; ``salt`` gives another stream."""
    base = jax.vmap(jax.random.key)(cfg.train.seed + VARIANCE_SEED_OFFSET + jnp.arange(cfg.train.num_seeds))
    base = jax.vmap(jax.random.fold_in, in_axes=(0, None))(base, salt)
    return jax.vmap(lambda k: jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(batches)))(base)


NORMALISERS = ("auto", "visited", "source")  # `stmax variance --normaliser`
_VISITED_SALT = 7_919  # the key stream of the normaliser's pass, apart from every batch's


def with_visited_stats(cfg: Config, src: Source, steps: int) -> Source:
    """``src`` with, per seed, the normaliser statistics of the states its proposal visits in
    ``steps`` steps from reset under ``cfg`` (`Measurement.visited_stats`; its own keys, apart from
    the batches')."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, _VISITED_SALT))(batch_keys(cfg, 1)[:, 0])
    stats = Measurement(cfg).visited_stats(params_for(cfg, src), src.obs_stats, keys, steps)
    return dataclasses.replace(src, obs_stats=stats)


def measure_config(cfg: Config, src: Source, batches: int, *, warmup: int = 0,
                   batches_per_call: int = 1, bootstrap: int = DEFAULT_BOOTSTRAP,
                   progress: Callable[[int], None] | None = None,
                   measurement: Measurement | None = None, salt: int = 0) -> dict[str, Any]:
    """Measure one configuration: its figures per group and the Gram matrices (JSON-ready)."""
    m = measurement or Measurement(cfg, warmup=warmup, batches_per_call=batches_per_call)
    t0 = time.perf_counter()
    g = m.gradients(params_for(cfg, src), src.obs_stats, batch_keys(cfg, batches, salt), progress)
    seconds = time.perf_counter() - t0
    s = cfg.train.num_seeds
    idx = bootstrap_indices(s, batches, bootstrap)
    out: dict[str, Any] = {"depth": cfg.tree.depth, "tree": config_mod.to_dict(cfg.tree) if cfg.tree.depth
                           else {"depth": 0}, "seconds": seconds, "compile_s": m.compile_s,
                           "transitions_per_batch": cfg.batch_size,
                           "reward_mean": float(np.mean(g["_reward_mean"])),
                           "advantage_std": float(np.mean(g["_advantage_std"])),
                           "groups": {}, "gram": {}}
    for group in m.groups:
        K = gram(g[group])
        st = stats_from_gram(K, idx)
        st["params"] = int(g[group].shape[-1])
        out["groups"][group] = st
        if group != "all" or len(m.groups) > 2:  # "all" of one group is that group
            out["gram"][group] = [[float(f"{x:.9g}") for x in row] for row in K.reshape(-1, K.shape[-1])]
            out["gram_shape"] = list(K.shape)
    return out


__all__ = ["DEFAULT_BOOTSTRAP", "FIGURES", "GROUPS", "NORMALISERS", "VARIANCE_SEED_OFFSET",
           "Measurement", "Source", "batch_keys", "groups_of", "measure_config", "params_for",
           "pg_loss", "with_visited_stats"]
