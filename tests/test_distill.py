"""Distillation (`tree.distill_coef`): the loss term -sum_k p_k log pi_phi(a_k|s) that moves the
proposal towards the tree's acting-time distribution over its root candidates.

One rollout of a depth-1 tree (K = 4) on pendulum-swingup is stored; every loss below runs on it.

1. The term's value against NumPy: p is the softmax of the logits the rollout stored (checked to be
   the acting ones: their log-softmax at the chosen candidate is the stored acting log-probability),
   log pi_phi the squashed Gaussian's density written out in float64 from the actor's mean and std;
   the loss at coefficient c is the loss at 0 plus c times that cross-entropy.
2. Its gradient, alone (zero advantages, no value or entropy terms): one small step raises
   sum_k p_k log pi_phi(a_k|s) (evaluated in NumPy), and with p concentrated on one candidate per
   state the proposal's mean moves towards that candidate.
3. At coefficient 0 the loss and its gradient do not depend on the stored logits at all: bit for
   bit the same with NaN logits (which any arithmetic use of them would spread).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from stmax_mjx import config, train
from stmax_mjx.ppo import PPO, gae

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py

TINY = {
    "task": "pendulum-swingup",
    "env": {"num_envs": 4, "reset_pool": 8},
    "network": {"policy_hidden": [8], "value_hidden": [8]},
    "ppo": {"num_steps": 4, "num_epochs": 2, "num_minibatches": 2},
    "eval": {"every": 0},
}


def _cfg(ppo=None, **tree):
    data = {**TINY, "ppo": {**TINY["ppo"], **(ppo or {})},
            "tree": {"depth": 1, "branching": [4], "beta_init": 2.0, **tree}}
    return config.from_dict(data)


@functools.cache
def _ppo(coef: float, alone: bool = False) -> PPO:
    """PPO at distillation weight ``coef``; ``alone``: no value or entropy terms in the loss."""
    return PPO(_cfg({"vf_coef": 0.0, "ent_coef": 0.0} if alone else None, distill_coef=coef))


@functools.cache
def _collected():
    """(train state, minibatch of the whole rollout: 16 decisions)."""
    ppo = _ppo(0.0)
    ts = jax.jit(ppo.init)(jax.random.key(0))
    ts, batch, _ = jax.jit(ppo.collect)(ts)
    p = ppo.cfg.ppo
    adv, target = gae(batch.reward, batch.value, batch.next_value, batch.terminated, batch.done,
                      p.gamma, p.gae_lambda)
    mb = {"obs": batch.obs, "log_prob": batch.log_prob, "advantage": adv, "target": target,
          "record": batch.record}
    return ts, jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), mb)


@functools.cache
def _loss(ppo: PPO):
    return jax.jit(jax.value_and_grad(ppo.loss, has_aux=True))


def _np_log_density(ppo: PPO, params, mb) -> np.ndarray:
    """(B, K) float64 log-density of each stored candidate squash(u_k) under the actor at ``params``:
    the Gaussian's log-density of u minus log |d squash / du| = log((hi - lo) / 2 (1 - tanh(u)^2))."""
    mu, std = (np.asarray(x, np.float64)[:, None] for x in ppo.policy.proposal(params, mb["obs"]))
    u = np.asarray(mb["record"]["tree"].u, np.float64)
    lo, hi = (np.asarray(x, np.float64) for x in (ppo.task.action_low, ppo.task.action_high))
    gauss = -0.5 * ((u - mu) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    jac = np.log((hi - lo) / 2 * (1 - np.tanh(u) ** 2))
    return (gauss - jac).sum(-1)


def _np_softmax(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _np_target(ppo: PPO, params, mb, p) -> float:
    """mean_b sum_k p_bk log pi_phi(a_bk|s_b): what distillation raises."""
    return float(np.mean(np.sum(p * _np_log_density(ppo, params, mb), -1)))


def test_distillation_loss_is_the_cross_entropy_of_the_stored_tree_distribution():
    ts, mb = _collected()
    logits = np.asarray(mb["record"]["logits"], np.float64)
    assert logits.shape == (16, 4) and np.ptp(_np_softmax(logits), -1).max() > 0.05
    # the stored logits are the acting ones: the acting log-probability (snis at the acting
    # parameters: no correction) is their log-softmax at the chosen candidate
    choice = np.asarray(mb["record"]["choice"])
    acting = np.log(_np_softmax(logits))[np.arange(16), choice]
    np.testing.assert_allclose(np.asarray(mb["log_prob"])[:, 0], acting, rtol=1e-5, atol=1e-6)
    ce = -_np_target(_ppo(0.0), ts.params, mb, _np_softmax(logits))
    (base, m0), _ = _loss(_ppo(0.0))(ts.params, mb)
    np.testing.assert_allclose(float(m0["distill_loss"]), ce, rtol=1e-5)  # logged at 0 too
    for coef in (0.5, 2.0):
        (total, m), _ = _loss(_ppo(coef))(ts.params, mb)
        np.testing.assert_allclose(float(m["distill_loss"]), ce, rtol=1e-5)
        np.testing.assert_allclose(float(total - base), coef * ce, rtol=1e-4)


def _distill_step(mb, logits, lr):
    """Parameters after one SGD step on the loss with distillation alone (coefficient 1, zero
    advantages, no value or entropy terms); the step moves only the actor."""
    ts, _ = _collected()
    ppo = _ppo(1.0, alone=True)
    mb = {**mb, "advantage": jnp.zeros_like(mb["advantage"]),
          "record": {**mb["record"], "logits": jnp.asarray(logits, jnp.float32)}}
    (_, m), g = _loss(ppo)(ts.params, mb)
    assert float(m["pg_loss"]) == 0.0
    for name in ("critic", "log_beta"):
        assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g[name])), name
    return ppo, ts.params, jax.tree.map(lambda p, d: p - lr * d, ts.params, g)


def test_one_step_of_distillation_raises_the_likelihood_of_the_tree_distribution():
    _, mb = _collected()
    p = _np_softmax(mb["record"]["logits"])
    ppo, before, after = _distill_step(mb, mb["record"]["logits"], 1e-2)
    gain = _np_target(ppo, after, mb, p) - _np_target(ppo, before, mb, p)
    assert gain > 1e-4, gain


@pytest.mark.parametrize("which", ["largest", "smallest"])
def test_distillation_towards_one_candidate_moves_the_proposal_mean_to_it(which):
    """p all on one candidate per state, the one of largest (or smallest) pre-squash action: the
    mean moves up (or down) towards it, whatever the tree's own distribution."""
    _, mb = _collected()
    u_all = np.asarray(mb["record"]["tree"].u)[..., 0]  # (B, K), one action dimension
    target = np.argmax(u_all, -1) if which == "largest" else np.argmin(u_all, -1)
    logits = np.where(np.arange(4) == target[:, None], 30.0, 0.0)
    ppo, before, after = _distill_step(mb, logits, 3e-2)
    u = u_all[np.arange(16), target]

    def distance(params):
        mu, _ = ppo.policy.proposal(params, mb["obs"])
        return np.abs(np.asarray(mu)[:, 0] - u)

    d0, d1 = distance(before), distance(after)
    assert np.mean(d1) < np.mean(d0) - 1e-3, (np.mean(d0), np.mean(d1))
    assert np.sum(d1 < d0) >= 12, (d0, d1)  # per state, nearly everywhere (one shared network)


def test_coefficient_zero_never_reads_the_stored_logits():
    ts, mb = _collected()
    nan = {**mb, "record": {**mb["record"], "logits": jnp.full_like(mb["record"]["logits"], jnp.nan)}}
    (l0, m0), g0 = _loss(_ppo(0.0))(ts.params, mb)
    (l1, m1), g1 = _loss(_ppo(0.0))(ts.params, nan)
    assert np.isfinite(float(l0)) and np.isnan(float(m1["distill_loss"]))  # only the metric sees them
    np.testing.assert_array_equal(np.asarray(l0), np.asarray(l1))
    for k in m0:
        if k != "distill_loss":
            np.testing.assert_array_equal(np.asarray(m0[k]), np.asarray(m1[k]), err_msg=k)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    (l2, _), _ = _loss(_ppo(0.5))(ts.params, nan)
    assert np.isnan(float(l2))  # a positive coefficient does read them


def test_distill_coef_is_a_documented_key_on_by_default(tmp_path):
    assert config.TreeConfig().distill_coef == 0.1
    assert config.load("pendulum-swingup").tree.distill_coef == 0.1
    assert config.load("pendulum-swingup", overrides=["tree.distill_coef=0"]).tree.distill_coef == 0.0
    assert "cross-entropy" in config.field_docs()["tree.distill_coef"]
    with pytest.raises(config.ConfigError, match="tree.distill_coef: must be >= 0"):
        _cfg(distill_coef=-0.1)
    # a run written before the key existed trained without distillation, and reads back so
    data = config.to_dict(_cfg())
    del data["tree"]["distill_coef"]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    assert train.load_run_config(tmp_path).tree.distill_coef == 0.0
    data["tree"]["distill_coef"] = 0.5  # one that has it keeps its value
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    assert train.load_run_config(tmp_path).tree.distill_coef == 0.5
