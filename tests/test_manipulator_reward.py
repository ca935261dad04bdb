"""manipulator-bring_ball's reward against dm-control's near the target.

Random actions never bring the ball within reach of the target, so the parity test sees only zero
rewards. Here dm-control's own episodes (fresh targets) get the ball placed 0-4 cm from the target
in random directions, and the task's reward on that physics must equal dm-control's ``get_reward``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import tasks
from tasks.base import mjx

N_STATES = 128


def test_reward_near_the_target_matches_dm_control():
    task = tasks.load("manipulator-bring_ball")
    env = task.dm_control_env(seed=4)
    rng = np.random.default_rng(4)
    qpos, aux, want = [], [], []
    physics = env.physics
    for i in range(N_STATES):
        if i % 8 == 0:
            env.reset()
        target = physics.named.model.body_pos["target_ball", ["x", "z"]]
        angle, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0, 0.04)
        physics.named.data.qpos[["ball_x", "ball_z"]] = target + radius * np.array([np.cos(angle),
                                                                                    np.sin(angle)])
        physics.forward()
        want.append(float(env.task.get_reward(physics)))
        qpos.append(np.asarray(physics.data.qpos, np.float32))
        aux.append(task.aux_from_dm_control(physics))
    want = np.array(want)
    assert (want > 0.99).sum() >= 10 and ((want > 0.01) & (want < 0.9)).sum() >= 20, want

    d0 = task._data0

    def reward(q, a):
        return task.get_reward(mjx.kinematics(task.model, d0.replace(qpos=q)), a)

    got = jax.jit(jax.vmap(reward))(jnp.asarray(np.stack(qpos)), jax.tree.map(lambda *x: jnp.stack(x), *aux))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)
