"""The ``stmax variance`` command and the measurement along training: what to measure (`plan`:
configurations by depth, parameters from a run's checkpoints or a task's initial parameters), running
it (`run_plan`), its table (`format_table`), and the ``{"kind": "variance"}`` rows of
``train.variance_every`` (`training_record`, through the training hook `hook`)."""

from __future__ import annotations

import dataclasses
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from stmax_mjx import checkpoint as ckpt
from stmax_mjx import config as config_mod
from stmax_mjx.config import Config
from stmax_mjx.ppo import PPO, TrainState
from stmax_mjx.runs import RunError, compile_key, load_run_config, read_metrics
from stmax_mjx.train import IterationCall, seed_keys, template
from stmax_mjx.variance.gradients import (
    DEFAULT_BOOTSTRAP,
    NORMALISERS,
    Measurement,
    Source,
    measure_config,
    params_for,
    with_visited_stats,
)
from stmax_mjx.variance.statistics import FIGURES, add_ratios

MIN_BATCHES = 8
# Along training (``train.variance_every``): batches per record.
TRAINING_BATCHES = 16


class VarianceError(RunError):
    """A measurement cannot be made as asked (reported as a one-line error)."""


def depth_config(base: Config, depth: int) -> Config:
    """``base`` at ``tree.depth = depth``, its branching list cut to ``depth`` entries."""
    if depth < 0:
        raise VarianceError(f"--depths: a depth must be >= 0, got {depth}")
    data = config_mod.to_dict(base)
    data["tree"]["depth"] = depth
    if depth > 0:
        data["tree"]["branching"] = list(base.tree.branching)[:depth]
    try:
        return config_mod.from_dict(data)
    except config_mod.ConfigError as e:
        raise VarianceError(f"depth {depth}: the config cannot build this tree: {e}") from None


def check_compatible(cfg: Config, src: Source, label: str) -> None:
    """The measuring config can read the source's parameters (shapes only; nothing compiles)."""
    if cfg.task != src.cfg.task:
        raise VarianceError(f"{label}: the parameters are of task {src.cfg.task!r}, the measuring "
                            f"config of task {cfg.task!r}")
    if cfg.tree.depth > 0 and cfg.tree.leaf == "learned" and "leaf" not in src.params:
        raise VarianceError(f"{label}: tree.leaf=learned needs a run trained with a learned leaf "
                            "(this one has none); measure with tree.leaf=value or value_pg")
    if cfg.ppo.normalize_obs != src.cfg.ppo.normalize_obs:
        raise VarianceError(f"{label}: ppo.normalize_obs differs from the parameters' config")
    import tasks
    from stmax_mjx import policies

    policy = policies.make(cfg, tasks.load(cfg.task))
    k = jax.random.key(0)
    want = jax.eval_shape(policy.init, k, k)
    have = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), params_for(cfg, src))
    if jax.tree.structure(want) != jax.tree.structure(have) or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(have), strict=True)):
        raise VarianceError(f"{label}: the parameters' networks differ from the measuring config's "
                            "(network.* overridden with --set?)")


def at_return_checkpoints(run_dir: pathlib.Path, cfg: Config, fraction: float) -> list[dict[str, Any]]:
    """Per seed, the first checkpoint whose evaluation return (deterministic) reached ``fraction``
    of the seed's final return (its last evaluation). Checkpoints count only at iterations with an
    evaluation. Returns ``[{"iteration", "return", "final_return", "path"}]`` per seed."""
    if not 0 < fraction <= 1:
        raise VarianceError(f"--at-return {fraction}: expected a fraction in (0, 1]")
    evals = sorted((r for r in read_metrics(run_dir) if r["kind"] == "eval" and r["mode"] == "mean"),
                   key=lambda r: r["iteration"])
    if not evals:
        raise VarianceError(f"--at-return: {run_dir} has no evaluations in metrics.jsonl")
    paths = {int(ckpt._NAME.match(p.name).group(1)): p
             for p in ckpt.list_checkpoints(run_dir / "checkpoints")}
    with_ckpt = [r for r in evals if r["iteration"] in paths]
    if not with_ckpt:
        raise VarianceError(f"--at-return: no checkpoint of {run_dir} is at an evaluated iteration "
                            "(train with train.checkpoint_every = eval.every and a large "
                            "train.keep_checkpoints)")
    out = []
    for s in range(cfg.train.num_seeds):
        final = evals[-1]["per_seed_mean"][s]
        target = fraction * final
        hit = next((r for r in with_ckpt if r["per_seed_mean"][s] >= target), None)
        if hit is None:
            raise VarianceError(f"--at-return {fraction}: seed {s} reaches {target:.1f} only after "
                                "its last kept checkpoint (raise train.keep_checkpoints)")
        out.append({"iteration": hit["iteration"], "return": hit["per_seed_mean"][s],
                    "final_return": final, "path": paths[hit["iteration"]]})
    return out


def resolve_run(run_dir: pathlib.Path | str, checkpoint: int | None = None,
                at_return: float | None = None) -> tuple[Config, list[pathlib.Path], dict[str, Any]]:
    """The run's config, the checkpoint file of each seed and a description; checks the
    checkpoints' task (reads only their metadata)."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise VarianceError(f"run directory {run_dir} does not exist")
    cfg = load_run_config(run_dir)
    n = cfg.train.num_seeds
    desc: dict[str, Any] = {"run_dir": str(run_dir)}
    if at_return is not None:
        if checkpoint is not None:
            raise VarianceError("give --checkpoint ITER or --at-return FRACTION, not both")
        picks = at_return_checkpoints(run_dir, cfg, at_return)
        paths = [p["path"] for p in picks]
        desc.update(at_return=at_return, iterations=[p["iteration"] for p in picks],
                    returns=[p["return"] for p in picks], final_returns=[p["final_return"] for p in picks])
    else:
        path = ckpt.find(run_dir / "checkpoints", checkpoint)
        paths = [path] * n
        desc["iterations"] = [int(ckpt.read_meta(path)["iteration"])] * n
    for path in sorted(set(paths)):
        task = ckpt.read_meta(path).get("task")
        if task != cfg.task:
            raise VarianceError(f"checkpoint {path} is of task {task!r}, but the run {run_dir} is of "
                                f"task {cfg.task!r}")
    return cfg, paths, desc


def load_source(cfg: Config, paths: Sequence[pathlib.Path], desc: dict[str, Any]) -> Source:
    """Seed s's parameters from ``paths[s]`` (checkpoints of one run)."""
    tmpl = template(cfg)
    loaded = {p: ckpt.load(p, tmpl, expect={"task": cfg.task, "num_seeds": cfg.train.num_seeds})[0]
              for p in sorted(set(paths))}

    def pick(attr):
        return jax.tree.map(lambda *xs: jnp.stack(xs),
                            *[jax.tree.map(lambda x, s=s: x[s], getattr(loaded[p], attr))
                              for s, p in enumerate(paths)])

    return Source(cfg, pick("params"), pick("obs_stats"), desc)


def initial_source(cfg: Config) -> Source:
    """A task config's initial parameters (`PPO.init` of its seeds)."""
    ts = jax.jit(jax.vmap(PPO(cfg).init))(seed_keys(cfg))
    return Source(cfg, ts.params, ts.obs_stats, {"initial": True})


@dataclasses.dataclass
class Plan:
    """A validated measurement: the base config, the configurations and where parameters come from."""

    base: Config
    configs: list[tuple[str, Config]]
    load: Callable[[], Source]
    describe: dict[str, Any]


def plan(*, run_dir: str | None = None, task: str | None = None, checkpoint: int | None = None,
         at_return: float | None = None, depths: Sequence[int] | None = None,
         overrides: Sequence[str] = (), preset: str | None = None, batches: int = 32) -> Plan:
    """Check everything about a measurement that can be checked before anything compiles."""
    if batches < MIN_BATCHES:
        raise VarianceError(f"--batches {batches}: at least {MIN_BATCHES} batches are needed for an "
                            "interval")
    if (run_dir is None) == (task is None):
        raise VarianceError("give a RUN_DIR or --task TASK (one of them)")
    if run_dir is not None:
        run_cfg, paths, desc = resolve_run(run_dir, checkpoint, at_return)
        data = config_mod.to_dict(run_cfg)
        if overrides:
            data = config_mod.merge(data, config_mod.parse_set(list(overrides)))
        base = config_mod.from_dict(data)
        if base.task != run_cfg.task:
            raise VarianceError(f"the checkpoint is of task {run_cfg.task!r}, not {base.task!r} "
                                "(--set task=...)")
        if base.train.num_seeds != run_cfg.train.num_seeds:
            raise VarianceError("train.num_seeds is the run's: each seed is measured at its own "
                                "parameters")
        src_cfg = run_cfg

        def load() -> Source:
            return load_source(run_cfg, paths, desc)
    else:
        if checkpoint is not None or at_return is not None:
            raise VarianceError("--checkpoint and --at-return need a RUN_DIR")
        base = config_mod.load(task, None, list(overrides), preset)
        desc = {"initial": True}
        deepest = max(depths or [base.tree.depth])
        src_cfg = depth_config(base, deepest) if deepest > 0 else depth_config(base, 0)

        def load() -> Source:
            return initial_source(src_cfg)
    depths = list(depths) if depths else [base.tree.depth]
    if len(set(depths)) != len(depths):
        raise VarianceError(f"--depths {depths}: a depth is repeated")
    configs = [(f"depth={d}", depth_config(base, d)) for d in depths]
    # shapes of the source's parameters, without loading or computing them
    tmpl = jax.eval_shape(jax.vmap(PPO(src_cfg).init), seed_keys(src_cfg))
    shape_src = Source(src_cfg, tmpl.params, tmpl.obs_stats, desc)
    for name, cfg in configs:
        check_compatible(cfg, shape_src, name)
    return Plan(base, configs, load, desc)


def normaliser_of(src_describe: dict[str, Any], normaliser: str, cfg: Config, warmup: int
                  ) -> dict[str, Any]:
    """What the measurement normalises observations with (the JSON's ``normaliser``): ``auto`` is
    ``visited`` at initial parameters (their statistics hold reset states only) and ``source`` at
    a run's checkpoints (its training's running statistics)."""
    if normaliser not in NORMALISERS:
        raise VarianceError(f"--normaliser {normaliser!r}: choose one of {', '.join(NORMALISERS)}")
    how = normaliser if normaliser != "auto" else (
        "visited" if src_describe.get("initial") else "source")
    if not cfg.ppo.normalize_obs:
        return {"statistics": "none (ppo.normalize_obs is off)"}
    if how == "source":
        return {"statistics": "initial (reset states)" if src_describe.get("initial")
                else "the checkpoint's (training's running statistics)"}
    return {"statistics": "visited states", "steps": warmup + cfg.ppo.num_steps,
            "envs": cfg.env.num_envs}


def run_plan(p: Plan, batches: int, *, warmup: int = 0, batches_per_call: int = 1,
             bootstrap: int = DEFAULT_BOOTSTRAP, progress: bool = True, command: str = "",
             normaliser: str = "auto") -> dict[str, Any]:
    """Measure every configuration of ``p``; the JSON document of `stmax variance`. ``normaliser``
    (`normaliser_of`): ``visited`` replaces each seed's normaliser statistics by those of the
    states its proposal visits in warm-up + T steps from reset (`with_visited_stats`), once,
    before every configuration is measured with them."""
    norm = normaliser_of(p.describe, normaliser, p.base, warmup)
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=batches * len(p.configs), desc=f"variance {p.base.task}", unit="batch",
                   file=sys.stderr, dynamic_ncols=True)
    src = p.load()
    if norm["statistics"] == "visited states":
        src = with_visited_stats(p.configs[0][1], src, norm["steps"])
    results = []
    for name, cfg in p.configs:
        if bar is not None:
            bar.set_postfix_str(name)
        r = measure_config(cfg, src, batches, warmup=warmup, batches_per_call=batches_per_call,
                           bootstrap=bootstrap, progress=bar.update if bar is not None else None)
        results.append({"name": name, **r})
    if bar is not None:
        bar.close()
    add_ratios(results, p.base.ppo.gamma, bootstrap)
    return {"kind": "stmax-variance", "task": p.base.task, "source": _jsonable(src.describe),
            "normaliser": norm, "batches": batches, "bootstrap": bootstrap, "warmup": warmup,
            "seeds": p.base.train.num_seeds, "gamma": p.base.ppo.gamma,
            "num_envs": p.base.env.num_envs, "num_steps": p.base.ppo.num_steps,
            "device": jax.devices()[0].device_kind, "date": time.strftime("%Y-%m-%d"),
            "command": command, "configs": results}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, pathlib.Path):
        return str(x)
    return x


def _fmt(x: float | None) -> str:
    if x is None:
        return "inf"
    return f"{x:.3g}"


def _ci(v: dict[str, Any], name: str) -> str:
    lo, hi = v[f"{name}_ci"]
    return f"{_fmt(v[name])} [{_fmt(lo)}, {_fmt(hi)}]"


def format_source(source: dict[str, Any]) -> str:
    """A measurement's ``source`` (`resolve_run`'s description) as text: ``key value, ...``."""
    if source.get("initial"):
        return "initial parameters"

    def value(v: Any) -> str:
        if isinstance(v, list):
            if v and all(x == v[0] for x in v):  # one per seed, all the same
                return value(v[0])
            return "/".join(value(x) for x in v)
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    names = {"run_dir": "run", "iterations": "checkpoint", "at_return": "at return",
             "returns": "return", "final_returns": "final return"}
    return ", ".join(f"{names.get(k, k)} {value(v)}" for k, v in source.items())


def format_normaliser(doc: dict[str, Any]) -> str:
    """The measurement's ``normaliser`` as text (documents without one: the source's)."""
    n = doc.get("normaliser") or {"statistics": "the source's"}
    if n["statistics"] == "visited states":
        return f"statistics of the visited states ({n['steps']} steps x {n['envs']} envs per seed)"
    return n["statistics"]


def format_table(doc: dict[str, Any]) -> str:
    """The stdout table of a measurement: one line per configuration and group."""
    head = (f"{'config':<10} {'group':<9} {'params':>6} {'variance [95%]':>28} {'|mean g|^2':>10} "
            f"{'normalised var [95%]':>28} {'cosine [95%]':>28} {'nvar/base':>9} {'gamma^2d':>8}")
    lines = [f"{doc['task']}: {doc['seeds']} seed(s) x {doc['batches']} batches of "
             f"{doc['num_envs']} envs x {doc['num_steps']} steps; source: "
             f"{format_source(doc['source'])}; normaliser: {format_normaliser(doc)}", head,
             "-" * len(head)]
    for r in doc["configs"]:
        for group, v in r["groups"].items():
            if group == "all" and len(r["groups"]) == 2:  # the same as the only other group
                continue
            rat = r.get("ratio_to_depth0", {}).get(group) or r.get("ratio_to_base", {}).get(group)
            nv = (_fmt(rat["normalized_variance"]) if rat["normalized_variance"] is not None
                  else "n/a") if rat else ""
            if rat and "base_depth" in rat:  # the leaf's: to the lowest depth with a leaf
                nv = f"{nv}/d{rat['base_depth']}"
            g2 = f"{rat.get('gamma_2d', r['gamma_2d']):.3f}" if rat else ""
            lines.append(f"{r['name']:<10} {group:<9} {v['params']:>6} {_ci(v, 'variance'):>28} "
                         f"{_fmt(v['mean_sq_norm']):>10} {_ci(v, 'normalized_variance'):>28} "
                         f"{_ci(v, 'cosine'):>28} {nv:>9} {g2:>8}")
    return "\n".join(lines)


# -- along training ----------------------------------------------------------------------------------

_TRAINING: dict[Config, Measurement] = {}


def training_record(cfg: Config, ts: TrainState, iteration: int, env_steps: int, elapsed: float
                    ) -> dict[str, Any]:
    """A ``{"kind": "variance"}`` metrics row of the run's own policy at its current parameters
    (all seeds): `TRAINING_BATCHES` batches, each group's figures (seed-aggregated, with 95%
    intervals as ``<figure>_ci``) under ``<group>/<figure>``."""
    key = compile_key(cfg)
    if key not in _TRAINING:
        _TRAINING[key] = Measurement(cfg)
    m = _TRAINING[key]
    src = Source(cfg, ts.params, ts.obs_stats, {})
    r = measure_config(cfg, src, TRAINING_BATCHES, measurement=m, salt=iteration)
    row: dict[str, Any] = {"kind": "variance", "iteration": iteration, "env_steps": env_steps,
                           "time": elapsed, "batches": TRAINING_BATCHES, "seconds": r["seconds"]}
    for group, v in r["groups"].items():
        for name in FIGURES:
            row[f"{group}/{name}"] = v[name]
            row[f"{group}/{name}_ci"] = v[f"{name}_ci"]
    return row


def hook(call: IterationCall) -> list[dict[str, Any]]:
    """The training hook of ``train.variance_every`` (`stmax_mjx.train.train`'s ``hooks``): at every
    multiple of it, the `training_record` of the call's state; nothing where it is 0."""
    every = call.cfg.train.variance_every
    if not every or call.iteration % every:
        return []
    return [training_record(call.cfg, call.state, call.iteration, call.env_steps, call.elapsed)]


def hooks(cfg: Config) -> list[Callable[[IterationCall], list[dict[str, Any]]]]:
    """The hooks that ``cfg`` asks for: [`hook`] where ``train.variance_every`` is on, else []."""
    return [hook] if cfg.train.variance_every else []
