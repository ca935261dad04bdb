"""dm-control suite tasks on MJX.

    import tasks
    tasks.names()                      # ['acrobot-swingup', ...]
    task = tasks.load("cartpole-swingup")
    state = task.reset(jax.random.key(0)); state = task.step(state, action)

Importing `tasks` changes no global state. Code that steps tasks outside the library's entry points
calls ``stmax_mjx.runtime.setup()`` first: it installs MuJoCo's contact geometry where MJX's differs
(`tasks.mjx_contacts`) and the small-matrix linear algebra (`tasks.small_linalg`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tasks.base import ModelEdit, State, Task

# name -> (module, class). Modules are imported on first use.
_REGISTRY: dict[str, tuple[str, str]] = {
    "acrobot-swingup": ("tasks.acrobot", "Swingup"),
    "acrobot-swingup_sparse": ("tasks.acrobot", "SwingupSparse"),
    "ball_in_cup-catch": ("tasks.ball_in_cup", "Catch"),
    "cartpole-balance": ("tasks.cartpole", "Balance"),
    "cartpole-balance_sparse": ("tasks.cartpole", "BalanceSparse"),
    "cartpole-swingup": ("tasks.cartpole", "Swingup"),
    "cartpole-swingup_sparse": ("tasks.cartpole", "SwingupSparse"),
    "cheetah-run": ("tasks.cheetah", "Run"),
    "finger-spin": ("tasks.finger", "Spin"),
    "finger-turn_easy": ("tasks.finger", "TurnEasy"),
    "finger-turn_hard": ("tasks.finger", "TurnHard"),
    "fish-swim": ("tasks.fish", "Swim"),
    "fish-upright": ("tasks.fish", "Upright"),
    "hopper-stand": ("tasks.hopper", "Stand"),
    "hopper-hop": ("tasks.hopper", "Hop"),
    "humanoid-stand": ("tasks.humanoid", "Stand"),
    "humanoid-walk": ("tasks.humanoid", "Walk"),
    "humanoid-run": ("tasks.humanoid", "Run"),
    "manipulator-bring_ball": ("tasks.manipulator", "BringBall"),
    "pendulum-swingup": ("tasks.pendulum", "Swingup"),
    "point_mass-easy": ("tasks.point_mass", "Easy"),
    "reacher-easy": ("tasks.reacher", "Easy"),
    "reacher-hard": ("tasks.reacher", "Hard"),
    "swimmer-swimmer6": ("tasks.swimmer", "Swimmer6"),
    "swimmer-swimmer15": ("tasks.swimmer", "Swimmer15"),
    "walker-stand": ("tasks.walker", "Stand"),
    "walker-walk": ("tasks.walker", "Walk"),
    "walker-run": ("tasks.walker", "Run"),
}

# name -> (obs_size, action_size, control_timestep, n_substeps, episode_length): what
# `Task.describe` computes once the model is built, kept here so that `stmax tasks` lists the
# tasks without building any (tests/test_cli_tasks.py checks every row against the built task).
_DESCRIPTIONS: dict[str, tuple[int, int, float, int, int]] = {
    "acrobot-swingup": (6, 1, 0.01, 1, 1000),
    "acrobot-swingup_sparse": (6, 1, 0.01, 1, 1000),
    "ball_in_cup-catch": (8, 2, 0.02, 10, 1000),
    "cartpole-balance": (5, 1, 0.01, 1, 1000),
    "cartpole-balance_sparse": (5, 1, 0.01, 1, 1000),
    "cartpole-swingup": (5, 1, 0.01, 1, 1000),
    "cartpole-swingup_sparse": (5, 1, 0.01, 1, 1000),
    "cheetah-run": (17, 6, 0.01, 1, 1000),
    "finger-spin": (9, 2, 0.02, 2, 1000),
    "finger-turn_easy": (12, 2, 0.02, 2, 1000),
    "finger-turn_hard": (12, 2, 0.02, 2, 1000),
    "fish-swim": (24, 5, 0.04, 10, 1000),
    "fish-upright": (21, 5, 0.04, 10, 1000),
    "hopper-hop": (15, 4, 0.02, 4, 1000),
    "hopper-stand": (15, 4, 0.02, 4, 1000),
    "humanoid-run": (67, 21, 0.025, 5, 1000),
    "humanoid-stand": (67, 21, 0.025, 5, 1000),
    "humanoid-walk": (67, 21, 0.025, 5, 1000),
    "manipulator-bring_ball": (44, 5, 0.01, 10, 1000),
    "pendulum-swingup": (3, 1, 0.02, 1, 1000),
    "point_mass-easy": (4, 2, 0.02, 1, 1000),
    "reacher-easy": (6, 2, 0.02, 1, 1000),
    "reacher-hard": (6, 2, 0.02, 1, 1000),
    "swimmer-swimmer15": (61, 14, 0.03, 15, 1000),
    "swimmer-swimmer6": (25, 5, 0.03, 15, 1000),
    "walker-run": (24, 6, 0.025, 10, 1000),
    "walker-stand": (24, 6, 0.025, 10, 1000),
    "walker-walk": (24, 6, 0.025, 10, 1000),
}

_CACHE: dict[str, Task] = {}


def __getattr__(name: str) -> Any:
    """`Task`, `State`, `ModelEdit` (and `tasks.base`) on first use: ``import tasks`` itself
    imports neither JAX nor MuJoCo (`describe` and `names` need neither)."""
    if name in ("ModelEdit", "State", "Task", "base"):
        from tasks import base

        return base if name == "base" else getattr(base, name)
    raise AttributeError(f"module 'tasks' has no attribute {name!r}")


class UnknownTaskError(KeyError):
    """Raised by `load` for a name that is not a registered task."""

    def __str__(self) -> str:
        return str(self.args[0])


def names() -> list[str]:
    """Registered task names, ``domain-task`` as in dm-control."""
    return sorted(_REGISTRY)


def task_class(name: str) -> type[Task]:
    if name not in _REGISTRY:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    module, cls = _REGISTRY[name]
    return getattr(importlib.import_module(module), cls)


def describe(name: str) -> dict[str, Any]:
    """``load(name).describe()`` without building the task (a table of this module)."""
    if name not in _REGISTRY:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    obs, act, dt, substeps, length = _DESCRIPTIONS[name]
    return {"name": name, "obs_size": obs, "action_size": act, "control_timestep": dt,
            "n_substeps": substeps, "episode_length": length}


def load(name: str) -> Task:
    """The task ``name`` (one instance per process: building the MJX model is not free)."""
    if name not in _CACHE:
        _CACHE[name] = task_class(name)()
    return _CACHE[name]


__all__ = ["ModelEdit", "State", "Task", "UnknownTaskError", "describe", "load", "names",
           "task_class"]
