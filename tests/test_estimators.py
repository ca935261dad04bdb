"""The tree policy's policy-gradient estimators against the gradient of what the policy executes.

On a one-step bandit (smooth reward of a 1-D or 2-D action in a box) a depth-1 tree sees each
candidate's exact reward, so the executed policy is: draw K candidates from the squashed Gaussian
proposal N(mu, sigma^2), pick k* ~ softmax(beta / gamma * R(a_k)). Its expected reward

    J(mu, sigma) = E_{eps}[ sum_k softmax(beta / gamma * R(a_k))_k R(a_k) ],  a_k = squash(mu + sigma eps_k)

is differentiated here by the pathwise (reparameterisation) gradient of a large Monte Carlo with
autodiff, independently of the policy's code. Each estimator's mean over many decisions,
``E[grad log P(record) * (R(a_k*) - b)]`` with the log-probability parts of `TreePolicy.terms`, is
compared with it: ``exact`` within Monte Carlo error; ``snis`` at beta = 0 equals (1 - 1/K) times the
true gradient (its closed form there), and at beta = 3 its bias is reported.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config, policies
from stmax_mjx.normalize import RunningStats
from tests.probes import Bandit

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py

GAMMA = 0.9
MU = {1: np.array([0.3]), 2: np.array([0.3, -0.5])}
SIGMA = {1: np.array([0.6]), 2: np.array([0.6, 0.9])}


class SmoothBandit(Bandit):
    """Reward ``1 - sum_i w_i (a_i - c_i)^2`` of an A-dimensional action in [-1, 1]^A."""

    def __init__(self, action_size: int):
        self.action_size = action_size
        self.action_low = -np.ones(action_size, np.float32)
        self.action_high = np.ones(action_size, np.float32)
        self.centre = np.array([0.4, -0.2][:action_size], np.float32)
        self.weight = np.array([1.0, 0.5][:action_size], np.float32)

    def reward(self, a):
        return 1.0 - jnp.sum(self.weight * (a - self.centre) ** 2, axis=-1)

    def step(self, state, action):
        return self._state(state.obs, self.reward(action), state.step + 1, True, False)


def _squash(u):
    return jnp.tanh(u)  # the box [-1, 1]: lo + (tanh(u) + 1) / 2 (hi - lo)


def pathwise_gradient(task, mu, sigma, K, beta, n=400_000, seed=0):
    """(dJ/dmu, dJ/dsigma) and their standard errors, by autodiff through reparameterised samples."""
    eps = jax.random.normal(jax.random.key(seed), (n, K, task.action_size))

    def per_sample(m, s, e):
        a = _squash(m + s * e)
        r = task.reward(a)
        return jnp.sum(jax.nn.softmax(beta / GAMMA * r) * r)

    g = jax.jit(jax.vmap(jax.grad(per_sample, argnums=(0, 1)), in_axes=(None, None, 0)))(
        jnp.asarray(mu, jnp.float32), jnp.asarray(sigma, jnp.float32), eps)
    g = np.concatenate([np.asarray(g[0]), np.asarray(g[1])], axis=1)
    return g.mean(0), g.std(0) / np.sqrt(n)


@functools.cache
def _policy(action_size: int, K: int, estimator: str) -> policies.TreePolicy:
    cfg = config.from_dict({
        "ppo": {"gamma": GAMMA, "reward_scaling": 1.0},
        "tree": {"depth": 1, "branching": [K], "leaf": "value", "estimator": estimator},
    })
    policy = policies.TreePolicy(cfg, SmoothBandit(action_size))

    def proposal(params, obs):  # the proposal N(mu, sigma^2), whatever the observation
        shape = obs.shape[:-1] + (action_size,)
        return (jnp.broadcast_to(params["actor"]["mu"], shape),
                jnp.broadcast_to(params["actor"]["sigma"], shape))

    policy.proposal = proposal
    return policy


@functools.cache
def _estimate_fn(action_size: int, K: int, estimator: str, chunks: int, per_chunk: int):
    policy = _policy(action_size, K, estimator)
    task = policy.task
    stats = RunningStats.create(task.obs_size)

    def chunk(params, key):
        k_reset, k_act = jax.random.split(key)
        states = jax.vmap(task.reset)(jax.random.split(k_reset, per_chunk))
        act = policy.act(params, stats, states.obs, states, k_act, "sample")
        r = task.reward(act.action)
        adv = r - jnp.mean(r)

        def surrogate(actor):
            p = {**params, "actor": actor}
            logp = policy.terms(p, states.obs, act.record).log_prob
            return jnp.mean(jnp.sum(logp, axis=-1) * adv)

        g = jax.grad(surrogate)(params["actor"])
        return jnp.concatenate([g["mu"], g["sigma"]]), jnp.mean(r)

    return jax.jit(jax.vmap(chunk, in_axes=(None, 0)))


def estimator_gradient(action_size, K, beta, estimator, chunks=64, per_chunk=4096, seed=1):
    """Mean of the estimator's gradient w.r.t. (mu, sigma) over chunks x per_chunk decisions, its
    standard error over chunks, and the executed policy's mean reward."""
    policy = _policy(action_size, K, estimator)
    params = policy.init(jax.random.key(0), jax.random.key(1))  # the critic: W is unused (terminal)
    params = {**params, "log_beta": jnp.log(jnp.float32(max(beta, 1e-12))),
              "actor": {"mu": jnp.asarray(MU[action_size], jnp.float32),
                        "sigma": jnp.asarray(SIGMA[action_size], jnp.float32)}}
    g, r = _estimate_fn(action_size, K, estimator, chunks, per_chunk)(
        params, jax.random.split(jax.random.key(seed), chunks))
    g = np.asarray(g, np.float64)
    return g.mean(0), g.std(0) / np.sqrt(chunks), float(np.mean(r))


CASES = [(a, k, b) for a in (1, 2) for k in (2, 8) for b in (0.0, 3.0)]


@pytest.mark.parametrize("action_size, K, beta", CASES)
def test_exact_estimator_is_unbiased_and_snis_is_as_stated(action_size, K, beta):
    task = _policy(action_size, K, "exact").task
    true, true_se = pathwise_gradient(task, MU[action_size], SIGMA[action_size], K, beta)
    exact, exact_se, _ = estimator_gradient(action_size, K, beta, "exact")
    snis, snis_se, _ = estimator_gradient(action_size, K, beta, "snis")
    se = np.sqrt(exact_se**2 + true_se**2)
    print(f"A={action_size} K={K} beta={beta}: true {np.round(true, 4)}, exact {np.round(exact, 4)} "
          f"(se {np.round(exact_se, 4)}), snis {np.round(snis, 4)}, snis/true {np.round(snis / true, 3)}")
    assert np.abs(true).max() > 10 * se.max(), "the Monte Carlo must resolve the gradient"
    np.testing.assert_allclose(exact, true, atol=float(4.5 * se.max()))
    if beta == 0.0:  # k* uniform: E[snis] = (1 - 1/K) * true, exactly
        np.testing.assert_allclose(snis, (1 - 1 / K) * true,
                                   atol=float(4.5 * np.sqrt(snis_se**2 + true_se**2).max()))


# -- depth 2, behaviour proposal: the inner actions' densities are part of `exact` ---------------
#
# A 1-D chain x' = x + a (a in [-1, 1]), reward r(x') = 1 - (x' - C)^2, from x0; the proposal's mean
# depends on the observation, mu(x) = m0 + m1 x, with a free sigma. A (K, b) tree with leaf score 0
# has logits l_k = beta gamma^-2 mean_i (r(x1_k) + gamma r(x2_ki)), where x1_k = x0 + a_k and the
# b actions below candidate k are drawn from the proposal at x1_k. The decision's reward is
# r(x1_k*), so the executed policy's expected reward is
#
#     J(m0, m1, sigma) = E_{eps, eta}[ sum_k softmax(l)_k r(x1_k) ]
#
# (reparameterised: a_k = tanh(mu(x0) + sigma eps_k), a_ki = tanh(mu(x1_k) + sigma eta_ki)),
# differentiated pathwise with autodiff, independently of the policy's code. Its inner actions
# move the logits, so an estimator that leaves their densities out is biased (the test measures it).

CHAIN_X0, CHAIN_C = 0.2, 0.6
CHAIN_PARAMS = {"m0": 0.1, "m1": -0.5, "sigma": 0.5}
CHAIN_CASES = [(2, 2, 3.0), (4, 2, 3.0)]


class Chain(Bandit):
    """The chain above, from ``CHAIN_X0``; observation [x], never terminating."""

    obs_size = 1
    episode_length = 100

    @staticmethod
    def reward(x):
        return 1.0 - (x - CHAIN_C) ** 2

    def reset(self, key):
        return self._state(jnp.full((1,), CHAIN_X0, jnp.float32), 0.0, 0, False, False)

    def step(self, state, action):
        x = state.obs[0] + action[0]
        return self._state(x[None], self.reward(x), state.step + 1, False, False)


def chain_pathwise_gradient(K, b, beta, n=400_000, seed=0):
    """(dJ/dm0, dJ/dm1, dJ/dsigma) of the chain's executed policy and their standard errors."""
    k1, k2 = jax.random.split(jax.random.key(seed))
    eps, eta = jax.random.normal(k1, (n, K)), jax.random.normal(k2, (n, K, b))

    def per_sample(p, e, h):
        x1 = CHAIN_X0 + jnp.tanh(p[0] + p[1] * CHAIN_X0 + p[2] * e)  # (K,)
        x2 = x1[:, None] + jnp.tanh(p[0] + p[1] * x1[:, None] + p[2] * h)  # (K, b)
        r1 = Chain.reward(x1)
        logits = beta / GAMMA**2 * jnp.mean(r1[:, None] + GAMMA * Chain.reward(x2), axis=1)
        return jnp.sum(jax.nn.softmax(logits) * r1)

    p = jnp.asarray([CHAIN_PARAMS[k] for k in ("m0", "m1", "sigma")], jnp.float32)
    g = np.asarray(jax.jit(jax.vmap(jax.grad(per_sample), in_axes=(None, 0, 0)))(p, eps, eta))
    return g.mean(0), g.std(0) / np.sqrt(n)


@functools.cache
def _chain_policy(K: int, b: int, inner: bool, max_width: int = 0) -> policies.TreePolicy:
    cfg = config.from_dict({
        "ppo": {"gamma": GAMMA, "reward_scaling": 1.0, "normalize_obs": False},
        "tree": {"depth": 2, "branching": [K, b], "leaf": "value", "estimator": "exact",
                 "behaviour": "proposal", "max_width": max_width},
    })
    policy = policies.TreePolicy(cfg, Chain())
    assert policy.store_inner
    policy.store_inner = inner  # False: the estimator as it was, without the inner densities

    def proposal(params, obs):  # N(m0 + m1 x, sigma^2)
        a = params["actor"]
        return a["m0"] + a["m1"] * obs, jnp.broadcast_to(a["sigma"], obs.shape)

    policy.proposal = proposal
    policy.leaf_score = lambda params, obs: jnp.zeros(obs.shape[:-1], obs.dtype)
    return policy


def _chain_params(policy, beta):
    params = policy.init(jax.random.key(0), jax.random.key(1))
    return {**params, "log_beta": jnp.log(jnp.float32(beta)),
            "actor": {k: jnp.float32(v) for k, v in CHAIN_PARAMS.items()}}


@functools.cache
def _chain_estimate_fn(K: int, b: int, inner: bool, per_chunk: int):
    policy = _chain_policy(K, b, inner)
    task = policy.task
    stats = RunningStats.create(task.obs_size)

    def chunk(params, key):
        states = jax.vmap(task.reset)(jax.random.split(key, per_chunk))
        act = policy.act(params, stats, states.obs, states, key, "sample")
        r = task.reward(CHAIN_X0 + act.action[:, 0])
        adv = r - jnp.mean(r)

        def surrogate(actor):
            logp = policy.terms({**params, "actor": actor}, states.obs, act.record).log_prob
            return jnp.mean(jnp.sum(logp, axis=-1) * adv)

        g = jax.grad(surrogate)(params["actor"])
        return jnp.stack([g["m0"], g["m1"], g["sigma"]])

    return jax.jit(jax.vmap(chunk, in_axes=(None, 0)))


def chain_estimator_gradient(K, b, beta, inner, chunks=64, per_chunk=4096, seed=1):
    policy = _chain_policy(K, b, inner)
    g = _chain_estimate_fn(K, b, inner, per_chunk)(
        _chain_params(policy, beta), jax.random.split(jax.random.key(seed), chunks))
    g = np.asarray(g, np.float64)
    return g.mean(0), g.std(0) / np.sqrt(chunks)


@pytest.mark.parametrize("K, b, beta", CHAIN_CASES)
def test_exact_estimator_is_unbiased_at_depth_two_with_proposal_actions(K, b, beta):
    true, true_se = chain_pathwise_gradient(K, b, beta)
    exact, exact_se = chain_estimator_gradient(K, b, beta, inner=True)
    old, old_se = chain_estimator_gradient(K, b, beta, inner=False)
    se = np.sqrt(exact_se**2 + true_se**2)
    print(f"K={K} b={b} beta={beta}: true {np.round(true, 4)} (se {np.round(true_se, 4)}), exact "
          f"{np.round(exact, 4)} (se {np.round(exact_se, 4)}), without the inner densities "
          f"{np.round(old, 4)} (se {np.round(old_se, 4)})")
    assert np.abs(true).max() > 10 * se.max(), "the Monte Carlo must resolve the gradient"
    np.testing.assert_allclose(exact, true, atol=float(4.5 * se.max()))
    # the test has the power to see what the inner densities add: without them, dJ/dm1 (the
    # proposal's dependence on the observation, felt only below the root here) is off
    old_err = np.abs(old - true) / np.sqrt(old_se**2 + true_se**2)
    assert old_err.max() > 6, f"without the inner densities the bias should show: {old_err}"


def test_exact_log_prob_at_depth_two_is_the_records_density_at_acting_parameters():
    """At the acting parameters the update's parts equal the acting ones, and the candidate part is
    the sum of the root candidates' and the live inner edges' squashed-Gaussian log-densities,
    recomputed here in NumPy from the stored actions and observations; pruning (leaf value) keeps
    the drawn edges of pruned nodes in the record."""
    K, b, M = 2, 3, 4
    policy = _chain_policy(K, b, True, M)
    policy.store_inner = True
    params = _chain_params(policy, 3.0)
    task, stats = policy.task, RunningStats.create(1)
    states = jax.vmap(task.reset)(jax.random.split(jax.random.key(3), 16))
    act = jax.jit(lambda k: policy.act(params, stats, states.obs, states, k, "sample"))(
        jax.random.key(4))
    tree = act.record["tree"]
    assert tree.inner_u.shape == (16, policy.shape.inner_edges, 1) == (16, K * b, 1)
    terms = jax.jit(lambda p: policy.terms(p, states.obs, act.record))(params)
    np.testing.assert_allclose(terms.log_prob, act.log_prob, atol=1e-5)

    def log_density(u, x):
        mu, s = CHAIN_PARAMS["m0"] + CHAIN_PARAMS["m1"] * x, CHAIN_PARAMS["sigma"]
        return (-0.5 * ((u - mu) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
                - np.log(1 - np.tanh(u) ** 2))

    u, x = np.asarray(tree.inner_u[..., 0], np.float64), np.asarray(tree.inner_obs[..., 0], np.float64)
    want = (log_density(np.asarray(tree.u[..., 0], np.float64), CHAIN_X0).sum(-1)
            + np.where(np.asarray(tree.inner_live), log_density(u, x), 0.0).sum(-1))
    np.testing.assert_allclose(np.asarray(act.log_prob)[:, 0], want, rtol=1e-5, atol=1e-4)
    # the inner edges were drawn at the candidates' children: x1 = x0 + a_k, b copies each
    np.testing.assert_allclose(x, np.repeat(CHAIN_X0 + np.asarray(tree.candidates[..., 0]), b, axis=1),
                               atol=1e-6)


def test_exact_refuses_pruning_whose_priorities_have_policy_parameters():
    base = {"ppo": {"gamma": GAMMA}, "tree": {"depth": 2, "branching": [2, 4], "max_width": 4,
                                             "estimator": "exact"}}
    for leaf in ("learned", "value_pg"):
        with pytest.raises(config.ConfigError, match="tree.estimator: exact cannot be exact"):
            config.from_dict(config.merge(base, {"tree": {"leaf": leaf}}))
    config.from_dict(config.merge(base, {"tree": {"leaf": "value"}}))  # stop-gradient critic
    config.from_dict(config.merge(base, {"tree": {"leaf": "learned", "max_width": 8}}))  # no pruning
    config.from_dict(config.merge(base, {"tree": {"leaf": "learned", "estimator": "snis"}}))


def test_tree_memory_counts_the_inner_edges_and_the_acting_leaf_scores():
    import tasks

    base = {"env": {"num_envs": 8}, "ppo": {"num_steps": 4, "num_minibatches": 1},
            "tree": {"depth": 2, "branching": [4, 3], "max_width": 8}}

    def mem(**tree):
        return config.tree_memory_bytes(config.from_dict(config.merge(base, {"tree": tree})))

    task = tasks.load(config.Config().task)
    E_T, inner, leaves = 8 * 4, 4 * 3, 8  # level 2's 12 edges are drawn before pruning to 8
    assert mem(estimator="exact") - mem() == 4 * E_T * inner * (task.action_size + task.obs_size + 1)
    assert mem(estimator="exact", behaviour="gaussian") == mem()  # no density to store
    assert mem(update_leaf="acting") - mem() == 4 * E_T * leaves
