"""Recording a trained policy: MP4 videos, the trajectory and a summary of each episode.

    policy = evaluate.load_policy(run_dir)
    summary = record(policy, "recordings/cartpole", episodes=2, width=320, height=240)

The episodes run on MJX (one jitted scan, vmapped over episodes, collecting the physics of every
step); then each step is rendered offscreen with `mujoco.Renderer` on a copy of the task's C model
(after `Task.prepare_render_model` has written the episode's task state into it). ``--out`` gets:

    episode_<k>.mp4   frame 0 is the initial state, frame t the state after step t (length + 1)
    trajectory.npz    per-episode arrays, padded to the longest episode (see `record`)
    summary.json      returns, lengths, task, checkpoint, settings

Everything is written to a temporary folder next to ``--out`` and moved into place at the end, so
a failure leaves nothing behind.

Headless rendering: MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first
imported. `stmax_mjx.runtime.setup` (which ``stmax`` calls first) sets ``MUJOCO_GL=egl`` where it is
unset and libEGL loads; `ensure_gl_backend` also switches a process that imported mujoco without it
(e.g. a test session) to the headless backend named by ``MUJOCO_GL`` (default ``egl``), without
changing the environment.
"""

from __future__ import annotations

import contextlib
import copy
import datetime
import importlib
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from stmax_mjx.evaluate import (
    EvalError,
    Policy,
    check_episodes,
    check_eval_memory,
    episode_keys,
    rollout_fn,
)
from stmax_mjx.runtime import DEFAULT_GL

MAX_FPS = 60
# Optional per-step arrays of SoftTreeMax policies (from the policy's extras), stored when present.
CANDIDATE_KEYS = ("candidate_actions", "candidate_weights", "chosen_candidate")
_HEADLESS = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa"}


def ensure_gl_backend() -> str:
    """Make `mujoco.Renderer` use the headless backend of ``MUJOCO_GL`` (default egl); returns it.

    mujoco reads ``MUJOCO_GL`` once, at import; if it was imported before the variable was set it
    chose a display-based backend (GLFW), which fails without a display. Then the headless context
    class is loaded now and installed where `mujoco.Renderer` looks it up.
    """
    backend = (os.environ.get("MUJOCO_GL") or DEFAULT_GL).lower()
    from mujoco.rendering.classic import gl_context

    module = _HEADLESS.get(backend)
    current = getattr(gl_context, "GLContext", None)
    if module and getattr(current, "__module__", None) != module:
        try:
            gl_context.GLContext = importlib.import_module(module).GLContext
        except Exception as e:  # ImportError, OSError, RuntimeError from PyOpenGL
            raise EvalError(f"cannot load the {backend} OpenGL backend (MUJOCO_GL={backend}): {e}; "
                            "see docs/evaluation.md") from None
    return backend


def default_fps(control_timestep: float) -> int:
    return max(1, min(MAX_FPS, round(1.0 / control_timestep)))


def _camera_id(mj_model: Any, camera: int | str | None) -> int:
    import mujoco

    names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
    have = ", ".join(f"{i}={n}" for i, n in enumerate(names)) or "none"
    if camera is None:
        return 0 if mj_model.ncam else -1
    if isinstance(camera, str) and not camera.lstrip("-").isdigit():
        if camera not in names:
            raise EvalError(f"--camera {camera!r}: no such camera (the model's cameras: {have}; "
                            "-1 is the free camera)")
        return names.index(camera)
    cam = int(camera)
    if not -1 <= cam < mj_model.ncam:
        raise EvalError(f"--camera {cam}: out of range (the model's cameras: {have}; -1 is the free "
                        "camera)")
    return cam


class Frames:
    """Renders states of one task: a copy of its C model, one `mujoco.Renderer`."""

    def __init__(self, policy: Policy, width: int, height: int, camera: int | str | None):
        import mujoco

        self.task = policy.task
        self.model = copy.deepcopy(self.task.mj_model)
        g = self.model.vis.global_
        g.offwidth, g.offheight = max(g.offwidth, width), max(g.offheight, height)
        self.camera = _camera_id(self.model, camera)
        self.data = mujoco.MjData(self.model)
        self.gl_backend = ensure_gl_backend()
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:
            raise EvalError(f"cannot create an offscreen renderer (MUJOCO_GL="
                            f"{self.gl_backend}): {type(e).__name__}: {e}") from None

    def set_episode(self, aux: dict[str, np.ndarray]) -> None:
        self.task.prepare_render_model(self.model, aux)

    def render(self, qpos, qvel, act=None, mocap_pos=None, mocap_quat=None) -> np.ndarray:
        import mujoco

        m, d = self.model, self.data
        d.qpos[:], d.qvel[:] = qpos, qvel
        if m.na and act is not None:
            d.act[:] = act
        if m.nmocap and mocap_pos is not None:
            d.mocap_pos[:], d.mocap_quat[:] = mocap_pos, mocap_quat
        mujoco.mj_forward(m, d)
        self.renderer.update_scene(d, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def check_settings(episodes: int, width: int, height: int, fps: float | None,
                   max_steps: int | None) -> None:
    check_episodes(episodes)
    for name, v in (("--width", width), ("--height", height)):
        if v < 16 or v % 2:
            raise EvalError(f"{name} {v}: must be an even number >= 16 (H.264 needs even sizes)")
    if fps is not None and not fps > 0:
        raise EvalError(f"--fps {fps}: must be > 0")
    if max_steps is not None and max_steps < 1:
        raise EvalError(f"--max-steps {max_steps}: must be >= 1")


def check_out(out: pathlib.Path, force: bool) -> None:
    """``out`` may be written: new, or an empty folder, or ``force``."""
    if out.exists() and not out.is_dir():
        raise EvalError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise EvalError(f"--out {out} exists and is not empty; choose another folder or pass --force")


def prepare_out(out: pathlib.Path, force: bool) -> tuple[pathlib.Path, list[pathlib.Path]]:
    """A fresh temporary folder next to ``out`` (and the parent folders created for it)."""
    check_out(out, force)
    created = []
    parent = out.absolute().parent
    for p in reversed([parent, *parent.parents]):
        if not p.exists():
            try:
                p.mkdir()
            except OSError as e:
                _remove_created(created)
                raise EvalError(f"cannot create {p}: {e.strerror or e}") from None
            created.append(p)
    try:
        tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private; the recording is an ordinary folder
    except OSError as e:
        _remove_created(created)
        raise EvalError(f"cannot write to {parent}: {e.strerror or e}") from None
    return tmp, created


def _remove_created(created: list[pathlib.Path]) -> None:
    for p in reversed(created):
        with contextlib.suppress(OSError):
            p.rmdir()


def _progress(enabled: bool, total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="rendering", unit="frame", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True, mininterval=0.5)


def _policy_stats(extras: dict[str, np.ndarray], lengths: np.ndarray) -> dict[str, float]:
    """Mean over the steps inside the episodes of each per-step scalar extra (SoftTreeMax:
    candidate entropy, tree edges and physics steps per decision)."""
    out = {}
    for k, v in extras.items():
        v = np.asarray(v)
        if v.ndim == 2 and k not in CANDIDATE_KEYS:  # (episodes, T)
            inside = np.arange(v.shape[1]) < lengths[:, None]
            out[k] = float(v[inside].mean()) if inside.any() else float("nan")
    return out


def record(policy: Policy, out: pathlib.Path | str, *, episodes: int = 1, mode: str = "mean",
           camera: int | str | None = None, width: int = 320, height: int = 240,
           fps: float | None = None, max_steps: int | None = None, seed: int = 0,
           force: bool = False, progress: bool = True,
           before_rollout: Callable[[], None] | None = None) -> dict[str, Any]:
    """Roll out ``episodes`` episodes of at most ``max_steps`` steps on MJX and write ``out``
    (``before_rollout``: called once every check has passed, before the rollout compiles).

    ``trajectory.npz`` (E episodes, T = the steps rolled out, padded beyond each episode's length):

      lengths (E,), returns (E,), observations (E, T, obs_size) the raw observation each action was
      chosen at, actions (E, T, A), rewards (E, T), qpos (E, T + 1, nq) and qvel (E, T + 1, nv) from
      the initial state on (``act`` (E, T + 1, na) when the model has activations), and -- for
      SoftTreeMax policies only -- ``candidate_actions`` (E, T, K, A), ``candidate_weights``
      (E, T, K) (the distribution softmax(l) over the candidates at each step, summing to 1) and
      ``chosen_candidate`` (E, T) (the executed candidate; under mode ``mean`` the most probable one,
      the executed action being the weighted mean).

    Returns the summary (also ``summary.json``); for SoftTreeMax it has ``policy_stats``: the mean
    candidate entropy, task steps and physics steps per decision.
    """
    import imageio.v2 as imageio

    out = pathlib.Path(out)
    check_settings(episodes, width, height, fps, max_steps)
    check_eval_memory(policy, episodes)
    ran, note = policy.resolve_mode(mode)
    task = policy.task
    steps = min(max_steps or task.episode_length, task.episode_length)
    fps = fps or default_fps(policy.control_timestep)
    _camera_id(task.mj_model, camera)  # a bad camera fails before anything is written
    tmp, created = prepare_out(out, force)
    frames = None
    try:
        frames = Frames(policy, width, height, camera)  # checks the GL backend
        if before_rollout is not None:
            before_rollout()
        t0 = time.perf_counter()
        fn = rollout_fn(policy, ran, steps, collect=True)
        roll = jax.device_get(fn(policy.params, episode_keys(seed, episodes)))
        rollout_s = time.perf_counter() - t0
        lengths = np.asarray(roll["lengths"], np.int64)

        def with_initial(name: str) -> np.ndarray:
            return np.concatenate([roll[f"{name}_0"][:, None], roll[name]], axis=1)

        traj = {"lengths": lengths, "returns": np.asarray(roll["returns"], np.float64),
                "observations": roll["observations"], "actions": roll["actions"],
                "rewards": roll["rewards"], "qpos": with_initial("qpos"),
                "qvel": with_initial("qvel")}
        if task.mj_model.na:
            traj["act"] = with_initial("act")
        for k in CANDIDATE_KEYS:
            if k in roll["extras"]:
                traj[k] = roll["extras"][k]
        policy_stats = _policy_stats(roll["extras"], lengths)
        physics = {k: with_initial(k) for k in ("qpos", "qvel", "act", "mocap_pos", "mocap_quat")}
        files = []
        t1 = time.perf_counter()
        with _progress(progress, int((lengths + 1).sum())) as bar, warnings.catch_warnings():
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # imageio runs ffmpeg
            for ep in range(episodes):
                frames.set_episode({k: np.asarray(v[ep]) for k, v in roll["aux"].items()})
                name = f"episode_{ep}.mp4"
                writer = imageio.get_writer(tmp / name, fps=fps, codec="libx264", macro_block_size=2,
                                            ffmpeg_log_level="error")
                try:
                    for t in range(int(lengths[ep]) + 1):
                        writer.append_data(frames.render(**{k: v[ep, t] for k, v in physics.items()}))
                        bar.update()
                finally:
                    writer.close()
                files.append(name)
        render_s = time.perf_counter() - t1
        np.savez_compressed(tmp / "trajectory.npz", **traj)
        summary = {
            **policy.describe(), "mode": ran, "mode_requested": mode, "note": note,
            "episodes": episodes, "returns": [float(r) for r in traj["returns"]],
            "return_mean": float(traj["returns"].mean()), "lengths": [int(x) for x in lengths],
            "settings": {"camera": frames.camera, "width": width, "height": height, "fps": fps,
                         "max_steps": steps, "seed": seed, "gl_backend": frames.gl_backend},
            "control_timestep": policy.control_timestep, "episode_length": task.episode_length,
            "videos": files, "trajectory_keys": sorted(traj),
            **({"policy_stats": policy_stats} if policy_stats else {}),
            "rollout_s": rollout_s, "render_s": render_s,
            "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        os.replace(tmp, out)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_created(created)
        if isinstance(e, OSError):
            raise EvalError(f"cannot write the recording to {out}: {e.strerror or e}") from None
        raise
    finally:
        if frames is not None:
            frames.close()
    return summary
