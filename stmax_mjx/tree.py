"""Sampled look-ahead trees through the task's physics (docs/algorithm.md).

For a root state ``s`` the tree has ``K = branching[0]`` root candidates ``a_1..a_K`` drawn from the
proposal, then levels ``2..d`` where every frontier node is copied ``branching[l-1]`` times and each copy
takes an action of the behaviour policy (``proposal``: a sample of the proposal at that node;
``gaussian``: the parent edge's action plus fixed-sigma noise, clipped to the box; ``uniform``: uniform in
the box). One edge holds its action for ``edge_steps = m`` agent steps of the task (``task.step``,
substeps included; m = 1 by default). Each of an edge's m steps is one batched call of ``task.step``
over the whole frontier (under ``vmap`` over envs, with
`flat_batched`, one call on the flattened envs x frontier batch). Depth and
widths are static; no Python loop runs over envs, nodes or samples.

A leaf's partial return is ``R = sum_{t<H} gamma^t r_t`` along its path, over its ``H = d m`` control
steps (gamma per control step); ``alive`` says whether the path reached depth d without terminating
(then the leaf bootstraps: ``G = R + gamma^H W(s_d)``). A termination inside an edge ends the path at
that step: the terminating step pays its reward, the rest of the edge and the path pay nothing. Only
termination ends a path: the episode's time limit is not part of the dynamics, so a path that
crosses it goes on (and bootstraps) as the value target of GAE does at a truncation. A node whose
physics became non-finite is terminated and invalid. With ``max_width`` a level that would exceed it keeps
``max_width`` nodes sampled without replacement (Gumbel top-k) from ``softmax(R + gamma^(l m) W(node))``,
each survivor keeping its root candidate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from tasks.base import State

# Actions below the root: proposal samples, parent action + Gaussian noise, or uniform in the box.
BEHAVIOURS = ("proposal", "gaussian", "uniform")


class TreeShapeError(ValueError):
    """A tree setting is impossible; ``key`` names the setting (``branching``, ``max_width``, ...)."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key, self.message = key, message


@dataclasses.dataclass(frozen=True)
class TreeShape:
    """Static shape of the tree.

    Attributes:
      branching: ``(K, b_2, ..., b_d)``; its length is the depth d.
      behaviour: ``proposal`` | ``gaussian`` | ``uniform`` (actions inside the tree).
      max_width: prune levels wider than this (0: never).
      gaussian_sigma: noise of the ``gaussian`` behaviour, as a fraction of the action box half-width.
      edge_steps: control steps each edge holds its action for (m).
    """

    branching: tuple[int, ...]
    behaviour: str = "proposal"
    max_width: int = 0
    gaussian_sigma: float = 0.3
    edge_steps: int = 1

    def __post_init__(self) -> None:
        """Every check of the tree's settings (the config reports them under ``tree.<key>``)."""
        if not self.branching or any(b < 1 for b in self.branching):
            raise TreeShapeError("branching", f"must be positive widths, got {list(self.branching)}")
        if self.behaviour not in BEHAVIOURS:
            raise TreeShapeError("behaviour", f"must be one of {BEHAVIOURS}, got {self.behaviour!r}")
        if self.max_width < 0:
            raise TreeShapeError("max_width", f"must be >= 0, got {self.max_width}")
        if self.max_width and self.max_width < self.branching[0]:
            raise TreeShapeError("max_width", f"{self.max_width} is below the root width "
                                 f"{self.branching[0]} (the root candidates are never pruned)")
        if isinstance(self.edge_steps, bool) or not isinstance(self.edge_steps, int) \
                or self.edge_steps < 1:
            raise TreeShapeError("edge_steps", f"must be an integer >= 1, got {self.edge_steps!r}")
        if not self.gaussian_sigma > 0:
            raise TreeShapeError("gaussian_sigma", f"must be > 0, got {self.gaussian_sigma}")

    @property
    def depth(self) -> int:
        return len(self.branching)

    @property
    def horizon(self) -> int:
        """Control steps from the root to a leaf, ``depth x edge_steps``."""
        return self.depth * self.edge_steps

    @property
    def num_candidates(self) -> int:
        return self.branching[0]

    def widths(self) -> tuple[int, ...]:
        """Nodes at each level 1..d after pruning."""
        out, n = [], 1
        for b in self.branching:
            n *= b
            if self.max_width:
                n = min(n, self.max_width)
            out.append(n)
            n = out[-1]
        return tuple(out)

    @property
    def num_leaves(self) -> int:
        return self.widths()[-1]

    @property
    def edges(self) -> int:
        """Task steps (tree edges) of one expansion: ``sum_l width_{l-1} * b_l``, where
        ``width_{l-1}`` is the previous level's width after pruning (``width_0 = 1``): a pruned
        level is stepped in full and pruned afterwards."""
        total, n = 0, 1
        for b in self.branching:
            total += n * b
            n = min(n * b, self.max_width) if self.max_width else n * b
        return total

    @property
    def inner_edges(self) -> int:
        """Edges of levels 2..d (``edges - K``), pruned nodes' edges included: the actions the
        behaviour draws below the root candidates."""
        return self.edges - self.num_candidates

    @property
    def prunes(self) -> bool:
        """Some level is wider than ``max_width`` after stepping, so pruning draws its survivors."""
        n = self.branching[0]
        for b in self.branching[1:]:
            if self.max_width and n * b > self.max_width:
                return True
            n = min(n * b, self.max_width) if self.max_width else n * b
        return False

    @property
    def task_steps(self) -> int:
        """Task steps of one expansion: every edge steps its node ``edge_steps`` times."""
        return self.edges * self.edge_steps


@struct.dataclass
class Tree:
    """One expansion at one root state (add leading batch axes, e.g. (E,) or (T, E)).

    K = candidates, L = leaves, A = action size, D = observation size.

    Attributes:
      u: (K, A) pre-squash root candidates (for the proposal's log-probability).
      candidates: (K, A) root candidate actions in the box.
      log_prob: (K,) log-probability of each candidate under the proposal that drew it.
      leaf_obs: (L, D) observation at each leaf (raw; normalise before scoring).
      partial_return: (L,) ``sum_{t<H} gamma^t r_t`` along the path's H = depth x edge_steps control
        steps (nothing after a termination).
      alive: (L,) the path reached depth d without terminating (the leaf bootstraps).
      leaf_candidate: (L,) int32 index of the leaf's root candidate.
      valid: (L,) bool, no node on the path became non-finite.
      inner_u, inner_obs, inner_live: only with ``expand(..., inner=True)`` (behaviour
        ``proposal``; else None): for each of the N = ``TreeShape.inner_edges`` edges of levels 2..d
        (in level order, pruned nodes' edges included), (N, A) its pre-squash action, (N, D) the
        observation of the node it was drawn at (raw, like ``leaf_obs``), and (N,) bool whether that
        node's path was alive and valid (else nothing below the edge reaches the logits or the
        pruning priorities). What the exact estimator needs to score the inner actions again.
    """

    u: jax.Array
    candidates: jax.Array
    log_prob: jax.Array
    leaf_obs: jax.Array
    partial_return: jax.Array
    alive: jax.Array
    leaf_candidate: jax.Array
    valid: jax.Array
    inner_u: jax.Array | None = None
    inner_obs: jax.Array | None = None
    inner_live: jax.Array | None = None


# propose(obs (N, D) raw, key) -> (u (N, A), action (N, A), log_prob (N,)): samples of the proposal.
ProposeFn = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]]
# score(obs (N, D) raw) -> W (N,)
ScoreFn = Callable[[jax.Array], jax.Array]
# step(states (N,), actions (N, A)) -> states (N,): the task's step over a batch of nodes.
StepFn = Callable[[State, jax.Array], State]


def flat_batched(step: StepFn) -> StepFn:
    """``step`` over a batch of nodes (N,) that, under ``vmap`` (over envs, over seeds), runs as
    one call on the flattened batch (envs x N,) instead of as a ``vmap`` of itself: the physics
    then sees one flat batch of states, as plain batched ``mjx.step`` does, rather than arrays with
    several batch axes. Same results; no derivatives through it (the tree needs none)."""

    @jax.custom_batching.custom_vmap
    def flat(states, actions):
        return step(states, actions)

    @flat.def_vmap
    def _rule(axis_size, in_batched, states, actions):
        def merge(x, batched):
            x = x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
            return x.reshape((axis_size * x.shape[1],) + x.shape[2:])  # explicit: leaves can be empty

        s_batched, a_batched = in_batched
        out = flat(jax.tree.map(merge, states, s_batched), merge(actions, a_batched))
        out = jax.tree.map(lambda x: x.reshape((axis_size, x.shape[0] // axis_size) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return flat


def _repeat(tree_of_arrays, n: int):
    return jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), tree_of_arrays)


def _take(tree_of_arrays, idx: jax.Array):
    return jax.tree.map(lambda x: x[idx], tree_of_arrays)


def _hold(step: StepFn, nodes: State, action: jax.Array, alive: jax.Array, valid: jax.Array, m: int,
          gamma: float, reward_scale: float) -> tuple[State, jax.Array, jax.Array, jax.Array]:
    """Control steps 2..m of a held edge whose first step has been taken: ``action`` stepped m - 1
    more times (one ``lax.scan``, so the physics compiles once whatever m). Returns the nodes, the
    edge's reward from its second step on, ``sum_{j=1..m-1} gamma^j c r_j`` (a reward counts while
    the path is alive before its step: the terminating step pays, later ones do not), and the
    updated ``alive`` and ``valid``."""

    def body(carry, j):
        nodes, total, alive, valid = carry
        nodes = step(nodes, action)
        total = total + jnp.power(gamma, j) * reward_scale * jnp.where(alive, nodes.reward, 0.0)
        return (nodes, total, alive & ~nodes.terminated, valid & ~nodes.nonfinite), None

    zero = jnp.zeros(alive.shape, jnp.result_type(nodes.reward))
    (nodes, total, alive, valid), _ = jax.lax.scan(
        body, (nodes, zero, alive, valid), jnp.arange(1, m, dtype=jnp.float32))
    return nodes, total, alive, valid


def expand(
    shape: TreeShape,
    step: StepFn,
    root: State,
    key: jax.Array,
    propose: ProposeFn,
    score: ScoreFn | None,
    gamma: float,
    action_low: jax.Array,
    action_high: jax.Array,
    reward_scale: float = 1.0,
    return_children: bool = False,
    inner: bool = False,
) -> Tree | tuple[Tree, State]:
    """Expand the sampled tree below one root ``State`` (``vmap`` this over envs).

    ``step`` is the task's step over a batch of nodes (``jax.vmap(task.step)``); each level calls it
    ``shape.edge_steps`` times on the whole frontier.

    ``reward_scale`` multiplies the rewards summed into the partial returns (the learner's reward
    scaling, so that returns and the value leaf are in the same units). ``score`` (the leaf score on
    raw observations) is needed only for pruning. ``return_children``: also return the K states the
    root candidates reached after one control step (the first step of level 1, (K,)), from which the
    chosen one can be executed without stepping it again. ``inner`` (behaviour ``proposal``): also
    keep each inner edge's pre-squash action, the observation it was drawn at and whether its path
    was alive and valid (`Tree.inner_u`, ``inner_obs``, ``inner_live``).
    """
    if inner and shape.behaviour != "proposal":
        raise ValueError("inner edges are kept for the proposal behaviour only (the others' "
                         "densities do not depend on the policy's parameters)")
    K = shape.num_candidates
    m = shape.edge_steps
    keys = jax.random.split(key, 2 * shape.depth + 1)
    obs = jnp.broadcast_to(root.obs, (K,) + root.obs.shape)
    u, cand, logp = propose(obs, keys[0])
    nodes = step(jax.tree.map(lambda x: jnp.broadcast_to(x, (K,) + x.shape), root), cand)
    children = nodes  # after the first control step: what executing a candidate reaches
    ret = reward_scale * nodes.reward
    alive = ~nodes.terminated  # a time limit is not part of the dynamics: only termination ends a path
    valid = ~nodes.nonfinite
    if m > 1:
        nodes, held, alive, valid = _hold(step, nodes, cand, alive, valid, m, gamma, reward_scale)
        ret = ret + held
    origin = jnp.arange(K, dtype=jnp.int32)
    action = cand
    kept = []  # (u, obs, live) of each inner level, with inner=True
    for level in range(1, shape.depth):
        b = shape.branching[level]
        k_act, k_prune = keys[2 * level - 1], keys[2 * level]
        nodes, ret, alive, valid, origin, action = _repeat((nodes, ret, alive, valid, origin, action), b)
        n = ret.shape[0]
        if shape.behaviour == "proposal":
            u_inner, action, _ = propose(nodes.obs, k_act)
            if inner:
                kept.append((u_inner, nodes.obs, alive & valid))
        elif shape.behaviour == "gaussian":
            half = 0.5 * (action_high - action_low)
            noise = shape.gaussian_sigma * half * jax.random.normal(k_act, action.shape)
            action = jnp.clip(action + noise, action_low, action_high)
        else:
            action = jax.random.uniform(k_act, action.shape, minval=action_low, maxval=action_high)
        nodes = step(nodes, action)
        ret = ret + (gamma ** (level * m)) * reward_scale * jnp.where(alive, nodes.reward, 0.0)
        alive = alive & ~nodes.terminated
        valid = valid & ~nodes.nonfinite
        if m > 1:
            nodes, held, alive, valid = _hold(step, nodes, action, alive, valid, m, gamma, reward_scale)
            ret = ret + (gamma ** (level * m)) * held
        if shape.max_width and n > shape.max_width:
            w = score(nodes.obs) if score is not None else jnp.zeros(n)
            priority = ret + (gamma ** ((level + 1) * m)) * jnp.where(alive, w, 0.0)
            priority = jnp.where(valid, priority, -jnp.inf)
            gumbel = jax.random.gumbel(k_prune, (n,))
            _, keep = jax.lax.top_k(priority + gumbel, shape.max_width)
            nodes, ret, alive, valid, origin, action = _take(
                (nodes, ret, alive, valid, origin, action), keep)
    tree = Tree(u=u, candidates=cand, log_prob=logp, leaf_obs=nodes.obs, partial_return=ret,
                alive=alive, leaf_candidate=origin, valid=valid)
    if inner and kept:
        tree = tree.replace(**{name: jnp.concatenate([k[i] for k in kept], axis=0)
                               for i, name in enumerate(("inner_u", "inner_obs", "inner_live"))})
    return (tree, children) if return_children else tree
