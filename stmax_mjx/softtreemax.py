"""The SoftTreeMax distribution over a tree's root candidates (docs/algorithm.md).

With leaf returns ``G = R + gamma^d W(s_d)`` (``alive`` leaves only bootstrap) and the valid leaves
``S_k`` below candidate ``k``:

    C-SoftTreeMax:  l_k = beta gamma^{-d} mean_{i in S_k} G_i
    E-SoftTreeMax:  l_k = log mean_{i in S_k} exp(beta gamma^{-d} G_i)

A candidate with no valid leaf gets ``l_k = NO_LEAF`` (-1e9, probability 0); if none has one, all
logits are 0 (uniform).
Acting samples ``k* ~ softmax(l)``. PPO's log-probability of a decision is one of `ESTIMATORS`
(``tree.estimator``): ``snis``,

    log pi(k*|s) = log softmax_k(l_k + log pi_phi(a_k|s) - log pi_phi_old(a_k|s))[k*]

whose correction term is zero at the acting parameters, or ``exact``, the log-probability of the
K candidates (and, behaviour ``proposal`` at depth >= 2, of the actions drawn below them) and the
choice, ``sum_j log pi_phi(a_j|s) [+ sum_e log pi_phi(a_e|s_e)] + log softmax(l)[k*]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

VARIANTS = ("C", "E")
# Logit of a candidate without valid leaves: finite, so that softmax gives it exactly 0 and every
# gradient stays finite (an -inf would turn 0 * inf into NaN in the entropy and in where-gradients).
NO_LEAF = -1e9
EVAL_MODES = ("sample", "mean", "argmax")


def leaf_returns(partial_return: jax.Array, alive: jax.Array, leaf_score: jax.Array, gamma: float,
                 horizon: int) -> jax.Array:
    """``G = R + gamma^H W`` where the path is alive, ``R`` where it terminated; shapes (..., L).
    ``horizon`` H: control steps from the root to the leaves (depth x edge steps)."""
    return partial_return + jnp.where(alive, gamma**horizon * leaf_score, 0.0)


def logits(G: jax.Array, leaf_candidate: jax.Array, valid: jax.Array, num_candidates: int,
           beta: jax.Array, gamma: float, horizon: int, variant: str) -> jax.Array:
    """Root logits (..., K) from leaf returns ``G`` (..., L) (see the module docstring); ``horizon``
    H as in `leaf_returns`."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    scale = beta * gamma ** (-horizon)
    member = (leaf_candidate[..., :, None] == jnp.arange(num_candidates)) & valid[..., :, None]
    count = member.sum(-2)
    x = (scale * G)[..., :, None]
    if variant == "C":
        out = jnp.sum(jnp.where(member, x, 0.0), axis=-2) / jnp.maximum(count, 1)
    else:
        out = jax.nn.logsumexp(jnp.where(member, x, NO_LEAF), axis=-2) - jnp.log(jnp.maximum(count, 1))
    out = jnp.where(count > 0, out, NO_LEAF)
    return jnp.where(jnp.any(count > 0, axis=-1, keepdims=True), out, 0.0)


def corrected_logits(l: jax.Array, log_prob_new: jax.Array, log_prob_old: jax.Array) -> jax.Array:
    """``l_k + log pi_phi(a_k|s) - log pi_phi_old(a_k|s)`` (the PPO log-probability's logits)."""
    return l + (log_prob_new - log_prob_old)


def log_prob(corrected: jax.Array, choice: jax.Array) -> jax.Array:
    """``log softmax(corrected)[choice]``; ``choice`` has the batch shape of ``corrected[..., 0]``."""
    logp = jax.nn.log_softmax(corrected, axis=-1)
    return jnp.take_along_axis(logp, choice[..., None], axis=-1)[..., 0]


def entropy(corrected: jax.Array) -> jax.Array:
    """Entropy of ``softmax(corrected)`` over the candidates."""
    logp = jax.nn.log_softmax(corrected, axis=-1)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def choose(l: jax.Array, candidates: jax.Array, key: jax.Array, mode: str) -> tuple[jax.Array, jax.Array]:
    """Executed candidate index and action from logits (..., K) and candidates (..., K, A).

    ``sample``: ``k* ~ softmax(l)``; ``argmax``: the most probable; ``mean``: the ``softmax(l)``-
    weighted mean of the candidates (MPPI's mean; the returned index is then the argmax).
    """
    if mode not in EVAL_MODES:
        raise ValueError(f"mode must be one of {EVAL_MODES}, got {mode!r}")
    k = jax.random.categorical(key, l, axis=-1) if mode == "sample" else jnp.argmax(l, axis=-1)
    if mode == "mean":
        p = jax.nn.softmax(l, axis=-1)
        return k, jnp.sum(p[..., None] * candidates, axis=-2)
    return k, jnp.take_along_axis(candidates, k[..., None, None], axis=-2)[..., 0, :]


# -- estimators: the log-probability PPO ratios ---------------------------------------------------
# Each maps (logits l (..., K) under the current leaf score and beta, the proposal's current and
# acting-time log-densities of the candidates (..., K), the chosen index k*) to
# (log-probability parts (..., P), logits of the candidate distribution whose entropy is reported).
# PPO clips each part's ratio on its own, or their product as one (``ppo.ratio_clip``,
# `stmax_mjx.ppo.loss`); at the acting parameters
# (current = acting densities) the parts are the acting-time log-probabilities.


def snis_log_prob(l, log_prob_new, log_prob_old, choice):
    """One part, ``log softmax(l + log pi_phi(a_k) - log pi_phi_old(a_k))[k*]``: the tilted
    distribution pi_phi e^l / Z estimated by self-normalised importance weights over the K candidates.
    Consistent as K -> infinity; at finite K its proposal gradient is biased (docs/algorithm.md)."""
    corrected = corrected_logits(l, log_prob_new, log_prob_old)
    return log_prob(corrected, choice)[..., None], corrected


def exact_log_prob(l, log_prob_new, log_prob_old, choice, inner=None):
    """Two parts of the probability of the augmented action (the K i.i.d. candidates, the actions
    drawn below them and the choice among them): ``sum_j log pi_phi(a_j) + inner`` and
    ``log softmax(l)[k*]``. ``inner`` (batch shape) is the summed log-density of the actions the
    proposal drew inside the tree (levels 2..d, behaviour ``proposal``; None where their densities
    do not depend on the parameters). The sum is the exact log-probability of what the policy drew, so
    its score is unbiased at every K and depth (docs/algorithm.md)."""
    del log_prob_old
    candidates = jnp.sum(log_prob_new, axis=-1)
    if inner is not None:
        candidates = candidates + inner
    return jnp.stack([candidates, log_prob(l, choice)], axis=-1), l


ESTIMATORS = {"snis": snis_log_prob, "exact": exact_log_prob}
