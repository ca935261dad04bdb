"""Divergence of each task from dm-control over whole episodes, and what a model edit changes in it.

dm-control's own environment of the task runs ``--episode-steps`` agent steps under uniform random
actions (``numpy.random.default_rng(seed)``) for each of ``--seeds`` (the environment's seed too).
From every ``--every``-th visited state (after ``physics.forward()``, as tests/test_task_parity.py)
the MJX task starts from ``Task.state_from_arrays`` of that physics and takes the episode's next
``--window`` actions; its observation is compared with the one dm-control's ``env.step`` returned
at the end of that window: ``max |mjx - dmc| / (1 + |dmc|)`` over the observation entries (the
parity test's measure; its 10-step windows are ``--window 10``). All windows of a task run as one
batch. Each row gives the distribution over starts: median, 90th and 99th percentiles, max, the
fraction above 1e-2, and where the max is (seed, step, observation key).

Variants (one per row; ``--variants`` lists them, comma-separated):

* ``all``: the task as it is (its model edits, MuJoCo's contact geometry of tasks/mjx_contacts.py).
* ``without:EDIT``: the task built without that `ModelEdit` (MJX must be able to run it).
* ``solver:I_L``: the task with its solver cap (``solver_*`` edit) replaced by I iterations and L
  line-search steps.
* ``mjx_contacts``: MJX's own capsule-plane and sphere-capsule collision functions instead of
  tasks/mjx_contacts.py's.
* ``c_without:EDIT``: no MJX; C MuJoCo, from the same states and under the same controls, with
  the task's edits against the task's edits less EDIT (edits MJX cannot run without, e.g.
  ``no_energy``): max |qpos| and |qvel| difference after each window, and the number of windows
  whose end states are bitwise identical.

Table on stdout, JSON (with every start's divergence) rewritten after each row. With
``JAX_ENABLE_X64=1`` MJX runs in float64 (the model and the states; rewards stay float32).

    python benchmarks/episode_divergence.py --tasks humanoid-stand \
        --variants all,mjx_contacts,without:solver_16_8
    python benchmarks/episode_divergence.py --tasks acrobot-swingup_sparse --variants c_without:no_energy
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import sys
import time
import traceback

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

# The flags of tests/conftest.py; set before JAX creates its CPU client.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"

COLUMNS = (
    ("task", "task", ""),
    ("variant", "variant", ""),
    ("starts", "starts", "d"),
    ("median", "median", ".2e"),
    ("p90", "90th pct", ".2e"),
    ("p99", "99th pct", ".2e"),
    ("max", "max", ".2e"),
    ("frac_above_1e-2", "> 1e-2", ".1%"),
    ("worst_at", "max at (seed, step, key)", ""),
    ("max_qpos_diff", "C: max |dqpos|", ".1e"),
    ("max_qvel_diff", "C: max |dqvel|", ".1e"),
    ("identical", "C: identical windows", "d"),
)


def dm_control_episodes(task, seeds, episode_steps: int, every: int, window: int):
    """Per start: (seed, step, the physics arrays, C state, the window's actions, dm-control's
    observation at the window's end, its qpos and qvel there)."""
    import numpy as np
    from dm_control.rl.control import flatten_observation

    starts = []
    for seed in seeds:
        env = task.dm_control_env(seed=seed)
        env.reset()
        rng = np.random.default_rng(seed)
        actions = rng.uniform(task.action_low, task.action_high, size=(episode_steps, task.action_size))
        pending: dict[int, dict] = {}
        for t in range(episode_steps):
            if t % every == 0 and t + window <= episode_steps:
                env.physics.forward()
                d = env.physics.data
                pending[t] = {
                    "seed": seed, "step": t, "arrays": task.dm_control_arrays(env.physics, step=t),
                    "c_state": {k: np.array(getattr(d, k)) for k in
                                ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time")},
                    "actions": actions[t:t + window],
                }
            timestep = env.step(actions[t])
            end = t + 1 - window
            if end in pending:
                s = pending.pop(end)
                s["dm_obs"] = np.asarray(flatten_observation(timestep.observation)["observations"],
                                         np.float64)
                s["dm_qpos"] = np.array(env.physics.data.qpos)
                s["dm_qvel"] = np.array(env.physics.data.qvel)
                starts.append(s)
    return starts


def mjx_divergence(task, starts, window: int) -> tuple[list[float], list[int], int]:
    """Per start: the divergence, the index of its worst observation entry; and how many starts
    ended non-finite."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    def final(arrays, actions):
        s = task.state_from_arrays(*arrays)
        s = jax.lax.scan(lambda c, a: (task.step(c, a), None), s, actions)[0]
        return s.obs, s.nonfinite

    fn = jax.jit(jax.vmap(final))
    arrays = jax.tree.map(lambda *x: jnp.stack(x), *[s["arrays"] for s in starts])
    actions = jnp.asarray(np.stack([s["actions"] for s in starts]), task._data0.qpos.dtype)
    obs, nonfinite = jax.block_until_ready(fn(arrays, actions))
    obs = np.asarray(obs, np.float64)
    dm = np.stack([s["dm_obs"] for s in starts])
    rel = np.abs(obs - dm) / (1 + np.abs(dm))
    return rel.max(axis=1).tolist(), rel.argmax(axis=1).tolist(), int(np.sum(nonfinite))


def c_model_without(task, edit_name: str):
    """C MuJoCo model of ``task`` with all its edits but ``edit_name``."""
    spec = task.load_spec()
    for e in task.edits:
        if e.name != edit_name:
            e.apply(spec)
    return spec.compile()


def c_difference(task, starts, edit_name: str) -> dict:
    """C MuJoCo with all edits against all edits but ``edit_name``, from each start."""
    import mujoco
    import numpy as np

    models = (task.mj_model, c_model_without(task, edit_name))
    dq, dv, same = 0.0, 0.0, 0
    for s in starts:
        ends = []
        for m in models:
            d = mujoco.MjData(m)
            for k, v in s["c_state"].items():
                if k == "time":
                    d.time = float(v)
                else:
                    getattr(d, k)[:] = v
            for a in s["actions"]:
                d.ctrl[:] = a
                for _ in range(task.n_substeps):
                    mujoco.mj_step(m, d)
            ends.append((d.qpos.copy(), d.qvel.copy()))
        (q0, v0), (q1, v1) = ends
        dq, dv = max(dq, float(np.abs(q0 - q1).max())), max(dv, float(np.abs(v0 - v1).max()))
        same += int(np.array_equal(q0, q1) and np.array_equal(v0, v1))
    return {"max_qpos_diff": dq, "max_qvel_diff": dv, "identical": same}


def obs_key(task, index: int) -> str:
    for key, size in task.observation_spec.items():
        if index < size:
            return key
        index -= size
    return "?"


def parse_variant(variant: str) -> tuple[str, str]:
    """(kind, argument) of a ``--variants`` entry; SystemExit naming the entry if it is malformed."""
    kind, _, arg = variant.partition(":")
    ok = {"all": not arg, "mjx_contacts": not arg, "without": bool(arg), "c_without": bool(arg),
          "solver": re.fullmatch(r"[1-9]\d*_[1-9]\d*", arg) is not None}
    if not ok.get(kind, False):
        raise SystemExit(f"bad variant {variant!r}: all, mjx_contacts, without:EDIT, c_without:EDIT or "
                         "solver:ITERATIONS_LINESEARCH (e.g. solver:8_8)")
    return kind, arg


def check_edits(task, variants: list[str]) -> None:
    """SystemExit if a variant names an edit that ``task`` does not have (before anything runs)."""
    names = [e.name for e in task.edits]
    edits = ", ".join(names) or "none"
    for v in variants:
        kind, arg = parse_variant(v)
        if kind in ("without", "c_without") and arg not in names:
            raise SystemExit(f"{task.name} has no edit {arg!r}; its edits: {edits}")
        if kind == "solver" and not any(n.startswith("solver_") for n in names):
            raise SystemExit(f"{task.name} has no solver cap to replace; its edits: {edits}")


def run_variant(name: str, variant: str, seeds, episode_steps: int, every: int, window: int,
                mjx_functions: dict) -> dict:
    import numpy as np
    from mujoco.mjx._src import collision_driver

    import tasks
    from tasks.base import solver_iterations

    task = tasks.load(name)
    row: dict = {"task": name, "variant": variant, "seeds": list(seeds), "episode_steps": episode_steps,
                 "every": every, "window": window}
    kind, edit = parse_variant(variant)
    t0 = time.perf_counter()
    starts = dm_control_episodes(task, seeds, episode_steps, every, window)
    row["starts"] = len(starts)
    if kind == "c_without":
        row.update(c_difference(task, starts, edit))
        row["seconds"] = time.perf_counter() - t0
        return row
    saved = dict(collision_driver._COLLISION_FUNC)
    try:
        if kind == "without":
            task = tasks.task_class(name)(edits=tuple(e for e in task.edits if e.name != edit))
        elif kind == "solver":
            iterations, ls_iterations = (int(x) for x in edit.split("_"))
            kept = tuple(e for e in task.edits if not e.name.startswith("solver_"))
            task = tasks.task_class(name)(edits=(*kept, solver_iterations(iterations, ls_iterations)))
        elif kind == "mjx_contacts":
            collision_driver._COLLISION_FUNC.update(mjx_functions)
        div, worst_entry, nonfinite = mjx_divergence(task, starts, window)
    finally:
        collision_driver._COLLISION_FUNC.clear()
        collision_driver._COLLISION_FUNC.update(saved)
    d = np.asarray(div)
    i = int(d.argmax())
    row.update(median=float(np.median(d)), p90=float(np.percentile(d, 90)),
               p99=float(np.percentile(d, 99)), max=float(d.max()),
               **{"frac_above_1e-2": float(np.mean(d > 1e-2))}, nonfinite=nonfinite,
               worst_at=f"{starts[i]['seed']}, {starts[i]['step']}, {obs_key(task, worst_entry[i])}",
               divergence=[float(x) for x in d], seconds=time.perf_counter() - t0)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", required=True, help="comma-separated task names")
    p.add_argument("--variants", default="all", help="comma-separated variants (default: all; see above)")
    p.add_argument("--seeds", default="1,2", help="dm-control episode seeds (default: 1,2)")
    p.add_argument("--episode-steps", type=int, default=1000, help="agent steps per episode (default: 1000)")
    p.add_argument("--every", type=int, default=10, help="a window from every N-th state (default: 10)")
    p.add_argument("--window", type=int, default=10, help="agent steps per window (default: 10)")
    p.add_argument("--test-xla-flags", action="store_true",
                   help=f"compile as the test suite does (XLA_FLAGS += {TEST_XLA_FLAGS!r}); faster to "
                        "compile, results differ from the optimised build's in the last bits")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON path (default: benchmarks/results/episode_divergence-<device>.json)")
    p.add_argument("--force", action="store_true",
                   help="overwrite --out where it exists (without it an existing file is refused)")
    args = p.parse_args(argv)
    if args.test_xla_flags:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
    for flag, value in (("--every", args.every), ("--window", args.window),
                        ("--episode-steps", args.episode_steps)):
        if value < 1:
            raise SystemExit(f"{flag} must be at least 1")
    from stmax_mjx import runtime

    runtime.setup()  # MUJOCO_GL for dm-control, before mujoco is imported (see stmax_mjx/runtime.py)
    from _common import claim_out, finish, header, parse_ints, parse_names, write_json

    import tasks
    from tasks import mjx_contacts

    mjx_functions = mjx_contacts.replaced()  # MJX's own, which the setup replaced
    names = parse_names(args.tasks, tasks.names())
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        parse_variant(v)
    for name in names:
        task = tasks.load(name)
        check_edits(task, variants)
        if args.episode_steps > task.episode_length:
            raise SystemExit(f"--episode-steps {args.episode_steps}: {name}'s episodes have "
                             f"{task.episode_length} steps")
    seeds = parse_ints(args.seeds)
    out = claim_out(args, "episode_divergence")
    payload = {**header(argv), "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": []}
    for name in names:
        for variant in variants:
            print(f"{name} {variant} ...", flush=True)
            try:
                row = run_variant(name, variant, seeds, args.episode_steps, args.every, args.window,
                                  mjx_functions)
            except SystemExit:
                raise
            except Exception as e:  # one failing variant is a row, not the end of the run
                traceback.print_exc()
                row = {"task": name, "variant": variant, "error": f"{type(e).__name__}: {e}"}
            payload["rows"].append(row)
            write_json(out, payload)
    return finish(payload, COLUMNS, out, label=lambda r: f"{r['task']} {r['variant']}")


if __name__ == "__main__":
    sys.exit(main())
