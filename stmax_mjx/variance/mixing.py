"""How fast the behaviour policy forgets the root action: the mixing factor of SoftTreeMax's
variance bound, measured directly (docs/variance.md, "Mixing").

The bound on the policy gradient's variance decays with depth ``d`` like ``(gamma * lambda)^(2 d)``,
``lambda`` the behaviour policy's mixing rate: how fast the state distribution below a root action
stops depending on that action. `candidate_spread` measures it at a batch of root states: each of
K root candidates is executed, then R branches per candidate follow the behaviour policy with
independent random numbers, and at each horizon ``h`` (control steps after the root edge) the
variance over the candidates of a feature's conditional mean (the leaf score, or the normalised
observation), estimated without the branches' noise, is averaged over root states. It measures
how much the distribution below a root action still depends on that action (a coupling of
branches through shared random numbers would measure instead how trajectories separate, which
grows on chaotic dynamics while the distributions mix). Where the dependence fades geometrically
at rate ``lambda`` per control step, this spread falls like ``lambda^(2 h)``: `fit_rate` reads
``lambda`` off the slope of its logarithm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Step = Callable[[Any, jax.Array], Any]  # (state, action) -> state, one env (unbatched)
Behave = Callable[[Any, jax.Array], jax.Array]  # (state, key) -> action, one env
Feature = Callable[[Any], jax.Array]  # state -> (F,) features, one env


def candidate_spread(step: Step, behave: Behave, feature: Feature, state: Any,
                     root_actions: jax.Array, key: jax.Array, horizon: int, hold: int = 1,
                     replicates: int = 16) -> jax.Array:
    """How much the root action still moves a feature's mean, at one root ``state``:
    ``(horizon + 1,)``, entry ``h`` the variance over the K ``root_actions`` (K, A) of the mean of
    ``feature`` ``h`` control steps after the root edge (``h = 0``: the states the root actions
    reach), summed over features. Each candidate has ``replicates`` R branches that follow
    ``behave`` with independent keys, a new action every ``hold`` control steps (a tree with
    ``tree.edge_steps = hold``; the root action is held ``hold`` steps too). The estimate is
    unbiased for the variance of the conditional means: the variance of the K branch means less
    their noise, the mean within-candidate variance / R (one-way analysis of variance; it can be
    slightly negative where the root action no longer matters)."""
    if replicates < 2:
        raise ValueError(f"replicates must be at least 2 (a within-candidate variance), got {replicates}")
    k = root_actions.shape[0]
    n = k * replicates
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), state)
    vstep = jax.vmap(step)

    def spread(s):
        f = jax.vmap(feature)(s).reshape(k, replicates, -1)  # (K, R, F)
        between = jnp.var(jnp.mean(f, axis=1), axis=0, ddof=1)
        within = jnp.mean(jnp.var(f, axis=1, ddof=1), axis=0)
        return jnp.sum(between - within / replicates)

    def held(s, a):
        """``hold`` control steps of actions ``a`` (N, A); the spread after each."""
        def one(s, _):
            s = vstep(s, a)
            return s, spread(s)
        return jax.lax.scan(one, s, None, hold)

    states, _ = held(states, jnp.repeat(root_actions, replicates, axis=0))
    edges = -(-horizon // hold)

    def edge(s, key):
        return held(s, jax.vmap(behave)(s, jax.random.split(key, n)))

    _, after = jax.lax.scan(edge, states, jax.random.split(key, edges))  # (edges, hold)
    return jnp.concatenate([spread(states)[None], after.reshape(-1)[:horizon]])


def state_spreads(step: Step, behave: Behave, feature: Feature, states: Any,
                  root_actions: jax.Array, key: jax.Array, horizon: int, hold: int = 1,
                  replicates: int = 16) -> jax.Array:
    """`candidate_spread` at each of a batch of root ``states`` (B, ...) with ``root_actions``
    (B, K, A): ``(B, horizon + 1)``."""
    keys = jax.random.split(key, root_actions.shape[0])
    return jax.vmap(lambda s, a, k: candidate_spread(step, behave, feature, s, a, k, horizon, hold,
                                                     replicates))(states, root_actions, keys)


def mean_spread(step: Step, behave: Behave, feature: Feature, states: Any,
                root_actions: jax.Array, key: jax.Array, horizon: int, hold: int = 1,
                replicates: int = 16) -> jax.Array:
    """`state_spreads` averaged over the root states: ``(horizon + 1,)``."""
    return jnp.mean(state_spreads(step, behave, feature, states, root_actions, key, horizon, hold,
                                  replicates), axis=0)


def fit_rate(spread: np.ndarray, rel_floor: float = 1e-2, min_steps: int = 5) -> dict[str, Any]:
    """``lambda`` per control step from a spread curve (`mean_spread`): ``exp(slope / 2)`` of the
    least-squares line of ``log spread`` against ``h`` from the curve's peak (``peak_step``: a root
    action's effect can grow before it fades, e.g. a small push that decides a swing) over the run
    of entries that follow it above ``rel_floor`` times the peak (where the estimate still stands
    above its noise), with ``half_life``: the control steps in which the spread halves
    (``log 2 / -slope``; inf where it does not fall). Fewer than ``min_steps`` such entries (the
    peak at the end of the horizon: no fall seen) give a rate of nan."""
    s = np.asarray(spread, np.float64)
    peak = int(np.argmax(s))
    tail = s[peak:]
    above = tail > rel_floor * tail[0] if tail[0] > 0 else np.zeros(len(tail), bool)
    n = len(tail) if above.all() else int(np.argmin(above))  # the leading run after the peak
    out = {"peak_step": peak, "fitted_steps": n}
    if n < max(2, min_steps):
        return {"rate": float("nan"), "slope": float("nan"), "half_life": float("nan"), **out}
    slope = float(np.polyfit(np.arange(n), np.log(tail[:n]), 1)[0])
    return {"rate": float(np.exp(slope / 2)), "slope": slope,
            "half_life": float(np.log(2) / -slope) if slope < 0 else float("inf"), **out}


def rate_interval(per_state: np.ndarray, reps: int = 1000, seed: int = 0, **fit: Any
                  ) -> dict[str, Any]:
    """95% percentile-bootstrap interval of `fit_rate`'s rate over the root states of
    ``per_state`` (B, H + 1) (`state_spreads`), resampled with replacement; ``found``: the share of
    resamples with a rate (the others saw no fall)."""
    rng = np.random.default_rng(seed)
    b = per_state.shape[0]
    rates = np.array([fit_rate(per_state[rng.integers(0, b, b)].mean(0), **fit)["rate"]
                      for _ in range(reps)])
    ok = rates[np.isfinite(rates)]
    lo, hi = np.percentile(ok, [2.5, 97.5]) if len(ok) else (float("nan"), float("nan"))
    return {"rate_ci": [float(lo), float(hi)], "found": float(len(ok) / reps)}


__all__ = ["candidate_spread", "fit_rate", "mean_spread", "rate_interval", "state_spreads"]
