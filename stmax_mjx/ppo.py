"""PPO on a batched MJX task: one training iteration as a pure, jittable function of `TrainState`.

An iteration collects ``T = ppo.num_steps`` steps over ``E = env.num_envs`` envs with ``lax.scan``,
computes GAE (bootstrapping from the value of the final observation on truncation, not on
termination), and runs ``ppo.num_epochs`` epochs of ``ppo.num_minibatches`` shuffled minibatches of

    L = -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)] + c_v E[(V - V_target)^2] / 2 - c_e E[H]

with global-norm gradient clipping and Adam. ``jax.vmap(ppo.iteration)`` trains many seeds at once.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import tasks
from stmax_mjx import networks
from stmax_mjx.config import Config
from stmax_mjx.normalize import RunningStats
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
      u: (T, E, A) pre-squash action.
      log_prob: (T, E) log-probability of the executed action under the acting policy.
      value: (T, E) critic at ``obs``.
      next_value: (T, E) critic at the observation the step reached (the final one if it ended).
      reward: (T, E) scaled reward.
      terminated: (T, E) episode ended by the task (no bootstrap).
      done: (T, E) episode ended (terminated or truncated).
    """

    obs: jax.Array
    raw_obs: jax.Array
    u: jax.Array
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


class PPO:
    """Static parts of training (config, task, networks, optimiser); the methods are pure
    functions of their arguments (``self`` is never mutated), so they jit and vmap."""

    def __init__(self, cfg: Config, task: tasks.Task | None = None):
        self.cfg = cfg
        self.task = task if task is not None else tasks.load(cfg.task)
        net = cfg.network
        self.env = BatchedEnv(self.task, cfg.env.num_envs, cfg.env.reset_pool or None)
        self.actor = networks.Actor(net.policy_hidden, self.task.action_size, net.activation,
                                    net.init_log_std, net.min_std, net.state_dependent_std)
        self.critic = networks.Critic(net.value_hidden, net.activation)
        p = cfg.ppo
        steps = cfg.num_iterations * p.num_epochs * p.num_minibatches
        lr = (optax.linear_schedule(p.learning_rate, 0.0, steps)
              if p.lr_schedule == "linear" else p.learning_rate)
        self.optimizer = optax.chain(optax.clip_by_global_norm(p.max_grad_norm),
                                     optax.adam(lr, eps=1e-5))

    # -- policy -------------------------------------------------------------------------------

    def _norm(self, stats: RunningStats, obs: jax.Array) -> jax.Array:
        return stats.normalize(obs) if self.cfg.ppo.normalize_obs else obs

    def policy(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, std) of the pre-squash Gaussian at normalised ``obs``."""
        return self.actor.apply(params["actor"], obs)

    def act(self, params: dict[str, Any], obs: jax.Array, key: jax.Array,
            mode: str = "sample") -> tuple[jax.Array, jax.Array, jax.Array]:
        """Action for normalised ``obs`` (..., D): (action, u, log_prob).

        ``mode``: ``sample`` draws from the policy; ``mean`` executes the squashed mean.
        """
        mean, std = self.policy(params, obs)
        u = mean if mode == "mean" else mean + std * jax.random.normal(key, mean.shape)
        lo, hi = self.task.action_low, self.task.action_high
        return networks.squash(u, lo, hi), u, networks.log_prob(u, mean, std, lo, hi)

    def value(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return self.critic.apply(params["critic"], obs)

    # -- state --------------------------------------------------------------------------------

    def init(self, key: jax.Array) -> TrainState:
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        dummy = jnp.zeros((self.task.obs_size,), jnp.float32)
        params = {"actor": self.actor.init(k_actor, dummy),
                  "critic": self.critic.init(k_critic, dummy)}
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

        def body(carry, k):
            env, ep_ret, ret_sum, ret_cnt, nonfinite = carry
            obs_raw = env.env.obs
            obs = self._norm(ts.obs_stats, obs_raw)
            action, u, logp = self.act(ts.params, obs, k)
            value = self.value(ts.params, obs)
            env, info = self.env.step(env, action)
            next_value = self.value(ts.params, self._norm(ts.obs_stats, info.obs))
            done = info.terminated | info.truncated
            ep_ret = ep_ret + info.reward
            ret_sum = ret_sum + jnp.sum(jnp.where(done, ep_ret, 0.0))
            ret_cnt = ret_cnt + jnp.sum(done)
            ep_ret = jnp.where(done, 0.0, ep_ret)
            tr = Transition(obs, obs_raw, u, logp, value, next_value,
                            info.reward * self.cfg.ppo.reward_scaling, info.terminated, done)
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

    def loss(self, params: dict[str, Any], mb: dict[str, jax.Array]) -> tuple[jax.Array, dict]:
        p = self.cfg.ppo
        mean, std = self.policy(params, mb["obs"])
        lo, hi = self.task.action_low, self.task.action_high
        logp = networks.log_prob(mb["u"], mean, std, lo, hi)
        log_ratio = logp - mb["log_prob"]
        ratio = jnp.exp(log_ratio)
        adv = mb["advantage"]
        if p.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = -jnp.mean(jnp.minimum(ratio * adv,
                                        jnp.clip(ratio, 1 - p.clip_eps, 1 + p.clip_eps) * adv))
        v_loss = 0.5 * jnp.mean((self.value(params, mb["obs"]) - mb["target"]) ** 2)
        entropy = jnp.mean(networks.gaussian_entropy(std))
        total = pg_loss + p.vf_coef * v_loss - p.ent_coef * entropy
        return total, {
            "loss": total,
            "pg_loss": pg_loss,
            "v_loss": v_loss,
            "entropy": entropy,
            "approx_kl": jnp.mean((ratio - 1) - log_ratio),
            "clip_frac": jnp.mean(jnp.abs(ratio - 1) > p.clip_eps),
        }

    def update(self, ts: TrainState, batch: Transition) -> tuple[TrainState, dict]:
        """GAE, then epochs x shuffled minibatches of the PPO loss."""
        p = self.cfg.ppo
        adv, target = gae(batch.reward, batch.value, batch.next_value, batch.terminated,
                          batch.done, p.gamma, p.gae_lambda)
        flat = {"obs": batch.obs, "u": batch.u, "log_prob": batch.log_prob, "advantage": adv,
                "target": target}
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), flat)
        grad_fn = jax.grad(self.loss, has_aux=True)

        def minibatch(carry, mb):
            params, opt_state = carry
            grads, metrics = grad_fn(params, mb)
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            metrics["grad_norm"] = optax.global_norm(grads)
            return (optax.apply_updates(params, updates), opt_state), metrics

        def epoch(carry, k):
            perm = jax.random.permutation(k, self.cfg.batch_size)
            shuffled = jax.tree.map(
                lambda x: x[perm].reshape((p.num_minibatches, -1) + x.shape[1:]), flat)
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
        """Returns of full episodes from fresh resets, ``{"mean": (N,), "sample": (N,)}`` with
        N = eval.num_envs: the deterministic policy (squashed mean) and the stochastic one, run
        side by side in one scan of ``episode_length`` steps."""
        n = self.cfg.eval.num_envs
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(self.task.reset)(jax.random.split(k_reset, n))
        state = jax.tree.map(lambda x: jnp.concatenate([x, x]), state)  # same starts, both modes
        deterministic = jnp.arange(2 * n) < n

        def body(carry, k):
            state, ret, alive = carry
            obs = self._norm(ts.obs_stats, state.obs)
            mean, std = self.policy(ts.params, obs)
            u = jnp.where(deterministic[:, None], mean,
                          mean + std * jax.random.normal(k, mean.shape))
            action = networks.squash(u, self.task.action_low, self.task.action_high)
            state = jax.vmap(self.task.step)(state, action)
            ret = ret + jnp.where(alive, state.reward, 0.0)
            return (state, ret, alive & ~state.done), None

        carry0 = (state, jnp.zeros(2 * n, jnp.float32), jnp.ones(2 * n, bool))
        keys = jax.random.split(k_act, self.task.episode_length)
        (_, ret, _), _ = jax.lax.scan(body, carry0, keys)
        return {"mean": ret[:n], "sample": ret[n:]}
