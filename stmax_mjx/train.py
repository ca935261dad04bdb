"""Training runs: the host loop around the jitted iteration, evaluation, checkpoints, resuming,
and the hooks called after each iteration call.

The run directory it writes (config.yaml, metrics.jsonl, checkpoints/, summary.json) and its
readers are `stmax_mjx.runs`; `RunError`, `MetricsLog`, `read_metrics`, `load_run_config`,
`prepare_run_dir`, `compile_key` and `default_preset` are importable from here too.

Hooks (`train(..., hooks=[...])`, like Brax's ``progress_fn``): callables ``hook(call)`` of a
`IterationCall` (the config, the training state after the call, its last iteration, env steps,
elapsed seconds and the call's logged records), run after each iteration call (after its
evaluation, before its checkpoint); each may return records (dicts with a ``kind``) that go to
metrics.jsonl. The training loop measures nothing else itself: the policy-gradient variance along
training (``train.variance_every``) is the hook `stmax_mjx.variance.hook`, which `stmax train`
attaches; a caller of `train` passes ``hooks=stmax_mjx.variance.hooks(cfg)`` for the same.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent import futures
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from stmax_mjx import checkpoint, config, distributed, runtime, sharding
from stmax_mjx.ppo import PPO, TrainState
from stmax_mjx.progress import CompileStatus
from stmax_mjx.runs import (  # noqa: F401  (re-exported: their home was this module)
    MetricsLog,
    RunDirLock,
    RunError,
    compile_key,
    default_preset,
    load_run_config,
    prepare_run_dir,
    read_metrics,
)

# Evaluation keys are seeded apart from training's: train-time evaluation uses seed + this offset,
# `stmax eval` and `stmax record` a stream folded from the same (`evaluate.episode_keys`).
EVAL_SEED_OFFSET = 1_000_003


def seed_keys(cfg: config.Config) -> jax.Array:
    return jax.vmap(jax.random.key)(cfg.train.seed + jnp.arange(cfg.train.num_seeds))


def eval_keys(cfg: config.Config, iteration: int) -> jax.Array:
    """Evaluation keys of ``iteration``, independent of the training randomness."""
    base = jax.vmap(jax.random.key)(cfg.train.seed + EVAL_SEED_OFFSET
                                    + jnp.arange(cfg.train.num_seeds))
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(base, iteration)


class Trainer:
    """Compiled functions of one config, shared by training, resuming and evaluation."""

    def __init__(self, cfg: config.Config):
        runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
        self.cfg = cfg
        self.ppo = PPO(cfg)
        # Over N > 1 devices: the state's shardings (`stmax_mjx.sharding`), pinned on the inputs and
        # outputs of the jitted functions; on one device no sharding at all.
        self.devices = sharding.resolve(cfg)
        # Over several processes (`stmax_mjx.distributed`) inputs are built as global arrays, each
        # process putting its own shards (`place`, `keys`); in one process JAX places them.
        self.processes = jax.process_count()
        jit_init, jit_step, jit_eval = {}, {}, {}
        self._template: TrainState | None = None
        self.state_shardings = None
        self.key_shardings = None
        self.sharded_axis = None
        if self.devices > 1:
            self.sharded_axis = sharding.axis_of(cfg, self.devices)
            sharder = sharding.Sharder(self.devices, self.sharded_axis)
            if self.sharded_axis == "envs":
                self.ppo.shard_envs = sharder.constrain
            self._template = template(cfg)
            self.state_shardings = sh = sharder.state(self._template)
            rep, seeds = sharder.replicated, sharder.seeds
            self.key_shardings = seeds
            jit_init = {"in_shardings": (seeds,), "out_shardings": sh}
            jit_step = {"in_shardings": (sh,), "out_shardings": (sh, rep)}
            jit_eval = {"in_shardings": (sh, seeds), "out_shardings": rep}
        self.init = jax.jit(jax.vmap(self.ppo.init), **jit_init)
        donate = () if jax.default_backend() == "cpu" else (0,)  # CPU cannot donate buffers
        # `iteration`: state -> (state, metrics), `per_call` iterations of all seeds; metrics are
        # (seeds,), or (per_call, seeds) when it is above 1 (a scan).
        self.per_call = k = cfg.train.iterations_per_call
        one = jax.vmap(self.ppo.iteration)
        if k > 1:
            def many(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
                return jax.lax.scan(lambda s, _: one(s), ts, None, length=k)
            self.iteration = jax.jit(many, donate_argnums=donate, **jit_step)
        else:
            self.iteration = jax.jit(one, donate_argnums=donate, **jit_step)
        self._evaluate = jax.jit(jax.vmap(self.ppo.evaluate), **jit_eval)
        self._compiled: dict[str, futures.Future] = {}
        self.compile_seconds: dict[str, float] = {}  # of the background compiles, as they end

    def compile_in_background(self, evaluate: bool = True) -> bool:
        """Start compiling the iteration and (with ``evaluate``) the evaluation, each in its own
        thread, from abstract shapes; `run_iteration` and `evaluate` wait for them and then run
        what they compiled. The two compile side by side and while the host prepares the run (the
        first evaluation's compile then no longer stalls training). Each one's seconds (lowering
        and compiling, or loading from the persistent cache) go into ``compile_seconds``.
        Idempotent: returns whether this call started the compiles."""
        if self._compiled:
            return False
        wanted = {"iteration", "evaluate"} if evaluate else {"iteration"}  # init runs right away
        pool = futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="stmax-compile")

        def timed(name: str, fn: Any, args: tuple) -> Any:
            t0 = time.perf_counter()
            compiled = fn.lower(*args).compile()
            self.compile_seconds[name] = time.perf_counter() - t0
            return compiled

        for name, fn, args in self._lowerings():
            if name in wanted:
                self._compiled[name] = pool.submit(timed, name, fn, args)
        pool.shutdown(wait=False)
        return True

    def place(self, ts: TrainState) -> TrainState:
        """A state from a checkpoint (host arrays, whole) onto this trainer's devices."""
        if self.processes > 1:
            return distributed.place(ts, self.state_shardings, self.template())
        return ts if self.state_shardings is None else jax.device_put(ts, self.state_shardings)

    def keys(self, keys: jax.Array) -> jax.Array:
        """Per-seed keys (`seed_keys`, `eval_keys`) as the input of `init` or `evaluate`: as they
        are in one process, a global array of the seed sharding over several."""
        if self.processes == 1:
            return keys
        return distributed.place(keys, self.key_shardings, keys)

    def run_iteration(self, ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        """`iteration`, through the background compile if one was started."""
        f = self._compiled.get("iteration")
        return f.result()(ts) if f is not None else self.iteration(ts)

    def evaluate(self, ts: TrainState, keys: jax.Array) -> dict[str, np.ndarray]:
        """``{mode: returns (seeds, eval.num_envs)}`` for the policy's ``train_eval_modes``;
        ``keys``: one per seed, `eval_keys` of the run's config."""
        f = self._compiled.get("evaluate")
        keys = self.keys(keys)
        out = f.result()(ts, keys) if f is not None else self._evaluate(ts, keys)
        if self.processes > 1:
            out = distributed.fetch({m: out[m] for m in self.ppo.policy.train_eval_modes})
        return {m: np.asarray(out[m]) for m in self.ppo.policy.train_eval_modes}

    @classmethod
    def for_config(cls, cfg: config.Config) -> Trainer:
        """One `Trainer` per config and process: its compiled functions are reused (resuming in
        the same process, evaluation after training, tests)."""
        key = compile_key(cfg)
        if key not in _TRAINERS:
            _TRAINERS[key] = cls(key)
        return _TRAINERS[key]

    def compile(self) -> dict[str, float]:
        """Compile ``init``, ``iteration`` and evaluation ahead of time from abstract shapes
        (nothing runs); seconds of each. With a persistent compilation cache on
        (`enable_compile_cache`), a later process training the same config loads them from
        there instead of compiling."""
        seconds = {}
        for name, fn, args in self._lowerings():
            t0 = time.perf_counter()
            fn.lower(*args).compile()
            seconds[name] = time.perf_counter() - t0
        return seconds

    def _lowerings(self) -> list[tuple[str, Any, tuple]]:
        """(name, jitted function, abstract arguments) of init, iteration and evaluate."""
        ts = self.template()
        return [("init", self.init, (seed_keys(self.cfg),)),
                ("iteration", self.iteration, (ts,)),
                ("evaluate", self._evaluate, (ts, eval_keys(self.cfg, 0)))]

    def template(self) -> TrainState:
        """A state of the right structure (for restoring checkpoints), without computing it: the
        shapes of jitted ``init``, whose trace its first call then reuses (tracing the resets of
        an MJX model takes seconds)."""
        if self._template is None:
            self._template = self.init.eval_shape(seed_keys(self.cfg))
        return self._template


_TEMPLATES: dict[config.Config, TrainState] = {}


def template(cfg: config.Config) -> TrainState:
    """The structure of ``cfg``'s training state (all seeds), from shapes alone (nothing compiles);
    once per config and process."""
    if cfg not in _TEMPLATES:
        _TEMPLATES[cfg] = jax.eval_shape(jax.vmap(PPO(cfg).init), seed_keys(cfg))
    return _TEMPLATES[cfg]


_TRAINERS: dict[config.Config, Trainer] = {}


def enable_compile_cache(path: pathlib.Path | str) -> None:
    """Keep every compiled function in JAX's persistent compilation cache at ``path``: a process
    that compiles the same function again (same config, shapes, JAX version and device) loads it
    from there; tracing still runs. (tests/conftest.py sets the cache itself, before mujoco is
    imported.)"""
    pathlib.Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def eval_record(returns: np.ndarray, mode: str, iteration: int, env_steps: int,
                elapsed: float, task_steps: int | None = None) -> dict[str, Any]:
    """Mean and spread of returns (seeds, envs) over envs and seeds; ``task_steps``: the training
    task steps per seed up to ``iteration`` (`train`'s ``task_steps``)."""
    per_seed = returns.mean(axis=1)
    steps = {} if task_steps is None else {"task_steps": task_steps}
    return {
        "kind": "eval", "iteration": iteration, "env_steps": env_steps, **steps, "time": elapsed,
        "mode": mode,
        "return_mean": float(returns.mean()), "return_std": float(returns.std()),
        "return_min": float(returns.min()), "return_max": float(returns.max()),
        "seed_std": float(per_seed.std()), "per_seed_mean": [float(x) for x in per_seed],
        "episodes": int(returns.size),
    }


def _mean_over_seeds(metrics: dict[str, jax.Array]) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        finite = v[np.isfinite(v)]
        out[k] = float(finite.mean()) if finite.size else None
    return out


def device_peak_bytes() -> int | None:
    """Peak bytes in use on the first device, where JAX exposes it (GPU), else None."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


@dataclasses.dataclass(frozen=True)
class IterationCall:
    """What a training hook sees after an iteration call (`train`'s ``hooks``).

    Attributes:
      cfg: the run's config.
      state: the training state after the call (all seeds; on the trainer's devices).
      iteration: the call's last iteration (1-based; ``train.iterations_per_call`` per call).
      env_steps: env steps per seed up to it.
      task_steps: task steps per seed up to it (env steps plus the tree's).
      elapsed: seconds of training so far (a resumed run counts its earlier time).
      records: the records this call logged so far (its train rows, then its eval rows).
    """

    cfg: config.Config
    state: TrainState
    iteration: int
    env_steps: int
    task_steps: int
    elapsed: float
    records: tuple[dict[str, Any], ...]


# ``hook(call) -> records or None``; each record a JSON-ready dict with ``kind`` (its ``iteration``,
# ``env_steps``, ``task_steps`` and ``time`` are filled in from the call where it has none).
Hook = Callable[[IterationCall], Iterable[dict[str, Any]] | None]


def _hook_record(r: dict[str, Any], call: IterationCall) -> dict[str, Any]:
    if "kind" not in r:
        raise RunError(f"a training hook returned a record without 'kind': {sorted(r)}")
    return {"kind": r["kind"], "iteration": call.iteration, "env_steps": call.env_steps,
            "task_steps": call.task_steps, "time": call.elapsed, **r}


def train(cfg: config.Config, out: pathlib.Path | str, *, force: bool = False,
          progress: bool = True, resume: bool = False, stop_after: int | None = None,
          devices: int | None = None, hooks: Sequence[Hook] = ()) -> dict[str, Any]:
    """Train ``cfg`` into run directory ``out`` (or continue it with ``resume``).

    ``stop_after``: stop after this many iterations of this call (for tests of resuming).
    ``devices``: on resume, the device count to continue on (``train.devices``; default the run's).
    ``hooks``: called in order after each iteration call, after its evaluation and before its
    checkpoint, with an `IterationCall`; the records each returns are logged to metrics.jsonl
    (see the module docstring). ``train.variance_every`` is honoured only through its hook: pass
    ``hooks=stmax_mjx.variance.hooks(cfg)`` (as `stmax train` does); without any hook no variance
    rows are written (and a warning says so). On resume ``cfg`` is the run's own (the hooks see it
    in ``call.cfg``).
    Returns the summary (also written to ``summary.json`` when the run completes).

    In a multi-process run (`stmax_mjx.distributed.initialize` first) every process calls it with
    the same arguments; only process 0 reads or writes ``out`` (the others may pass any path), and
    every process returns the summary. An error that a process's death can cause (a collective's
    connection reset) waits for the watchdog's verdict (`distributed.peers_checked`).
    """
    # process 0 holds the run directory while it trains (a second process training into it stops)
    with distributed.peers_checked(), RunDirLock(out, enabled=distributed.is_main()) as held:
        return _train(cfg, out, held, force=force, progress=progress, resume=resume,
                      stop_after=stop_after, devices=devices, hooks=hooks)


def _train(cfg: config.Config, out: pathlib.Path | str, held: RunDirLock, *, force: bool,
           progress: bool, resume: bool, stop_after: int | None, devices: int | None,
           hooks: Sequence[Hook]) -> dict[str, Any]:
    out = pathlib.Path(out)
    processes, main = jax.process_count(), distributed.is_main()
    if resume:
        if processes == 1:
            cfg = load_run_config(out)
        else:  # process 0 reads it
            cfg = config.from_run_dict(yaml.safe_load(distributed.from_main(
                lambda: config.dump(load_run_config(out)))))
        if devices is not None:
            cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, devices=devices))
    n_devices = sharding.resolve(cfg)  # before anything is written or compiled
    distributed.check_same(cfg)  # every process the same config, code and JAX (several processes)
    if processes > 1 and hooks:
        raise distributed.DistributedError("training hooks (e.g. train.variance_every) run in one "
                                           "process only; set train.variance_every=0")
    if not resume:
        def prepare() -> None:
            prepare_run_dir(out, force)
            held.acquire()  # a directory made only now
            (out / "config.yaml").write_text(config.dump(cfg))

        distributed.from_main(prepare)
        distributed.note_checkpoint(out, None)  # for the line of a process ended by another's death
    trainer = Trainer.for_config(cfg)
    compiling = trainer.compile_in_background(evaluate=bool(cfg.eval.every))  # every=0: no evaluation
    log = MetricsLog(out) if main else _NoLog()
    ckpt_dir = out / "checkpoints"
    meta = {"task": cfg.task, "num_seeds": cfg.train.num_seeds, "num_envs": cfg.env.num_envs}
    t0 = time.perf_counter()
    if resume:
        loaded: dict[str, Any] = {}

        def read() -> dict[str, Any]:
            path = checkpoint.find_readable(ckpt_dir)  # the newest that reads (a warning names others)
            loaded["ts"], ck_meta = checkpoint.load(path, trainer.template(), expect=meta)
            return {"meta": ck_meta, "name": path.name}

        got = distributed.from_main(read)  # process 0 reads, the others get its state
        ck_meta, ts = got["meta"], loaded.get("ts")
        if processes > 1:
            ts = distributed.broadcast(ts, trainer.template())
        ts = trainer.place(ts)
        start = int(ck_meta["iteration"])
        distributed.note_checkpoint(out, start)
        if main:
            print(f"resuming from iteration {start} ({start * cfg.batch_size} env steps per seed, "
                  f"{got['name']})", file=sys.stderr)
        log.truncate(start)  # the records after the checkpoint actually used, and its evaluation
        prior_time = float(ck_meta.get("time", 0.0))
    else:
        start, prior_time = 0, 0.0
    n_iter, k = cfg.num_iterations, trainer.per_call
    if start % k:
        raise RunError(f"{out}: checkpoint at iteration {start} is not a multiple of "
                       f"train.iterations_per_call = {k}")
    end = n_iter if stop_after is None else min(n_iter, start + -(-stop_after // k) * k)
    steps_per_iter = cfg.batch_size
    # Task steps per env step of training: 1 at depth 0; a tree's expansion (edges x edge steps;
    # the executed step is its chosen child's). Logged as ``task_steps`` beside ``env_steps``: the
    # compute of a run, in task steps per seed (evaluation's steps are not counted).
    task_steps_per_env_step = trainer.ppo.policy.training_task_steps_per_decision
    bar = _progress(progress and main, n_iter * steps_per_iter, start * steps_per_iter, cfg.task)
    # until the first call returns: "compiling N s" on the bar, or a line before and after
    status = (CompileStatus("the training iteration" + (" and the evaluation" if cfg.eval.every
                                                         else ""), bar).start()
              if compiling and start < end and main else None)
    if not resume:
        ts = trainer.init(trainer.keys(seed_keys(cfg)))  # compiles init while the other two compile
    last_eval: float | None = None
    compile_time = None
    steady_time = 0.0
    # Each call's metrics are fetched before the next call is dispatched, and a call's seconds run
    # from the previous fetch (or the end of host work) to its own: on a GPU, where dispatching a
    # call can block until it is nearly done, a host running one call behind would time each call
    # by the dispatch of the next.
    t_mark = time.perf_counter()

    def finish(it: int, metrics: dict[str, jax.Array]) -> list[dict[str, Any]]:
        """Log the call that ended with iteration ``it``; returns its records."""
        nonlocal compile_time, steady_time, t_mark
        fetched = jax.device_get(metrics) if processes == 1 else distributed.fetch(metrics)
        now = time.perf_counter()
        if status is not None:
            status.stop()
        dt, t_mark = now - t_mark, now
        if compile_time is None:
            compile_time = dt
        else:
            steady_time += dt
        per_iter = [fetched] if k == 1 else [{n: v[j] for n, v in fetched.items()}
                                             for j in range(k)]
        records = []
        for j, m in enumerate(per_iter):
            metrics = _mean_over_seeds(m)
            i = it - k + 1 + j
            record = {"kind": "train", "iteration": i, "env_steps": i * steps_per_iter,
                      "task_steps": i * steps_per_iter * task_steps_per_env_step,
                      "time": prior_time + now - t0 - dt * (k - 1 - j) / k,  # spread over the call
                      "sps": k * steps_per_iter * cfg.train.num_seeds / dt, **metrics}
            log.write(record)
            records.append(record)
        if bar is not None:
            bar.update(k * steps_per_iter)
            post = {"sps": f"{record['sps']:.3g}"}
            if metrics.get("train_return") is not None:
                post["train"] = f"{metrics['train_return']:.1f}"
            if last_eval is not None:
                post["eval"] = f"{last_eval:.1f}"
            bar.set_postfix(post, refresh=False)
        return records

    hooks = list(hooks)
    if cfg.train.variance_every and not hooks:
        warnings.warn("train.variance_every is measured by its hook: pass "
                      "hooks=stmax_mjx.variance.hooks(cfg) to train() (no variance rows are written)",
                      stacklevel=2)
    announced = None  # (processes other than 0) the iteration of the last checkpoint gathered

    def evaluates(it: int) -> bool:
        return bool(cfg.eval.every) and (it % cfg.eval.every == 0 or it == n_iter)

    def after_call(it: int, records: list[dict[str, Any]], save: bool) -> None:
        """The work after the call that ended with iteration ``it``: its checkpoint (``save``),
        then its evaluation and hooks. The checkpoint comes first, so that a run stopped while
        evaluating resumes from it (and evaluates again: `MetricsLog.truncate`)."""
        nonlocal announced, last_eval
        env_steps = it * steps_per_iter
        if save:
            # several processes: whole host arrays, gathered by every process, saved by process 0
            whole = distributed.gather(ts) if processes > 1 else ts
            if main:
                checkpoint.save(ckpt_dir, it, whole, {**meta, "env_steps": env_steps,
                                                      "time": prior_time + time.perf_counter() - t0},
                                keep=cfg.train.keep_checkpoints)
                if processes > 1:
                    distributed.note_checkpoint(out, it)
            else:
                announced = it
        elapsed = prior_time + time.perf_counter() - t0
        if evaluates(it):
            returns = trainer.evaluate(ts, eval_keys(cfg, it))
            for mode, r in returns.items():
                records.append(eval_record(r, mode, it, env_steps, elapsed,
                                           env_steps * task_steps_per_env_step))
                log.write(records[-1])
            last_eval = float(returns["mean"].mean())
        if hooks:
            call = IterationCall(cfg, ts, it, env_steps, env_steps * task_steps_per_env_step, elapsed,
                                 tuple(records))
            for hook in hooks:
                for r in hook(call) or ():
                    log.write(_hook_record(r, call))

    if resume and (evaluates(start) or hooks):  # the checkpoint's evaluation and hooks, again
        def call_records() -> list[dict[str, Any]]:
            return [r for r in read_metrics(out)
                    if r["kind"] == "train" and start - k < r["iteration"] <= start]

        after_call(start, distributed.from_main(call_records), save=False)
        t_mark = time.perf_counter()
    for it in range(start + k, end + 1, k):  # `it`: the last iteration of the call
        ts, metrics = trainer.run_iteration(ts)
        records = finish(it, metrics)
        if announced is not None:  # this call's collectives ran with process 0: it saved before
            distributed.note_checkpoint(out, announced)
            announced = None
        do_ckpt = it % cfg.train.checkpoint_every == 0 or it == end
        if evaluates(it) or do_ckpt or hooks:
            after_call(it, records, do_ckpt)
        t_mark = time.perf_counter()
    if bar is not None:
        bar.close()
    wall = prior_time + time.perf_counter() - t0
    done_iters = end - start
    summary = {
        "task": cfg.task, "iterations": end, "env_steps_per_seed": end * steps_per_iter,
        "task_steps_per_seed": end * steps_per_iter * task_steps_per_env_step,
        "num_seeds": cfg.train.num_seeds, "wall_time_s": wall,
        # the first call's seconds from the end of init to its metrics: it waits for the rest of
        # the background compile, which may have ended during init; `compile_s` gives each compile
        # whole (empty where this process had compiled the config before)
        "first_call_s": compile_time,
        "compile_s": dict(trainer.compile_seconds) if compiling else {},
        "steps_per_s": (done_iters - k) * steps_per_iter * cfg.train.num_seeds / steady_time
        if done_iters > k and steady_time > 0 else None,
        "task_steps_per_decision": trainer.ppo.policy.training_task_steps_per_decision,
        "device": jax.devices()[0].device_kind, "processes": processes, "devices": n_devices,
        "sharded_axis": trainer.sharded_axis,
        "peak_device_bytes": device_peak_bytes(),
        "complete": end == n_iter,
    }
    evals = [r for r in read_metrics(out) if r["kind"] == "eval"] if main else []
    if evals:
        summary["final_eval"] = {r["mode"]: r for r in evals if r["iteration"] == evals[-1]["iteration"]}
    if end == n_iter and main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


class _NoLog:
    """The metrics log of a process other than process 0 (it writes nothing)."""

    def write(self, record: dict[str, Any]) -> None:
        pass

    def truncate(self, iteration: int) -> None:
        pass


def _progress(enabled: bool, total: int, initial: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", unit_scale=True,
                file=sys.stderr, mininterval=1.0, smoothing=0.1, dynamic_ncols=True)
