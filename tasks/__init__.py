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

_CACHE: dict[str, Task] = {}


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


def load(name: str) -> Task:
    """The task ``name`` (one instance per process: building the MJX model is not free)."""
    if name not in _CACHE:
        _CACHE[name] = task_class(name)()
    return _CACHE[name]


__all__ = ["ModelEdit", "State", "Task", "UnknownTaskError", "load", "names", "task_class"]
