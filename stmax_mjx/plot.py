"""Pictures of runs: learning curves of one or several runs, and the rewards of a recording.

    plot_runs(["runs/a", "runs/b"], "curves.png", x="steps", mode="mean")
    plot_recording("recordings/cartpole", "rewards.png")

Learning curves use the ``{"kind": "eval"}`` lines of each run's ``metrics.jsonl``: the line is the
mean return over seeds (each seed's mean over its evaluation episodes, ``per_seed_mean``); the band
is the min..max over seeds when the run has several, else +-std over the evaluation episodes. Each
run is labelled from its config (``<task> depth=<d>``), with the folder name added where labels
collide. Images are written with matplotlib's Agg backend, atomically.
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np

from stmax_mjx.evaluate import EvalError
from stmax_mjx.runs import load_run_config, read_metrics, task_steps

# x axes: env steps (decisions), task steps (env steps plus the tree's: compute), wall-clock
X_AXES = ("steps", "task_steps", "time")
X_LABELS = {"steps": "env steps per seed", "task_steps": "task steps per seed (env steps + tree)",
            "time": "wall-clock time (s)"}


def _x(rows: list[dict[str, Any]], x: str, run_dir: pathlib.Path) -> np.ndarray:
    if x == "task_steps":
        cfg = load_run_config(run_dir)
        return np.array([task_steps(r, cfg) for r in rows], np.float64)
    return np.array([r["env_steps"] if x == "steps" else r["time"] for r in rows], np.float64)
PLOT_MODES = ("mean", "sample")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run_label(run_dir: pathlib.Path) -> str:
    cfg = load_run_config(run_dir)
    t = cfg.tree
    if not t.depth:
        return f"{cfg.task} depth=0"
    return f"{cfg.task} depth={t.depth} {t.variant} K={','.join(map(str, t.shape_branching()))}"


def learning_curve(run_dir: pathlib.Path | str, x: str = "steps", mode: str = "mean"
                   ) -> dict[str, Any]:
    """``{"x", "mean", "low", "high", "band", "seeds"}`` of a run's evaluations in ``mode``."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise EvalError(f"run directory {run_dir} does not exist")
    load_run_config(run_dir)  # RunError if it is no run directory
    rows = [r for r in read_metrics(run_dir) if r["kind"] == "eval" and r["mode"] == mode]
    if not rows:
        raise EvalError(f"{run_dir} has no evaluations of mode {mode} in metrics.jsonl (trained with "
                        "eval.every=0?); `stmax eval` evaluates a checkpoint")
    rows.sort(key=lambda r: r["iteration"])
    xs = _x(rows, x, run_dir)
    per_seed = [np.asarray(r["per_seed_mean"], np.float64) for r in rows]
    seeds = len(per_seed[0])
    mean = np.array([p.mean() for p in per_seed])
    if seeds > 1:
        low, high = np.array([p.min() for p in per_seed]), np.array([p.max() for p in per_seed])
        band = f"min..max over {seeds} seeds"
    else:
        std = np.array([r["return_std"] for r in rows])
        low, high = mean - std, mean + std
        band = "+-std over episodes"
    return {"x": xs, "mean": mean, "low": low, "high": high, "band": band, "seeds": seeds}


def variance_curve(run_dir: pathlib.Path | str, x: str = "steps", group: str = "proposal",
                   figure: str = "normalized_variance") -> dict[str, Any] | None:
    """``{"x", "y", "low", "high"}`` of a run's ``{"kind": "variance"}`` rows (``train.variance_every``)
    for one group and figure (its bootstrap 95% interval as the band), or None if it has none."""
    rows = sorted((r for r in read_metrics(run_dir) if r["kind"] == "variance" and f"{group}/{figure}" in r),
                  key=lambda r: r["iteration"])
    if not rows:
        return None

    def num(v):
        return np.nan if v is None else float(v)

    y = np.array([num(r[f"{group}/{figure}"]) for r in rows])
    high = np.array([num(r[f"{group}/{figure}_ci"][1]) for r in rows])
    # an unbounded interval (None: the resampled signal reached 0) is drawn to 10x the largest value
    finite = np.r_[y, high][np.isfinite(np.r_[y, high])]
    top = 10 * finite.max() if finite.size else 1.0
    return {"x": _x(rows, x, pathlib.Path(run_dir)),
            "y": y, "low": np.array([num(r[f"{group}/{figure}_ci"][0]) for r in rows]),
            "high": np.where(np.isnan(high), top, high)}


def labels(run_dirs: Sequence[pathlib.Path]) -> list[str]:
    """Labels from the configs; the folder name is added to those that collide."""
    base = [run_label(d) for d in run_dirs]
    out = []
    for d, label in zip(run_dirs, base, strict=True):
        out.append(f"{label} ({d.name})" if base.count(label) > 1 else label)
    if len(set(out)) < len(out):  # same folder name too: use the paths
        out = [f"{label} ({d})" for d, label in zip(run_dirs, base, strict=True)]
    return out


def _save(fig: Any, out: pathlib.Path) -> None:
    """Write ``fig`` to ``out`` atomically (a temporary file in the same folder, then a rename)."""
    plt = _pyplot()
    if not out.parent.is_dir():
        plt.close(fig)
        raise EvalError(f"--out {out}: folder {out.parent} does not exist")
    fd, tmp = None, None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.tmp-", suffix=out.suffix or ".png",
                                   dir=out.parent)
        with os.fdopen(fd, "wb") as f:
            fd = None
            fig.savefig(f, format=(out.suffix[1:] or "png"), dpi=120)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
        tmp = None
    except OSError as e:
        raise EvalError(f"cannot write {out}: {e.strerror or e}") from None
    except ValueError as e:  # unknown image format
        raise EvalError(f"cannot write {out}: {e}") from None
    finally:
        if fd is not None:
            os.close(fd)
        if tmp is not None:
            pathlib.Path(tmp).unlink(missing_ok=True)
        plt.close(fig)


def plot_runs(run_dirs: Sequence[pathlib.Path | str], out: pathlib.Path | str, x: str = "steps",
              mode: str = "mean", title: str = "learning curves") -> pathlib.Path:
    """Learning curves of ``run_dirs`` (eval return vs env steps, task steps or wall-clock time)
    into ``out``."""
    if x not in X_AXES:
        raise EvalError(f"--x {x!r}: expected one of {', '.join(X_AXES)}")
    if mode not in PLOT_MODES:
        raise EvalError(f"--mode {mode!r}: expected one of {', '.join(PLOT_MODES)}")
    if not run_dirs:
        raise EvalError("give at least one run directory")
    run_dirs = [pathlib.Path(d) for d in run_dirs]
    curves = [learning_curve(d, x, mode) for d in run_dirs]
    names = labels(run_dirs)
    variances = [variance_curve(d, x) for d in run_dirs]
    plt = _pyplot()
    if any(v is not None for v in variances):  # the gradient variance beside the return
        fig, (ax, vax) = plt.subplots(1, 2, figsize=(13, 4.5))
    else:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        vax = None
    for c, v, name in zip(curves, variances, names, strict=True):
        (line,) = ax.plot(c["x"], c["mean"], marker="o" if len(c["x"]) < 20 else None, ms=3,
                          label=f"{name} ({c['band']})")
        ax.fill_between(c["x"], c["low"], c["high"], color=line.get_color(), alpha=0.2, lw=0)
        if vax is not None and v is not None:
            vax.plot(v["x"], v["y"], marker="o", ms=3, color=line.get_color(), label=name)
            vax.fill_between(v["x"], v["low"], v["high"], color=line.get_color(), alpha=0.2, lw=0)
    if vax is not None:
        vax.set_yscale("log")
        vax.set_xlabel(X_LABELS[x])
        vax.set_ylabel("normalised PG variance, proposal (tr Cov / |E g|^2)")
        vax.set_title("policy-gradient variance (95% bootstrap band)")
        vax.grid(alpha=0.3)
        vax.legend(fontsize=8)
    ax.set_xlabel(X_LABELS[x])
    what = {"mean": "deterministic policy", "sample": "stochastic policy", "proposal": "proposal alone"}
    ax.set_ylabel(f"eval return ({what.get(mode, mode)})")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = pathlib.Path(out)
    _save(fig, out)
    return out


def plot_recording(rec_dir: pathlib.Path | str, out: pathlib.Path | str | None = None
                   ) -> pathlib.Path:
    """Reward over time of each recorded episode (and, for SoftTreeMax recordings, the weight of the
    chosen candidate) into ``out`` (default ``<rec_dir>/rewards.png``)."""
    rec_dir = pathlib.Path(rec_dir)
    npz, summary_path = rec_dir / "trajectory.npz", rec_dir / "summary.json"
    if not npz.is_file() or not summary_path.is_file():
        raise EvalError(f"{rec_dir} is not a recording (no trajectory.npz and summary.json; "
                        "see `stmax record`)")
    try:
        summary = json.loads(summary_path.read_text())
        with np.load(npz) as z:
            traj = {k: z[k] for k in z.files}
        rewards, lengths = traj["rewards"], traj["lengths"]
    except (OSError, ValueError, KeyError) as e:
        raise EvalError(f"{rec_dir}: cannot read the recording ({type(e).__name__}: {e})") from None
    weights = None
    if "candidate_weights" in traj and "chosen_candidate" in traj:
        idx = traj["chosen_candidate"].astype(np.int64)[..., None]
        weights = np.take_along_axis(traj["candidate_weights"], idx, axis=-1)[..., 0]
    dt = float(summary.get("control_timestep", 1.0))
    plt = _pyplot()
    rows = 2 if weights is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(7, 3 + 2 * rows), sharex=True, squeeze=False)
    for ep in range(rewards.shape[0]):
        n = int(lengths[ep])
        t = np.arange(1, n + 1) * dt
        axes[0, 0].plot(t, rewards[ep, :n], lw=1, label=f"episode {ep}: return {rewards[ep, :n].sum():.1f}")
        if weights is not None:
            axes[1, 0].plot(t, weights[ep, :n], lw=1)
    axes[0, 0].set_ylabel("reward")
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title(f"{summary.get('task', '?')} depth={summary.get('depth', '?')}, checkpoint "
                         f"{summary.get('iteration', '?')}, mode {summary.get('mode', '?')}")
    if weights is not None:
        axes[1, 0].set_ylabel("weight of the chosen candidate")
    axes[-1, 0].set_xlabel("time (s)")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = pathlib.Path(out) if out is not None else rec_dir / "rewards.png"
    _save(fig, out)
    return out
