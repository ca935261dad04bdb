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
from stmax_mjx import networks, softtreemax
from stmax_mjx.config import Config
from stmax_mjx.normalize import RunningStats
from stmax_mjx.tree import Tree, TreeShape, expand, flat_batched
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
      u: (T, E, A) pre-squash action (depth 0; None for SoftTreeMax).
      tree: SoftTreeMax tree context (depth > 0, else None): `Tree` with leaves (T, E, ...), its
        ``leaf_obs`` normalised as at acting time.
      choice: (T, E) int32 executed candidate k* (depth > 0, else None).
      log_prob: (T, E) log-probability of the executed action (depth 0) or of k* (depth > 0) under
        the acting policy.
      value: (T, E) critic at ``obs``.
      next_value: (T, E) critic at the observation the step reached (the final one if it ended).
      reward: (T, E) scaled reward.
      terminated: (T, E) episode ended by the task (no bootstrap).
      done: (T, E) episode ended (terminated or truncated).
    """

    obs: jax.Array
    raw_obs: jax.Array
    u: jax.Array | None
    tree: Tree | None
    choice: jax.Array | None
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
        t = cfg.tree
        self.depth = t.depth
        self.shape = (TreeShape(t.shape_branching(), t.behaviour, t.max_width, t.gaussian_sigma,
                                t.mean_candidate) if t.depth else None)
        self.leaf_net = (networks.Critic(t.leaf_hidden, net.activation)
                         if t.depth and t.leaf == "learned" else None)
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

    # -- SoftTreeMax policy (depth > 0) ---------------------------------------------------------

    def _propose(self, params: dict[str, Any], stats: RunningStats, obs_raw: jax.Array,
                 key: jax.Array, mean: bool = False) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Proposal samples at raw observations (N, D): (u, action, log_prob)."""
        action, u, logp = self.act(params, self._norm(stats, obs_raw), key, "mean" if mean else "sample")
        return u, action, logp

    def leaf_score(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        """``W_theta`` at normalised observations: the learned head, or the critic (``value``:
        without policy gradient, ``value_pg``: with it)."""
        if self.leaf_net is not None:
            return self.leaf_net.apply(params["leaf"], obs)
        v = self.value(params, obs)
        return jax.lax.stop_gradient(v) if self.cfg.tree.leaf == "value" else v

    def beta(self, params: dict[str, Any]) -> jax.Array:
        log_beta = params["log_beta"]
        return jnp.exp(log_beta if self.cfg.tree.learn_beta else jax.lax.stop_gradient(log_beta))

    def expand_trees(self, params: dict[str, Any], stats: RunningStats, states: tasks.State,
                     key: jax.Array, flat_step: bool = True) -> Tree:
        """Trees at a batch of root states (E,); leaves (E, ...), raw leaf observations.

        ``flat_step``: each level's physics is one call on the flattened (E x nodes) batch
        (`tree.flat_batched`); ``False`` vmaps the per-root step instead (same results, kept for
        benchmarks/tree_throughput.py to compare)."""
        step = jax.vmap(self.task.step)
        if flat_step:
            step = flat_batched(step)

        def propose(obs, k, mean=False):
            return self._propose(params, stats, obs, k, mean)

        def score(obs):
            return self.leaf_score(params, self._norm(stats, obs))

        def one(state, k):
            return expand(self.shape, step, state, k, propose, score, self.cfg.ppo.gamma,
                          self.task.action_low, self.task.action_high, self.cfg.ppo.reward_scaling)

        keys = jax.random.split(key, states.obs.shape[0])
        return jax.vmap(one)(states, keys)

    def tree_logits(self, params: dict[str, Any], tree: Tree) -> jax.Array:
        """SoftTreeMax logits (..., K) of trees whose ``leaf_obs`` are normalised."""
        w = self.leaf_score(params, tree.leaf_obs)
        g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, self.cfg.ppo.gamma, self.depth)
        return softtreemax.logits(g, tree.leaf_candidate, tree.valid, self.shape.num_candidates,
                                  self.beta(params), self.cfg.ppo.gamma, self.depth, self.cfg.tree.variant)

    def act_tree(self, params: dict[str, Any], stats: RunningStats, states: tasks.State,
                 key: jax.Array, mode: str = "sample"):
        """SoftTreeMax action at root states (E,): (action (E, A), tree with normalised leaf
        observations, choice k* (E,), log pi(k*|s) (E,), logits (E, K))."""
        k_tree, k_choice = jax.random.split(key)
        tree = self.expand_trees(params, stats, states, k_tree)
        tree = tree.replace(leaf_obs=self._norm(stats, tree.leaf_obs))
        logits = self.tree_logits(params, tree)
        choice, action = softtreemax.choose(logits, tree.candidates, k_choice, mode)
        return action, tree, choice, softtreemax.log_prob(logits, choice), logits

    # -- state --------------------------------------------------------------------------------

    def init(self, key: jax.Array) -> TrainState:
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        dummy = jnp.zeros((self.task.obs_size,), jnp.float32)
        params = {"actor": self.actor.init(k_actor, dummy),
                  "critic": self.critic.init(k_critic, dummy)}
        if self.depth:
            params["log_beta"] = jnp.log(jnp.asarray(self.cfg.tree.beta_init, jnp.float32))
            if self.leaf_net is not None:
                params["leaf"] = self.leaf_net.init(jax.random.fold_in(k_critic, 1), dummy)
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
            if self.depth:
                action, tree, choice, logp, _ = self.act_tree(ts.params, ts.obs_stats, env.env, k)
                u = None
            else:
                action, u, logp = self.act(ts.params, obs, k)
                tree = choice = None
            value = self.value(ts.params, obs)
            env, info = self.env.step(env, action)
            next_value = self.value(ts.params, self._norm(ts.obs_stats, info.obs))
            done = info.terminated | info.truncated
            ep_ret = ep_ret + info.reward
            ret_sum = ret_sum + jnp.sum(jnp.where(done, ep_ret, 0.0))
            ret_cnt = ret_cnt + jnp.sum(done)
            ep_ret = jnp.where(done, 0.0, ep_ret)
            tr = Transition(obs, obs_raw, u, tree, choice, logp, value, next_value,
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
        extra = {}
        if self.depth:
            tree = mb["tree"]
            proposal = networks.log_prob(tree.u, mean[:, None], std[:, None], lo, hi)  # (B, K)
            if self.cfg.tree.mean_candidate:  # candidate 1 was not sampled: no density correction
                proposal = proposal.at[:, 0].set(tree.log_prob[:, 0])
            corrected = softtreemax.corrected_logits(self.tree_logits(params, tree), proposal,
                                                     tree.log_prob)
            logp = softtreemax.log_prob(corrected, mb["choice"])
            cand_entropy = jnp.mean(softtreemax.entropy(corrected))
            extra = {"candidate_entropy": cand_entropy, "beta": self.beta(params)}
        else:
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
        if self.depth:
            total = total - self.cfg.tree.candidate_ent_coef * extra["candidate_entropy"]
        return total, {
            **extra,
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
        flat = {"obs": batch.obs, "log_prob": batch.log_prob, "advantage": adv, "target": target}
        if self.depth:
            flat["tree"], flat["choice"] = batch.tree, batch.choice
        else:
            flat["u"] = batch.u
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
            if self.depth:  # one tree per env; "mean" envs act with the weighted mean
                k1, k2 = jax.random.split(k)
                tree = self.expand_trees(ts.params, ts.obs_stats, state, k1)
                logits = self.tree_logits(ts.params, tree.replace(
                    leaf_obs=self._norm(ts.obs_stats, tree.leaf_obs)))
                _, det = softtreemax.choose(logits, tree.candidates, k2, "mean")
                _, sto = softtreemax.choose(logits, tree.candidates, k2, "sample")
                action = jnp.where(deterministic[:, None], det, sto)
            else:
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
