"""PPO on a batched MJX task: one training iteration as a pure, jittable function of `TrainState`.

An iteration collects ``T = ppo.num_steps`` steps over ``E = env.num_envs`` envs with ``lax.scan``,
computes GAE (bootstrapping from the value of the final observation on truncation, not on
termination), and runs ``ppo.num_epochs`` epochs of ``ppo.num_minibatches`` shuffled minibatches of

    L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)] + c_v E[(V - V_target)^2] / 2 - c_e E[H]

with global-norm gradient clipping and Adam. ``jax.vmap(ppo.iteration)`` trains many seeds at once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import tasks
from stmax_mjx import policies
from stmax_mjx.config import Config, PPOConfig
from stmax_mjx.normalize import RunningStats
from stmax_mjx.policies import BasePolicy
from tasks.batched import BatchedEnv, BatchState


@struct.dataclass
class TrainState:
    """Everything that changes during training (one seed; vmapped states have a leading axis).

    Attributes:
      params: ``{"actor": ..., "critic": ...}`` Flax parameters.
      opt_state: optax state of the Adam optimiser.
      obs_stats: observation normaliser.
      env: batched env state (E envs and the reset pool).
      episode_return: (E,) return of each env's current episode so far (unscaled reward).
      key: PRNG key.
      iteration: () int32 completed iterations.
    """

    params: dict[str, Any]
    opt_state: Any
    obs_stats: RunningStats
    env: BatchState
    episode_return: jax.Array
    key: jax.Array
    iteration: jax.Array


@struct.dataclass
class Transition:
    """One rollout, leaves (T, E, ...).

    Attributes:
      obs: (T, E, D) normalised observation the action was chosen at.
      raw_obs: (T, E, D) the same, unnormalised (to update the normaliser).
      record: the policy's record of each decision (`policies.Act.record`), read by its ``terms``.
      log_prob: (T, E) or (T, E, P) log-probability of each decision under the acting policy.
      value: (T, E) critic at ``obs``.
      next_value: (T, E) critic at the observation the step reached (the final one if it ended).
      reward: (T, E) scaled reward.
      terminated: (T, E) episode ended by the task (no bootstrap).
      done: (T, E) episode ended (terminated or truncated).
    """

    obs: jax.Array
    raw_obs: jax.Array
    record: Any
    log_prob: jax.Array
    value: jax.Array
    next_value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over the time axis 0.

    ``delta_t = r_t + gamma (1 - terminated_t) V'_t - V_t`` with ``V'_t`` the value of the state the
    step reached, and ``A_t = delta_t + gamma lam (1 - done_t) A_{t+1}``.

    Returns:
      (advantages, value targets ``A + V``), each of ``reward``'s shape (T, ...).
    """
    not_term = 1.0 - terminated.astype(reward.dtype)
    not_done = 1.0 - done.astype(reward.dtype)
    delta = reward + gamma * not_term * next_value - value

    def body(adv_next: jax.Array, xs: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        d, nd = xs
        adv = d + gamma * lam * nd * adv_next
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(delta[0]), (delta, not_done), reverse=True)
    return adv, adv + value


def loss(policy: BasePolicy, params: dict[str, Any], mb: dict[str, Any], cfg: PPOConfig
         ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The clipped PPO loss of one minibatch and its metrics.

    ``mb``: ``obs`` (B, D) normalised, ``record`` (the policy's records), ``log_prob`` (B,) at
    acting time, ``advantage`` (B,), ``target`` (B,) value targets. The policy scores its records
    (`BasePolicy.terms`); the loss is
    ``pg_loss + vf_coef * v_loss - ent_coef * entropy - bonus`` (the bonus is the policy's own).
    A log-probability of P parts, (B, P), gives ``pg_loss`` as the sum of each part's clipped
    surrogate: its gradient at ratio 1 is the whole log-probability's score, while each ratio is
    kept within the clip range on its own (``ppo.ratio_clip: parts``); with ``ratio_clip: joint``
    the product of the parts' ratios, ``exp(sum of the log-ratio parts)``, is clipped as one ratio.
    ``approx_kl`` and ``clip_frac`` are of the whole ratio (the product of the parts') either way.
    """
    terms = policy.terms(params, mb["obs"], mb["record"])
    log_ratio = terms.log_prob - mb["log_prob"]
    ratio = jnp.exp(log_ratio)
    adv = mb["advantage"]
    if cfg.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    if log_ratio.ndim > 1 and cfg.ratio_clip == "joint":  # the parts' product as one ratio
        log_ratio = jnp.sum(log_ratio, axis=-1)
        ratio = jnp.exp(log_ratio)
    if log_ratio.ndim == 1:
        pg_loss = -jnp.mean(jnp.minimum(ratio * adv,
                                        jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
    else:  # parts of the log-probability, each ratio clipped on its own
        a = adv[:, None]
        pg_loss = -jnp.mean(jnp.sum(jnp.minimum(
            ratio * a, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * a), axis=-1))
        log_ratio = jnp.sum(log_ratio, axis=-1)
        ratio = jnp.exp(log_ratio)
    v_loss = 0.5 * jnp.mean((policy.value(params, mb["obs"]) - mb["target"]) ** 2)
    total = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * terms.entropy - terms.bonus
    return total, {
        **terms.metrics,
        "loss": total,
        "pg_loss": pg_loss,
        "v_loss": v_loss,
        "entropy": terms.entropy,
        "approx_kl": jnp.mean((ratio - 1) - log_ratio),
        "clip_frac": jnp.mean(jnp.abs(ratio - 1) > cfg.clip_eps),
    }


def episode_returns(policy_step: Callable, env_step: Callable, state: Any, keys: jax.Array,
                    collect: Callable | None = None) -> tuple[jax.Array, jax.Array, Any]:
    """Roll one batch of episodes (or one episode) forward for ``len(keys)`` steps.

    ``policy_step(state, key) -> (action, extras)``, ``env_step(state, action) -> state``; rewards
    count while the episode is alive (until the first ``done``). ``collect(state, action, next,
    extras, reward)`` gives per-step outputs. Returns (returns, alive at each step (T, ...),
    collected (T, ...) or None).
    """

    def body(carry, k):
        state, ret, alive = carry
        action, extras = policy_step(state, k)
        nxt = env_step(state, action)
        reward = jnp.where(alive, nxt.reward, 0.0)
        out = collect(state, action, nxt, extras, reward) if collect is not None else None
        return (nxt, ret + reward, alive & ~nxt.done), (alive, out)

    batch = state.reward.shape
    carry0 = (state, jnp.zeros(batch, jnp.float32), jnp.ones(batch, bool))
    (_, ret, _), (alive, out) = jax.lax.scan(body, carry0, keys)
    return ret, alive, out


class PPO:
    """Static parts of training (config, task, policy, optimiser); the methods are pure
    functions of their arguments (``self`` is never mutated), so they jit and vmap.

    ``policy``: the policy to train (default: `policies.make` of the config)."""

    def __init__(self, cfg: Config, task: tasks.Task | None = None, policy: BasePolicy | None = None):
        self.cfg = cfg
        self.task = task if task is not None else tasks.load(cfg.task)
        self.env = BatchedEnv(self.task, cfg.env.num_envs, cfg.env.reset_pool or None)
        self.policy = policy if policy is not None else policies.make(cfg, self.task)
        p = cfg.ppo
        self.optimizer = optax.chain(optax.clip_by_global_norm(p.max_grad_norm),
                                     optax.adam(p.learning_rate, eps=1e-5))
        # ``shard_envs(tree, axis)``: the same tree with that axis of its per-env leaves split over
        # devices (`stmax_mjx.sharding.Sharder.constrain`); None on one device.
        self.shard_envs: Callable[[Any, int], Any] | None = None

    def _envs(self, tree: Any, axis: int = 0) -> Any:
        return tree if self.shard_envs is None else self.shard_envs(tree, axis)

    def init(self, key: jax.Array) -> TrainState:
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        params = self.policy.init(k_actor, k_critic)
        env = self.env.reset(k_env, stagger=self.cfg.env.stagger)
        stats = RunningStats.create(self.task.obs_size)
        if self.cfg.ppo.normalize_obs:
            stats = stats.update(env.env.obs)
        return TrainState(
            params=params,
            opt_state=self.optimizer.init(params),
            obs_stats=stats,
            env=env,
            episode_return=jnp.zeros(self.cfg.env.num_envs, jnp.float32),
            key=k_next,
            iteration=jnp.zeros((), jnp.int32),
        )

    # -- one iteration ------------------------------------------------------------------------

    def collect(self, ts: TrainState) -> tuple[TrainState, Transition, dict[str, jax.Array]]:
        """Roll out ``T`` steps of every env with the current policy."""
        key, k_roll = jax.random.split(ts.key)
        pol = self.policy

        def body(carry, k):
            env, ep_ret, ret_sum, ret_cnt, nonfinite = carry
            obs_raw = env.env.obs
            obs = pol.normalize(ts.obs_stats, obs_raw)
            act = pol.act(ts.params, ts.obs_stats, obs_raw, env.env, k)
            value = pol.value(ts.params, obs)
            if act.next_state is None:
                env, info = self.env.step(env, act.action)
            else:  # the policy has stepped the executed action already
                env, info = self.env.advance(env, act.next_state)
            env = env.replace(env=self._envs(env.env))
            next_value = pol.value(ts.params, pol.normalize(ts.obs_stats, info.obs))
            done = info.terminated | info.truncated
            ep_ret = ep_ret + info.reward
            ret_sum = ret_sum + jnp.sum(jnp.where(done, ep_ret, 0.0))
            ret_cnt = ret_cnt + jnp.sum(done)
            ep_ret = jnp.where(done, 0.0, ep_ret)
            tr = self._envs(Transition(obs, obs_raw, act.record, act.log_prob, value, next_value,
                                       info.reward * self.cfg.ppo.reward_scaling, info.terminated,
                                       done))
            return (env, ep_ret, ret_sum, ret_cnt, nonfinite + info.nonfinite_count), tr

        zero = jnp.zeros((), jnp.float32)
        carry0 = (ts.env, ts.episode_return, zero, jnp.zeros((), jnp.int32),
                  jnp.zeros((), jnp.int32))
        keys = jax.random.split(k_roll, self.cfg.ppo.num_steps)
        (env, ep_ret, ret_sum, ret_cnt, nonfinite), batch = jax.lax.scan(body, carry0, keys)
        metrics = {
            "train_return": jnp.where(ret_cnt > 0, ret_sum / jnp.maximum(ret_cnt, 1), jnp.nan),
            "train_episodes": ret_cnt,
            "nonfinite_resets": nonfinite,
            "reward_mean": jnp.mean(batch.reward) / self.cfg.ppo.reward_scaling,
        }
        return ts.replace(env=env, episode_return=ep_ret, key=key), batch, metrics

    def loss(self, params: dict[str, Any], mb: dict[str, Any]) -> tuple[jax.Array, dict]:
        """`loss` of this PPO's policy and config."""
        return loss(self.policy, params, mb, self.cfg.ppo)

    def update(self, ts: TrainState, batch: Transition) -> tuple[TrainState, dict]:
        """GAE, then epochs x shuffled minibatches of the PPO loss."""
        p = self.cfg.ppo
        adv, target = gae(batch.reward, batch.value, batch.next_value, batch.terminated,
                          batch.done, p.gamma, p.gae_lambda)
        flat = {"obs": batch.obs, "log_prob": batch.log_prob, "advantage": adv, "target": target,
                "record": batch.record}
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), flat)
        grad_fn = jax.grad(self.loss, has_aux=True)

        def minibatch(carry, mb):
            params, opt_state = carry
            grads, metrics = grad_fn(params, mb)
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            metrics["grad_norm"] = optax.tree_utils.tree_norm(grads)
            return (optax.apply_updates(params, updates), opt_state), metrics

        def epoch(carry, k):
            perm = jax.random.permutation(k, self.cfg.batch_size)
            shuffled = self._envs(jax.tree.map(
                lambda x: x[perm].reshape((p.num_minibatches, -1) + x.shape[1:]), flat), 1)
            return jax.lax.scan(minibatch, carry, shuffled)

        key, k_epochs = jax.random.split(ts.key)
        (params, opt_state), metrics = jax.lax.scan(
            epoch, (ts.params, ts.opt_state), jax.random.split(k_epochs, p.num_epochs))
        stats = ts.obs_stats.update(batch.raw_obs) if p.normalize_obs else ts.obs_stats
        ts = ts.replace(params=params, opt_state=opt_state, obs_stats=stats, key=key,
                        iteration=ts.iteration + 1)
        return ts, jax.tree.map(jnp.mean, metrics)

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        """One training iteration: collect, GAE, update. Pure; jit it, vmap it over seeds."""
        ts, batch, collect_metrics = self.collect(ts)
        ts, update_metrics = self.update(ts, batch)
        return ts, {**collect_metrics, **update_metrics}

    # -- evaluation ---------------------------------------------------------------------------

    def evaluate(self, ts: TrainState, key: jax.Array) -> dict[str, jax.Array]:
        """Returns of full episodes from fresh resets, ``{mode: (N,)}`` for the policy's
        ``train_eval_modes`` (``mean``: deterministic, ``sample``: stochastic, and for the tree
        ``proposal``: the proposal alone) with N = eval.num_envs, from the same starts, side by side
        in one scan of ``episode_length`` steps."""
        n, modes = self.cfg.eval.num_envs, self.policy.train_eval_modes
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(self.task.reset)(jax.random.split(k_reset, n))
        state = jax.tree.map(lambda x: jnp.concatenate([x] * len(modes)), state)  # same starts
        state = self._envs(state)
        which = jnp.arange(len(modes) * n) // n

        def act(state, k):
            return self.policy.act_eval(ts.params, ts.obs_stats, state.obs, state, k, which), {}

        keys = jax.random.split(k_act, self.task.episode_length)
        ret, _, _ = episode_returns(act, jax.vmap(self.task.step), state, keys)
        return {m: ret[i * n:(i + 1) * n] for i, m in enumerate(modes)}
