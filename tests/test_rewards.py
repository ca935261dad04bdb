"""The JAX `tolerance` against dm-control's own NumPy implementation."""

import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

from tasks import rewards

SIGMOIDS = ["gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear", "quadratic",
            "tanh_squared"]


@pytest.mark.parametrize("sigmoid", SIGMOIDS)
@pytest.mark.parametrize("bounds,margin,value_at_margin", [
    ((0.0, 0.0), 1.0, 0.1), ((-0.5, 0.3), 2.0, 0.3), ((1.0, np.inf), 0.7, 0.5), ((0.0, 0.0), 0.0, 0.1),
])
def test_tolerance_matches_dm_control(sigmoid, bounds, margin, value_at_margin):
    if sigmoid in ("cosine", "linear", "quadratic"):
        value_at_margin = min(value_at_margin, 0.0) if margin == 2.0 else value_at_margin
    x = np.random.default_rng(0).uniform(-4, 4, size=257)
    want = dm_rewards.tolerance(x, bounds, margin, sigmoid, value_at_margin)
    got = np.asarray(rewards.tolerance(x, bounds, margin, sigmoid, value_at_margin))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_tolerance_rejects_bad_arguments():
    with pytest.raises(ValueError):
        rewards.tolerance(0.0, bounds=(1.0, 0.0))
    with pytest.raises(ValueError):
        rewards.tolerance(0.0, margin=-1.0)
    with pytest.raises(ValueError):
        rewards.tolerance(2.0, margin=1.0, sigmoid="nope")
