"""The policies that PPO trains, behind one interface.

`GaussianPolicy` (``tree.depth = 0``) acts with the tanh-squashed Gaussian proposal; `TreePolicy`
(``tree.depth > 0``) expands a sampled tree below each state through the task's physics and chooses
among its root candidates with the SoftTreeMax distribution (docs/algorithm.md). `make` builds the
one a config names.

A policy owns its networks and their parameters, ``{"actor": proposal, "critic": value}`` plus, for
the tree, ``"log_beta"`` and (``tree.leaf: learned``) ``"leaf"``. Its methods are pure functions of
their arguments (jit and vmap them):

    init(key_actor, key_critic) -> params
    act(params, stats, obs, state, key, mode) -> Act      one action per env of a batch (E,)
    act_eval(params, stats, obs, state, key, which) -> actions (E, A)
    terms(params, obs, record) -> Terms                    what the PPO loss needs of stored steps
    value(params, obs) -> values

``act`` takes raw observations (E, D) and normalises them with the run's ``stats``; ``state`` is the
task `State` batch they came from (the tree expands from it; ``needs_state`` says whether a policy
reads it, the Gaussian policy does not). ``Act.record`` is the pytree that `terms` reads back in the
loss (``{"u"}``: the pre-squash action; ``{"tree", "choice", "logits"}``: the tree context, the
chosen candidate and the acting-time SoftTreeMax logits); ``Act.extras`` are per-step statistics
that evaluation averages and the recorder stores. `terms` and `value` take normalised observations.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from stmax_mjx import networks, softtreemax
from stmax_mjx.config import Config
from stmax_mjx.normalize import RunningStats
from stmax_mjx.tree import Tree, TreeShape, expand, flat_batched

# Evaluation modes. ``sample`` draws from the policy; ``mean`` executes the Gaussian's squashed mean
# (depth 0) or the softmax-weighted mean of the tree's candidates; ``argmax`` the most probable
# candidate. Training evaluates each policy's ``train_eval_modes``: the deterministic mode, the
# stochastic one and, for the tree, ``proposal``: the proposal's squashed mean alone, no tree.
MODES = softtreemax.EVAL_MODES


@struct.dataclass
class Act:
    """One decision for a batch of envs (E,).

    Attributes:
      action: (E, A) executed actions, inside the task's action box.
      record: what `BasePolicy.terms` needs to score this decision again (leaves (E, ...)).
      log_prob: (E,) log-probability of the decision under the acting parameters, or (E, P): P
        parts whose PPO ratios are clipped apart (`softtreemax.ESTIMATORS`).
      extras: per-step statistics, ``{name: (E, ...)}`` (empty for the Gaussian policy).
      next_state: the task states (E,) that executing ``action`` reaches, where the policy has
        already stepped it (the tree's chosen child), else None (the env steps it).
    """

    action: jax.Array
    record: Any
    log_prob: jax.Array
    extras: dict[str, jax.Array]
    next_state: Any = None


@struct.dataclass
class Terms:
    """The loss's view of a minibatch of stored decisions under new parameters.

    Attributes:
      log_prob: (B,) or (B, P) log-probability of each stored decision (as `Act.log_prob`).
      entropy: () mean entropy of the Gaussian proposal (weighted by ``ppo.ent_coef``).
      bonus: () the policy's own weighted bonus, subtracted from the loss (0 for the Gaussian; minus the
        tree's weighted distillation loss).
      metrics: the policy's own metrics (logged with the loss's).
    """

    log_prob: jax.Array
    entropy: jax.Array
    bonus: jax.Array
    metrics: dict[str, jax.Array]


class BasePolicy:
    """What every policy shares: the Gaussian proposal (actor), the critic, the observation
    normaliser. Subclasses define `act`, `act_eval`, `terms` and `modes`."""

    modes: tuple[str, ...] = ()
    deterministic_mode = "mean"
    train_eval_modes: tuple[str, ...] = ("mean", "sample")
    needs_state = False

    def __init__(self, cfg: Config, task: Any):
        self.cfg, self.task = cfg, task
        net = cfg.network
        self.actor = networks.Actor(net.policy_hidden, task.action_size, net.activation,
                                    net.init_log_std, net.min_std, net.state_dependent_std)
        self.critic = networks.Critic(net.value_hidden, net.activation)
        self.action_low, self.action_high = task.action_low, task.action_high

    def normalize(self, stats: RunningStats, obs: jax.Array) -> jax.Array:
        return stats.normalize(obs) if self.cfg.ppo.normalize_obs else obs

    def init(self, key_actor: jax.Array, key_critic: jax.Array) -> dict[str, Any]:
        dummy = jnp.zeros((self.task.obs_size,), jnp.float32)
        return {"actor": self.actor.init(key_actor, dummy), "critic": self.critic.init(key_critic, dummy)}

    def proposal(self, params: dict[str, Any], obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean, std) of the pre-squash Gaussian at normalised ``obs``."""
        return self.actor.apply(params["actor"], obs)

    def sample_proposal(self, params: dict[str, Any], obs: jax.Array, key: jax.Array,
                        mean: bool = False) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(action, u, log_prob) at normalised ``obs`` (..., D): a sample of the proposal, or its
        mean with ``mean``, squashed into the action box; log_prob is the executed action's."""
        mu, std = self.proposal(params, obs)
        u = mu if mean else mu + std * jax.random.normal(key, mu.shape)
        lo, hi = self.action_low, self.action_high
        return networks.squash(u, lo, hi), u, networks.log_prob(u, mu, std, lo, hi)

    def value(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        return self.critic.apply(params["critic"], obs)

    @property
    def task_steps_per_decision(self) -> int:
        """Task steps one decision costs in evaluation: the tree's edges (if any) plus the
        executed step."""
        return 1

    @property
    def training_task_steps_per_decision(self) -> int:
        """The same in training, where a tree's chosen child is executed without a further step."""
        return self.task_steps_per_decision

    def describe(self) -> dict[str, Any]:
        """The policy's settings, for evaluation and recording summaries."""
        return {"policy": type(self).__name__, "depth": self.cfg.tree.depth}

    def check_mode(self, mode: str) -> None:
        if mode not in self.modes:
            raise ValueError(f"mode must be one of {self.modes}, got {mode!r}")


class GaussianPolicy(BasePolicy):
    """Plain Gaussian PPO: the proposal is the policy (``tree.depth = 0``)."""

    modes = ("sample", "mean")

    def act(self, params, stats, obs, state, key, mode="sample") -> Act:
        del state
        self.check_mode(mode)
        action, u, logp = self.sample_proposal(params, self.normalize(stats, obs), key, mode == "mean")
        return Act(action=action, record={"u": u}, log_prob=logp, extras={})

    def act_eval(self, params, stats, obs, state, key, which) -> jax.Array:
        """Actions (E, A) of each env's train-time evaluation mode, ``train_eval_modes[which]``."""
        del state
        mean, std = self.proposal(params, self.normalize(stats, obs))
        u = jnp.where((which == 0)[:, None], mean, mean + std * jax.random.normal(key, mean.shape))
        return networks.squash(u, self.action_low, self.action_high)

    def terms(self, params, obs, record) -> Terms:
        mean, std = self.proposal(params, obs)
        logp = networks.log_prob(record["u"], mean, std, self.action_low, self.action_high)
        return Terms(log_prob=logp, entropy=jnp.mean(networks.gaussian_entropy(std)),
                     bonus=jnp.zeros((), logp.dtype), metrics={})


class TreePolicy(BasePolicy):
    """SoftTreeMax: K proposal candidates, a sampled subtree below each, a choice among them.

    The loss's log-probability of the stored choice k* is

        log softmax_k(l_k + log pi_phi(a_k|s) - log pi_phi_old(a_k|s))[k*]

    with l the SoftTreeMax logits of the stored tree under the current leaf score and beta; its
    correction term is zero at the acting parameters (docs/algorithm.md). With ``estimator: exact``
    the log-probability is the record's (the candidates, the proposal's actions inside the tree where
    ``store_inner``, and the choice); with ``update_leaf: acting`` the update's logits use the leaf
    scores stored at acting time (``record["leaf_score"]``)."""

    modes = MODES
    train_eval_modes = ("mean", "sample", "proposal")
    needs_state = True
    # In modes that execute one of the candidates (sample, argmax), `act` returns the state that
    # candidate reached in the tree's first level as `Act.next_state`: the env does not step again.
    execute_from_tree = True

    def __init__(self, cfg: Config, task: Any):
        super().__init__(cfg, task)
        t = cfg.tree
        self.shape = TreeShape(t.shape_branching(), t.behaviour, t.max_width, t.gaussian_sigma,
                               t.edge_steps)
        self.leaf_net = (networks.Critic(t.leaf_hidden, cfg.network.activation)
                         if t.leaf == "learned" else None)
        # One level's step over its nodes: under the vmap over envs (and seeds), one physics call
        # on the flattened (envs x nodes) batch (`tree.flat_batched`).
        self.node_step = flat_batched(jax.vmap(task.step))
        self.estimator = softtreemax.ESTIMATORS[t.estimator]
        # exact with proposal actions below the root: their densities are part of the record's
        # log-probability, so the tree keeps each inner edge's pre-squash action and observation.
        self.store_inner = (t.estimator == "exact" and t.behaviour == "proposal"
                            and self.shape.depth >= 2)
        # update_leaf: acting: the record keeps the acting-time leaf scores, which the update's
        # logits use instead of the critic being trained.
        self.store_leaf_score = t.update_leaf == "acting"

    def init(self, key_actor: jax.Array, key_critic: jax.Array) -> dict[str, Any]:
        params = super().init(key_actor, key_critic)
        params["log_beta"] = jnp.log(jnp.asarray(self.cfg.tree.beta_init, jnp.float32))
        if self.leaf_net is not None:
            dummy = jnp.zeros((self.task.obs_size,), jnp.float32)
            params["leaf"] = self.leaf_net.init(jax.random.fold_in(key_critic, 1), dummy)
        return params

    def leaf_score(self, params: dict[str, Any], obs: jax.Array) -> jax.Array:
        """``W`` at normalised observations: the learned head, or the critic (``value``: without
        policy gradient, ``value_pg``: with it)."""
        if self.leaf_net is not None:
            return self.leaf_net.apply(params["leaf"], obs)
        v = self.value(params, obs)
        return jax.lax.stop_gradient(v) if self.cfg.tree.leaf == "value" else v

    def beta(self, params: dict[str, Any]) -> jax.Array:
        log_beta = params["log_beta"]
        return jnp.exp(log_beta if self.cfg.tree.learn_beta else jax.lax.stop_gradient(log_beta))

    def expand(self, params: dict[str, Any], stats: RunningStats, states: Any, key: jax.Array,
               return_children: bool = False) -> Tree | tuple[Tree, Any]:
        """Trees at a batch of root states (E,), each level one call of `node_step`; leaves
        (E, ...), raw leaf observations. ``return_children``: also the (E, K) states of the first
        level (`tree.expand`)."""
        step = self.node_step

        def propose(obs, k):
            action, u, logp = self.sample_proposal(params, self.normalize(stats, obs), k)
            return u, action, logp

        def score(obs):
            return self.leaf_score(params, self.normalize(stats, obs))

        def one(state, k):
            return expand(self.shape, step, state, k, propose, score, self.cfg.ppo.gamma,
                          self.action_low, self.action_high, self.cfg.ppo.reward_scaling,
                          return_children, self.store_inner)

        return jax.vmap(one)(states, jax.random.split(key, states.obs.shape[0]))

    def logits(self, params: dict[str, Any], tree: Tree, w: jax.Array | None = None) -> jax.Array:
        """SoftTreeMax logits (..., K) of trees whose ``leaf_obs`` are normalised; ``w`` (..., L):
        leaf scores to use instead of `leaf_score` at the leaves (the acting-time ones)."""
        h = self.shape.horizon  # control steps to the leaves: depth x edge steps
        if w is None:
            w = self.leaf_score(params, tree.leaf_obs)
        g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, self.cfg.ppo.gamma, h)
        return softtreemax.logits(g, tree.leaf_candidate, tree.valid, self.shape.num_candidates,
                                  self.beta(params), self.cfg.ppo.gamma, h, self.cfg.tree.variant)

    def _tree_and_logits(self, params, stats, state, key, children=False):
        if state is None:
            raise ValueError("a SoftTreeMax policy needs the task state to expand its tree")
        out = self.expand(params, stats, state, key, children)
        tree, kids = out if children else (out, None)
        tree = tree.replace(leaf_obs=self.normalize(stats, tree.leaf_obs))
        if tree.inner_obs is not None:
            tree = tree.replace(inner_obs=self.normalize(stats, tree.inner_obs))
        return tree, self.logits(params, tree), kids

    def inner_log_prob(self, params: dict[str, Any], tree: Tree) -> jax.Array | None:
        """(...,) summed log-density under the proposal ``params`` of the actions drawn inside the
        tree at its live nodes (`Tree.inner_u` at the normalised ``inner_obs``); None where the tree
        keeps none (`store_inner`)."""
        if tree.inner_u is None:
            return None
        mean, std = self.proposal(params, tree.inner_obs)
        logp = networks.log_prob(tree.inner_u, mean, std, self.action_low, self.action_high)
        return jnp.sum(jnp.where(tree.inner_live, logp, 0.0), axis=-1)

    def act(self, params, stats, obs, state, key, mode="sample") -> Act:
        del obs  # the tree reads each root's observation from its state
        self.check_mode(mode)
        k_tree, k_choice = jax.random.split(key)
        reuse = self.execute_from_tree and mode != "mean"
        tree, logits, children = self._tree_and_logits(params, stats, state, k_tree, reuse)
        choice, action = softtreemax.choose(logits, tree.candidates, k_choice, mode)
        nxt = (jax.vmap(lambda kids, k: jax.tree.map(lambda x: x[k], kids))(children, choice)
               if reuse else None)
        batch = logits.shape[:-1]
        steps = self.task_steps_per_decision
        extras = {"candidate_actions": tree.candidates, "candidate_weights": jax.nn.softmax(logits),
                  "chosen_candidate": choice, "entropy": softtreemax.entropy(logits),
                  "task_steps": jnp.full(batch, steps, jnp.float32),
                  "physics_steps": jnp.full(batch, steps * self.task.n_substeps, jnp.float32)}
        logp, _ = self._estimate(params, tree, logits, tree.log_prob, choice)
        record = {"tree": tree, "choice": choice, "logits": logits}
        if self.store_leaf_score:
            record["leaf_score"] = self.leaf_score(params, tree.leaf_obs)
        return Act(action=action, record=record, log_prob=logp, extras=extras, next_state=nxt)

    def _estimate(self, params, tree, logits, proposal, choice):
        """The estimator's log-probability parts, with the inner actions' densities for exact."""
        if self.store_inner:
            return self.estimator(logits, proposal, tree.log_prob, choice,
                                  inner=self.inner_log_prob(params, tree))
        return self.estimator(logits, proposal, tree.log_prob, choice)

    def act_eval(self, params, stats, obs, state, key, which) -> jax.Array:
        """One tree per env, acting by ``train_eval_modes[which]``: the weighted mean, a sample, or
        the proposal's mean alone (tree-free)."""
        k_tree, k_choice = jax.random.split(key)
        tree, logits, _ = self._tree_and_logits(params, stats, state, k_tree)
        _, det = softtreemax.choose(logits, tree.candidates, k_choice, "mean")
        _, sto = softtreemax.choose(logits, tree.candidates, k_choice, "sample")
        alone, _, _ = self.sample_proposal(params, self.normalize(stats, obs), key, mean=True)
        return jnp.where((which == 0)[:, None], det, jnp.where((which == 1)[:, None], sto, alone))

    def terms(self, params, obs, record) -> Terms:
        tree = record["tree"]
        mean, std = self.proposal(params, obs)
        proposal = networks.log_prob(tree.u, mean[:, None], std[:, None], self.action_low,
                                     self.action_high)  # (B, K)
        logits = self.logits(params, tree, record["leaf_score"] if self.store_leaf_score else None)
        logp, dist = self._estimate(params, tree, logits, proposal, record["choice"])
        cand_entropy = jnp.mean(softtreemax.entropy(dist))
        distill = distill_loss(record["logits"], proposal)
        bonus = jnp.zeros((), logp.dtype)
        if self.cfg.tree.distill_coef:  # at 0 the loss is only logged: nothing of it reaches the gradient
            bonus = bonus - self.cfg.tree.distill_coef * distill
        return Terms(log_prob=logp,
                     entropy=jnp.mean(networks.gaussian_entropy(std)),
                     bonus=bonus,
                     metrics={"candidate_entropy": cand_entropy, "beta": self.beta(params),
                              "distill_loss": distill})

    @property
    def task_steps_per_decision(self) -> int:
        return self.shape.task_steps + 1

    @property
    def training_task_steps_per_decision(self) -> int:
        return self.shape.task_steps + (0 if self.execute_from_tree else 1)

    def describe(self) -> dict[str, Any]:
        t = self.cfg.tree
        return {**super().describe(),
                "tree": {"branching": list(self.shape.branching), "variant": t.variant,
                         "behaviour": t.behaviour, "leaf": t.leaf, "max_width": t.max_width,
                         "estimator": t.estimator, "edge_steps": self.shape.edge_steps,
                         "horizon_steps": self.shape.horizon,
                         "edges": self.shape.edges, "leaves": self.shape.num_leaves,
                         "task_steps_per_decision": self.task_steps_per_decision,
                         "physics_steps_per_decision": self.task_steps_per_decision
                         * self.task.n_substeps}}


def distill_loss(acting_logits: jax.Array, log_density: jax.Array) -> jax.Array:
    """``mean_b -sum_k p_bk log pi_phi(a_bk|s_b)``: the cross-entropy of the proposal's log-densities
    (B, K) at the root candidates under the tree's acting-time distribution ``p = softmax(logits)``
    (B, K), a fixed target (no gradient flows into ``p``)."""
    p = jax.lax.stop_gradient(jax.nn.softmax(acting_logits, axis=-1))
    return -jnp.mean(jnp.sum(p * log_density, axis=-1))


def make(cfg: Config, task: Any) -> BasePolicy:
    """The policy ``cfg`` describes: `TreePolicy` for ``tree.depth > 0``, else `GaussianPolicy`."""
    return TreePolicy(cfg, task) if cfg.tree.depth > 0 else GaussianPolicy(cfg, task)
