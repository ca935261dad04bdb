"""Tree expansion (`stmax_mjx.tree.expand`) against brute force in C MuJoCo.

With a finite candidate set and a deterministic behaviour policy (a ``propose`` that returns a fixed
action grid by node index: root candidate ``k`` takes ``ROOT[k]``, the ``j``-th copy of a node at
level ``l`` takes ``LEVEL[l][j]``) every leaf of the tree is one known action sequence. Each sequence
is replayed from the same root state two independent ways in float64 C MuJoCo:

* dm-control itself: ``task.dm_control_env()``, the state set inside ``physics.reset_context()``,
  then per edge ``task.before_step`` / ``physics.step(n_sub_steps)`` / ``task.get_reward`` exactly as
  ``control.Environment.step`` does (legacy stepping: position stages fresh after each step);
* bare ``mujoco.mj_step`` on ``task.mj_model`` (the model MJX runs), ``n_substeps`` steps, then
  ``mj_step1`` so that the position stage is fresh, and a NumPy reward written here from dm-control's
  formula.

Tolerances: the two float64 references agree to 1e-9; the float32 MJX tree agrees with them to
``RTOL = 1e-4`` relative (``ATOL = 1e-5`` absolute, in reward units) on partial returns and leaf
observations over depth 2-3.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control.rl.control import flatten_observation
from dm_control.utils import rewards as dm_rewards

import tasks
from stmax_mjx import softtreemax
from stmax_mjx.tree import TreeShape, expand, flat_batched

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py

RTOL, ATOL = 1e-4, 1e-5
GAMMA = 0.9
SCALE = 2.0  # reward_scale: partial returns are in scaled units
# Deterministic action grids: ROOT[k] is root candidate k; LEVEL[l][j] the action of copy j at level l+2.
ROOT = (-1.0, 0.25, 0.9)
LEVEL = ((0.6, -0.4, 0.1), (-0.8, 0.5))
# Root states (qpos, qvel): mid-swing for cartpole, near the 8-degree upright band for pendulum so
# that the sparse reward is 1 on some paths and 0 on others.
ROOTS = {"cartpole-swingup": ([0.3, 1.1], [0.8, -2.0]), "pendulum-swingup": ([0.11], [0.9])}


@functools.cache
def _task(name: str) -> tasks.Task:
    return tasks.load(name)


@functools.cache
def _env(name: str):
    return _task(name).dm_control_env(seed=0)


def _grid_propose(shape: TreeShape):
    """``propose`` returning the fixed grid: the level is recognised by the (static) frontier size."""
    level_of = {shape.num_candidates: 0}
    width = shape.num_candidates
    for level, b in enumerate(shape.branching[1:], start=1):
        assert width * b not in level_of, "frontier sizes must identify the level"
        level_of[width * b] = level
        width = shape.widths()[level]

    def propose(obs, key):
        del key
        n = obs.shape[0]
        level = level_of[n]
        grid = ROOT if level == 0 else LEVEL[level - 1][: shape.branching[level]]
        grid = jnp.asarray(grid, jnp.float32)
        action = jnp.tile(grid, n // grid.shape[0])[:, None]  # node i takes grid[i % b]
        return action, action, jnp.full((n,), -0.5 * level - 1.0)

    return propose


def _nan_step(task: tasks.Task, nan_actions: tuple[float, ...]):
    """``task.step`` whose physics becomes NaN when the action is one of ``nan_actions``."""
    def step(state, action):
        bad = jnp.any(jnp.asarray(nan_actions, jnp.float32) == action[0]) if nan_actions else False
        qvel = jnp.where(bad, jnp.nan, state.data.qvel)
        return task.step(state.replace(data=state.data.replace(qvel=qvel)), action)
    return step


@functools.cache
def _expand_fn(name: str, branching: tuple[int, ...], max_width: int = 0,
               nan_actions: tuple[float, ...] = (), with_score: bool = False):
    """Jitted ``(root, key, reward_scale) -> Tree`` with the grid proposal."""
    task = _task(name)
    shape = TreeShape(branching, behaviour="proposal", max_width=max_width)
    step = jax.vmap(_nan_step(task, nan_actions))
    score = (lambda obs: obs[:, 0]) if with_score else None

    def f(root, key, scale):
        return expand(shape, step, root, key, _grid_propose(shape), score, GAMMA, task.action_low,
                      task.action_high, scale)

    return jax.jit(f)


@functools.cache
def _root(name: str, step: int = 0) -> tasks.State:
    """A real MJX state (built by `Task.state_from_dm_control`: forwarded) at ``ROOTS[name]``."""
    task, env = _task(name), _env(name)
    env.reset()
    qpos, qvel = ROOTS[name]
    with env.physics.reset_context():
        env.physics.data.qpos[:] = qpos
        env.physics.data.qvel[:] = qvel
        env.physics.data.ctrl[:] = 0.3
        env.physics.data.time = 1.25
    return task.state_from_dm_control(env.physics, step=step)


def _paths(branching: tuple[int, ...]) -> list[tuple[int, ...]]:
    """Index paths ``(k, j_2, ..., j_d)`` in the leaf order of an unpruned tree."""
    return list(itertools.product(*(range(b) for b in branching)))


def _actions(path: tuple[int, ...]) -> list[float]:
    return [ROOT[path[0]]] + [LEVEL[lv][j] for lv, j in enumerate(path[1:])]


def _set_root(data, root: tasks.State) -> None:
    d = jax.device_get(root.data)
    data.qpos[:] = np.asarray(d.qpos, np.float64)
    data.qvel[:] = np.asarray(d.qvel, np.float64)
    data.ctrl[:] = np.asarray(d.ctrl, np.float64)
    if data.act.size:
        data.act[:] = np.asarray(d.act, np.float64)
    data.time = float(d.time)


def _dm_control_reference(name: str, root: tasks.State, actions: list[float]):
    """(rewards, ended after each edge, final flat observation) from dm-control's own stepping."""
    task, env = _task(name), _env(name)
    physics = env.physics
    assert env._n_sub_steps == task.n_substeps
    with physics.reset_context():
        _set_root(physics.data, root)
    rewards, ended, step = [], [], int(root.step)
    for a in actions:
        env.task.before_step(np.array([a]), physics)
        physics.step(env._n_sub_steps)
        env.task.after_step(physics)
        rewards.append(float(env.task.get_reward(physics)))
        step += 1
        ended.append(step >= task.episode_length or env.task.get_termination(physics) is not None)
    obs = flatten_observation(env.task.get_observation(physics))["observations"]
    return np.array(rewards), np.array(ended), np.asarray(obs, np.float64)


def _numpy_reward(name: str, m: mujoco.MjModel, d: mujoco.MjData) -> float:
    """dm-control's reward formulas on a C MjData."""
    tol = dm_rewards.tolerance
    if name == "cartpole-swingup":
        upright = (d.xmat[m.body("pole_1").id, 8] + 1) / 2
        centered = (1 + tol(d.qpos[0], margin=2)) / 2
        small_control = (4 + tol(d.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic")[0]) / 5
        small_velocity = (1 + tol(d.qvel[1:], margin=5).min()) / 2
        return float(upright * small_control * small_velocity * centered)
    if name == "pendulum-swingup":
        return float(tol(d.xmat[m.body("pole").id, 8], bounds=(np.cos(np.deg2rad(8)), 1)))
    raise KeyError(name)


def _mj_step_reference(name: str, root: tasks.State, actions: list[float]):
    """(rewards, pole cosines) from bare ``mujoco.mj_step`` on ``task.mj_model``."""
    task = _task(name)
    m = task.mj_model
    d = mujoco.MjData(m)
    _set_root(d, root)
    mujoco.mj_forward(m, d)
    rewards, cosines = [], []
    pole = m.body("pole_1" if name.startswith("cartpole") else "pole").id
    for a in actions:
        d.ctrl[:] = np.clip(a, task.action_low, task.action_high)
        for _ in range(task.n_substeps):
            mujoco.mj_step(m, d)
        mujoco.mj_step1(m, d)  # position stage of the new state, as dm-control's legacy step
        rewards.append(_numpy_reward(name, m, d))
        cosines.append(float(d.xmat[pole, 8]))
    return np.array(rewards), np.array(cosines)


def _discounted(rewards: np.ndarray, ended: np.ndarray) -> float:
    """``sum_t gamma^t r_t`` up to and including the edge that ended the episode."""
    total = 0.0
    for t, r in enumerate(rewards):
        total += GAMMA**t * r
        if ended[t]:
            break
    return total


def _np(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


# -- shapes --------------------------------------------------------------------------------------


@pytest.mark.parametrize("branching, max_width, widths, edges", [
    ((16,), 0, (16,), 16),
    ((16, 4), 0, (16, 64), 16 + 64),
    ((16, 4, 2), 0, (16, 64, 128), 16 + 64 + 128),
    ((16, 4, 2, 2), 0, (16, 64, 128, 256), 16 + 64 + 128 + 256),
    ((64, 4), 0, (64, 256), 64 + 256),
    ((16, 4, 2), 32, (16, 32, 32), 16 + 64 + 64),         # 64 -> 32 kept; 32 x 2 = 64 -> 32
    ((16, 4, 2, 2), 100, (16, 64, 100, 100), 16 + 64 + 128 + 200),
    ((64, 4), 64, (64, 64), 64 + 256),
    ((3, 3, 2), 5, (3, 5, 5), 3 + 9 + 10),
])
def test_tree_shape_widths_and_edges_match_hand_count(branching, max_width, widths, edges):
    shape = TreeShape(branching, max_width=max_width)
    assert shape.widths() == widths
    assert shape.edges == edges
    assert shape.depth == len(branching) and shape.num_candidates == branching[0]
    assert shape.num_leaves == widths[-1]


def test_tree_shape_rejects_bad_widths():
    with pytest.raises(ValueError, match="positive"):
        TreeShape((4, 0))
    with pytest.raises(ValueError, match="behaviour"):
        TreeShape((4,), behaviour="greedy")
    with pytest.raises(ValueError, match="below the root"):
        TreeShape((8, 2), max_width=4)


# -- brute force -----------------------------------------------------------------------------------

BRUTE = {"cartpole-swingup": (3, 2, 2), "pendulum-swingup": (3, 3, 2)}


@pytest.mark.parametrize("name", list(BRUTE))
def test_expanded_returns_equal_c_mujoco(name):
    branching = BRUTE[name]
    task, root = _task(name), _root(name)
    tree = _np(_expand_fn(name, branching)(root, jax.random.key(0), SCALE))
    paths = _paths(branching)
    L, K = len(paths), branching[0]
    assert tree.candidates.shape == (K, 1) and tree.u.shape == (K, 1) and tree.log_prob.shape == (K,)
    assert tree.leaf_obs.shape == (L, task.obs_size)
    for x in (tree.partial_return, tree.alive, tree.leaf_candidate, tree.valid):
        assert x.shape == (L,)
    np.testing.assert_array_equal(tree.candidates[:, 0], np.float32(ROOT))
    np.testing.assert_array_equal(tree.log_prob, -1.0)  # passed through from the proposal
    assert tree.leaf_candidate.dtype == np.int32
    want_ret, want_obs, all_rewards = [], [], []
    for path in paths:
        rewards, ended, obs = _dm_control_reference(name, root, _actions(path))
        mj_rewards, cosines = _mj_step_reference(name, root, _actions(path))
        np.testing.assert_allclose(mj_rewards, rewards, rtol=1e-9, atol=1e-12)  # the references agree
        if name == "pendulum-swingup":  # the sparse reward is a step: stay clear of its edge
            assert np.min(np.abs(cosines - np.cos(np.deg2rad(8)))) > 1e-4
        assert not ended.any()
        want_ret.append(SCALE * _discounted(rewards, ended))
        want_obs.append(obs)
        all_rewards.extend(rewards)
    if name == "pendulum-swingup":
        assert 0 < np.mean(all_rewards) < 1, "the root should make some rewards 1 and some 0"
    np.testing.assert_allclose(tree.partial_return, want_ret, rtol=RTOL, atol=SCALE * ATOL)
    np.testing.assert_allclose(tree.leaf_obs, np.stack(want_obs), rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(tree.leaf_candidate, [p[0] for p in paths])
    assert tree.alive.all() and tree.valid.all()
    # The leaf score bootstraps alive leaves: G = R + gamma^d W.
    w = np.linspace(-1, 1, L).astype(np.float32)
    g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, GAMMA, len(branching))
    np.testing.assert_allclose(g, tree.partial_return + GAMMA ** len(branching) * w, rtol=1e-6)


@pytest.mark.parametrize("edges_left", [1, 2])
def test_time_limit_inside_the_tree_does_not_end_a_path(edges_left):
    """Root ``edges_left`` steps before the time limit: the edge that reaches it truncates the
    episode, but the tree's paths go on through it (every reward summed, every leaf bootstraps),
    as dm-control's own stepping past the limit gives."""
    name, branching = "cartpole-swingup", BRUTE["cartpole-swingup"]
    task = _task(name)
    root = _root(name, step=task.episode_length - edges_left)
    assert not bool(root.done)
    tree = _np(_expand_fn(name, branching)(root, jax.random.key(0), SCALE))
    assert tree.alive.all() and tree.valid.all()
    for i, path in enumerate(_paths(branching)):
        rewards, ended, obs = _dm_control_reference(name, root, _actions(path))
        assert ended.tolist() == [t >= edges_left - 1 for t in range(len(branching))]
        want = SCALE * sum(GAMMA**t * r for t, r in enumerate(rewards))
        np.testing.assert_allclose(tree.partial_return[i], want, rtol=RTOL, atol=SCALE * ATOL)
        np.testing.assert_allclose(tree.leaf_obs[i], obs, rtol=RTOL, atol=ATOL)
    w = np.full(tree.partial_return.shape, 123.0, np.float32)
    g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, GAMMA, len(branching))
    np.testing.assert_allclose(g, tree.partial_return + GAMMA ** len(branching) * w, rtol=1e-6)


def _terminating_step(state, action):
    """Chain ``x' = x + a``, reward ``1 + x'``, terminated once ``x' > 0.35``."""
    x = state.data + action[0]
    return state.replace(data=x, obs=x[None], reward=1.0 + x, terminated=x > 0.35)


def test_termination_inside_the_tree_ends_the_path():
    """The step that terminates still pays its reward; the path then sums nothing more and its
    leaf does not bootstrap (hand-computed returns on the chain, PRUNE_* action grids)."""
    shape = TreeShape((3, 2), behaviour="proposal")
    lo, hi = np.array([-2.0], np.float32), np.array([2.0], np.float32)
    tree = _np(jax.jit(lambda k: expand(shape, jax.vmap(_terminating_step), _chain_state(0.0), k,
                                        _prune_propose, None, GAMMA, lo, hi))(jax.random.key(0)))
    want_ret, want_alive = [], []
    for k in range(3):
        for j in range(2):
            x1 = PRUNE_ROOT[k]
            x2 = x1 + PRUNE_LEVEL[j]
            if x1 > 0.35:
                want_ret.append(1 + x1)
                want_alive.append(False)
            else:
                want_ret.append(1 + x1 + GAMMA * (1 + x2))
                want_alive.append(x2 <= 0.35)
    assert not all(want_alive) and any(want_alive) and sum(not a for a in want_alive) > 2
    np.testing.assert_allclose(tree.partial_return, want_ret, rtol=1e-6)
    np.testing.assert_array_equal(tree.alive, want_alive)
    assert tree.valid.all()


def test_nonfinite_nodes_are_masked_out():
    """Actions -1.0 (root candidate 0) and -0.4 (copy 1 at level 2) make the physics NaN: those
    leaves are invalid, everything stays finite, and candidate 0 gets probability 0."""
    name, branching = "pendulum-swingup", (3, 3)
    root = _root(name)
    tree = _np(_expand_fn(name, branching, nan_actions=(-1.0, -0.4))(root, jax.random.key(0), SCALE))
    paths = _paths(branching)
    want_valid = np.array([p[0] != 0 and p[1] != 1 for p in paths])
    np.testing.assert_array_equal(tree.valid, want_valid)
    assert np.isfinite(tree.partial_return).all() and np.isfinite(tree.leaf_obs).all()
    assert not tree.alive[~want_valid].any()  # a non-finite step also ends the episode
    for i in np.flatnonzero(want_valid):
        rewards, ended, obs = _dm_control_reference(name, root, _actions(paths[i]))
        np.testing.assert_allclose(tree.partial_return[i], SCALE * _discounted(rewards, ended),
                                   rtol=RTOL, atol=SCALE * ATOL)
        np.testing.assert_allclose(tree.leaf_obs[i], obs, rtol=RTOL, atol=ATOL)
    w = np.asarray(tree.leaf_obs[:, 0])
    g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, GAMMA, 2)
    for variant in softtreemax.VARIANTS:
        lg = np.asarray(softtreemax.logits(g, tree.leaf_candidate, tree.valid, 3, 1.5, GAMMA, 2,
                                           variant))
        p = np.asarray(jax.nn.softmax(lg))
        assert p[0] == 0.0 and np.isclose(p.sum(), 1.0, atol=1e-6)
        x = 1.5 * GAMMA**-2 * np.asarray(g, np.float64)
        for k in (1, 2):
            sel = want_valid & (tree.leaf_candidate == k)
            assert sel.sum() == 2
            want = x[sel].mean() if variant == "C" else np.log(np.mean(np.exp(x[sel])))
            np.testing.assert_allclose(lg[k], want, rtol=1e-5, atol=1e-5)


def test_pruning_keeps_max_width_valid_nodes_with_their_root_candidates():
    """(3, 3, 2) pruned to 5 nodes per level, root candidate 0 non-finite: every survivor is a valid
    node of the unpruned tree (found by brute force) with its own root candidate and return."""
    name, branching, width = "cartpole-swingup", (3, 3, 2), 5
    root = _root(name)
    fn = _expand_fn(name, branching, max_width=width, nan_actions=(-1.0,), with_score=True)
    paths = _paths(branching)
    ref = {}
    for path in paths:
        rewards, ended, obs = _dm_control_reference(name, root, _actions(path))
        ref[path] = (SCALE * _discounted(rewards, ended), obs)
    obs_all = np.stack([ref[p][1] for p in paths])
    seen = set()
    for seed in range(4):
        tree = _np(fn(root, jax.random.key(seed), SCALE))
        assert tree.partial_return.shape == (width,) and tree.leaf_obs.shape[0] == width
        assert tree.valid.all(), "6 valid nodes at level 2 >= max_width: no invalid survivor"
        assert tree.alive.all()
        survivors = []
        for i in range(width):
            dist = np.abs(obs_all - tree.leaf_obs[i]).max(axis=1)
            j = int(np.argmin(dist))
            assert dist[j] < 1e-4 and np.sort(dist)[1] > 1e-3, "a survivor is one unpruned leaf"
            path = paths[j]
            assert path[0] != 0
            assert tree.leaf_candidate[i] == path[0]
            np.testing.assert_allclose(tree.partial_return[i], ref[path][0], rtol=RTOL,
                                       atol=SCALE * ATOL)
            np.testing.assert_allclose(tree.leaf_obs[i], ref[path][1], rtol=RTOL, atol=ATOL)
            survivors.append(path)
        assert len(set(survivors)) == width, "sampled without replacement"
        seen.update(survivors)
    assert len(seen) > width, "different keys prune differently"


def _plackett_luce_inclusion(priority: np.ndarray, keep: int) -> np.ndarray:
    """P(node i is among ``keep`` nodes drawn one by one without replacement, each draw with
    probability proportional to ``exp(priority)`` among the nodes not yet drawn), by enumerating
    every ordered draw (float64)."""
    w = np.exp(priority - priority.max())
    incl = np.zeros(len(w))
    for seq in itertools.permutations(range(len(w)), keep):
        p, left = 1.0, w.sum()
        for i in seq:
            p *= w[i] / left
            left -= w[i]
        incl[list(seq)] += p
    return incl


PRUNE_ROOT, PRUNE_LEVEL = (-0.6, 0.1, 0.7), (0.3, -0.5)


def _prune_reward(x):
    return 1.5 * np.cos(3.0 * x)


def _prune_score(x):
    return 2.0 * np.sin(2.0 * x) + x


def _prune_step(state, action):
    x = state.data + action[0]
    return state.replace(data=x, obs=x[None], reward=jnp.asarray(1.5, jnp.float32) * jnp.cos(3.0 * x))


def _prune_propose(obs, key):
    """Root candidate k takes PRUNE_ROOT[k]; copy j of a level-1 node takes PRUNE_LEVEL[j]."""
    del key
    n = obs.shape[0]
    grid = jnp.asarray(PRUNE_ROOT if n == 3 else PRUNE_LEVEL, jnp.float32)
    a = jnp.tile(grid, n // grid.shape[0])[:, None]
    return a, a, jnp.zeros((n,))


def test_pruning_draws_survivors_from_the_softmax_of_return_plus_leaf_score():
    """A (3, 2) tree pruned to 3 of its 6 leaves on a deterministic chain (``x' = x + a``, reward
    ``1.5 cos 3x'``): over many keys, how often each leaf survives matches the exact inclusion
    probabilities of drawing 3 without replacement from ``softmax(R + gamma^2 W(x))``, with R the
    discounted rewards along the path and W the score, both computed here in NumPy from the
    actions; the survivors keep their root candidates."""
    shape = TreeShape((3, 2), behaviour="proposal", max_width=3)
    lo, hi = np.array([-2.0], np.float32), np.array([2.0], np.float32)
    score = lambda obs: 2.0 * jnp.sin(2.0 * obs[:, 0]) + obs[:, 0]  # noqa: E731, _prune_score
    root = _chain_state(0.0)

    def one(key):
        return expand(shape, jax.vmap(_prune_step), root, key, _prune_propose, score, GAMMA, lo, hi)

    n = 20000
    trees = _np(jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(11), n)))
    leaves = [(k, j) for k in range(3) for j in range(2)]
    x1 = np.array([PRUNE_ROOT[k] for k, _ in leaves])
    x2 = x1 + np.array([PRUNE_LEVEL[j] for _, j in leaves])
    ret = _prune_reward(x1) + GAMMA * _prune_reward(x2)
    want = _plackett_luce_inclusion(ret + GAMMA**2 * _prune_score(x2), 3)
    assert np.ptp(want) > 0.5, "the priorities must make the inclusion probabilities far from uniform"
    # which unpruned leaf each survivor is, by its position
    idx = np.abs(trees.leaf_obs[..., 0][..., None] - x2.astype(np.float32)).argmin(-1)  # (n, 3)
    np.testing.assert_allclose(trees.leaf_obs[..., 0], x2[idx], atol=1e-6)
    assert (np.sort(idx, axis=1)[:, 1:] != np.sort(idx, axis=1)[:, :-1]).all(), "without replacement"
    np.testing.assert_array_equal(trees.leaf_candidate, np.array([k for k, _ in leaves])[idx])
    np.testing.assert_allclose(trees.partial_return, ret[idx], rtol=1e-5, atol=1e-5)
    freq = np.bincount(idx.ravel(), minlength=6) / n
    se = np.sqrt(want * (1 - want) / n)
    np.testing.assert_allclose(freq, want, atol=float(4.5 * se.max()))


# -- behaviour policies (on a 1-D chain whose leaf position is the sum of its actions) -------------


def _chain_state(x):
    x = jnp.asarray(x, jnp.float32)
    return tasks.State(data=x, obs=x[None], reward=jnp.zeros((), jnp.float32),
                       terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
                       step=jnp.zeros((), jnp.int32), aux={}, nonfinite=jnp.zeros((), bool))


def _chain_step(state, action):
    return _chain_state(state.data + action[0])


def _noisy_propose(obs, key):
    """Proposal N(0.1, 0.05^2) in [-1, 1]; log-prob of the sample."""
    n = obs.shape[0]
    u = 0.1 + 0.05 * jax.random.normal(key, (n, 1))
    return u, jnp.clip(u, -1, 1), -0.5 * ((u[:, 0] - 0.1) / 0.05) ** 2


@pytest.mark.parametrize("behaviour", ["gaussian", "uniform"])
def test_behaviour_actions_inside_the_tree(behaviour):
    """Level-2 actions: parent action + N(0, (sigma * half-width)^2) clipped to the box, or uniform in
    the box."""
    shape = TreeShape((16, 256), behaviour=behaviour, gaussian_sigma=0.25)
    lo, hi = np.array([-1.0], np.float32), np.array([1.0], np.float32)
    x0 = 0.5
    tree = _np(jax.jit(lambda k: expand(shape, jax.vmap(_chain_step), _chain_state(x0), k,
                                        _noisy_propose, None, GAMMA, lo, hi))(jax.random.key(4)))
    parent = tree.candidates[tree.leaf_candidate, 0]
    second = tree.leaf_obs[:, 0] - x0 - parent  # the level-2 action of each leaf
    assert (second >= -1 - 1e-5).all() and (second <= 1 + 1e-5).all()
    n = second.size
    if behaviour == "gaussian":  # parents within ~0.1 +- 0.2: clipping at +-1 is > 2.8 sigma away
        noise = second - parent
        np.testing.assert_allclose(noise.mean(), 0, atol=4 * 0.25 / np.sqrt(n))
        np.testing.assert_allclose(noise.std(), 0.25, rtol=0.05)
    else:
        np.testing.assert_allclose(second.mean(), 0, atol=4 * np.sqrt(1 / 3 / n))
        np.testing.assert_allclose(second.var(), 1 / 3, rtol=0.1)


def test_flat_batched_step_equals_the_vmapped_step_on_one_flat_batch():
    """Under vmap over roots and seeds, `flat_batched` runs the step once on the flattened batch
    (the shapes it is traced with say so) and gives the vmapped step's results, unbatched and
    empty leaves included; so does a pruned tree expanded with it."""
    seen = []

    def step(states, actions):
        seen.append(actions.shape)
        return {"x": states["x"] + actions[:, 0], "c": states["c"] * 2, "e": states["e"]}

    flat = flat_batched(step)
    n, seeds, roots = 3, 2, 4
    x = jnp.arange(seeds * roots * n, dtype=jnp.float32).reshape(seeds, roots, n)
    states = {"x": x, "c": jnp.ones((n,)), "e": jnp.zeros((seeds, roots, n, 0))}
    actions = jnp.ones((seeds, roots, n, 1))
    axes = ({"x": 0, "c": None, "e": 0}, 0)
    inner = {"x": 0, "c": None, "e": 0}
    want = jax.vmap(jax.vmap(step, in_axes=(inner, 0)), in_axes=axes)(states, actions)
    seen.clear()
    got = jax.jit(jax.vmap(jax.vmap(flat, in_axes=(inner, 0)), in_axes=axes))(states, actions)
    assert seen[-1] == (seeds * roots * n, 1)  # traced last on the flat batch (a vmap: (n, 1))
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])

    shape = TreeShape((3, 2, 2), behaviour="gaussian", max_width=4)
    lo, hi = jnp.array([-1.0]), jnp.array([1.0])

    def trees(step_fn, x0, key):
        return expand(shape, step_fn, _chain_state(x0), key, _noisy_propose, lambda o: o[:, 0],
                      GAMMA, lo, hi)

    x0 = jnp.linspace(-0.5, 0.5, 5)
    keys = jax.random.split(jax.random.key(7), 5)
    a = jax.jit(jax.vmap(functools.partial(trees, jax.vmap(_chain_step))))(x0, keys)
    b = jax.jit(jax.vmap(functools.partial(trees, flat_batched(jax.vmap(_chain_step)))))(x0, keys)
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(u, np.float64), np.asarray(v, np.float64), rtol=1e-6)
