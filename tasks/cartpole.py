"""Cartpole (dm-control ``suite/cartpole.py``): balance and swing-up, smooth and sparse rewards."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from tasks import rewards
from tasks.base import ModelEdit, Task, disable_energy, mjx, solver_iterations


class _Cartpole(Task):
    domain = "cartpole"
    time_limit = 10.0
    divergence_tolerance = 3e-7  # measured 1.2e-07 (swingup), 5.7e-08 (balance)
    # The only constraint is the slider's joint limit: Newton converges in one iteration there.
    model_edits: ClassVar[tuple[ModelEdit, ...]] = (disable_energy(), solver_iterations(2, 4))
    swing_up: ClassVar[bool]
    sparse: ClassVar[bool] = False
    _CART_RANGE = (-0.25, 0.25)           # sparse reward: cart within these bounds
    _ANGLE_COSINE_RANGE = (0.995, 1.0)    # and the pole's cosine within these

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        nv = self.mj_model.nv
        k1, k2, k3, k4 = jax.random.split(key, 4)
        if self.swing_up:
            qpos = jnp.concatenate([
                0.01 * jax.random.normal(k1, (1,)),
                np.pi + 0.01 * jax.random.normal(k2, (1,)),
                0.1 * jax.random.normal(k3, (nv - 2,)),
            ])
        else:
            qpos = jnp.concatenate([
                jax.random.uniform(k1, (1,), minval=-0.1, maxval=0.1),
                jax.random.uniform(k2, (nv - 1,), minval=-0.034, maxval=0.034),
            ])
        qvel = 0.01 * jax.random.normal(k4, (nv,))
        return self.data_from(qpos, qvel), {}

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        # bounded_position: cart position, then (zz, xz) of every pole's xmat.
        poles = data.xmat[2:]
        position = jnp.concatenate([data.qpos[:1], jnp.stack([poles[:, 2, 2], poles[:, 0, 2]], -1).ravel()])
        return {"position": position, "velocity": data.qvel}

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        cart_position = data.qpos[0]
        if self.sparse:
            cart_in_bounds = rewards.tolerance(cart_position, self._CART_RANGE)
            angle_in_bounds = rewards.tolerance(data.xmat[2:, 2, 2], self._ANGLE_COSINE_RANGE).prod()
            return cart_in_bounds * angle_in_bounds
        upright = (data.xmat[2:, 2, 2] + 1) / 2
        centered = (1 + rewards.tolerance(cart_position, margin=2)) / 2
        small_control = rewards.tolerance(
            data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic"
        )[0]
        small_control = (4 + small_control) / 5
        small_velocity = (1 + rewards.tolerance(data.qvel[1:], margin=5).min()) / 2
        return upright.mean() * small_control * small_velocity * centered


class Balance(_Cartpole):
    task = "balance"
    swing_up = False


class Swingup(_Cartpole):
    task = "swingup"
    swing_up = True


class BalanceSparse(_Cartpole):
    task = "balance_sparse"
    swing_up = False
    sparse = True


class SwingupSparse(_Cartpole):
    task = "swingup_sparse"
    swing_up = True
    sparse = True
