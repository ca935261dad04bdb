"""A batch of environments of one task, with auto-reset, for training.

Resets inside a jitted (and possibly seed-``vmap``ped) rollout cannot be skipped per env: under
``vmap`` a ``lax.cond`` runs both branches, so a fresh ``initialize_episode`` (some tasks settle the
physics for hundreds of steps or rejection-sample a collision-free pose) would be paid on every step.
`BatchedEnv` therefore draws a *reset pool* of ``pool_size`` independent initial states from the task's
own distribution once, in `reset`, and an env whose episode ends continues from a uniformly drawn pool
entry. Evaluation uses `Task.reset` directly (a fresh draw per episode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from tasks.base import State, Task


@struct.dataclass
class BatchState:
    """State of a `BatchedEnv`.

    Attributes:
      env: `State` with leaves (E, ...): the current step of every env.
      pool: `State` with leaves (P, ...): initial states to reset into.
      key: PRNG key for choosing pool entries.
    """

    env: State
    pool: State
    key: jax.Array


@struct.dataclass
class StepInfo:
    """What one batched step produced, before auto-reset.

    Attributes:
      obs: (E, obs_size) observation reached by the step (the final one where the episode ended; use
        it to bootstrap on truncation).
      reward: (E,) reward.
      terminated: (E,) bool, ended by the task or by non-finite physics.
      truncated: (E,) bool, ended by the time limit.
      nonfinite: (E,) bool, physics became non-finite (that env was reset).
      nonfinite_count: () int32 number of such envs in this step.
    """

    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    nonfinite: jax.Array
    nonfinite_count: jax.Array


class BatchedEnv:
    """``num_envs`` copies of ``task`` stepped as one ``vmap``; ended episodes restart from a pool."""

    def __init__(self, task: Task, num_envs: int, pool_size: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.task = task
        self.num_envs = num_envs
        self.pool_size = pool_size or max(num_envs, 256)
        if self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {self.pool_size}")

    def reset(self, key: jax.Array, stagger: bool = False) -> BatchState:
        """Fresh initial states for every env and for the reset pool.

        ``stagger``: start each env's step counter at a uniform random value in
        [0, episode_length), so that the first episodes end (truncated) at different times and the
        envs are spread over the episode instead of all resetting in the same step (dm-control
        episodes have a fixed length). Only the first episode of each env is shortened.
        """
        k_env, k_pool, k_next, k_step = jax.random.split(key, 4)
        # One batch of resets for both (one trace and one compiled reset instead of two).
        keys = jnp.concatenate([jax.random.split(k_env, self.num_envs),
                                jax.random.split(k_pool, self.pool_size)])
        both = jax.vmap(self.task.reset)(keys)
        env = jax.tree.map(lambda x: x[:self.num_envs], both)
        pool = jax.tree.map(lambda x: x[self.num_envs:], both)
        if stagger:
            steps = jax.random.randint(k_step, (self.num_envs,), 0, self.task.episode_length)
            env = env.replace(step=steps.astype(env.step.dtype))
        return BatchState(env=env, pool=pool, key=k_next)

    def step(self, state: BatchState, action: jax.Array) -> tuple[BatchState, StepInfo]:
        """Step every env with ``action`` (E, action_size); ended envs restart from the pool."""
        return self.advance(state, jax.vmap(self.task.step)(state.env, action))

    def advance(self, state: BatchState, nxt: State) -> tuple[BatchState, StepInfo]:
        """Move every env to ``nxt`` (E,), the states its step reached (computed elsewhere, e.g. by
        a look-ahead tree that already stepped the executed action); ended envs restart from the
        pool. `step` is ``advance`` of ``vmap(task.step)``."""
        key, k_idx = jax.random.split(state.key)
        done = nxt.done

        def restart(env: State) -> State:
            idx = jax.random.randint(k_idx, (self.num_envs,), 0, self.pool_size)
            fresh = jax.tree.map(lambda p: p[idx], state.pool)

            def pick(new: jax.Array, old: jax.Array) -> jax.Array:
                mask = done.reshape(done.shape + (1,) * (new.ndim - 1))
                return jnp.where(mask, new, old)

            return jax.tree.map(pick, fresh, env)

        # Skipped when no episode ended (under an outer vmap the cond becomes a select).
        env = jax.lax.cond(jnp.any(done), restart, lambda env: env, nxt)
        info = StepInfo(
            obs=nxt.obs,
            reward=nxt.reward,
            terminated=nxt.terminated,
            truncated=nxt.truncated,
            nonfinite=nxt.nonfinite,
            nonfinite_count=jnp.sum(nxt.nonfinite, dtype=jnp.int32),
        )
        return BatchState(env=env, pool=state.pool, key=key), info
