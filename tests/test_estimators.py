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
