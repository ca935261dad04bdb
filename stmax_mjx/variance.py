"""Policy-gradient variance at fixed parameters (docs/variance.md).

At fixed parameters (a checkpoint of a run, or a task config's initial parameters) each
*configuration* (a tree depth, variant, behaviour, estimator, ...) draws N independent rollout
batches (fresh env states and keys; E envs x T steps each, as one training iteration collects) and
computes each batch's policy-gradient estimate, the gradient of the policy loss at ratio 1,

    L_pg = -mean_t(log pi(decision_t) * A_t)

with that batch's GAE advantages (raw: PPO's per-minibatch advantage normalisation is not applied;
no value loss, no entropy, no bonus). The gradient is split into parameter groups: ``proposal`` (the
actor phi), ``leaf`` (the leaf score theta where it has policy-gradient parameters: the learned leaf
head, or the critic with ``tree.leaf: value_pg``), ``log_beta`` (with ``tree.learn_beta``) and
``all`` (every group together). Per configuration and group, over the N batches g_1..g_N:

    variance              tr Cov(g), the unbiased sample covariance's trace
    mean_sq_norm          |mean_i g_i|^2, the squared norm of the mean gradient
    signal                mean_{i != j} g_i . g_j, an unbiased estimate of |E g|^2
                          (= mean_sq_norm - variance / N)
    normalized_variance   variance / signal: tr Cov(g) / |E g|^2, the inverse signal-to-noise ratio
                          (scale-free: unchanged when the gradient is multiplied by a constant)
    normalized_variance_plain   variance / mean_sq_norm (biased low by the noise in the mean: about
                          N when the noise dominates)
    cosine                mean_{i != j} cos(g_i, g_j) between independent batches' gradients

each with a percentile bootstrap 95% interval that resamples batches. The figures are written as
averages over pairs of distinct batches (``variance = mean_i |g_i|^2 - signal``), and a resample
pairs only distinct batches (a batch drawn twice is not paired with itself), so that a resample's
expected figure is the sample's own and the intervals are not shifted. Everything is
computed from each seed's Gram matrix ``G G^T`` of the N batch gradients, which the JSON keeps
(``gram``: rows of the (S, N, N) array of shape ``gram_shape``, 9 significant digits), so
figures and paired ratios between configurations (`ratio`) can be recomputed from it. Over seeds
(each seed its own parameters, vmapped), ``variance``, ``mean_sq_norm``, ``signal`` and ``cosine``
are averaged and ``normalized_variance`` is the ratio of the averages (each seed's own is under
``per_seed``); the bootstrap resamples each seed's batches apart.

A checkpoint of one depth is measured at another with its own proposal phi and critic: the
depth-d policy's proposal is the run's actor, its value leaf is the run's critic, and beta is the
run's (where it has one and ``tree.learn_beta`` is on) or ``tree.beta_init`` (``--set
tree.learn_beta=false tree.beta_init=B`` fixes it). A learned leaf needs a run that has one. The
measuring config is the run's (or the task's) with ``--set`` applied and ``tree.depth = d``; its
``tree.branching`` list is cut to d entries (a list [8, 2, 2, 2] measures 8, 8x2, 8x2x2, ...).

The batches of every configuration use the same keys (batch i of seed s: the same env resets and
warm-up), so configurations are compared on common random numbers. ``warmup`` W > 0 first rolls
each env a uniform random number of steps in [0, W] with the proposal (sampling), so that a batch
covers later parts of the episodes than its first T steps; the warm-up is the same at every depth.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from stmax_mjx import checkpoint as ckpt
from stmax_mjx import config as config_mod
from stmax_mjx.config import Config
from stmax_mjx.ppo import PPO, TrainState, gae
from stmax_mjx.train import RunError, load_run_config, read_metrics, seed_keys

MIN_BATCHES = 8
GROUPS = ("proposal", "leaf", "log_beta", "all")
FIGURES = ("variance", "mean_sq_norm", "signal", "normalized_variance", "normalized_variance_plain",
           "cosine")
# Keys of the measurement's batches: seed s of a run (train.seed + s) uses seed + s + this offset,
# apart from training's and evaluation's streams.
VARIANCE_SEED_OFFSET = 2_000_003
# Along training (``train.variance_every``): batches per record and bootstrap replicates.
TRAINING_BATCHES = 16
DEFAULT_BOOTSTRAP = 1000


class VarianceError(RunError):
    """A measurement cannot be made as asked (reported as a one-line error)."""


# -- the per-batch gradient ----------------------------------------------------------------------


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


# -- statistics from Gram matrices -----------------------------------------------------------------


def gram(g: np.ndarray) -> np.ndarray:
    """(S, N, N) Gram matrices of (S, N, P) gradients, in float64."""
    g = np.asarray(g, np.float64)
    return np.einsum("snp,smp->snm", g, g)


def bootstrap_indices(seeds: int, batches: int, replicates: int, seed: int = 0) -> np.ndarray:
    """(S, B, N) resampled batch indices (each seed apart); the same arrays for every configuration
    of a measurement, so that ratios between configurations are paired."""
    return np.random.default_rng(seed).integers(0, batches, size=(seeds, replicates, batches))


def counts(idx: np.ndarray, n: int) -> np.ndarray:
    """(S, R, N) times each batch is drawn in each replicate of ``idx`` (S, R, N)."""
    return (idx[..., None] == np.arange(n)).sum(-2).astype(np.float64)


def _figures(K: np.ndarray, w: np.ndarray) -> dict[str, np.ndarray]:
    """Figures of Gram matrices K (S, N, N) under batch weights w (S, R, N) (counts summing to N;
    all ones: the sample itself). Returns arrays (S, R)."""
    n = K.shape[-1]
    d = np.einsum("snn->sn", K)
    q = np.einsum("srn,snm,srm->sr", w, K, w)
    w2 = w * w
    sw2 = w2.sum(-1)
    pairs = np.maximum(n * n - sw2, 1e-12)  # weight of pairs of distinct batches
    norm = np.sqrt(np.maximum(d, 0.0))
    denom = norm[:, :, None] * norm[:, None, :]
    C = np.where(denom > 0, K / np.where(denom > 0, denom, 1.0), 0.0)
    cd = np.einsum("snn->sn", C)
    qc = np.einsum("srn,snm,srm->sr", w, C, w)
    mean_sq = q / n**2
    signal = (q - np.einsum("srn,sn->sr", w2, d)) / pairs
    # tr Cov = mean_i |g_i|^2 - mean_{i != j} g_i . g_j (the unbiased covariance's trace when all
    # weights are 1); in this form a resample's expectation is the sample's own figure
    variance = np.einsum("srn,sn->sr", w, d) / n - signal
    cosine = (qc - np.einsum("srn,sn->sr", w2, cd)) / pairs
    return {"variance": variance, "mean_sq_norm": mean_sq, "signal": signal, "cosine": cosine}


def _aggregate(f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Over seeds (axis 0): means, and normalised variance as the ratio of the means."""
    out = {k: f[k].mean(0) for k in ("variance", "mean_sq_norm", "signal", "cosine")}
    with np.errstate(divide="ignore", invalid="ignore"):
        out["normalized_variance"] = np.where(out["signal"] > 0, out["variance"] / out["signal"], np.inf)
        out["normalized_variance_plain"] = out["variance"] / out["mean_sq_norm"]
    return out


def _per_seed_ratios(f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"normalized_variance": np.where(f["signal"] > 0, f["variance"] / f["signal"], np.inf),
                "normalized_variance_plain": f["variance"] / f["mean_sq_norm"]}


def _interval(x: np.ndarray, level: float = 0.95) -> list[float]:
    """Percentile interval; an infinite replicate (a ratio whose resampled signal is <= 0) counts as
    larger than every finite one, and an end among them is inf (None in the JSON: unbounded)."""
    big = np.finfo(np.float64).max
    x = np.where(np.isnan(x), big, np.clip(x, -big, big))
    lo, hi = np.quantile(x, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return [float(v) if abs(v) < big else float("inf") for v in (lo, hi)]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def stats_from_gram(K: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    """Every figure of one group: point estimates over seeds, 95% intervals from the bootstrap
    indices ``idx`` (S, R, N), and each seed's own point estimates (``per_seed``)."""
    s, n, _ = K.shape
    point = _figures(K, np.ones((s, 1, n)))
    w = counts(idx, n)
    boot = _aggregate(_figures(K, w))
    agg = _aggregate(point)
    out: dict[str, Any] = {"params": None, "seeds": s, "batches": n}
    for name in FIGURES:
        out[name] = _finite(agg[name][0])
        out[f"{name}_ci"] = [_finite(v) for v in _interval(boot[name])]
    per = {k: point[k][:, 0] for k in ("variance", "mean_sq_norm", "signal", "cosine")}
    per.update({k: v[:, 0] for k, v in _per_seed_ratios(point).items()})
    out["per_seed"] = {k: [_finite(x) for x in v] for k, v in per.items()}
    return out


def _div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ok = np.isfinite(a) & np.isfinite(b) & (b > 0)
    return np.where(ok, a / np.where(ok, b, 1.0), np.nan)


def ratio(K_num: np.ndarray, K_den: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    """Ratios of the seed-aggregated figures of two configurations measured with the same seeds
    and bootstrap indices (e.g. depth d over depth 0), with paired bootstrap 95% intervals."""
    s, n, _ = K_num.shape
    w = counts(idx, n)
    one = np.ones((s, 1, n))
    out: dict[str, Any] = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        pa, pb = _aggregate(_figures(K_num, one)), _aggregate(_figures(K_den, one))
        ba, bb = _aggregate(_figures(K_num, w)), _aggregate(_figures(K_den, w))
        for name in ("variance", "mean_sq_norm", "normalized_variance"):
            # a ratio of an unbounded figure (signal <= 0) is undefined: None, an end of inf
            out[name] = _finite(_div(pa[name], pb[name])[0])
            out[f"{name}_ci"] = [_finite(v) for v in _interval(_div(ba[name], bb[name]))]
    return out


# -- what to measure: configurations and parameters -------------------------------------------------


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


def depth_config(base: Config, depth: int) -> Config:
    """``base`` at ``tree.depth = depth``, its branching list cut to ``depth`` entries."""
    if depth < 0:
        raise VarianceError(f"--depths: a depth must be >= 0, got {depth}")
    data = config_mod.to_dict(base)
    data["tree"]["depth"] = depth
    if depth > 0:
        data["tree"]["branching"] = list(base.tree.branching)[:depth]
    try:
        return config_mod.from_dict(data)
    except config_mod.ConfigError as e:
        raise VarianceError(f"depth {depth}: the config cannot build this tree: {e}") from None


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


def check_compatible(cfg: Config, src: Source, label: str) -> None:
    """The measuring config can read the source's parameters (shapes only; nothing compiles)."""
    if cfg.task != src.cfg.task:
        raise VarianceError(f"{label}: the parameters are of task {src.cfg.task!r}, the measuring "
                            f"config of task {cfg.task!r}")
    if cfg.tree.depth > 0 and cfg.tree.leaf == "learned" and "leaf" not in src.params:
        raise VarianceError(f"{label}: tree.leaf=learned needs a run trained with a learned leaf "
                            "(this one has none); measure with tree.leaf=value or value_pg")
    if cfg.ppo.normalize_obs != src.cfg.ppo.normalize_obs:
        raise VarianceError(f"{label}: ppo.normalize_obs differs from the parameters' config")
    import tasks
    from stmax_mjx import policies

    policy = policies.make(cfg, tasks.load(cfg.task))
    k = jax.random.key(0)
    want = jax.eval_shape(policy.init, k, k)
    have = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), params_for(cfg, src))
    if jax.tree.structure(want) != jax.tree.structure(have) or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(have), strict=True)):
        raise VarianceError(f"{label}: the parameters' networks differ from the measuring config's "
                            "(network.* overridden with --set?)")


def at_return_checkpoints(run_dir: pathlib.Path, cfg: Config, fraction: float) -> list[dict[str, Any]]:
    """Per seed, the first checkpoint whose evaluation return (deterministic) reached ``fraction``
    of the seed's final return (its last evaluation). Checkpoints count only at iterations with an
    evaluation. Returns ``[{"iteration", "return", "final_return", "path"}]`` per seed."""
    if not 0 < fraction <= 1:
        raise VarianceError(f"--at-return {fraction}: expected a fraction in (0, 1]")
    evals = sorted((r for r in read_metrics(run_dir) if r["kind"] == "eval" and r["mode"] == "mean"),
                   key=lambda r: r["iteration"])
    if not evals:
        raise VarianceError(f"--at-return: {run_dir} has no evaluations in metrics.jsonl")
    paths = {int(ckpt._NAME.match(p.name).group(1)): p
             for p in ckpt.list_checkpoints(run_dir / "checkpoints")}
    with_ckpt = [r for r in evals if r["iteration"] in paths]
    if not with_ckpt:
        raise VarianceError(f"--at-return: no checkpoint of {run_dir} is at an evaluated iteration "
                            "(train with train.checkpoint_every = eval.every and a large "
                            "train.keep_checkpoints)")
    out = []
    for s in range(cfg.train.num_seeds):
        final = evals[-1]["per_seed_mean"][s]
        target = fraction * final
        hit = next((r for r in with_ckpt if r["per_seed_mean"][s] >= target), None)
        if hit is None:
            raise VarianceError(f"--at-return {fraction}: seed {s} reaches {target:.1f} only after "
                                "its last kept checkpoint (raise train.keep_checkpoints)")
        out.append({"iteration": hit["iteration"], "return": hit["per_seed_mean"][s],
                    "final_return": final, "path": paths[hit["iteration"]]})
    return out


def resolve_run(run_dir: pathlib.Path | str, checkpoint: int | None = None,
                at_return: float | None = None) -> tuple[Config, list[pathlib.Path], dict[str, Any]]:
    """The run's config, the checkpoint file of each seed and a description; checks the
    checkpoints' task (reads only their metadata)."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise VarianceError(f"run directory {run_dir} does not exist")
    cfg = load_run_config(run_dir)
    n = cfg.train.num_seeds
    desc: dict[str, Any] = {"run_dir": str(run_dir)}
    if at_return is not None:
        if checkpoint is not None:
            raise VarianceError("give --checkpoint ITER or --at-return FRACTION, not both")
        picks = at_return_checkpoints(run_dir, cfg, at_return)
        paths = [p["path"] for p in picks]
        desc.update(at_return=at_return, iterations=[p["iteration"] for p in picks],
                    returns=[p["return"] for p in picks], final_returns=[p["final_return"] for p in picks])
    else:
        path = ckpt.find(run_dir / "checkpoints", checkpoint)
        paths = [path] * n
        desc["iterations"] = [int(ckpt.read_meta(path)["iteration"])] * n
    for path in sorted(set(paths)):
        task = ckpt.read_meta(path).get("task")
        if task != cfg.task:
            raise VarianceError(f"checkpoint {path} is of task {task!r}, but the run {run_dir} is of "
                                f"task {cfg.task!r}")
    return cfg, paths, desc


def load_source(cfg: Config, paths: Sequence[pathlib.Path], desc: dict[str, Any]) -> Source:
    """Seed s's parameters from ``paths[s]`` (checkpoints of one run)."""
    from stmax_mjx import train

    template = train.template(cfg)
    loaded = {p: ckpt.load(p, template, expect={"task": cfg.task, "num_seeds": cfg.train.num_seeds})[0]
              for p in sorted(set(paths))}

    def pick(attr):
        return jax.tree.map(lambda *xs: jnp.stack(xs),
                            *[jax.tree.map(lambda x, s=s: x[s], getattr(loaded[p], attr))
                              for s, p in enumerate(paths)])

    return Source(cfg, pick("params"), pick("obs_stats"), desc)


def initial_source(cfg: Config) -> Source:
    """A task config's initial parameters (`PPO.init` of its seeds)."""
    ts = jax.jit(jax.vmap(PPO(cfg).init))(seed_keys(cfg))
    return Source(cfg, ts.params, ts.obs_stats, {"initial": True})


def batch_keys(cfg: Config, batches: int, salt: int = 0) -> jax.Array:
    """(S, N) keys of the batches: seed s of the run, batch i; ``salt`` gives another stream."""
    base = jax.vmap(jax.random.key)(cfg.train.seed + VARIANCE_SEED_OFFSET + jnp.arange(cfg.train.num_seeds))
    base = jax.vmap(jax.random.fold_in, in_axes=(0, None))(base, salt)
    return jax.vmap(lambda k: jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(batches)))(base)


@dataclasses.dataclass
class Plan:
    """A validated measurement: the base config, the configurations and where parameters come from."""

    base: Config
    configs: list[tuple[str, Config]]
    load: Callable[[], Source]
    describe: dict[str, Any]


def plan(*, run_dir: str | None = None, task: str | None = None, checkpoint: int | None = None,
         at_return: float | None = None, depths: Sequence[int] | None = None,
         overrides: Sequence[str] = (), preset: str | None = None, batches: int = 32) -> Plan:
    """Check everything about a measurement that can be checked before anything compiles."""
    if batches < MIN_BATCHES:
        raise VarianceError(f"--batches {batches}: at least {MIN_BATCHES} batches are needed for an "
                            "interval")
    if (run_dir is None) == (task is None):
        raise VarianceError("give a RUN_DIR or --task TASK (one of them)")
    if run_dir is not None:
        run_cfg, paths, desc = resolve_run(run_dir, checkpoint, at_return)
        data = config_mod.to_dict(run_cfg)
        if overrides:
            data = config_mod.merge(data, config_mod.parse_set(list(overrides)))
        base = config_mod.from_dict(data)
        if base.task != run_cfg.task:
            raise VarianceError(f"the checkpoint is of task {run_cfg.task!r}, not {base.task!r} "
                                "(--set task=...)")
        if base.train.num_seeds != run_cfg.train.num_seeds:
            raise VarianceError("train.num_seeds is the run's: each seed is measured at its own "
                                "parameters")
        src_cfg = run_cfg

        def load() -> Source:
            return load_source(run_cfg, paths, desc)
    else:
        if checkpoint is not None or at_return is not None:
            raise VarianceError("--checkpoint and --at-return need a RUN_DIR")
        base = config_mod.load(task, None, list(overrides), preset)
        desc = {"initial": True}
        deepest = max(depths or [base.tree.depth])
        src_cfg = depth_config(base, deepest) if deepest > 0 else depth_config(base, 0)

        def load() -> Source:
            return initial_source(src_cfg)
    depths = list(depths) if depths else [base.tree.depth]
    if len(set(depths)) != len(depths):
        raise VarianceError(f"--depths {depths}: a depth is repeated")
    configs = [(f"depth={d}", depth_config(base, d)) for d in depths]
    # shapes of the source's parameters, without loading or computing them
    tmpl = jax.eval_shape(jax.vmap(PPO(src_cfg).init), seed_keys(src_cfg))
    shape_src = Source(src_cfg, tmpl.params, tmpl.obs_stats, desc)
    for name, cfg in configs:
        check_compatible(cfg, shape_src, name)
    return Plan(base, configs, load, desc)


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


def load_gram(result: dict[str, Any], group: str) -> np.ndarray:
    """The (S, N, N) Gram matrices of one group of a configuration's JSON result."""
    K = np.asarray(result["gram"][group], np.float64)
    return K.reshape(result["gram_shape"]) if "gram_shape" in result else K


def add_ratios(results: list[dict[str, Any]], gamma: float, bootstrap: int) -> None:
    """Beside each configuration of depth d > 0: ratios of its figures to the depth-0 one's (same
    seeds and batches), for the groups they share, and the paper's gamma^(2d)."""
    base = next((r for r in results if r["depth"] == 0), None)
    if base is None:
        return
    for r in results:
        r["gamma_2d"] = gamma ** (2 * r["depth"])
        if r is base:
            continue
        r["ratio_to_depth0"] = {}
        for group in ("proposal",):
            Kn, Kd = load_gram(r, group), load_gram(base, group)
            idx = bootstrap_indices(Kn.shape[0], Kn.shape[1], bootstrap)
            r["ratio_to_depth0"][group] = ratio(Kn, Kd, idx)


def run_plan(p: Plan, batches: int, *, warmup: int = 0, batches_per_call: int = 1,
             bootstrap: int = DEFAULT_BOOTSTRAP, progress: bool = True, command: str = ""
             ) -> dict[str, Any]:
    """Measure every configuration of ``p``; the JSON document of `stmax variance`."""
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=batches * len(p.configs), desc=f"variance {p.base.task}", unit="batch",
                   file=sys.stderr, dynamic_ncols=True)
    src = p.load()
    results = []
    for name, cfg in p.configs:
        if bar is not None:
            bar.set_postfix_str(name)
        r = measure_config(cfg, src, batches, warmup=warmup, batches_per_call=batches_per_call,
                           bootstrap=bootstrap, progress=bar.update if bar is not None else None)
        results.append({"name": name, **r})
    if bar is not None:
        bar.close()
    add_ratios(results, p.base.ppo.gamma, bootstrap)
    return {"kind": "stmax-variance", "task": p.base.task, "source": _jsonable(src.describe),
            "batches": batches, "bootstrap": bootstrap, "warmup": warmup,
            "seeds": p.base.train.num_seeds, "gamma": p.base.ppo.gamma,
            "num_envs": p.base.env.num_envs, "num_steps": p.base.ppo.num_steps,
            "device": jax.devices()[0].device_kind, "date": time.strftime("%Y-%m-%d"),
            "command": command, "configs": results}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, pathlib.Path):
        return str(x)
    return x


def _fmt(x: float | None) -> str:
    if x is None:
        return "inf"
    return f"{x:.3g}"


def _ci(v: dict[str, Any], name: str) -> str:
    lo, hi = v[f"{name}_ci"]
    return f"{_fmt(v[name])} [{_fmt(lo)}, {_fmt(hi)}]"


def format_table(doc: dict[str, Any]) -> str:
    """The stdout table of a measurement: one line per configuration and group."""
    head = (f"{'config':<10} {'group':<9} {'params':>6} {'variance [95%]':>28} {'|mean g|^2':>10} "
            f"{'normalised var [95%]':>28} {'cosine [95%]':>28} {'nvar/d0':>8} {'gamma^2d':>8}")
    lines = [f"{doc['task']}: {doc['seeds']} seed(s) x {doc['batches']} batches of "
             f"{doc['num_envs']} envs x {doc['num_steps']} steps; source {doc['source']}", head,
             "-" * len(head)]
    for r in doc["configs"]:
        for group, v in r["groups"].items():
            if group == "all" and len(r["groups"]) == 2:  # the same as the only other group
                continue
            rat = r.get("ratio_to_depth0", {}).get(group)
            nv = (_fmt(rat["normalized_variance"]) if rat["normalized_variance"] is not None
                  else "n/a") if rat else ""
            g2 = f"{r['gamma_2d']:.3f}" if rat else ""
            lines.append(f"{r['name']:<10} {group:<9} {v['params']:>6} {_ci(v, 'variance'):>28} "
                         f"{_fmt(v['mean_sq_norm']):>10} {_ci(v, 'normalized_variance'):>28} "
                         f"{_ci(v, 'cosine'):>28} {nv:>8} {g2:>8}")
    return "\n".join(lines)


# -- along training ----------------------------------------------------------------------------------

_TRAINING: dict[Config, Measurement] = {}


def training_record(cfg: Config, ts: TrainState, iteration: int, env_steps: int, elapsed: float
                    ) -> dict[str, Any]:
    """A ``{"kind": "variance"}`` metrics row of the run's own policy at its current parameters
    (all seeds): `TRAINING_BATCHES` batches, each group's figures (seed-aggregated, with 95%
    intervals as ``<figure>_ci``) under ``<group>/<figure>``."""
    from stmax_mjx.train import compile_key

    key = compile_key(cfg)
    if key not in _TRAINING:
        _TRAINING[key] = Measurement(cfg)
    m = _TRAINING[key]
    src = Source(cfg, ts.params, ts.obs_stats, {})
    r = measure_config(cfg, src, TRAINING_BATCHES, measurement=m, salt=iteration)
    row: dict[str, Any] = {"kind": "variance", "iteration": iteration, "env_steps": env_steps,
                           "time": elapsed, "batches": TRAINING_BATCHES, "seconds": r["seconds"]}
    for group, v in r["groups"].items():
        for name in FIGURES:
            row[f"{group}/{name}"] = v[name]
            row[f"{group}/{name}_ci"] = v[f"{name}_ci"]
    return row
