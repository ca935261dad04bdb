"""Sparse (indicator) rewards against dm-control's ``get_reward`` on both sides of their boundary.

Random actions (tests/test_task_parity.py) rarely reach the rewarded region of these tasks, so there
both rewards are 0 nearly everywhere. Here dm-control's own physics is put at states drawn around
the boundary (cart range and pole cosine, acrobot tip in the target, finger tip in the target), and
the task's ``get_reward`` on that physics (``mjx.put_data``: dm-control's own forward pass, no MJX
physics) must equal dm-control's for every state, with both values occurring often.
"""

from __future__ import annotations

import numpy as np
import pytest

import tasks
from tasks.base import mjx

N_STATES = 200


def _cartpole(physics, rng):
    physics.named.data.qpos["slider"] = rng.uniform(-0.35, 0.35)
    physics.named.data.qpos["hinge_1"] = rng.uniform(-0.15, 0.15)  # cos 0.995 at 0.1 rad


def _acrobot(physics, rng):
    # qpos 0 points both arms up, the tip at the target's centre (radius 0.2).
    physics.named.data.qpos[["shoulder", "elbow"]] = rng.uniform(-0.2, 0.2, 2)


def _finger_turn(physics, rng):
    # The target on the spinner's circle at a small angle from the tip (hard target radius 0.03).
    physics.named.data.qpos["hinge"] = rng.uniform(-np.pi, np.pi)
    physics.forward()
    anchor = physics.named.data.xanchor["hinge", ["x", "z"]]
    tip = physics.named.data.site_xpos["tip", ["x", "z"]] - anchor
    angle = np.arctan2(tip[0], tip[1]) + rng.uniform(-0.5, 0.5)
    radius = physics.named.model.geom_size["cap1"].sum()
    physics.named.model.site_pos["target", ["x", "z"]] = anchor + radius * np.array(
        [np.sin(angle), np.cos(angle)]
    )


CASES = {
    "cartpole-balance_sparse": _cartpole,
    "cartpole-swingup_sparse": _cartpole,
    "acrobot-swingup_sparse": _acrobot,
    "finger-turn_hard": _finger_turn,
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_sparse_reward_matches_dm_control(name):
    task = tasks.load(name)
    env = task.dm_control_env(seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    physics = env.physics
    ours, theirs = [], []
    for _ in range(N_STATES):
        CASES[name](physics, rng)
        physics.forward()
        theirs.append(float(env.task.get_reward(physics)))
        data = mjx.put_data(task.mj_model, physics.data.ptr, impl="jax")
        ours.append(float(task.get_reward(data, task.aux_from_dm_control(physics))))
    ours, theirs = np.array(ours), np.array(theirs)
    assert set(np.unique(theirs)) == {0.0, 1.0}, f"{name}: dm-control reward not sparse"
    assert 0.2 < theirs.mean() < 0.8, f"{name}: states do not straddle the boundary ({theirs.mean()})"
    np.testing.assert_array_equal(ours, theirs, err_msg=f"{name}: sparse reward")
