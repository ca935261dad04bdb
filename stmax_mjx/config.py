"""Typed run configuration, loaded from YAML and validated before anything compiles.

A run's config is `configs/defaults.yaml`, overlaid with `configs/<task>.yaml`, then an optional
``--config FILE``, then a preset (``cpu`` or ``gpu``, each file may define both under ``presets:``),
then ``--set key=value`` overrides (dotted keys, YAML values). Every key is a field of the frozen
dataclasses below; an unknown key, a wrong type or an impossible value is a `ConfigError` naming
the key.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import types
import typing
from typing import Any, Literal

import yaml

from stmax_mjx.softtreemax import ESTIMATORS, VARIANTS
from stmax_mjx.tree import BEHAVIOURS, TreeShape, TreeShapeError

# Leaf scores W: a learned head, the critic without policy gradient, or the critic with it.
LEAVES = ("learned", "value", "value_pg")
CONFIG_DIR = pathlib.Path(__file__).resolve().parents[1] / "configs"
PRESETS = ("cpu", "gpu")


class ConfigError(ValueError):
    """A config key is unknown, has the wrong type, or an impossible value."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    num_envs: int = 2048
    """Parallel training environments per seed (E)."""
    reset_pool: int = 0
    """Initial states drawn once per run to restart ended episodes from (0: max(num_envs, 256)).
    Larger: more distinct restarts; smaller: less memory and start-up time for a costly reset."""
    stagger: bool = True
    """Truncate each env's first episode after a random number of steps, spreading the envs over
    the episode (dm-control episodes have a fixed length, so they would all reset together).
    False: every first episode runs its full length (early training returns not cut short)."""


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    policy_hidden: tuple[int, ...] = (32, 32, 32, 32)
    """Hidden layer sizes of the proposal (actor) MLP."""
    value_hidden: tuple[int, ...] = (256, 256, 256, 256, 256)
    """Hidden layer sizes of the critic MLP."""
    activation: Literal["swish", "tanh", "relu", "elu"] = "swish"
    """Hidden activation of both networks (swish: Brax PPO's; tanh: SB3's and CleanRL's MuJoCo
    PPO, to compare with those)."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian before the tanh squash: more or less
    exploration at the start of training."""
    min_std: float = 0.001
    """Lower bound added to the softplus-parametrised standard deviation: raise it to keep a
    policy exploring (and its log-densities bounded) late in training."""
    state_dependent_std: bool = True
    """Std is an output of the actor (True, Brax PPO's) or a free parameter vector (False, SB3's
    and CleanRL's), to compare with either."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_steps: int = 30
    """Rollout length T per iteration (agent steps per env)."""
    num_epochs: int = 16
    """Passes over each rollout batch."""
    num_minibatches: int = 2
    """Minibatches per epoch; must divide num_envs * num_steps."""
    learning_rate: float = 1e-3
    """Adam learning rate, constant over the run; MuJoCo Playground's per-task Brax PPO settings
    vary it (as they vary gae_lambda, vf_coef and max_grad_norm), so a task config can match them."""
    gamma: float = 0.995
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda (bias-variance trade-off of the advantages; a per-task PPO setting)."""
    clip_eps: float = 0.3
    """PPO ratio clipping."""
    vf_coef: float = 0.5
    """Value loss coefficient (a per-task PPO setting)."""
    ent_coef: float = 1e-2
    """Entropy bonus coefficient."""
    max_grad_norm: float = 1.0
    """Global-norm gradient clipping (a per-task PPO setting; raise it if clipping slows learning)."""
    reward_scaling: float = 10.0
    """Rewards are multiplied by this before GAE and the value loss."""
    normalize_obs: bool = True
    """Running mean/variance observation normalisation (false: for observations already in unit
    scale, or to measure what it adds)."""
    normalize_advantages: bool = True
    """Per-minibatch advantage normalisation (false: the unnormalised PPO objective, whose step size
    follows the reward scale)."""
    ratio_clip: Literal["parts", "joint"] = "parts"
    """How a log-probability of several parts (tree.estimator exact: the candidates' and the
    choice's) is clipped: ``parts`` clips each part's ratio on its own (the joint ratio can then
    reach (1 + clip_eps)^2, and the K-fold candidate ratio clips far sooner than depth 0's);
    ``joint`` clips the product of the parts' ratios as one ratio, PPO's trust region on the whole
    decision as at depth 0. One-part log-probabilities (depth 0, snis) train the same either way."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    every: int = 50
    """Evaluate every this many iterations (and after the last); 0 disables evaluation."""
    num_envs: int = 128
    """Evaluation episodes per seed and per mode (full episodes from fresh resets)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    total_env_steps: int = 60_000_000
    """Env steps per seed; rounded up to whole iterations."""
    seed: int = 0
    """Seed of the first run; seed i of --seeds N uses seed + i (set it to add seeds to a study from
    another process without repeating one)."""
    num_seeds: int = 1
    """Independent runs vmapped in one process."""
    checkpoint_every: int = 50
    """Write a checkpoint every this many iterations (and after the last)."""
    keep_checkpoints: int = 3
    """How many checkpoints to keep (the newest); more: `stmax variance --checkpoint/--at-return`
    and `stmax eval` can read earlier points (docs/variance.md's stages keep them all)."""
    iterations_per_call: int = 1
    """Iterations run inside one jitted call (a ``lax.scan``); the host logs their metrics after
    the call. More than 1 saves the host's per-call cost (dispatch, fetching metrics) on a GPU.
    eval.every and checkpoint_every must be multiples of it; the run's iterations are rounded up
    to one."""
    variance_every: int = 0
    """Every this many iterations, record the policy-gradient variance figures of ``stmax
    variance`` (16 batches of the run's own policy at its current parameters) into metrics.jsonl as
    a ``{"kind": "variance"}`` row; 0: never. A multiple of iterations_per_call. To follow the
    gradient's variance along one run (docs/variance.md, "Along training")."""
    devices: int = 0
    """Devices of this host to train on, data parallel over the env axis (`stmax_mjx.sharding`):
    each device steps env.num_envs / devices envs of every seed; 0: every device JAX sees. The same
    training on any count that divides env.num_envs; checkpoints resume on any such count."""


@dataclasses.dataclass(frozen=True)
class TreeConfig:
    depth: int = 0
    """SoftTreeMax depth d; 0 is plain Gaussian PPO (every other tree key is then unused)."""
    branching: tuple[int, ...] = (8,)
    """Widths [K, b_2, ..., b_d]: K root candidates, each level-l node copied b_l times. A list
    shorter than depth is padded with its last entry (and saved padded in a run's config.yaml)."""
    variant: Literal[VARIANTS] = "C"
    """C-SoftTreeMax (logit = scaled mean leaf return) or E- (log mean exp)."""
    behaviour: Literal[BEHAVIOURS] = "proposal"
    """Actions below the root: samples of the proposal, parent action + Gaussian noise, or uniform."""
    estimator: Literal[tuple(ESTIMATORS)] = "snis"
    """Log-probability PPO ratios: ``snis`` (softmax of the logits corrected by the proposal's
    density ratio; consistent as K grows) or ``exact`` (the K candidates, the proposal's actions
    inside the tree and the choice as one action: unbiased at every K and depth, at the cost of
    storing the inner actions and their observations; refused with pruning and a learned or
    value_pg leaf; its candidate and choice ratios are clipped as ppo.ratio_clip says)."""
    leaf: Literal[LEAVES] = "value"
    """Leaf score W: its own learned head, the critic (no policy gradient), or the critic with it."""
    update_leaf: Literal["current", "acting"] = "current"
    """Leaf scores of the update's logits: ``current`` scores the stored leaves with the critic
    being trained, so value updates move the policy's ratio within an iteration; ``acting`` uses the
    scores stored at acting time (E x T x leaves floats more), so that the ratio moves only with the
    policy's own parameters (beta, the proposal). Needs leaf: value (the learned head and
    value_pg's critic are policy parameters, which acting scores would not train)."""
    max_width: int = 0
    """Prune levels wider than this many nodes (0: no pruning)."""
    gaussian_sigma: float = 0.3
    """Noise of the gaussian behaviour, as a fraction of the action box half-width: how far the
    subtree's actions stray from the root candidate's (smaller: a more local search)."""
    edge_steps: int = 1
    """Control steps each tree edge holds its action for: the tree looks depth x edge_steps control
    steps ahead at depth x edges' cost in task steps; a decision still executes one control step of
    the chosen candidate and the tree is rebuilt at the next (receding horizon)."""
    beta_init: float = 1.0
    """Initial inverse temperature beta (learned as log beta)."""
    learn_beta: bool = True
    """Train log beta through the policy loss (else it stays at beta_init)."""
    distill_coef: float = 0.1
    """Weight of the distillation loss: the cross-entropy -sum_k p_k log pi_phi(a_k|s) that moves the
    proposal towards the tree's acting-time distribution p over its root candidates (0: off). At the
    default 0.1 docs/benchmarks.md's distillation benchmark measured a tree-free policy at least as
    good as depth-0 PPO's and no worse a tree; at 1 two of three tasks' deeper trees learned worse."""
    leaf_hidden: tuple[int, ...] = (256, 256)
    """Hidden sizes of the learned leaf head (leaf: learned): its capacity, sized like the critic's
    for a task with larger observations."""
    memory_budget_gb: float = 16.0
    """Refuse configs whose tree memory (stored context E x T x leaves x obs, plus the physics data
    of the widest level during expansion; all seeds) exceeds this many GiB: raise it on a card with
    more memory, lower it on a smaller one, before a run fails out of memory."""

    def shape_branching(self) -> tuple[int, ...]:
        """``branching`` padded/cut to ``depth`` entries (`load` saves it padded; a run directory
        written before that may hold a shorter list)."""
        b = tuple(self.branching)
        if len(b) < self.depth:
            b = b + (b[-1],) * (self.depth - len(b))
        return b[: self.depth]


@dataclasses.dataclass(frozen=True)
class Config:
    task: str = "cartpole-balance"
    """Task name, ``domain-task`` (see ``stmax tasks``)."""
    env: EnvConfig = EnvConfig()
    network: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()
    tree: TreeConfig = TreeConfig()
    eval: EvalConfig = EvalConfig()
    train: TrainConfig = TrainConfig()

    @property
    def batch_size(self) -> int:
        """Transitions per iteration and seed (E * T)."""
        return self.env.num_envs * self.ppo.num_steps

    @property
    def num_iterations(self) -> int:
        n = max(1, -(-self.train.total_env_steps // self.batch_size))
        k = max(1, self.train.iterations_per_call)
        return -(-n // k) * k


# -- dict <-> dataclass with checking ----------------------------------------------------------


def _check_value(key: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{key}: {value!r} is not one of {list(choices)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (elem,) = typing.get_args(tp)[:1]
        return tuple(_check_value(f"{key}[{i}]", elem, v) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _check_value(key, inner, value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{key}: unsupported field type {tp}")


def _from_dict(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]!s}; known keys under "
            f"{prefix.rstrip('.') or 'the top level'}: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _from_dict(tp, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_value(f"{prefix}{name}", tp, value)
    default = cls()
    return dataclasses.replace(default, **kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists), as written to a run's ``config.yaml``."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive overlay of ``over`` on ``base`` (mappings merge, everything else replaces)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["ppo.gamma=0.99", "tree.branching=[16,4]"]`` -> nested dict (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {key}: cannot parse value {raw!r}: {e}") from None
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {p} is not a section")
        node[parts[-1]] = value
    return out


def read_yaml(path: pathlib.Path | str) -> dict[str, Any]:
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {yaml_error_line(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def yaml_error_line(e: yaml.YAMLError) -> str:
    """PyYAML's multi-line message as one line: ``line L, column C: what (while ...)``."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    context = getattr(e, "context", None)
    ctx_mark = getattr(e, "context_mark", None)
    if context:
        at = f" at line {ctx_mark.line + 1}, column {ctx_mark.column + 1}" if ctx_mark is not None else ""
        problem += f" ({context}{at})"
    return where + problem


def _split_presets(data: dict[str, Any], source: str) -> tuple[dict[str, Any], dict[str, Any]]:
    data = dict(data)
    presets = data.pop("presets", {}) or {}
    if not isinstance(presets, dict) or set(presets) - set(PRESETS):
        raise ConfigError(f"{source}: presets must be a mapping with keys among {list(PRESETS)}")
    return data, presets


# A run's config.yaml holds every key of the code that wrote it. A key added later whose default is
# not what that code did is read, where the file lacks it, as the value the run trained with.
RUN_BACKFILL: dict[str, dict[str, Any]] = {
    "tree": {"distill_coef": 0.0},  # distillation did not exist: the runs trained without it
}


# Keys since removed, each with the value the code trained with by default and what its other values
# did. A run's config.yaml holding one at that default is read without it (the run trained as
# today's code does); at another value it is refused (the code can no longer train it).
RUN_REMOVED: dict[str, dict[str, tuple[Any, str]]] = {
    "ppo": {"lr_schedule": ("constant", "a learning rate that decayed linearly to 0")},
    "tree": {
        "mean_candidate": (False, "root candidate 1 the proposal mean instead of a sample"),
        "candidate_ent_coef": (0.0, "an entropy bonus on the distribution over candidates"),
    },
}


def _drop_removed(data: dict[str, Any]) -> dict[str, Any]:
    out = dict(data)
    for section, keys in RUN_REMOVED.items():
        if not isinstance(out.get(section), dict):
            continue
        out[section] = dict(out[section])
        for key, (default, what) in keys.items():
            if key not in out[section]:
                continue
            value = out[section].pop(key)
            if value != default or isinstance(value, bool) != isinstance(default, bool):
                raise ConfigError(f"{section}.{key}: this option was removed; the run trained with "
                                  f"{section}.{key}={value!r} ({what}), which this code cannot "
                                  f"reproduce")
    return out


def from_run_dict(data: dict[str, Any]) -> Config:
    """`from_dict` of a run's ``config.yaml``: keys it lacks from `RUN_BACKFILL` take the value the
    run trained with, not today's default; keys of `RUN_REMOVED` at their old default are dropped,
    at another value refused."""
    return from_dict(merge(RUN_BACKFILL, _drop_removed(data)))


def from_dict(data: dict[str, Any], check_memory: bool = True) -> Config:
    """Build and validate a `Config` from a nested dict (no presets); ``check_memory``: also refuse
    a tree whose training memory exceeds ``tree.memory_budget_gb`` (`check_tree_memory`)."""
    cfg = _from_dict(Config, data)
    validate(cfg, check_memory)
    return cfg


def load(
    task: str | None = None,
    config_file: str | pathlib.Path | None = None,
    overrides: list[str] | None = None,
    preset: str | None = None,
    config_dir: pathlib.Path = CONFIG_DIR,
    notes: list[str] | None = None,
) -> Config:
    """Resolve a run's config (see the module docstring for the order of the layers). A
    ``tree.branching`` shorter than ``tree.depth`` is padded with its last entry (``notes``, a
    list, gets a line saying so)."""
    layers: list[tuple[str, dict[str, Any]]] = []
    defaults = config_dir / "defaults.yaml"
    if defaults.is_file():
        layers.append((str(defaults), read_yaml(defaults)))
    if task is not None:
        task_file = config_dir / f"{task}.yaml"
        if task_file.is_file():
            layers.append((str(task_file), read_yaml(task_file)))
        layers.append(("task argument", {"task": task}))
    if config_file is not None:
        layers.append((str(config_file), read_yaml(config_file)))
    data: dict[str, Any] = {}
    presets: dict[str, Any] = {}
    for source, layer in layers:
        layer, layer_presets = _split_presets(layer, source)
        data = merge(data, layer)
        presets = merge(presets, layer_presets)
    if preset is not None and preset != "none":
        if preset not in PRESETS:
            raise ConfigError(f"--preset {preset!r}: expected one of {[*PRESETS, 'none']}")
        data = merge(data, presets.get(preset, {}))
    if overrides:
        data = merge(data, parse_set(overrides))
    cfg = from_dict(data)
    t = cfg.tree
    if 0 < len(t.branching) < t.depth:  # saved padded: the run directory states the shape it trains
        padded = t.shape_branching()
        if notes is not None:
            notes.append(f"tree.branching {list(t.branching)} padded to {list(padded)} for "
                         f"tree.depth={t.depth}")
        cfg = dataclasses.replace(cfg, tree=dataclasses.replace(t, branching=padded))
    return cfg


def rounding_note(cfg: Config) -> str | None:
    """What ``train.total_env_steps`` is rounded up to, and why; None where it is not rounded."""
    per_call = cfg.batch_size * cfg.train.iterations_per_call
    total = cfg.num_iterations * cfg.batch_size
    if total == cfg.train.total_env_steps:
        return None
    k = cfg.train.iterations_per_call
    calls = f" x train.iterations_per_call {k} = {per_call}" if k > 1 else ""
    return (f"train.total_env_steps {cfg.train.total_env_steps} -> {total}: whole iterations of "
            f"env.num_envs {cfg.env.num_envs} x ppo.num_steps {cfg.ppo.num_steps} = "
            f"{cfg.batch_size} env steps{calls}")


def validate(cfg: Config, check_memory: bool = True) -> None:
    """Impossible values, each reported with its key (``check_memory``: `check_tree_memory` too)."""
    import tasks

    if cfg.task not in tasks.names():
        raise ConfigError(f"task: unknown task {cfg.task!r}; known tasks: {', '.join(tasks.names())}")
    positive = {
        "env.num_envs": cfg.env.num_envs,
        "ppo.num_steps": cfg.ppo.num_steps,
        "ppo.num_epochs": cfg.ppo.num_epochs,
        "ppo.num_minibatches": cfg.ppo.num_minibatches,
        "train.total_env_steps": cfg.train.total_env_steps,
        "train.num_seeds": cfg.train.num_seeds,
        "train.checkpoint_every": cfg.train.checkpoint_every,
        "train.keep_checkpoints": cfg.train.keep_checkpoints,
        "train.iterations_per_call": cfg.train.iterations_per_call,
        "ppo.learning_rate": cfg.ppo.learning_rate,
        "ppo.reward_scaling": cfg.ppo.reward_scaling,
        "network.min_std": cfg.network.min_std,
        "tree.edge_steps": cfg.tree.edge_steps,
    }
    for key, value in positive.items():
        if not value > 0:
            raise ConfigError(f"{key}: must be > 0, got {value}")
    non_negative = {
        "env.reset_pool": cfg.env.reset_pool,
        "eval.every": cfg.eval.every,
        "ppo.vf_coef": cfg.ppo.vf_coef,
        "ppo.ent_coef": cfg.ppo.ent_coef,
        "ppo.max_grad_norm": cfg.ppo.max_grad_norm,
        "tree.depth": cfg.tree.depth,
        "train.seed": cfg.train.seed,
        "train.variance_every": cfg.train.variance_every,
        "train.devices": cfg.train.devices,
    }
    for key, value in non_negative.items():
        if value < 0:
            raise ConfigError(f"{key}: must be >= 0, got {value}")
    k = cfg.train.iterations_per_call
    for key, value in (("eval.every", cfg.eval.every),
                       ("train.checkpoint_every", cfg.train.checkpoint_every),
                       ("train.variance_every", cfg.train.variance_every)):
        if value % k:
            raise ConfigError(f"{key}: must be a multiple of train.iterations_per_call = {k}, "
                              f"got {value}")
    if cfg.eval.every and cfg.eval.num_envs < 1:
        raise ConfigError(f"eval.num_envs: must be >= 1 when evaluating, got {cfg.eval.num_envs}")
    for key in ("ppo.gamma", "ppo.gae_lambda"):
        value = getattr(cfg.ppo, key.split(".")[1])
        if not 0 <= value <= 1:
            raise ConfigError(f"{key}: must be in [0, 1], got {value}")
    if not 0 < cfg.ppo.clip_eps < 1:
        raise ConfigError(f"ppo.clip_eps: must be in (0, 1), got {cfg.ppo.clip_eps}")
    if cfg.batch_size % cfg.ppo.num_minibatches:
        raise ConfigError(
            f"ppo.num_minibatches: {cfg.ppo.num_minibatches} does not divide the batch "
            f"env.num_envs * ppo.num_steps = {cfg.env.num_envs} * {cfg.ppo.num_steps} = "
            f"{cfg.batch_size}"
        )
    for key in ("network.policy_hidden", "network.value_hidden"):
        sizes = getattr(cfg.network, key.split(".")[1])
        if not sizes or any(s < 1 for s in sizes):
            raise ConfigError(f"{key}: must be a non-empty list of positive sizes, got {list(sizes)}")
    t = cfg.tree
    if t.depth > 0:
        if len(t.branching) > t.depth:
            raise ConfigError(f"tree.branching: {len(t.branching)} widths for depth {t.depth}")
        try:
            TreeShape(t.shape_branching() if t.branching else (), t.behaviour, t.max_width,
                      t.gaussian_sigma, t.edge_steps)
        except TreeShapeError as e:
            raise ConfigError(f"tree.{e.key}: {e.message}") from None
        if t.branching[0] < 2:
            raise ConfigError(f"tree.branching: needs K >= 2 root candidates, got {t.branching[0]}")
        if not cfg.ppo.gamma > 0:
            raise ConfigError(f"ppo.gamma: must be > 0 with a tree (its logits scale by gamma^-depth), "
                              f"got {cfg.ppo.gamma}")
        if not t.beta_init > 0:
            raise ConfigError(f"tree.beta_init: must be > 0, got {t.beta_init}")
        if t.distill_coef < 0:
            raise ConfigError(f"tree.distill_coef: must be >= 0, got {t.distill_coef}")
        shape = TreeShape(t.shape_branching(), t.behaviour, t.max_width, t.gaussian_sigma,
                          t.edge_steps)
        if t.estimator == "exact" and t.leaf != "value" and shape.prunes:
            raise ConfigError(
                f"tree.estimator: exact cannot be exact with pruning (tree.max_width={t.max_width}) "
                f"and tree.leaf={t.leaf}: the survivors' draw depends on the leaf score's policy "
                "parameters and its probability is not in the estimator; use tree.leaf=value, no "
                "pruning, or tree.estimator=snis")
        if t.update_leaf == "acting" and t.leaf != "value":
            raise ConfigError(
                f"tree.update_leaf: acting freezes the leaf scores at their acting-time values, so "
                f"the policy loss could not train tree.leaf={t.leaf}'s parameters; use "
                "tree.leaf=value or tree.update_leaf=current")
        if check_memory:
            check_tree_memory(cfg)


_DATA_BYTES: dict[str, int] = {}  # task -> bytes of one MJX data


def tree_memory_bytes(cfg: Config) -> int:
    """Bytes the tree adds to one iteration, all seeds: the stored context, E x T x (leaves x
    (obs + 3) + candidates x (2 A + 2)) float32 values (with estimator exact and behaviour proposal
    at depth >= 2 also inner edges x (A + obs + 1), with update_leaf acting also leaves), plus the
    physics data of the widest level while a tree is expanded (E x max width x one MJX data; with
    tree.edge_steps > 1 also the K root children after their first control step, kept while the
    edge is held)."""
    import jax

    import tasks

    task = tasks.load(cfg.task)
    obs, act = task.obs_size, task.action_size
    shape = TreeShape(cfg.tree.shape_branching(), max_width=cfg.tree.max_width)
    per_decision = shape.num_leaves * (obs + 3) + shape.num_candidates * (2 * act + 2)
    t = cfg.tree
    if t.estimator == "exact" and t.behaviour == "proposal" and t.depth >= 2:
        per_decision += shape.inner_edges * (act + obs + 1)  # inner edges' u, obs and live flag
    if t.update_leaf == "acting":
        per_decision += shape.num_leaves  # the acting-time leaf scores
    widest = max(w * b for w, b in zip((1, *shape.widths()), shape.branching, strict=False))
    if cfg.task not in _DATA_BYTES:  # traced once per task and process (seconds for some tasks)
        # shapes only: tracing the reset costs no physics (an eager reset of cheetah settles 200 steps)
        data = jax.eval_shape(task.reset, jax.random.key(0)).data
        _DATA_BYTES[cfg.task] = sum(math.prod(x.shape) * x.dtype.itemsize
                                    for x in jax.tree.leaves(data))
    data_bytes = _DATA_BYTES[cfg.task]
    stored = 4 * per_decision * cfg.batch_size
    held = shape.num_candidates if cfg.tree.edge_steps > 1 else 0
    expanding = (widest + held) * data_bytes * cfg.env.num_envs
    return (stored + expanding) * cfg.train.num_seeds


def check_tree_memory(cfg: Config, context: str = "") -> None:
    """Refuse ``cfg`` if `tree_memory_bytes` exceeds ``tree.memory_budget_gb`` (``context``
    starts the message, e.g. where the sizes come from)."""
    need = tree_memory_bytes(cfg)
    budget = cfg.tree.memory_budget_gb * 2**30
    if need > budget:
        leaves = TreeShape(cfg.tree.shape_branching(), max_width=cfg.tree.max_width).num_leaves
        raise ConfigError(
            f"tree.memory_budget_gb: {context}the tree needs {need / 2**30:.1f} GiB (stored context "
            f"E={cfg.env.num_envs} x T={cfg.ppo.num_steps} x {leaves} leaves x obs, plus the physics "
            f"data of the widest level, {cfg.train.num_seeds} seed(s), edge steps "
            f"{cfg.tree.edge_steps}) > budget "
            f"{cfg.tree.memory_budget_gb} GiB; lower "
            "env.num_envs, ppo.num_steps, tree.branching or tree.max_width, or raise the budget")


def dump(cfg: Config) -> str:
    """YAML text of the resolved config (what ``config.yaml`` in a run directory holds)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def field_docs(cls: type = Config, prefix: str = "") -> dict[str, str]:
    """``{dotted key: one-line doc}`` from the attribute docstrings in this module's source."""
    import ast
    import inspect

    docs: dict[str, str] = {}
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    for i, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            name = node.target.id
            tp = typing.get_type_hints(cls)[name]
            if dataclasses.is_dataclass(tp):
                docs.update(field_docs(tp, f"{prefix}{name}."))
            elif i + 1 < len(body) and isinstance(body[i + 1], ast.Expr):
                value = body[i + 1].value  # type: ignore[attr-defined]
                if isinstance(value, ast.Constant) and isinstance(value.value, str):
                    docs[f"{prefix}{name}"] = value.value
    return docs
