"""The PPO learner against independent references: GAE against a Python loop, probe tasks whose
answers are known by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stmax_mjx import config, networks, policies
from stmax_mjx.normalize import RunningStats
from stmax_mjx.ppo import PPO, gae
from stmax_mjx.ppo import loss as ppo_loss
from tests.probes import Bandit, ConstantReward


def _gae_loop(reward, value, next_value, terminated, done, gamma, lam):
    T, E = reward.shape
    adv = np.zeros((T, E))
    for e in range(E):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t, e] else next_value[t, e]
            delta = reward[t, e] + gamma * bootstrap - value[t, e]
            running = delta + gamma * lam * (0.0 if done[t, e] else running)
            adv[t, e] = running
    return adv, adv + value


def test_gae_matches_python_loop_with_truncation_and_termination():
    rng = np.random.default_rng(0)
    T, E = 17, 5
    reward, value, next_value = (rng.normal(size=(T, E)) for _ in range(3))
    terminated = rng.random((T, E)) < 0.1
    truncated = (rng.random((T, E)) < 0.1) & ~terminated
    done = terminated | truncated
    assert terminated.any() and truncated.any()
    want_adv, want_target = _gae_loop(reward, value, next_value, terminated, done, 0.97, 0.9)
    adv, target = gae(*(jnp.asarray(x) for x in (reward, value, next_value, terminated, done)),
                      0.97, 0.9)
    np.testing.assert_allclose(adv, want_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(target, want_target, rtol=1e-5, atol=1e-5)


def test_running_stats_match_numpy():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (7, 50, 13)]
    stats = RunningStats.create(4)
    for b in batches:
        stats = stats.update(jnp.asarray(b, jnp.float32))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats.var, allx.var(0), rtol=1e-3)


def test_log_prob_is_exact_density_of_executed_action():
    """Integrate exp(log_prob) over the action box numerically: it must be 1."""
    mean, std = jnp.array([0.3]), jnp.array([0.8])
    lo, hi = np.array([-2.0]), np.array([1.0])
    a = np.linspace(lo[0] + 1e-6, hi[0] - 1e-6, 200001)
    t = (a - lo[0]) / (hi[0] - lo[0]) * 2 - 1
    u = np.arctanh(t)[:, None]
    density = np.exp(np.asarray(networks.log_prob(jnp.asarray(u), mean, std, lo, hi)))
    np.testing.assert_allclose(np.trapezoid(density, a), 1.0, atol=1e-3)
    np.testing.assert_allclose(networks.squash(jnp.asarray(u[:3]), lo, hi)[:, 0], a[:3], atol=1e-5)


def _probe_config(**ppo):
    return config.from_dict({
        "env": {"num_envs": 32, "reset_pool": 64},
        "network": {"policy_hidden": [32, 32], "value_hidden": [32, 32]},
        "ppo": {"num_steps": 16, "num_epochs": 4, "num_minibatches": 4, "reward_scaling": 1.0,
                **ppo},
    })


def _train(ppo: PPO, iterations: int):
    ts = jax.jit(ppo.init)(jax.random.key(0))
    step = jax.jit(ppo.iteration)
    for _ in range(iterations):
        ts, metrics = step(ts)
    return ts, metrics


def test_value_converges_to_constant_reward_return():
    gamma = 0.9
    ppo = PPO(_probe_config(gamma=gamma, learning_rate=3e-3, ent_coef=0.0), task=ConstantReward())
    ts, _ = _train(ppo, 150)
    obs = jax.random.normal(jax.random.key(5), (256, 2))
    values = ppo.policy.value(ts.params, ts.obs_stats.normalize(obs))
    np.testing.assert_allclose(float(values.mean()), 1.0 / (1 - gamma), rtol=0.05)
    assert float(values.std()) < 0.5


def test_policy_mean_converges_to_best_bandit_action():
    task = Bandit()
    ppo = PPO(_probe_config(gamma=0.0, learning_rate=3e-3, ent_coef=0.0), task=task)
    ts, _ = _train(ppo, 150)
    obs = ts.obs_stats.normalize(jax.random.normal(jax.random.key(6), (64, 2)))
    mean, _ = ppo.policy.proposal(ts.params, obs)
    action = np.asarray(networks.squash(mean, task.action_low, task.action_high))[:, 0]
    # The reward is 1 - (a - 0.4)^2, so the mean squared distance to 0.4 is the policy mean's regret.
    # Starting at a = 0 (regret 0.16), PPO's last steps still move the mean by a few hundredths
    # per observation (Adam at a fixed learning rate): the regret must fall below 0.0025.
    rms = float(np.sqrt(np.mean((action - task.best) ** 2)))
    assert rms < 0.05, f"policy mean {action.mean():.3f}, RMS distance to {task.best}: {rms:.3f}"


class _PartsPolicy(policies.GaussianPolicy):
    """A policy whose log-probability parts are parameters (B, P) and whose value is 0: the loss
    alone is under test."""

    def terms(self, params, obs, record):
        return policies.Terms(log_prob=params["lp"], entropy=jnp.zeros(()), bonus=jnp.zeros(()),
                              metrics={})

    def value(self, params, obs):
        return jnp.zeros(obs.shape[:-1])


def test_loss_clips_each_log_probability_part_on_its_own():
    """`ppo.loss` called alone on a hand-made minibatch of 2-part log-probabilities: each part's
    surrogate is ``min(rho A, clip(rho) A)`` (closed form), so the part whose ratio is past the clip
    range in the advantage's direction gets no gradient and the other gets ``-rho A / B``."""
    cfg = _probe_config(normalize_advantages=False, clip_eps=0.2).ppo
    policy = _PartsPolicy(config.from_dict({}), Bandit())
    old = jnp.zeros((2, 2))
    lp = jnp.log(jnp.array([[1.5, 1.0], [0.9, 0.5]]))  # ratios: (1.5, 1.0) and (0.9, 0.5)
    adv = jnp.array([2.0, -1.0])
    mb = {"obs": jnp.zeros((2, 2)), "record": {}, "log_prob": old, "advantage": adv,
          "target": jnp.zeros(2)}
    (total, metrics), grads = jax.value_and_grad(ppo_loss, argnums=1, has_aux=True)(
        policy, {"lp": lp}, mb, cfg)
    # sample 0 (A > 0): part 1 clipped at 1.2, part 2 at ratio 1; sample 1 (A < 0): part 1 at 0.9
    # (inside), part 2 clipped at 0.8 (min picks the clipped, larger -A term).
    want = -np.mean([1.2 * 2 + 1.0 * 2, 0.9 * -1 + 0.8 * -1])
    np.testing.assert_allclose(float(metrics["pg_loss"]), want, rtol=1e-6)
    np.testing.assert_allclose(float(total), want, rtol=1e-6)
    np.testing.assert_allclose(grads["lp"], [[0.0, -1.0 * 2 / 2], [-0.9 * -1 / 2, 0.0]], atol=1e-6)
    whole = np.array([1.5, 0.45])  # the product of each sample's ratios
    np.testing.assert_allclose(float(metrics["approx_kl"]), np.mean(whole - 1 - np.log(whole)), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["clip_frac"]), np.mean(np.abs(whole - 1) > 0.2))
