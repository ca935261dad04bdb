"""Evaluating a trained run: the policy of one checkpoint, full episodes on MJX or in dm-control.

    policy = load_policy("runs/cartpole-balance-...", checkpoint=None, seed_index=0)
    result = evaluate_mjx(policy, episodes=16, mode="mean")        # one jit, vmapped episodes
    result = evaluate_dm_control(policy, episodes=2, mode="mean")  # dm-control's own env, C MuJoCo

All access to the trained policy goes through `Policy` (`load_policy` builds it): ``act_fn(mode)``
is a pure, jittable ``(params, obs, key, state) -> (action, extras)`` of the *raw* observation (the
run's observation normaliser is applied inside) and the task `State` the observation came from,
through the run's `stmax_mjx.policies` policy (``Policy.model``). A depth-0 (Gaussian PPO) policy
ignores ``state`` and returns no extras. A SoftTreeMax policy (``tree.depth > 0``) expands its tree
from ``state`` (``needs_state`` is then true: the dm-control backend builds the state with
`Task.state_from_dm_control`; the tree reads the observation from ``state``) and returns per-step
extras, which the recorder stores and evaluation averages:

    candidate_actions (K, A)   the root candidates
    candidate_weights (K,)     their probabilities softmax(l) (sum to 1)
    chosen_candidate ()        the index k* the mode picked (``mean``: the most probable)
    entropy ()                 entropy of the candidate distribution
    task_steps ()              task steps of one decision: `TreeShape.task_steps` + the executed step
    physics_steps ()           the same in physics steps (x ``task.n_substeps``)
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import tasks
from stmax_mjx import checkpoint as ckpt
from stmax_mjx import config, policies, runtime, train
from stmax_mjx.config import Config
from stmax_mjx.ppo import episode_returns
from stmax_mjx.runs import RunError, load_run_config

MODES = policies.MODES
BACKENDS = ("mjx", "dm_control")

TREE_NEEDS_STATE = ("a SoftTreeMax policy expands its tree on MJX and needs the task's MJX State (the "
                    "dm_control backend mirrors dm-control's physics into one at every step, "
                    "Task.state_from_dm_control); --policy proposal acts from the observation alone")
# What the dm_control backend does for a tree run, in its results.
DM_CONTROL_TREE = ("the tree is expanded on MJX from dm-control's physics, mirrored into an MJX State "
                   "at every step; the executed action steps dm-control")

# Compiled functions, shared by every policy of one config: {(cfg, what, mode, ...): jitted fn}.
_COMPILED: dict[tuple, Callable] = {}


class EvalError(RunError):
    """Evaluation, recording or plotting cannot be done as asked (reported as a one-line error)."""


ActFn = Callable[[Any, jax.Array, jax.Array, Any], tuple[jax.Array, dict[str, jax.Array]]]


@dataclasses.dataclass
class Policy:
    """The policy of one seed of one checkpoint of a run.

    Attributes:
      cfg: the run's config.
      task: the task (MJX).
      params: pytree passed to the functions of `act_fn` (``{"net": ..., "obs_stats": ...}``).
      run_dir, checkpoint: where it came from.
      iteration, env_steps: training progress of the checkpoint (``env_steps`` per seed).
      seed_index: which of the run's vmapped seeds.
      meta: the checkpoint's metadata.
      tree_free: act with the proposal alone (its mean or samples, no tree, no simulator call
        beyond the environment's own step), whatever the run's depth.
      tree_overrides: ``tree.*`` settings of a tree at evaluation (``stmax eval --set``), other
        than the run's; ``cfg`` is then the run's config with them, and ``run_cfg`` the run's own.
    """

    cfg: Config
    task: tasks.Task
    params: Any
    run_dir: pathlib.Path
    checkpoint: pathlib.Path
    iteration: int
    env_steps: int | None
    seed_index: int
    meta: dict[str, Any]
    tree_free: bool = False
    tree_overrides: tuple[str, ...] = ()
    run_cfg: Config | None = None

    @property
    def depth(self) -> int:
        return self.cfg.tree.depth

    @property
    def model(self) -> policies.BasePolicy:
        """The policy that acts (`stmax_mjx.policies`): the run's, or with ``tree_free`` the
        Gaussian proposal alone (its parameters are the run's actor)."""
        return _model(self.cfg, self.tree_free)

    @property
    def needs_state(self) -> bool:
        """The policy needs the MJX `State` (SoftTreeMax expands a tree from it), not only obs."""
        return self.model.needs_state

    @property
    def control_timestep(self) -> float:
        return float(self.task.mj_model.opt.timestep) * self.task.n_substeps

    def resolve_mode(self, mode: str) -> tuple[str, str | None]:
        """(mode actually run, a note to show the user or None)."""
        if mode not in MODES:
            raise EvalError(f"--mode {mode!r}: expected one of {', '.join(MODES)}")
        if mode not in self.model.modes:
            ran = self.model.deterministic_mode
            what = "the proposal alone" if self.tree_free and self.depth else "a depth-0 policy"
            return ran, (f"mode {mode} is SoftTreeMax's (most likely candidate); this is {what}, a "
                         f"Gaussian, whose most likely action is its mean: ran mode {ran}")
        return mode, None

    def act_fn(self, mode: str) -> ActFn:
        """Pure ``(params, obs, key, state) -> (action, extras)``; ``obs`` raw, (obs_size,) or
        (N, obs_size), ``state`` the task `State` it came from (unbatched or (N,); only read by a
        policy that `needs_state`)."""
        mode, _ = self.resolve_mode(mode)
        model = self.model

        def act(params: Any, obs: jax.Array, key: jax.Array, state: Any = None
                ) -> tuple[jax.Array, dict[str, jax.Array]]:
            if model.needs_state and state is None:
                raise EvalError(TREE_NEEDS_STATE)
            single = obs.ndim == 1
            if single:
                obs = obs[None]
                state = None if state is None else jax.tree.map(lambda x: x[None], state)
            out = model.act(params["net"], params["obs_stats"], obs, state, key, mode)
            action, extras = out.action, out.extras
            if single:
                action, extras = action[0], {k: v[0] for k, v in extras.items()}
            return action, extras

        return act

    def describe(self) -> dict[str, Any]:
        run_depth = (self.run_cfg or self.cfg).tree.depth
        return {"task": self.task.name, "run_dir": str(self.run_dir),
                "checkpoint": str(self.checkpoint), "iteration": self.iteration,
                "env_steps": self.env_steps, "seed_index": self.seed_index, **self.model.describe(),
                "depth": self.depth, "run_depth": run_depth, "tree_free": self.tree_free,
                "tree_at_eval": list(self.tree_overrides) or None,
                "task_steps_per_decision": self.model.task_steps_per_decision}


def _model(cfg: Config, tree_free: bool = False) -> policies.BasePolicy:
    key = (cfg, "policy", tree_free)
    if key not in _COMPILED:
        task = tasks.load(cfg.task)
        _COMPILED[key] = policies.GaussianPolicy(cfg, task) if tree_free else policies.make(cfg, task)
    return _COMPILED[key]


def eval_config(run_cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """The run's config with ``tree.*`` overrides (``["tree.depth=2", "tree.edge_steps=4"]``): the
    tree a trained run plans with at evaluation. Only ``tree.*`` keys may change (the rest is what
    the run trained with); every value is checked as `stmax train` checks it, except the training
    memory (`check_eval_memory` checks evaluation's)."""
    data = config.parse_set(list(overrides))
    other = sorted(set(data) - {"tree"})
    if other:
        raise EvalError(f"--set {other[0]}: at evaluation only tree.* keys can change (the tree the "
                        f"trained policy plans with); the run's other settings are what it trained "
                        f"with")
    run = config.to_dict(run_cfg)
    tree = data.get("tree")
    if isinstance(tree, dict) and "depth" in tree and "branching" not in tree:
        # a run's config.yaml holds one width per level of its own depth: a shallower tree keeps
        # the first widths, as a run trained at that depth would
        depth = tree["depth"] if isinstance(tree["depth"], int) else None
        if depth and len(run["tree"]["branching"]) > depth:
            run["tree"]["branching"] = run["tree"]["branching"][:depth]
    return config.from_dict(config.merge(run, data), check_memory=False)


def _tree_params(run_params: dict[str, Any], run_cfg: Config, cfg: Config,
                 overrides: dict[str, Any]) -> dict[str, Any]:
    """Parameters of ``cfg``'s policy from a run trained with ``run_cfg``: the run's actor is the
    proposal and its critic the value leaf; beta is ``tree.beta_init`` where the overrides set it
    or the run has none, else the run's; a learned leaf must be the run's own."""
    net = {"actor": run_params["actor"], "critic": run_params["critic"]}
    if cfg.tree.depth == 0:
        return net
    if "beta_init" in overrides or "log_beta" not in run_params:
        net["log_beta"] = jnp.log(jnp.asarray(cfg.tree.beta_init, jnp.float32))
    else:
        net["log_beta"] = run_params["log_beta"]
    if cfg.tree.leaf == "learned":
        if "leaf" not in run_params:
            raise EvalError(f"--set tree.leaf=learned: the run has no learned leaf head (it trained "
                            f"with tree.depth={run_cfg.tree.depth}, tree.leaf={run_cfg.tree.leaf}); "
                            "use tree.leaf=value, the run's critic")
        net["leaf"] = run_params["leaf"]
    return net


def check_eval_memory(policy: Policy, episodes: int) -> None:
    """Refuse a tree at evaluation whose memory with ``episodes`` envs at once exceeds
    ``tree.memory_budget_gb`` (one line, before anything compiles)."""
    cfg = policy.cfg
    if policy.tree_free or cfg.tree.depth == 0:
        return
    sized = dataclasses.replace(
        cfg, env=dataclasses.replace(cfg.env, num_envs=episodes),
        ppo=dataclasses.replace(cfg.ppo, num_steps=1, num_minibatches=1),
        train=dataclasses.replace(cfg.train, num_seeds=1))
    try:
        config.check_tree_memory(sized, f"at evaluation ({episodes} episode(s) at once) ")
    except config.ConfigError as e:
        raise EvalError(f"{e}; or evaluate fewer --episodes") from None


def load_policy(run_dir: pathlib.Path | str, checkpoint: int | None = None,
                seed_index: int = 0, tree_free: bool = False,
                tree: list[str] | tuple[str, ...] | None = None,
                warn: Callable[[str], None] | None = None) -> Policy:
    """The policy of ``seed_index`` in the checkpoint of iteration ``checkpoint`` (default: the
    newest that reads, `checkpoint.find_readable`: ``warn`` gets the line naming a corrupt newer
    one); ``tree_free``: its proposal alone (`Policy.tree_free`); ``tree``: ``tree.*`` settings
    of a tree at evaluation (`eval_config`), on a run of any depth."""
    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    run_dir = pathlib.Path(run_dir)
    if not run_dir.exists():
        raise EvalError(f"run directory {run_dir} does not exist")
    if not run_dir.is_dir():
        raise EvalError(f"{run_dir} is not a directory")
    run_cfg = cfg = load_run_config(run_dir)
    tree = tuple(tree or ())
    if tree and tree_free:
        raise EvalError("--policy proposal acts without a tree: it takes no --set tree.* settings")
    if tree:
        cfg = eval_config(run_cfg, tree)  # before loading anything
    path = ckpt.find_readable(run_dir / "checkpoints", checkpoint, warn)
    meta = ckpt.read_meta(path)
    if meta.get("task") != cfg.task:
        raise ckpt.CheckpointError(
            f"checkpoint {path} is of task {meta.get('task')!r} but the run's config.yaml is of task "
            f"{cfg.task!r}")
    n = cfg.train.num_seeds
    if not 0 <= seed_index < n:
        raise EvalError(f"--seed-index {seed_index}: the run has {n} seed(s) (0..{n - 1})")
    ts, meta = ckpt.load(path, train.template(run_cfg), expect={"task": cfg.task, "num_seeds": n})
    one = jax.tree.map(lambda x: x[seed_index], {"net": ts.params, "obs_stats": ts.obs_stats})
    if tree:
        one["net"] = _tree_params(one["net"], run_cfg, cfg, config.parse_set(list(tree))["tree"])
    return Policy(cfg=cfg, task=tasks.load(cfg.task), params=one, run_dir=run_dir, checkpoint=path,
                  iteration=int(meta["iteration"]), env_steps=meta.get("env_steps"),
                  seed_index=seed_index, meta=meta, tree_free=tree_free, tree_overrides=tree,
                  run_cfg=run_cfg)


def export_policy(policy: Policy, out: pathlib.Path | str, force: bool = False) -> pathlib.Path:
    """Write ``policy``'s proposal (observation normaliser, actor, action box, task) to one file
    that `stmax_mjx.exported.load` turns into a controller without the run (``stmax export``).
    The file acts as ``stmax eval --policy proposal`` does, whatever the run's depth."""
    from stmax_mjx import exported, networks, normalize

    net = policy.cfg.network
    actor = policy.params["net"]["actor"]["params"]
    layers = len(net.policy_hidden) + 1
    arrays = {"obs_mean": policy.params["obs_stats"].mean, "obs_var": policy.params["obs_stats"].var,
              "action_low": policy.task.action_low, "action_high": policy.task.action_high}
    for i in range(layers):
        dense = actor["MLP_0"][f"Dense_{i}"]
        arrays[f"layer{i}/kernel"], arrays[f"layer{i}/bias"] = dense["kernel"], dense["bias"]
    if not net.state_dependent_std:
        arrays["std_param"] = actor["std_param"]
    header = {"task": policy.task.name, "obs_size": policy.task.obs_size,
              "action_size": policy.task.action_size, "activation": net.activation,
              "layers": layers, "state_dependent_std": net.state_dependent_std,
              "min_std": net.min_std, "std_offset": networks.std_offset(net.init_log_std, net.min_std),
              "normalize_obs": policy.cfg.ppo.normalize_obs, "obs_clip": normalize.CLIP,
              "obs_eps": normalize.EPS,
              "run_dir": str(policy.run_dir), "checkpoint": str(policy.checkpoint),
              "iteration": policy.iteration, "env_steps": policy.env_steps,
              "seed_index": policy.seed_index, "depth": policy.depth}
    arrays = {k: np.asarray(jax.device_get(v), np.float32) for k, v in arrays.items()}
    return exported.save(out, header, arrays, force)


def check_episodes(episodes: int) -> None:
    if episodes < 1:
        raise EvalError(f"--episodes {episodes}: must be >= 1")


def episode_keys(seed: int, episodes: int) -> jax.Array:
    """Keys of ``stmax eval`` / ``stmax record`` episodes: a stream of their own, apart from
    training's and from train-time evaluation's (`train.eval_keys`)."""
    base = jax.random.fold_in(jax.random.key(seed + train.EVAL_SEED_OFFSET), 1)
    return jax.random.split(base, episodes)


# -- MJX rollouts ------------------------------------------------------------------------------------


def rollout_fn(policy: Policy, mode: str, num_steps: int, collect: bool) -> Callable:
    """Jitted ``(params, keys (N,)) -> dict`` of N episodes of ``num_steps`` steps from fresh resets.

    The dict holds ``returns`` (N,) (rewards of steps inside the episode), ``lengths`` (N,) (steps
    inside the episode: all of them unless it terminated earlier) and, with ``collect``, per-step
    arrays (N, T, ...) -- ``observations`` (the raw observation each action was chosen at),
    ``actions``, ``rewards`` (0 after the episode ended), the physics after each step (``qpos``,
    ``qvel``, ``act``, ``mocap_pos``, ``mocap_quat``), the initial ones (``*_0``, (N, ...)), the
    task's ``aux`` of each episode, and the policy's extras. Compiled once per (config, mode, T).
    """
    mode, _ = policy.resolve_mode(mode)
    key = (policy.cfg, policy.tree_free, "rollout", mode, num_steps, collect)
    if key in _COMPILED:
        return _COMPILED[key]
    task, act = policy.task, policy.act_fn(mode)

    def physics(state: tasks.State) -> dict[str, jax.Array]:
        d = state.data
        return {"qpos": d.qpos, "qvel": d.qvel, "act": d.act, "mocap_pos": d.mocap_pos,
                "mocap_quat": d.mocap_quat}

    def episode(params: Any, key: jax.Array) -> dict[str, Any]:
        k_reset, k_act = jax.random.split(key)
        state0 = task.reset(k_reset)

        def policy_step(state, k):
            return act(params, state.obs, k, state)

        def per_step(state, action, nxt, extras, reward):
            if collect:
                return dict(observations=state.obs, actions=action, rewards=reward, extras=extras,
                            **physics(nxt))
            return {"extras": {k: v for k, v in extras.items()
                               if jnp.ndim(v) == 0 and k != "chosen_candidate"}}

        ret, alive, ys = episode_returns(policy_step, task.step, state0,
                                         jax.random.split(k_act, num_steps), per_step)
        out = {"returns": ret, "lengths": jnp.sum(alive), **ys}
        if collect:
            out.update({f"{k}_0": v for k, v in physics(state0).items()}, aux=state0.aux)
        else:
            alive = jnp.arange(num_steps) < out["lengths"]
            out["extras"] = {k: jnp.sum(jnp.where(alive, v, 0.0)) / jnp.maximum(out["lengths"], 1)
                             for k, v in out["extras"].items()}
        return out

    fn = jax.jit(jax.vmap(episode, in_axes=(None, 0)))
    _COMPILED[key] = fn
    return fn


def _stats(returns: np.ndarray) -> dict[str, Any]:
    return {"return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "return_min": float(np.min(returns)), "return_max": float(np.max(returns)),
            "returns": [float(r) for r in returns]}


def evaluate_mjx(policy: Policy, episodes: int = 16, mode: str = "mean", seed: int = 0
                 ) -> dict[str, Any]:
    """Full-length episodes on MJX, all at once (one jit, vmapped over episodes)."""
    check_episodes(episodes)
    check_eval_memory(policy, episodes)
    ran, note = policy.resolve_mode(mode)
    fn = rollout_fn(policy, ran, policy.task.episode_length, collect=False)
    t0 = time.perf_counter()
    out = jax.device_get(fn(policy.params, episode_keys(seed, episodes)))
    wall = time.perf_counter() - t0
    result = {"backend": "mjx", **policy.describe(), "mode": ran, "mode_requested": mode,
              "note": note, "seed": seed, "episodes": episodes,
              "episode_length": policy.task.episode_length, **_stats(out["returns"]),
              "lengths": [int(x) for x in out["lengths"]], "wall_time_s": wall}
    if out["extras"]:
        result["policy_stats"] = {k: float(np.mean(v)) for k, v in out["extras"].items()}
    return result


# -- dm-control ----------------------------------------------------------------------------------------


def dm_control_act_fn(policy: Policy, mode: str) -> Callable:
    """Jitted ``(params, obs, key, step, state) -> (action, extras)`` for one observation."""
    mode, _ = policy.resolve_mode(mode)
    key = (policy.cfg, policy.tree_free, "dm_control_act", mode)
    if key not in _COMPILED:
        act = policy.act_fn(mode)

        def fn(params, obs, k, step, state):
            return act(params, obs, jax.random.fold_in(k, step), state)

        _COMPILED[key] = jax.jit(fn)
    return _COMPILED[key]


def evaluate_dm_control(policy: Policy, episodes: int = 2, mode: str = "mean", seed: int = 0
                        ) -> dict[str, Any]:
    """Episodes in dm-control's own environment (C MuJoCo), one Python step at a time.

    Observations come from dm-control's TimeStep, flattened in key order
    (``dm_control.rl.control.flatten_observation``) and normalised with the run's statistics; the
    action comes from the jitted policy. ``seed`` seeds dm-control's task randomness.
    """
    from dm_control.rl import control

    check_episodes(episodes)
    check_eval_memory(policy, 1)
    ran, note = policy.resolve_mode(mode)
    act = dm_control_act_fn(policy, ran)
    env = policy.task.dm_control_env(seed)
    keys = episode_keys(seed, episodes)
    returns, lengths, stats = [], [], []
    t0 = time.perf_counter()
    for ep in range(episodes):
        ts = env.reset()
        ret, t = 0.0, 0
        sums: dict[str, float] = {}
        while not ts.last():
            obs = np.asarray(control.flatten_observation(ts.observation)["observations"], np.float32)
            if obs.shape != (policy.task.obs_size,):
                raise EvalError(f"dm-control's {policy.task.name} observation has {obs.size} entries; "
                                f"the MJX task's has {policy.task.obs_size}")
            state = policy.task.state_from_dm_control(env.physics, t) if policy.needs_state else None
            action, extras = act(policy.params, obs, keys[ep], t, state)
            for k, v in extras.items():
                if np.ndim(v) == 0 and k != "chosen_candidate":
                    sums[k] = sums.get(k, 0.0) + float(v)
            ts = env.step(np.asarray(action, np.float64))
            ret += float(ts.reward or 0.0)
            t += 1
        returns.append(ret)
        lengths.append(t)
        stats.append({k: v / max(t, 1) for k, v in sums.items()})
    wall = time.perf_counter() - t0
    result = {"backend": "dm_control", **policy.describe(), "mode": ran, "mode_requested": mode,
              "note": note, "seed": seed, "episodes": episodes,
              **({"tree_expansion": DM_CONTROL_TREE} if policy.needs_state else {}),
              "episode_length": policy.task.episode_length, **_stats(np.asarray(returns)),
              "lengths": lengths, "wall_time_s": wall}
    if stats and stats[0]:
        result["policy_stats"] = {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
    return result


def evaluate(policy: Policy, episodes: int = 16, mode: str = "mean", seed: int = 0,
             backend: str = "mjx") -> dict[str, Any]:
    if backend == "mjx":
        return evaluate_mjx(policy, episodes, mode, seed)
    if backend == "dm_control":
        return evaluate_dm_control(policy, episodes, mode, seed)
    raise EvalError(f"--backend {backend!r}: expected one of {', '.join(BACKENDS)}")


def format_result(r: dict[str, Any]) -> str:
    """Human-readable lines of an `evaluate` result."""
    alone = ", the proposal alone (tree-free)" if r.get("tree_free") and r["depth"] else ""
    if r.get("tree_at_eval"):
        alone = (f" (tree at evaluation: {' '.join(r['tree_at_eval'])}; the run trained at depth "
                 f"{r['run_depth']})")
    lines = [f"{r['task']} depth={r['depth']}{alone} checkpoint {r['iteration']} "
             f"({r['env_steps']} env steps) seed {r['seed_index']}, backend {r['backend']}, "
             f"mode {r['mode']}, {r['episodes']} episode(s) of up to {r['episode_length']} steps"]
    if r.get("note"):
        lines.append(f"note: {r['note']}")
    if r.get("tree_expansion"):
        lines.append(f"tree: {r['tree_expansion']}")
    lines.append(f"return {r['return_mean']:.2f} +- {r['return_std']:.2f} "
                 f"(min {r['return_min']:.2f}, max {r['return_max']:.2f})")
    lines.append("episodes: " + " ".join(f"{x:.2f}" for x in r["returns"]))
    if "task_steps_per_decision" in r:
        lines.append(f"task steps per decision: {r['task_steps_per_decision']}")
    for k, v in (r.get("policy_stats") or {}).items():
        if k == "task_steps":
            continue
        lines.append(f"{k}: {v:.4g}")
    lines.append(f"({r['wall_time_s']:.1f} s)")
    return "\n".join(lines)


__all__ = ["BACKENDS", "MODES", "EvalError", "Policy", "evaluate",
           "check_eval_memory", "eval_config", "evaluate_dm_control", "evaluate_mjx", "export_policy",
           "format_result", "load_policy",
           "rollout_fn"]
