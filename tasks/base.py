"""The task interface over MJX: ``reset(key) -> State`` and ``step(state, action) -> State``.

A `Task` is a dm-control suite task re-implemented on MJX. It loads dm-control's own packaged model,
edits it for MJX with `mujoco.MjSpec` (each edit a `ModelEdit` with its reason), and reproduces the
task's control timestep, time limit, initial-state distribution, reward and observation.

Stepping follows dm-control's ``Physics.step`` exactly: dm-control runs ``mj_step2`` / ``mj_step`` for
the physics substeps and then ``mj_step1``, so after every agent step the position- and
velocity-dependent quantities (``xpos``, ``xmat``, position/velocity sensors) describe the *new* state
while acceleration-stage sensors (touch) come from the last substep. `Task.step` keeps the same
invariant at the cost of exactly one ``mjx.step`` per substep: each substep finishes the forward pass
(actuation, acceleration, constraint solve, acceleration sensors), integrates, and recomputes the
position and velocity stages for the next one.

Every method is a pure function of its arguments, jittable and ``vmap``-able.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import warnings
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):  # mujoco.mjx prints when the optional warp is absent
    from mujoco import mjx



@struct.dataclass
class State:
    """One environment's state (add a leading axis for a batch).

    Attributes:
      data: MJX physics data; position and velocity stages are current.
      obs: (obs_size,) flattened observation, in dm-control's key order.
      reward: () reward of the last step (0 after reset).
      terminated: () bool, the episode ended by the task (no bootstrap).
      truncated: () bool, the episode hit its time limit (bootstrap from ``obs``).
      step: () int32 agent steps since reset.
      aux: task-specific state that dm-control keeps in its model (e.g. the target position).
      nonfinite: () bool, the physics became non-finite on the last step (then ``terminated`` is set
        and ``obs``/``reward`` are zeroed).
    """

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    step: jax.Array
    aux: dict[str, jax.Array]
    nonfinite: jax.Array

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


@dataclasses.dataclass(frozen=True)
class ModelEdit:
    """A change from dm-control's model, applied to its `mujoco.MjSpec` before compiling.

    Attributes:
      name: short identifier (used by ``benchmarks/model_edits.py``).
      reason: why the edit is there.
      apply: mutates the spec in place.
      required: MJX cannot load or run the model without it (so its speed effect is not measurable).
    """

    name: str
    reason: str
    apply: Callable[[mujoco.MjSpec], None]
    required: bool = False


def disable_energy() -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        spec.option.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)

    return ModelEdit(
        "no_energy",
        "MJX does not implement energy computation (mjENBL_ENERGY); no reward or observation uses it.",
        apply,
        required=True,
    )


def solver_iterations(iterations: int, ls_iterations: int) -> ModelEdit:
    def apply(spec: mujoco.MjSpec) -> None:
        spec.option.iterations = iterations
        spec.option.ls_iterations = ls_iterations

    return ModelEdit(
        f"solver_{iterations}_{ls_iterations}",
        f"Newton solver capped at {iterations} iterations / {ls_iterations} line-search steps: MJX "
        "runs every iteration of a batch in lock-step (a while-loop under vmap), so the cap bounds "
        "the slowest env; dm-control's default is 100 / 50.",
        apply,
    )


def randomize_limited_and_rotational_joints(
    key: jax.Array, mj_model: mujoco.MjModel, qpos: jax.Array
) -> jax.Array:
    """JAX port of dm-control's ``randomizers.randomize_limited_and_rotational_joints``.

    Limited hinges and slides are drawn uniformly in their range, unlimited hinges in [-pi, pi];
    unlimited slides keep their value. (Ball and free joints do not occur in the ported tasks.)
    """
    keys = jax.random.split(key, mj_model.njnt)
    for j in range(mj_model.njnt):
        jtype = int(mj_model.jnt_type[j])  # a numpy int is not `in` a tuple of mjtJoint
        adr = mj_model.jnt_qposadr[j]
        if jtype not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            raise NotImplementedError("ball and free joints are not supported")
        if mj_model.jnt_limited[j]:
            lo, hi = mj_model.jnt_range[j]
            qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=lo, maxval=hi))
        elif jtype == mujoco.mjtJoint.mjJNT_HINGE:
            qpos = qpos.at[adr].set(jax.random.uniform(keys[j], (), minval=-np.pi, maxval=np.pi))
    return qpos


def count_contacts(model: mjx.Model, data: mjx.Data) -> jax.Array:
    """MuJoCo's ``ncon`` at ``data``'s configuration: contacts with distance below their margin
    (geom margins; the ported models define no explicit ``<pair>``)."""
    data = mjx.collision(model, mjx.kinematics(model, data))
    contact = data._impl.contact
    margin = jnp.asarray(model.geom_margin)[contact.geom].sum(-1)
    return jnp.sum(contact.dist < margin)


def _finish_forward(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The acceleration half of ``mjx.forward`` (what ``mj_step2`` computes before integrating)."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=d.qacc_smooth)
    d = mjx.solve(m, d)
    return mjx.sensor_acc(m, d)


def _position_velocity(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mj_step1``: position and velocity stages with their sensors."""
    d = mjx.fwd_position(m, d)
    d = mjx.sensor_pos(m, d)
    d = mjx.fwd_velocity(m, d)
    return mjx.sensor_vel(m, d)


DIVERGENCE_STEPS = 10

_INTEGRATORS = {
    mujoco.mjtIntegrator.mjINT_EULER: mjx.euler,
    mujoco.mjtIntegrator.mjINT_RK4: mjx.rungekutta4,
    mujoco.mjtIntegrator.mjINT_IMPLICITFAST: mjx.implicit,
}


def load_dm_control_spec(domain: str, *model_args: Any) -> mujoco.MjSpec:
    """dm-control's model of ``domain`` (``suite.<domain>.get_model_and_assets(*model_args)``:
    packaged, or generated by dm-control from the arguments, e.g. swimmer's number of links)."""
    import importlib

    module = importlib.import_module(f"dm_control.suite.{domain}")
    xml, assets = module.get_model_and_assets(*model_args)
    if isinstance(xml, bytes):  # generated models come as lxml's bytes
        xml = xml.decode()
    return mujoco.MjSpec.from_string(xml, assets)


class Task:
    """A dm-control suite task on MJX.

    Subclasses set the class attributes and implement `initialize_episode`, `get_reward`,
    `get_observation` (and, where dm-control keeps task state in the model, `aux_from_dm_control`).

    Attributes:
      name: ``domain-task`` as in dm-control.
      mj_model: the MJX-edited MuJoCo model (C MuJoCo, for rendering and reference rollouts).
      model: the same model on MJX.
      n_substeps: physics steps per agent step (``control_timestep / timestep``).
      episode_length: agent steps per episode (``time_limit / control_timestep``).
      action_low, action_high: (action_size,) bounds of the action box (actuator ctrlrange).
      obs_size, action_size: sizes of the flat observation and of the action.
    """

    domain: ClassVar[str]
    task: ClassVar[str]
    control_timestep: ClassVar[float | None] = None  # None: one physics step per agent step
    time_limit: ClassVar[float]
    model_args: ClassVar[tuple[Any, ...]] = ()  # of dm-control's get_model_and_assets
    model_edits: ClassVar[tuple[ModelEdit, ...]] = ()
    # Measured: max over observation entries of |mjx - dm_control| / (1 + |dm_control|) after
    # `DIVERGENCE_STEPS` agent steps from the same state under the same random actions (the
    # parity test asserts it; docs/tasks.md lists it).
    divergence_tolerance: ClassVar[float] = 1e-3

    def __init__(self, edits: tuple[ModelEdit, ...] | None = None):
        self.edits = self.model_edits if edits is None else tuple(edits)
        spec = self.load_spec()
        for edit in self.edits:
            edit.apply(spec)
        with warnings.catch_warnings():
            # dm-control's cheetah.xml sets `settotalmass`, which MuJoCo still applies but warns
            # about on every compile; the model is dm-control's as it is.
            warnings.filterwarnings("ignore", "compiler attribute 'settotalmass'", UserWarning)
            self.mj_model = spec.compile()
        self.model = mjx.put_model(self.mj_model, impl="jax", device=jax.local_devices()[0])
        timestep = float(self.mj_model.opt.timestep)
        control_timestep = self.control_timestep or timestep
        self.n_substeps = int(round(control_timestep / timestep))
        if abs(self.n_substeps * timestep - control_timestep) > 1e-9:
            raise ValueError(f"{self.name}: control timestep is not a multiple of {timestep}")
        # dm-control: the episode ends when step_count >= time_limit / control_timestep.
        self.episode_length = int(np.ceil(self.time_limit / control_timestep - 1e-9))
        integrator = mujoco.mjtIntegrator(self.mj_model.opt.integrator)
        if integrator not in _INTEGRATORS:
            raise NotImplementedError(f"{self.name}: integrator {integrator.name} not on MJX")
        self._integrate = _INTEGRATORS[integrator]
        limited = self.mj_model.actuator_ctrllimited.astype(bool)
        ctrlrange = self.mj_model.actuator_ctrlrange
        self.action_low = np.where(limited, ctrlrange[:, 0], -np.inf).astype(np.float32)
        self.action_high = np.where(limited, ctrlrange[:, 1], np.inf).astype(np.float32)
        self.action_size = int(self.mj_model.nu)
        self._data0 = mjx.make_data(self.model, device=jax.local_devices()[0])
        self.setup()
        dummy = self.get_observation(self._data0, self.default_aux())
        self.observation_spec = {k: int(np.size(v)) for k, v in dummy.items()}
        self.obs_size = int(sum(self.observation_spec.values()))
        self._from_arrays = jax.jit(self.state_from_arrays)

    # -- to implement per task ------------------------------------------------------------------

    def load_spec(self) -> mujoco.MjSpec:
        """dm-control's model of this task, before the edits. Default: the domain's
        ``get_model_and_assets(*model_args)``; tasks whose dm-control model is built otherwise
        (manipulator's ``make_model``) override this."""
        return load_dm_control_spec(self.domain, *self.model_args)

    def setup(self) -> None:
        """Called once the model is built, before anything is computed: look up model indices
        (``self.mj_model``) here. Default: nothing."""

    def initialize_episode(self, key: jax.Array) -> tuple[mjx.Data, dict[str, jax.Array]]:
        """Sample the episode's initial physics (already `forward`ed, see `data_from`) and aux."""
        raise NotImplementedError

    def get_reward(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        """dm-control's ``get_reward`` on the current physics."""
        raise NotImplementedError

    def get_observation(self, data: mjx.Data, aux: dict[str, jax.Array]) -> Mapping[str, Any]:
        """dm-control's ``get_observation``: an ordered mapping of arrays."""
        raise NotImplementedError

    def get_termination(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        """dm-control's ``get_termination`` (``None`` there means never)."""
        del data, aux
        return jnp.asarray(False)

    def default_aux(self) -> dict[str, jax.Array]:
        """Aux of the right structure (used for shapes); tasks with aux override."""
        return {}

    def aux_from_dm_control(self, physics: Any) -> dict[str, jax.Array]:
        """Read the task-specific state (e.g. target position) out of a dm-control physics."""
        del physics
        return self.default_aux()

    def prepare_render_model(self, mj_model: mujoco.MjModel, aux: dict[str, np.ndarray]) -> None:
        """Write the aux back into a (copy of the) C model before rendering, e.g. the target's
        position that dm-control keeps in ``model.geom_pos``. Default: nothing to write."""
        del mj_model, aux

    # -- shared machinery -----------------------------------------------------------------------

    @property
    def name(self) -> str:
        return f"{self.domain}-{self.task}"

    def data_from(self, qpos: jax.Array, qvel: jax.Array | None = None) -> mjx.Data:
        """Fresh data (time 0, zero control) at ``qpos``/``qvel``, fully forwarded (``mj_forward``)."""
        d = self._data0.replace(qpos=jnp.asarray(qpos, self._data0.qpos.dtype))
        if qvel is not None:
            d = d.replace(qvel=jnp.asarray(qvel, self._data0.qvel.dtype))
        return mjx.forward(self.model, d)

    @property
    def qpos0(self) -> jax.Array:
        return self._data0.qpos

    def observation(self, state: State) -> jax.Array:
        """Flat observation of ``state`` (dm-control's ``flatten_observation`` order)."""
        return self._flat_obs(state.data, state.aux)

    def reward(self, state: State) -> jax.Array:
        """Reward of ``state`` as dm-control's ``get_reward`` scores the same physics."""
        return jnp.asarray(self.get_reward(state.data, state.aux), jnp.float32)

    def _flat_obs(self, data: mjx.Data, aux: dict[str, jax.Array]) -> jax.Array:
        parts = self.get_observation(data, aux).values()
        return jnp.concatenate([jnp.ravel(jnp.asarray(p, jnp.float32)) for p in parts])

    def reset(self, key: jax.Array) -> State:
        """A new episode drawn from dm-control's ``initialize_episode`` distribution."""
        data, aux = self.initialize_episode(key)
        return State(
            data=data,
            obs=self._flat_obs(data, aux),
            reward=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            step=jnp.zeros((), jnp.int32),
            aux=aux,
            nonfinite=jnp.zeros((), bool),
        )

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """``n_substeps`` physics steps under ``action`` (clipped to the action box)."""
        ctrl = jnp.clip(action, self.action_low, self.action_high).astype(data.ctrl.dtype)
        data = data.replace(ctrl=ctrl)

        def substep(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
            d = _finish_forward(self.model, d)
            d = self._integrate(self.model, d)
            return _position_velocity(self.model, d), None

        if self.n_substeps == 1:
            return substep(data, None)[0]
        return jax.lax.scan(substep, data, length=self.n_substeps)[0]

    def step(self, state: State, action: jax.Array) -> State:
        """One agent step: dm-control's ``Environment.step`` on MJX.

        A non-finite physics state is flagged (``nonfinite``, ``terminated``) with zero reward and
        observation; the batched env resets it.
        """
        data = self.physics_step(state.data, action)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        if data.act.size:
            finite &= jnp.all(jnp.isfinite(data.act))
        reward = jnp.asarray(self.get_reward(data, state.aux), jnp.float32)
        obs = self._flat_obs(data, state.aux)
        finite &= jnp.isfinite(reward) & jnp.all(jnp.isfinite(obs))
        step = state.step + 1
        terminated = jnp.logical_or(self.get_termination(data, state.aux), ~finite)
        return State(
            data=data,
            obs=jnp.where(finite, obs, 0.0),
            reward=jnp.where(finite, reward, 0.0),
            terminated=terminated,
            truncated=jnp.logical_and(step >= self.episode_length, ~terminated),
            step=step,
            aux=state.aux,
            nonfinite=~finite,
        )

    # -- mirroring dm-control -------------------------------------------------------------------

    def state_from_arrays(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        ctrl: jax.Array,
        act: jax.Array,
        time: jax.Array,
        qacc_warmstart: jax.Array,
        aux: dict[str, jax.Array],
        step: jax.Array,
    ) -> State:
        """The state at these physics arrays (``dm_control_arrays``), fully forwarded; traceable
        (``state_from_dm_control`` is its jitted use on a dm-control physics)."""
        d = self._data0.replace(
            qpos=qpos, qvel=qvel, ctrl=ctrl, act=act, time=time, qacc_warmstart=qacc_warmstart
        )
        d = mjx.forward(self.model, d)
        return State(
            data=d,
            obs=self._flat_obs(d, aux),
            reward=jnp.asarray(self.get_reward(d, aux), jnp.float32),
            terminated=jnp.zeros((), bool),
            truncated=step >= self.episode_length,
            step=step,
            aux=aux,
            nonfinite=jnp.zeros((), bool),
        )

    def state_from_dm_control(self, physics: Any, step: int = 0) -> State:
        """The MJX state that mirrors a dm-control ``physics`` (after ``physics.forward()``).

        Copies qpos, qvel, ctrl, act, time and the solver warm start, reads the task's aux from the
        physics, and runs a full ``mjx.forward``: the result equals dm-control's physics after
        ``mj_forward``. ``reward``/``obs`` are filled in; ``step`` is the agent step count.
        """
        return self._from_arrays(*self.dm_control_arrays(physics, step))

    def dm_control_arrays(self, physics: Any, step: int = 0) -> tuple[Any, ...]:
        """The arguments of ``state_from_arrays`` read off a dm-control ``physics``: qpos, qvel,
        ctrl, act, time, the solver warm start, the task's aux and the agent step count."""
        d = physics.data
        f32 = self._data0.qpos.dtype
        return (
            jnp.asarray(d.qpos, f32),
            jnp.asarray(d.qvel, f32),
            jnp.asarray(d.ctrl, f32),
            jnp.asarray(d.act, f32),
            jnp.asarray(d.time, f32),
            jnp.asarray(d.qacc_warmstart, f32),
            jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), self.aux_from_dm_control(physics)),
            jnp.asarray(step, jnp.int32),
        )

    def dm_control_env(self, seed: int | None = None, **environment_kwargs: Any):
        """dm-control's own environment of this task (C MuJoCo), for reference and evaluation."""
        from dm_control import suite

        return suite.load(
            self.domain,
            self.task,
            task_kwargs={"random": seed},
            environment_kwargs=environment_kwargs or None,
        )

    def describe(self) -> dict[str, Any]:
        """Sizes and timing of the task (what ``stmax tasks`` prints)."""
        return {
            "name": self.name,
            "obs_size": self.obs_size,
            "action_size": self.action_size,
            "control_timestep": float(self.mj_model.opt.timestep * self.n_substeps),
            "n_substeps": self.n_substeps,
            "episode_length": self.episode_length,
        }
