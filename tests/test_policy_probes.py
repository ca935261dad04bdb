"""The acting policy against probes whose answers are known without the code under test.

1. Log-probability: the density that `PPO.act` reports for its own samples (squashed Gaussian, two
   action dimensions with different boxes) integrates to each cell's area under the importance
   identity ``E_{a ~ act}[1{a in cell} / p(a)] = |cell|``; the tree's candidates carry the same
   density.
2. Learning at depth > 0: on a one-step bandit (reward ``1 - (a - 0.4)^2``, known optimum 1 at
   ``a = 0.4``) the tree sees each candidate's exact reward; PPO at depth 1 and depth 2 reaches the
   optimum within a small budget, and its executed policy beats the proposal alone (the policy that
   ignores the tree's logits: one candidate drawn uniformly) at the same parameters.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config
from stmax_mjx.ppo import PPO
from tests.probes import Bandit

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py


class Bandit2D(Bandit):
    """The bandit with two action dimensions and unequal boxes (only its action space is used)."""

    action_size = 2
    action_low = np.array([-2.0, 0.5], np.float32)
    action_high = np.array([1.0, 1.5], np.float32)

    def step(self, state, action):
        return super().step(state, action[:1])


def _cfg(depth: int = 0, iterations: int = 1, **tree) -> config.Config:
    return config.from_dict({
        "env": {"num_envs": 32, "reset_pool": 64},
        "network": {"policy_hidden": [32, 32], "value_hidden": [32, 32]},
        "ppo": {"num_steps": 16, "num_epochs": 4, "num_minibatches": 4, "reward_scaling": 1.0,
                "gamma": 0.9, "learning_rate": 3e-3, "ent_coef": 0.0},
        "eval": {"num_envs": 512},
        "train": {"total_env_steps": 32 * 16 * iterations},
        "tree": {"depth": depth, **tree},
    })


# -- 1. log-probability -----------------------------------------------------------------------------


def _shifted_params(ppo: PPO, key: jax.Array):
    """Initial parameters with the actor's output bias set so that the pre-squash mean is
    (0.7, -0.4) and the std (0.6, 0.9): far from the initial mean 0 and std 1."""
    params = jax.jit(ppo.init)(key).params
    dense = params["actor"]["params"]["MLP_0"]
    last = sorted(dense, key=lambda n: int(n.split("_")[1]))[-1]
    offset = np.log(np.expm1(1.0 - ppo.cfg.network.min_std))  # the actor's softplus offset
    want_std = np.array([0.6, 0.9]) - ppo.cfg.network.min_std
    raw = np.log(np.expm1(want_std)) - offset
    bias = jnp.asarray(np.concatenate([[0.7, -0.4], raw]), jnp.float32)
    kernel = jnp.zeros_like(dense[last]["kernel"])  # no dependence on the observation
    return {**params, "actor": {"params": {"MLP_0": {**dense, last: {"kernel": kernel, "bias": bias}}}}}


def _cell_integrals(actions: np.ndarray, log_prob: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    cells: int = 4, margin: float = 0.1):
    """Importance estimates of each cell's area (a grid over the box shrunk by ``margin`` of its
    width on each side), their standard errors and the true areas."""
    edges = [np.linspace(l + margin * (h - l), h - margin * (h - l), cells + 1)
             for l, h in zip(lo, hi, strict=True)]
    inv_p = np.exp(-log_prob.astype(np.float64))
    est, se, area = [], [], []
    for i in range(cells):
        for j in range(cells):
            inside = ((actions[:, 0] >= edges[0][i]) & (actions[:, 0] < edges[0][i + 1])
                      & (actions[:, 1] >= edges[1][j]) & (actions[:, 1] < edges[1][j + 1]))
            x = np.where(inside, inv_p, 0.0)
            est.append(x.mean())
            se.append(x.std() / np.sqrt(len(x)))
            area.append((edges[0][i + 1] - edges[0][i]) * (edges[1][j + 1] - edges[1][j]))
    return np.array(est), np.array(se), np.array(area)


def test_log_prob_of_act_is_the_density_of_its_samples():
    task = Bandit2D()
    ppo = PPO(_cfg(), task=task)
    params = _shifted_params(ppo, jax.random.key(0))
    obs = jnp.zeros((200_000, task.obs_size))
    action, u, logp = jax.jit(ppo.policy.sample_proposal)(params, obs, jax.random.key(1))
    mean, std = ppo.policy.proposal(params, obs[:1])
    np.testing.assert_allclose(mean[0], [0.7, -0.4], rtol=1e-5)
    np.testing.assert_allclose(std[0], [0.6, 0.9], rtol=1e-5)
    action, logp = np.asarray(action), np.asarray(logp)
    assert (action >= task.action_low).all() and (action <= task.action_high).all()
    est, se, area = _cell_integrals(action, logp, task.action_low, task.action_high)
    assert (se < 0.05 * area).all(), "enough samples to tell a wrong density"
    np.testing.assert_allclose(est, area, atol=float(5 * se.max()))


def test_tree_candidates_carry_the_proposal_density():
    task = Bandit2D()
    ppo = PPO(_cfg(depth=1, branching=[64]), task=task)
    ts = jax.jit(ppo.init)(jax.random.key(0))
    params = _shifted_params(ppo, jax.random.key(0))
    tree = jax.jit(ppo.policy.expand)(params, ts.obs_stats, _first_states(ts, 3000), jax.random.key(2))
    cand = np.asarray(tree.candidates).reshape(-1, 2)
    logp = np.asarray(tree.log_prob).reshape(-1)
    est, se, area = _cell_integrals(cand, logp, task.action_low, task.action_high)
    assert (se < 0.05 * area).all()
    np.testing.assert_allclose(est, area, atol=float(5 * se.max()))


def _first_states(ts, n):
    """``n`` copies of the first env's state (the proposal ignores the observation here)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x[0], (n,) + x.shape[1:]), ts.env.env)


# -- 2. learning at depth > 0 on the bandit -----------------------------------------------------------


EVAL_AT = (0, 5, 20)


@functools.cache
def _learning_curve(depth: int, distill_coef: float = 0.0):
    """{iteration: (tree returns by mode, returns of the proposal alone)} of a bandit run (without
    distillation unless ``distill_coef``: the proposal then learns only through the tree)."""
    task = Bandit()
    branching = [8] if depth == 1 else [8, 2]
    ppo = PPO(_cfg(depth, EVAL_AT[-1], branching=branching, beta_init=5.0, distill_coef=distill_coef),
              task=task)
    ts = jax.jit(ppo.init)(jax.random.key(0))
    step, evaluate = jax.jit(ppo.iteration), jax.jit(ppo.evaluate)
    curve = {}
    for it in range(EVAL_AT[-1] + 1):
        if it in EVAL_AT:
            tree = {m: float(r.mean()) for m, r in jax.device_get(evaluate(ts, jax.random.key(it))).items()}
            obs = ts.obs_stats.normalize(jax.random.normal(jax.random.key(100 + it), (512, task.obs_size)))
            action, _, _ = ppo.policy.sample_proposal(ts.params, obs, jax.random.key(200 + it))
            curve[it] = (tree, float(np.mean(1.0 - (np.asarray(action[:, 0]) - task.best) ** 2)))
        if it < EVAL_AT[-1]:
            ts, _ = step(ts)
    return curve


@pytest.mark.parametrize("depth", [1, 2])
def test_tree_policy_learns_the_bandit_and_beats_its_proposal(depth):
    curve = _learning_curve(depth)
    for it, (tree, proposal) in curve.items():
        print(f"depth {depth} iteration {it}: tree {tree}, proposal alone {proposal:.4f}")
    final, first = curve[EVAL_AT[-1]][0], curve[0][0]
    assert final["sample"] > 0.99 and final["mean"] > 0.99, "the optimum is 1"
    assert final["sample"] > first["sample"] + 0.05, "training improves the tree policy"
    for it in EVAL_AT[:-1]:  # while the proposal is still broad, the tree's choice is far better
        tree, proposal = curve[it]
        assert 1 - tree["sample"] < 0.5 * (1 - proposal), it
    assert final["sample"] > curve[EVAL_AT[-1]][1] - 2e-3


def test_distillation_moves_the_proposal_to_the_bandits_optimum_sooner():
    """The default distillation (0.1) trains the proposal towards the tree's choices: alone, it is
    nearer the optimum early in training than the proposal of the same run without it."""
    coef = config.TreeConfig().distill_coef
    assert coef > 0
    on, off = _learning_curve(1, coef), _learning_curve(1, 0.0)
    for it in EVAL_AT:
        print(f"iteration {it}: proposal alone {on[it][1]:.4f} with distillation, {off[it][1]:.4f} without")
    assert on[0][1] == off[0][1]  # the same initialisation
    assert 1 - on[EVAL_AT[1]][1] < 0.5 * (1 - off[EVAL_AT[1]][1])
    assert on[EVAL_AT[-1]][0]["sample"] > 0.99  # and the tree still learns the optimum


# -- 3. pruning inside PPO ---------------------------------------------------------------------------


class Chain(Bandit):
    """``x' = x + a``, observation ``(x, x^2)``, reward 0, no episode end: a leaf's priority in
    pruning is its leaf score alone."""

    episode_length = 100

    def reset(self, key):
        x = jax.random.normal(key, ())
        return self._state(jnp.stack([x, x * x]), 0.0, 0, False, False)

    def step(self, state, action):
        x = state.obs[0] + action[0]
        return self._state(jnp.stack([x, x * x]), 0.0, state.step + 1, False, False)


def test_pruning_inside_ppo_keeps_the_leaves_of_highest_leaf_score():
    """The value leaf scaled by 10^6 dominates the Gumbel noise of pruning: a (3, 4) tree pruned to
    6 keeps exactly the 6 of the unpruned tree's 12 leaves (same key, same actions) whose critic
    value is highest."""
    task = Chain()
    pruned, full = (PPO(_cfg(2, branching=[3, 4], max_width=w, leaf="value"), task=task) for w in (6, 0))
    ts = jax.jit(pruned.init)(jax.random.key(0))
    dense = ts.params["critic"]["params"]["MLP_0"]
    last = sorted(dense, key=lambda n: int(n.split("_")[1]))[-1]
    scaled = {k: 1e6 * v for k, v in dense[last].items()}
    params = {**ts.params, "critic": {"params": {"MLP_0": {**dense, last: scaled}}}}
    states = jax.tree.map(lambda x: x[:4], ts.env.env)
    key = jax.random.key(3)
    small = jax.device_get(jax.jit(pruned.policy.expand)(params, ts.obs_stats, states, key))
    big = jax.device_get(jax.jit(full.policy.expand)(params, ts.obs_stats, states, key))
    assert small.leaf_obs.shape == (4, 6, 2) and big.leaf_obs.shape == (4, 12, 2)
    w = np.asarray(full.policy.value(params, ts.obs_stats.normalize(big.leaf_obs)))
    for e in range(4):
        order = np.argsort(-w[e])
        assert w[e, order[5]] - w[e, order[6]] > 30, "a clear gap between kept and dropped leaves"
        kept = {tuple(np.round(o, 5)) for o in small.leaf_obs[e]}
        assert kept == {tuple(np.round(o, 5)) for o in big.leaf_obs[e, order[:6]]}
        np.testing.assert_array_equal(np.sort(small.leaf_candidate[e]),
                                      np.sort(big.leaf_candidate[e, order[:6]]))
