"""Held edges (``tree.edge_steps = m``): each tree edge holds its action for m control steps.

Checked against references that do not use `stmax_mjx.tree`: dm-control's own stepping of every
leaf's action sequence with each action repeated m times (float64 C MuJoCo, tests/test_tree.py's
reference), a Python loop on a terminating 1-D chain, and exact Plackett-Luce inclusion
probabilities for pruning. ``m = 1`` is today's tree; tests/test_tree.py and
tests/test_softtreemax.py check it unchanged.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config, policies, softtreemax
from stmax_mjx.normalize import RunningStats
from stmax_mjx.tree import TreeShape, TreeShapeError, expand
from tests.test_tree import (
    ATOL,
    GAMMA,
    PRUNE_LEVEL,
    PRUNE_ROOT,
    RTOL,
    SCALE,
    _actions,
    _chain_state,
    _dm_control_reference,
    _grid_propose,
    _np,
    _paths,
    _plackett_luce_inclusion,
    _prune_propose,
    _prune_reward,
    _prune_score,
    _prune_step,
    _root,
    _task,
)

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py

NAME, BRANCHING, M = "cartpole-swingup", (3, 2), 3


@functools.cache
def _held_fn(m: int, branching: tuple[int, ...] = BRANCHING):
    task = _task(NAME)
    shape = TreeShape(branching, behaviour="proposal", edge_steps=m)

    def f(root, key):
        return expand(shape, jax.vmap(task.step), root, key, _grid_propose(shape), None, GAMMA,
                      task.action_low, task.action_high, SCALE, return_children=True)

    return jax.jit(f)


def test_shape_counts_task_steps_and_horizon():
    shape = TreeShape((16, 4, 2), max_width=32, edge_steps=4)
    assert shape.edges == 16 + 64 + 64 and shape.task_steps == 4 * (16 + 64 + 64)
    assert shape.horizon == 12 and shape.depth == 3
    assert TreeShape((8,)).edge_steps == 1 and TreeShape((8,)).task_steps == 8
    for bad in (0, -2, 1.5, True):
        with pytest.raises(TreeShapeError, match="edge_steps"):
            TreeShape((8,), edge_steps=bad)


def test_held_edges_equal_dm_control_repeating_each_action():
    """Every leaf of a (3, 2) tree with m = 3: its partial return is the per-control-step
    discounted sum of dm-control's rewards along the action sequence with each action held 3 steps,
    its observation dm-control's after the 6 steps; the children are the states after one step."""
    root = _root(NAME)
    tree, children = _np(_held_fn(M)(root, jax.random.key(0)))
    want_ret, want_obs = [], []
    for path in _paths(BRANCHING):
        held = [a for a in _actions(path) for _ in range(M)]
        rewards, ended, obs = _dm_control_reference(NAME, root, held)
        assert not ended.any()
        want_ret.append(SCALE * sum(GAMMA**t * r for t, r in enumerate(rewards)))
        want_obs.append(obs)
    np.testing.assert_allclose(tree.partial_return, want_ret, rtol=RTOL, atol=SCALE * ATOL)
    np.testing.assert_allclose(tree.leaf_obs, np.stack(want_obs), rtol=RTOL, atol=ATOL)
    assert tree.alive.all() and tree.valid.all()
    for k in range(BRANCHING[0]):  # executing a candidate is one control step of it
        _, _, obs = _dm_control_reference(NAME, root, [_actions((k, 0))[0]])
        np.testing.assert_allclose(children.obs[k], obs, rtol=RTOL, atol=ATOL)
    # the leaf bootstraps with the discount of the whole path, gamma^(d m)
    w = np.linspace(-1, 1, len(want_ret)).astype(np.float32)
    g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, GAMMA, TreeShape(BRANCHING,
                                 edge_steps=M).horizon)
    np.testing.assert_allclose(g, tree.partial_return + GAMMA ** (len(BRANCHING) * M) * w, rtol=1e-6)


def _chain_terminating(state, action):
    """``x' = x + a``, reward ``1 + x'``, terminated once ``x' > 0.5``."""
    x = state.data + action[0]
    return state.replace(data=x, obs=x[None], reward=1.0 + x, terminated=x > 0.5)


@pytest.mark.parametrize("m", [1, 2, 4])
def test_termination_inside_an_edge_ends_the_path_there(m):
    """On the chain, a Python loop over each leaf's held actions: the terminating step pays its
    reward, nothing after it does, and the leaf is not alive; other leaves sum every step."""
    shape = TreeShape((3, 2), behaviour="proposal", edge_steps=m)
    lo, hi = np.array([-2.0], np.float32), np.array([2.0], np.float32)
    tree = _np(jax.jit(lambda k: expand(shape, jax.vmap(_chain_terminating), _chain_state(0.0), k,
                                        _prune_propose, None, GAMMA, lo, hi))(jax.random.key(0)))
    want_ret, want_alive, want_x = [], [], []
    for k in range(3):
        for j in range(2):
            x, total, alive = 0.0, 0.0, True
            for t, a in enumerate([PRUNE_ROOT[k]] * m + [PRUNE_LEVEL[j]] * m):
                x += a
                if alive:
                    total += GAMMA**t * (1.0 + x)
                    alive = x <= 0.5
            want_ret.append(total)
            want_alive.append(alive)
            want_x.append(x)
    if m > 1:  # some path terminates inside its first edge, after its first step
        assert not all(want_alive) and any(want_alive)
    np.testing.assert_allclose(tree.partial_return, want_ret, rtol=1e-5)
    np.testing.assert_array_equal(tree.alive, want_alive)
    np.testing.assert_allclose(tree.leaf_obs[:, 0], want_x, rtol=1e-5, atol=1e-6)


def test_pruning_priorities_use_the_discount_of_the_held_path():
    """(3, 2) pruned to 3 leaves with m = 2: survivors are drawn from softmax(R + gamma^(2 m) W) with
    R the per-step discounted sum over the held actions (NumPy here), exact inclusion probabilities."""
    m = 2
    shape = TreeShape((3, 2), behaviour="proposal", max_width=3, edge_steps=m)
    lo, hi = np.array([-2.0], np.float32), np.array([2.0], np.float32)
    score = lambda obs: 2.0 * jnp.sin(2.0 * obs[:, 0]) + obs[:, 0]  # noqa: E731, _prune_score

    def one(key):
        return expand(shape, jax.vmap(_prune_step), _chain_state(0.0), key, _prune_propose, score,
                      GAMMA, lo, hi)

    n = 20000
    trees = _np(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(3), n)))
    ret, x_leaf = [], []
    for k in range(3):
        for j in range(2):
            x, total = 0.0, 0.0
            for t, a in enumerate([PRUNE_ROOT[k]] * m + [PRUNE_LEVEL[j]] * m):
                x += a
                total += GAMMA**t * _prune_reward(x)
            ret.append(total)
            x_leaf.append(x)
    ret, x_leaf = np.array(ret), np.array(x_leaf)
    want = _plackett_luce_inclusion(ret + GAMMA ** (2 * m) * _prune_score(x_leaf), 3)
    assert np.ptp(want) > 0.3
    idx = np.abs(trees.leaf_obs[..., 0][..., None] - x_leaf.astype(np.float32)).argmin(-1)
    np.testing.assert_allclose(trees.partial_return, ret[idx], rtol=1e-5, atol=1e-5)
    freq = np.bincount(idx.ravel(), minlength=6) / n
    se = np.sqrt(want * (1 - want) / n)
    np.testing.assert_allclose(freq, want, atol=float(4.5 * se.max()))


def test_policy_scales_logits_by_the_horizon_and_executes_one_step():
    """A TreePolicy with edge_steps m: its logits are beta (gamma^-H R + W) averaged per candidate
    (C) with H = depth x m, the executed action reaches task.step's state, and a decision costs
    edges x m task steps in training (+1 in evaluation). One expansion, compiled once (pendulum:
    the cheapest physics to compile)."""
    m, name = 2, "pendulum-swingup"
    cfg = config.load(name, preset="cpu", overrides=[
        "tree.depth=2", "tree.branching=[3,2]", f"tree.edge_steps={m}", "env.num_envs=4"])
    task = _task(name)
    policy = policies.make(cfg, task)
    assert policy.shape.horizon == 4
    assert policy.training_task_steps_per_decision == (3 + 6) * m
    assert policy.task_steps_per_decision == (3 + 6) * m + 1
    params = policy.init(jax.random.key(0), jax.random.key(1))
    stats = RunningStats.create(task.obs_size)
    states = jax.vmap(task.reset)(jax.random.split(jax.random.key(2), 4))

    @jax.jit
    def run(key):
        out = policy.act(params, stats, states.obs, states, key, "sample")
        tree = out.record["tree"]  # leaf observations normalised, as the logits saw them
        return out, policy.leaf_score(params, tree.leaf_obs), jax.vmap(task.step)(states, out.action)

    out, w, stepped = jax.device_get(run(jax.random.key(5)))
    tree, logits = out.record["tree"], out.record["logits"]
    np.testing.assert_allclose(out.next_state.obs, stepped.obs, rtol=1e-5, atol=1e-5)
    beta, gamma = float(np.exp(params["log_beta"])), cfg.ppo.gamma
    ret = np.asarray(tree.partial_return, np.float64)
    x = beta * (gamma**-4 * ret + np.where(np.asarray(tree.alive), np.asarray(w, np.float64), 0.0))
    for e in range(4):
        for k in range(3):
            sel = np.asarray(tree.leaf_candidate[e]) == k
            np.testing.assert_allclose(logits[e, k], x[e][sel].mean(), rtol=1e-4, atol=1e-3)


def test_config_refuses_bad_edge_steps_in_one_line():
    for bad in ("0", "-1"):
        with pytest.raises(config.ConfigError, match=r"^tree.edge_steps: must be > 0"):
            config.load("cartpole-swingup", overrides=["tree.depth=1", f"tree.edge_steps={bad}"])
    with pytest.raises(config.ConfigError, match="tree.edge_steps: expected an integer"):
        config.load("cartpole-swingup", overrides=["tree.edge_steps=2.5"])
    cfg = config.load("cartpole-swingup", overrides=["tree.depth=1"])
    assert cfg.tree.edge_steps == 1
