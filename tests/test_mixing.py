"""The mixing measurement (`stmax_mjx.variance.mixing`) against closed forms: a linear system
``s' = lam * s + a`` whose conditional means forget the root action at a known rate. Its spread
is an unbiased estimate (of the variance of the conditional means over candidates), checked within
a tolerance its noise sets: 4096 branches per candidate."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from stmax_mjx.variance import mixing

LAM, C, DIM, K, R = 0.9, 0.3, 3, 5, 4096


def _step(s, a):
    return LAM * s + a


def _noise(s, key):  # a behaviour that ignores the state
    return jax.random.normal(key, s.shape)


def _feedback(s, key):  # a behaviour that acts on the state: a = -C s + noise
    return -C * s + jax.random.normal(key, s.shape)


def _roots(key, b=4):
    k1, k2 = jax.random.split(key)
    return jax.random.normal(k1, (b, DIM)), jax.random.normal(k2, (b, K, DIM))


def _var_over_candidates(a, scale=1.0):
    return np.mean(np.sum(np.var(np.asarray(a) * scale, axis=1, ddof=1), axis=-1))


def test_spread_falls_as_the_closed_form_and_the_fit_reads_the_rate():
    """Behaviour independent of the state: the conditional means are lam^h (lam s + a_k), so the
    spread is lam^(2h) times the root actions' variance over candidates; the fitted rate is lam."""
    s, a = _roots(jax.random.key(0))
    got = np.asarray(mixing.mean_spread(_step, _noise, lambda x: x, s, a, jax.random.key(1), 12,
                                        replicates=R))
    want = _var_over_candidates(a) * LAM ** (2 * np.arange(13))
    np.testing.assert_allclose(got, want, rtol=0.05, atol=0.01)
    fit = mixing.fit_rate(got)
    assert abs(fit["rate"] - LAM) < 0.01 and fit["fitted_steps"] == 13


def test_behaviour_acts_on_each_branch_and_holds_its_action():
    """a = -C s + noise: with a new action every step the means contract at lam - C; holding
    each action 2 steps (and the root action 2 steps: spread(0) is that of a_k (1 + lam)), by
    lam^2 - C (1 + lam) per held pair and lam - C at the odd steps, as the held recursion gives."""
    s, a = _roots(jax.random.key(2))
    got = np.asarray(mixing.mean_spread(_step, _feedback, lambda x: x, s, a, jax.random.key(3), 6,
                                        replicates=R))
    v0 = _var_over_candidates(a)
    np.testing.assert_allclose(got, v0 * (LAM - C) ** (2 * np.arange(7)), rtol=0.05, atol=0.01)
    held = np.asarray(mixing.mean_spread(_step, _feedback, lambda x: x, s, a, jax.random.key(3), 6,
                                         hold=2, replicates=R))
    pair = LAM ** 2 - C * (1 + LAM)
    want = [pair ** (2 * (h // 2)) * ((LAM - C) ** 2 if h % 2 else 1.0) for h in range(7)]
    np.testing.assert_allclose(held, _var_over_candidates(a, 1 + LAM) * np.asarray(want),
                               rtol=0.05, atol=0.01)


def test_spread_is_zero_in_expectation_where_the_root_action_does_not_matter():
    """Root candidates all equal: the spread estimates 0, within 5 standard errors of its mean
    over 256 root states, where the plain variance of the branch means would be their noise,
    within / R."""
    s, a = _roots(jax.random.key(4), b=256)
    a = np.broadcast_to(np.asarray(a)[:, :1], a.shape)
    got = np.asarray(mixing.mean_spread(_step, _noise, lambda x: x, s, a, jax.random.key(5), 8,
                                        replicates=64))
    within = DIM * (1 - LAM ** (2 * np.arange(9))) / (1 - LAM ** 2)  # the branches' own variance
    assert np.all(np.abs(got[1:]) < 0.1 * within[1:] / 64)  # 1.0 x that for the plain variance
    assert np.all(np.abs(got[0]) < 1e-9)  # no noise yet: the same state on every branch


def test_fit_reads_the_run_after_the_peak_above_the_floor():
    spread = np.array([1.0, 0.25, 0.0625, 0.001, 0.02])
    fit = mixing.fit_rate(spread, min_steps=2)
    assert fit["fitted_steps"] == 3 and fit["peak_step"] == 0 and abs(fit["rate"] - 0.5) < 1e-9
    rising = np.array([0.1, 0.5, 4.0, 1.0, 0.25, -0.01])  # grows for 2 steps, then falls by 4
    fit = mixing.fit_rate(rising, min_steps=2)
    assert fit["peak_step"] == 2 and fit["fitted_steps"] == 3 and abs(fit["rate"] - 0.5) < 1e-9
    assert mixing.fit_rate(np.ones(6))["half_life"] == float("inf")
    assert np.isnan(mixing.fit_rate(np.array([1.0, 0.0]))["rate"])
    with pytest.raises(ValueError, match="replicates"):
        mixing.candidate_spread(_step, _noise, lambda x: x, np.zeros(DIM), np.zeros((K, DIM)),
                                jax.random.key(0), 3, replicates=1)


def test_no_rate_where_the_horizon_shows_no_fall_and_the_interval_covers_the_rate():
    assert np.isnan(mixing.fit_rate(np.array([1.0, 2.0, 4.0, 8.0, 7.0, 6.0]))["rate"])  # peak at 3
    s, a = _roots(jax.random.key(6), b=64)
    per = np.asarray(mixing.state_spreads(_step, _noise, lambda x: x, s, a, jax.random.key(7), 12,
                                          replicates=256))
    ci = mixing.rate_interval(per, reps=200)
    assert ci["found"] == 1.0 and ci["rate_ci"][0] < LAM < ci["rate_ci"][1]
