"""The SoftTreeMax distribution (`stmax_mjx.softtreemax`) and its PPO training (`stmax_mjx.ppo`).

1. C and E logits against a NumPy loop, on random trees with invalid leaves, candidates without a
   valid leaf, and rows without any (float64 reference, ``rtol = 1e-5``).
2. Reduction to the paper: on a deterministic chain MDP with 3 actions, a proposal that enumerates
   the actions and a behaviour that enumerates them again at every level (so the leaves are every
   action sequence once: the uniform behaviour's expectation is the mean over leaves), the tree's
   distribution equals the paper's C- and E-SoftTreeMax (Eqs. 3-4), computed here by exhaustive
   enumeration without the tree.
3. PPO: at the acting parameters the correction term is zero (ratio 1 to float32 rounding,
   approx_kl 0), its gradient matches central differences (float64) and is the self-normalised
   proposal gradient; depth 0 trains bit for bit like the default config whatever the other tree
   keys say.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmax_mjx import config, networks, softtreemax
from stmax_mjx.policies import GaussianPolicy
from stmax_mjx.ppo import PPO, gae
from stmax_mjx.tree import TreeShape, expand
from tasks.base import State

pytestmark = pytest.mark.usefixtures("no_cache_writes")  # see tests/conftest.py

# -- 1. logits against NumPy ---------------------------------------------------------------------


def _np_logits(G, cand, valid, K, beta, gamma, depth, variant):
    B, _ = G.shape
    out = np.zeros((B, K))
    x = beta * gamma ** (-depth) * G.astype(np.float64)
    for b in range(B):
        if not valid[b].any():
            continue  # no valid leaf at all: uniform
        for k in range(K):
            sel = valid[b] & (cand[b] == k)
            if not sel.any():
                out[b, k] = softtreemax.NO_LEAF
            elif variant == "C":
                out[b, k] = x[b, sel].mean()
            else:
                m = x[b, sel].max()
                out[b, k] = m + np.log(np.mean(np.exp(x[b, sel] - m)))
    return out


def _random_tree(seed, B=7, L=24, K=5, spread=3.0):
    rng = np.random.default_rng(seed)
    G = rng.normal(0, spread, (B, L)).astype(np.float32)
    cand = rng.integers(0, K, (B, L)).astype(np.int32)
    valid = rng.random((B, L)) < 0.7
    valid[1, cand[1] == 2] = False      # a candidate without a valid leaf
    valid[2] = False                    # no valid leaf at all
    valid[3, cand[3] != 4] = False      # only candidate 4 has leaves
    return G, cand, valid, K


@pytest.mark.parametrize("variant", softtreemax.VARIANTS)
@pytest.mark.parametrize("beta, gamma, depth, spread", [(1.0, 0.99, 1, 1.0), (2.5, 0.9, 3, 3.0),
                                                        (40.0, 0.95, 2, 5.0)])
def test_logits_match_numpy(variant, beta, gamma, depth, spread):
    G, cand, valid, K = _random_tree(depth, spread=spread)
    got = np.asarray(softtreemax.logits(jnp.asarray(G), jnp.asarray(cand), jnp.asarray(valid), K,
                                        jnp.float32(beta), gamma, depth, variant))
    want = _np_logits(G, cand, valid, K, beta, gamma, depth, variant)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    p = np.asarray(jax.nn.softmax(got))
    np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-6)
    assert p[1, 2] == 0 and (p[3, :4] == 0).all() and p[3, 4] == 1
    np.testing.assert_array_equal(p[2], np.full(K, 1 / K, np.float32))


def test_leaf_returns_bootstrap_only_alive_leaves():
    rng = np.random.default_rng(0)
    R, W = rng.normal(size=(2, 3, 6)).astype(np.float32)
    alive = rng.random((3, 6)) < 0.5
    got = softtreemax.leaf_returns(R, alive, W, 0.9, 3)
    np.testing.assert_allclose(got, R + np.where(alive, 0.9**3 * W, 0), rtol=1e-6)


def test_log_prob_entropy_and_choose_match_numpy():
    rng = np.random.default_rng(1)
    lg = rng.normal(0, 2, (6, 5)).astype(np.float32)
    lg[0, 3] = softtreemax.NO_LEAF
    new, old = rng.normal(size=(2, 6, 5)).astype(np.float32)
    cor = np.asarray(softtreemax.corrected_logits(lg, new, old))
    np.testing.assert_allclose(cor, lg + new - old, rtol=1e-6)
    z = lg.astype(np.float64)
    logp = z - z.max(-1, keepdims=True)
    logp = logp - np.log(np.exp(logp).sum(-1, keepdims=True))
    choice = rng.integers(0, 5, 6).astype(np.int32)
    np.testing.assert_allclose(softtreemax.log_prob(jnp.asarray(lg), jnp.asarray(choice)),
                               logp[np.arange(6), choice], rtol=1e-5)
    p = np.exp(logp)
    np.testing.assert_allclose(softtreemax.entropy(jnp.asarray(lg)),
                               -(p * np.where(p > 0, logp, 0)).sum(-1), rtol=1e-5)
    g = jax.grad(lambda x: softtreemax.entropy(x).sum())(jnp.asarray(lg))  # NO_LEAF: finite grads
    assert np.isfinite(np.asarray(g)).all()
    cands = rng.normal(size=(6, 5, 2)).astype(np.float32)
    k, a = softtreemax.choose(jnp.asarray(lg), jnp.asarray(cands), jax.random.key(0), "argmax")
    np.testing.assert_array_equal(k, lg.argmax(-1))
    np.testing.assert_array_equal(a, cands[np.arange(6), lg.argmax(-1)])
    _, a = softtreemax.choose(jnp.asarray(lg), jnp.asarray(cands), jax.random.key(0), "mean")
    np.testing.assert_allclose(a, (p[..., None] * cands).sum(-2), rtol=1e-5, atol=1e-6)
    # sample: k* ~ softmax(l), by frequency over many keys
    keys = jax.random.split(jax.random.key(2), 20000)
    ks = jax.vmap(lambda key: softtreemax.choose(jnp.asarray(lg[1]), jnp.asarray(cands[1]), key,
                                                 "sample")[0])(keys)
    freq = np.bincount(np.asarray(ks), minlength=5) / len(keys)
    np.testing.assert_allclose(freq, p[1], atol=4 * np.sqrt(0.25 / len(keys)))
    with pytest.raises(ValueError):
        softtreemax.choose(jnp.asarray(lg), jnp.asarray(cands), jax.random.key(0), "greedy")
    with pytest.raises(ValueError):
        softtreemax.logits(jnp.asarray(lg), jnp.asarray(choice[:, None]), jnp.ones((6, 1), bool), 5,
                           1.0, 0.9, 1, "X")


# -- 2. reduction to the paper's discrete SoftTreeMax --------------------------------------------

ACTIONS = (-1.0, 0.0, 1.0)


def _chain_reward(x, a):
    return np.cos(x + a) + 0.3 * a


def _chain_theta(x):
    return 0.5 * np.sin(2 * x) + 0.2 * x


def _chain_state(x, reward=0.0):
    x = jnp.asarray(x, jnp.float32)
    return State(data=x, obs=x[None], reward=jnp.asarray(reward, jnp.float32),
                 terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
                 step=jnp.zeros((), jnp.int32), aux={}, nonfinite=jnp.zeros((), bool))


def _chain_step(state, action):
    """Deterministic chain: ``x' = x + a``, ``r = cos(x + a) + 0.3 a`` (the same formula in JAX)."""
    a = action[0]
    return _chain_state(state.data + a, jnp.cos(state.data + a) + 0.3 * a)


def _enumerate_propose(obs, key):
    """Every node's copies take the 3 actions in turn; the uniform proposal's log-probability."""
    del key
    n = obs.shape[0]
    a = jnp.tile(jnp.asarray(ACTIONS, jnp.float32), n // 3)[:, None]
    return a, a, jnp.full((n,), -np.log(3.0), jnp.float32)


@functools.cache
def _chain_tree_fn(depth: int, gamma: float):
    shape = TreeShape((3,) * depth, behaviour="proposal")
    lo, hi = np.array([-1.0], np.float32), np.array([1.0], np.float32)

    def f(x0):
        return expand(shape, jax.vmap(_chain_step), _chain_state(x0), jax.random.key(0),
                      _enumerate_propose, None, gamma, lo, hi)

    return jax.jit(f)


def _paper_distribution(x0, depth, beta, gamma, variant):
    """Eqs. 3-4 of the paper by exhaustive enumeration (uniform behaviour, deterministic MDP)."""
    weights = []
    for a0 in ACTIONS:
        returns = []
        for rest in itertools.product(ACTIONS, repeat=depth - 1):
            x, g = x0, 0.0
            for t, a in enumerate((a0, *rest)):
                g += gamma**t * _chain_reward(x, a)
                x = x + a
            returns.append(g + gamma**depth * _chain_theta(x))
        returns = np.array(returns)  # each sequence has probability (1/3)^(d-1) under pi_b
        if variant == "C":
            weights.append(np.exp(beta * gamma**-depth * returns.mean()))
        else:
            weights.append(np.mean(np.exp(beta * gamma**-depth * returns)))
    weights = np.array(weights)
    return weights / weights.sum()


@pytest.mark.parametrize("depth", [1, 2, 3])
@pytest.mark.parametrize("variant", softtreemax.VARIANTS)
def test_distribution_reduces_to_paper_softtreemax(depth, variant):
    gamma, beta = 0.8, 1.7
    fn = _chain_tree_fn(depth, gamma)
    for x0 in (0.3, -1.2):
        tree = fn(jnp.float32(x0))
        assert tree.partial_return.shape == (3**depth,) and tree.valid.all() and tree.alive.all()
        w = jnp.asarray(_chain_theta(np.asarray(tree.leaf_obs[:, 0], np.float64)), jnp.float32)
        g = softtreemax.leaf_returns(tree.partial_return, tree.alive, w, gamma, depth)
        lg = softtreemax.logits(g, tree.leaf_candidate, tree.valid, 3, jnp.float32(beta), gamma,
                                depth, variant)
        want = _paper_distribution(np.float32(x0).astype(np.float64), depth, beta, gamma, variant)
        np.testing.assert_allclose(jax.nn.softmax(lg), want, rtol=1e-5, atol=1e-6)
        # PPO's log-probability at the acting proposal (uniform: the correction is zero)
        cor = softtreemax.corrected_logits(lg, tree.log_prob, tree.log_prob)
        for k in range(3):
            np.testing.assert_allclose(softtreemax.log_prob(cor, jnp.int32(k)), np.log(want[k]),
                                       rtol=1e-5, atol=1e-6)


# -- 3. PPO ------------------------------------------------------------------------------------------

TINY = {
    "task": "pendulum-swingup",
    "env": {"num_envs": 4, "reset_pool": 8},
    "network": {"policy_hidden": [8], "value_hidden": [8]},
    "ppo": {"num_steps": 4, "num_epochs": 2, "num_minibatches": 2},
    "eval": {"every": 0},
}


def _cfg(**tree):
    data = dict(TINY)
    data["tree"] = tree
    return config.from_dict(data)


@functools.cache
def _ppo_and_collect(leaf: str):
    ppo = PPO(_cfg(depth=2, branching=[3, 2], leaf=leaf, beta_init=1.5, leaf_hidden=[8]))
    return ppo, jax.jit(ppo.init)(jax.random.key(0)), jax.jit(ppo.collect)


@functools.cache
def _collected(leaf: str):
    """(ppo, train state, minibatch of the whole rollout) for a depth-2 tree on pendulum."""
    ppo, ts, collect = _ppo_and_collect(leaf)
    ts, batch, _ = collect(ts)
    p = ppo.cfg.ppo
    adv, target = gae(batch.reward, batch.value, batch.next_value, batch.terminated, batch.done,
                      p.gamma, p.gae_lambda)
    mb = {"obs": batch.obs, "log_prob": batch.log_prob, "advantage": adv, "target": target,
          "record": batch.record}
    mb = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), mb)
    return ppo, ts, mb


def _log_prob_fn(ppo: PPO):
    """PPO's log pi(k*|s) of each stored decision (what the loss ratios), under ``params``."""

    def f(params, mb):
        return ppo.policy.terms(params, mb["obs"], mb["record"]).log_prob

    return f


def test_correction_term_is_zero_at_the_acting_parameters():
    ppo, ts, mb = _collected("learned")
    B, K = ppo.cfg.batch_size, 3
    tree = mb["record"]["tree"]
    assert tree.candidates.shape == (B, K, 1) and tree.leaf_obs.shape == (B, 6, 3)
    logp = jax.jit(_log_prob_fn(ppo))(ts.params, mb)
    # Equal to float32 rounding: acting evaluates the proposal on K broadcast copies of each
    # observation and the leaf score on (E, L, D) leaves, the loss on (B, D) and (B, L, D), and XLA
    # need not round those batch shapes alike, and how they round depends on the CPU's vector
    # instructions (measured: 1.2e-7 with XLA:CPU's default optimisation and 4.8e-7 with the suite's
    # unoptimised build, tests/conftest.py, on an Intel Xeon; 1.2e-6 on an AMD EPYC: 10 float32
    # ulps of a log-probability of -1.92). A wrong correction term is off by far more (order 1).
    np.testing.assert_allclose(logp, mb["log_prob"], rtol=0, atol=5e-6)
    _, metrics = jax.jit(ppo.loss)(ts.params, mb)
    assert abs(float(metrics["approx_kl"])) < 1e-10
    assert float(metrics["clip_frac"]) == 0.0
    np.testing.assert_allclose(float(metrics["beta"]), 1.5, rtol=1e-6)


def _directional_fd(f, params, mb, direction, eps):
    plus = jax.tree.map(lambda p, d: p + eps * d, params, direction)
    minus = jax.tree.map(lambda p, d: p - eps * d, params, direction)
    return (f(plus, mb) - f(minus, mb)) / (2 * eps)


@pytest.mark.parametrize("leaf", ["learned", "value"])
def test_log_prob_gradient_matches_finite_differences(leaf):
    ppo, ts, mb = _collected(leaf)
    logp = _log_prob_fn(ppo)
    with jax.enable_x64(True):
        f64 = functools.partial(jax.tree.map, lambda x: jnp.asarray(x, jnp.float64)
                                if jnp.issubdtype(x.dtype, jnp.floating) else x)
        params, batch = f64(ts.params), f64(mb)

        def f(p, b):
            return jnp.mean(logp(p, b))

        grad = jax.jit(jax.grad(f))(params, batch)
        leaves, treedef = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.key(1), len(leaves))
        for trial in range(3):
            d = jax.tree.unflatten(treedef, [
                jax.random.normal(jax.random.fold_in(k, trial), x.shape, jnp.float64)
                for k, x in zip(keys, leaves, strict=True)])
            if leaf == "value":  # W is the critic without policy gradient: don't move it
                d = {**d, "critic": jax.tree.map(jnp.zeros_like, d["critic"])}
            auto = sum(jnp.vdot(g, v) for g, v in zip(jax.tree.leaves(grad), jax.tree.leaves(d), strict=True))
            fd = _directional_fd(jax.jit(f), params, batch, d, 1e-5)
            np.testing.assert_allclose(float(auto), float(fd), rtol=1e-6, atol=1e-9)
        # The proposal's gradient is the self-normalised one:
        # grad log pi(k*|s) = grad log pi_phi(a_k*|s) - sum_k p_k grad log pi_phi(a_k|s), with p the
        # distribution over candidates (at the acting parameters softmax(l), to float32 rounding).
        lo, hi = ppo.task.action_low, ppo.task.action_high
        mean, std = ppo.policy.proposal(params, batch["obs"])
        cor = softtreemax.corrected_logits(
            ppo.policy.logits(params, batch["record"]["tree"]),
            networks.log_prob(batch["record"]["tree"].u, mean[:, None], std[:, None], lo, hi),
            batch["record"]["tree"].log_prob)
        p_old = jax.nn.softmax(cor)
        np.testing.assert_allclose(p_old, jax.nn.softmax(ppo.policy.logits(params,
                                                                           batch["record"]["tree"])),
                                   rtol=1e-5, atol=1e-7)

        def surrogate(actor):
            pr = {**params, "actor": actor}
            mean, std = ppo.policy.proposal(pr, batch["obs"])
            lp = networks.log_prob(batch["record"]["tree"].u, mean[:, None], std[:, None], lo, hi)
            chosen = jnp.take_along_axis(lp, batch["record"]["choice"][:, None], -1)[:, 0]
            return jnp.mean(chosen - jnp.sum(jax.lax.stop_gradient(p_old) * lp, -1))

        want = jax.grad(surrogate)(params["actor"])
        for g, w in zip(jax.tree.leaves(grad["actor"]), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-8, atol=1e-12)
        assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grad["actor"])) > 1e-4
        critic = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grad["critic"]))
        if leaf == "value":
            assert critic == 0.0  # the value leaf's policy gradient is stopped
        else:
            assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grad["leaf"])) > 1e-6
        assert abs(float(grad["log_beta"])) > 0


def test_depth_zero_is_plain_ppo_bit_for_bit():
    default = _cfg()
    other = _cfg(depth=0, branching=[4, 2], variant="E", behaviour="uniform", leaf="learned",
                 max_width=6, beta_init=3.0, estimator="exact", distill_coef=0.5)
    assert default != other and other.tree.depth == 0
    results = []
    for cfg in (default, other):
        ppo = PPO(cfg)
        assert isinstance(ppo.policy, GaussianPolicy)
        ts = jax.jit(ppo.init)(jax.random.key(3))
        step = jax.jit(ppo.iteration)
        history = []
        for _ in range(2):
            ts, metrics = step(ts)
            history.append(jax.device_get(metrics))
        results.append((jax.device_get(ts.params), history))
    (p0, h0), (p1, h1) = results
    assert "log_beta" not in p0 and jax.tree.structure(p0) == jax.tree.structure(p1)
    for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(p1), strict=True):
        np.testing.assert_array_equal(a, b)
    for m0, m1 in zip(h0, h1, strict=True):
        assert m0.keys() == m1.keys() and "candidate_entropy" not in m0
        for k in m0:
            np.testing.assert_array_equal(m0[k], m1[k], err_msg=k)


def test_tree_config_reaches_the_tree_shape():
    cfg = _cfg(depth=3, branching=[6, 2], max_width=10, behaviour="gaussian", gaussian_sigma=0.2)
    ppo = PPO(cfg)
    assert ppo.policy.shape == TreeShape((6, 2, 2), "gaussian", 10, 0.2)
    assert dataclasses.replace(cfg.tree, depth=0).shape_branching() == ()


# -- 4. every tree option reaches the loss ------------------------------------------------------------
# Each PPO below differs from `_collected`'s in one option; its loss runs on that stored rollout.
# References are computed here in NumPy from the stored tree (`_np_logits` above), with the leaf
# score from the networks' own ``apply``.


def _ppo_with(leaf: str, **tree) -> PPO:
    base = {"depth": 2, "branching": [3, 2], "leaf": leaf, "beta_init": 1.5, "leaf_hidden": [8]}
    return PPO(_cfg(**{**base, **tree}))


def _np_tree_logits(ppo: PPO, params, tree, variant: str) -> np.ndarray:
    """(B, K) float64 logits of the stored trees, by `_np_logits`, with W from the leaf network."""
    pol = ppo.policy
    net, p = (pol.leaf_net, params["leaf"]) if pol.leaf_net is not None else (pol.critic, params["critic"])
    w = np.asarray(net.apply(p, tree.leaf_obs), np.float64)
    gamma, depth = ppo.cfg.ppo.gamma, ppo.cfg.tree.depth
    G = np.asarray(tree.partial_return, np.float64) + np.where(np.asarray(tree.alive), gamma**depth * w, 0)
    beta = float(np.exp(np.asarray(params["log_beta"], np.float64)))
    return _np_logits(G, np.asarray(tree.leaf_candidate), np.asarray(tree.valid),
                      tree.candidates.shape[1], beta, gamma, depth, variant)


def _np_log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def _np_entropy(x: np.ndarray) -> float:
    logp = _np_log_softmax(x)
    return float(np.mean(-(np.exp(logp) * logp).sum(-1)))


@functools.cache
def _loss_fn(ppo: PPO):
    return jax.jit(jax.value_and_grad(ppo.loss, has_aux=True))


@pytest.mark.parametrize("leaf", ["learned", "value"])
def test_acting_log_prob_and_loss_entropy_follow_the_variant_and_leaf(leaf):
    """The stored log pi(k*|s) is the C-logits' (the rollout's variant) with W from the leaf the
    option names (learned head or critic); the loss's candidate entropy at the acting parameters is
    the C- or E-logits' entropy as configured."""
    _, ts, mb = _collected(leaf)
    tree, choice = mb["record"]["tree"], np.asarray(mb["record"]["choice"])
    ref = {v: _np_tree_logits(_ppo_with(leaf), ts.params, tree, v) for v in softtreemax.VARIANTS}
    assert abs(_np_entropy(ref["C"]) - _np_entropy(ref["E"])) > 1e-3, "the variants must differ here"
    acting = _np_log_softmax(ref["C"])[np.arange(len(choice)), choice]
    np.testing.assert_allclose(np.asarray(mb["log_prob"]).reshape(-1), acting, rtol=1e-5, atol=1e-5)
    for variant in softtreemax.VARIANTS:
        (_, metrics), _ = _loss_fn(_ppo_with(leaf, variant=variant))(ts.params, mb)
        np.testing.assert_allclose(float(metrics["candidate_entropy"]), _np_entropy(ref[variant]),
                                   rtol=1e-5, err_msg=variant)


def test_learn_beta_and_value_pg_decide_which_parameters_the_policy_gradient_reaches():
    """With no value loss, no entropy bonus and no distillation the loss is the policy loss alone:
    log beta gets a gradient only with ``learn_beta``; the critic gets one only with ``leaf:
    value_pg`` (as the leaf score), none with ``leaf: value``."""
    _, ts, mb = _collected("value")
    grads = {}
    for name, leaf, extra in (("value", "value", {}), ("value_pg", "value_pg", {}),
                              ("fixed_beta", "value", {"learn_beta": False})):
        ppo = PPO(config.from_dict({**TINY, "ppo": {**TINY["ppo"], "vf_coef": 0.0, "ent_coef": 0.0},
                                    "tree": {"depth": 2, "branching": [3, 2], "leaf": leaf,
                                             "beta_init": 1.5, "distill_coef": 0.0, **extra}}))
        grads[name] = jax.jit(jax.grad(lambda p, b, ppo=ppo: ppo.loss(p, b)[0]))(ts.params, mb)

    def size(g):
        return max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g))

    assert size(grads["value"]["critic"]) == 0.0
    assert size(grads["value_pg"]["critic"]) > 1e-6
    assert abs(float(grads["value"]["log_beta"])) > 1e-6
    assert float(grads["fixed_beta"]["log_beta"]) == 0.0
    for a, b in zip(jax.tree.leaves(grads["value"]["actor"]),  # the rest is unchanged
                    jax.tree.leaves(grads["fixed_beta"]["actor"]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_snis_density_correction_at_moved_parameters():
    """At moved actor parameters the loss's candidate distribution is softmax(l + log pi_new(a_k) -
    log pi_old(a_k)) over the stored candidates, the density computed here from its definition."""
    _, ts, mb = _collected("value")
    tree = mb["record"]["tree"]
    leaves, treedef = jax.tree.flatten(ts.params["actor"])
    keys = jax.random.split(jax.random.key(5), len(leaves))
    actor = jax.tree.unflatten(treedef, [x + 0.3 * jax.random.normal(k, x.shape)
                                         for k, x in zip(keys, leaves, strict=True)])
    moved = {**ts.params, "actor": actor}
    ppo = _ppo_with("value")
    lo, hi = ppo.task.action_low, ppo.task.action_high
    # the proposal's density at the stored pre-squash candidates, computed here from its definition
    mean, std = (np.asarray(x, np.float64)[:, None] for x in ppo.policy.actor.apply(actor, mb["obs"]))
    u = np.asarray(tree.u, np.float64)
    half = 0.5 * (hi - lo)
    log_new = np.sum(-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
                     - np.log(half * (1 - np.tanh(u) ** 2)), axis=-1)
    delta = log_new - np.asarray(tree.log_prob, np.float64)
    logits = _np_tree_logits(ppo, moved, tree, "C")
    assert abs(_np_entropy(logits + delta) - _np_entropy(logits)) > 1e-2  # the correction matters
    (_, metrics), _ = _loss_fn(ppo)(moved, mb)
    np.testing.assert_allclose(float(metrics["candidate_entropy"]), _np_entropy(logits + delta),
                               rtol=1e-4)


def test_executed_step_from_the_tree_equals_stepping_the_env():
    """Training executes the chosen candidate's state from the tree's first level instead of
    stepping the env again: the rollout (transitions, env states, auto-resets at the time limit)
    equals the one that steps the env with the chosen action, to float32 rounding."""
    ppo, ts, collect = _ppo_and_collect("value")
    limit = ppo.task.episode_length
    near = jnp.where(jnp.arange(ppo.cfg.env.num_envs) % 2 == 0, limit - 2, 5)
    ts = ts.replace(env=ts.env.replace(env=ts.env.env.replace(step=near.astype(jnp.int32))))
    stepping = PPO(ppo.cfg)
    stepping.policy.execute_from_tree = False
    a = jax.device_get(collect(ts))
    b = jax.device_get(jax.jit(stepping.collect)(ts))
    assert bool(np.asarray(a[1].done).any()), "episodes end inside the rollout"
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jnp.issubdtype(x.dtype, jnp.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
        elif not jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            np.testing.assert_array_equal(x, y)
