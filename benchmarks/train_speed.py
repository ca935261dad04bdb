"""Where the time of one training iteration goes: the iteration split into its phases, by seeds.

For each task and number of vmapped seeds S (``--seeds``) it times, side by side in one run
(compiled separately, one warm-up each, timed runs alternated, best of ``--repeats``):

* **physics**: ``T = ppo.num_steps`` batched ``task.step``s of the S x E envs under random actions
  (no network): the floor under the rollout;
* **collect**: ``vmap(ppo.collect)``: the rollout with the policy and value networks;
* **update**: ``vmap(ppo.update)`` on a collected batch: GAE and the epochs x minibatches of SGD;
* **iteration**: ``vmap(ppo.iteration)``, what ``stmax train`` runs (collect + update in one jit);
* **loop**: ``--loop`` iterations with the metrics fetched to the host after each one, as
  ``stmax train`` does (the host waits for the device, then the device for the host), per
  iteration; the host's share is ``loop - iteration``;
* **chain**: ``--loop`` iterations, each fed the state of the one before, nothing fetched until
  the end (``chain - iteration``: what evolving states cost; ``loop - chain``: what fetching does);
* **overlap**: the same as loop with the host one iteration behind: iteration ``i + 1`` is
  dispatched before the metrics of ``i`` are fetched (what the host loop gains where dispatch
  returns before the device is done);
* **scan**: ``--loop`` iterations inside one jitted ``lax.scan`` (one dispatch for all, metrics
  fetched once), per iteration: what one call per iteration costs.

Speeds are env steps per second of all seeds, ``S x E x T / seconds``. ``--profile DIR`` also traces
``--loop`` overlapped iterations with ``jax.profiler`` and summarises the device planes: per iteration, the
kernels launched, the seconds the device was busy (kernel time summed per stream) against the
wall-clock, and the kernels that take the most time (names as XLA gives them); the raw trace stays
in DIR. ``--variants NAME:VAR=VALUE;VAR=VALUE ...`` runs the whole measurement once per entry in a
child process with those environment variables set (``NAME:`` for none), e.g. ``XLA_FLAGS`` or
``STMAX_SMALL_LINALG`` (`tasks.small_linalg`), and reports each row's speed-up (of the overlapped
loop where measured) against the first entry, measured in the same run. A table goes to stdout,
JSON to ``--out`` after every row.

    python benchmarks/train_speed.py --tasks cartpole-swingup --seeds 1,5
    python benchmarks/train_speed.py --seeds 1 --phases iteration,overlap \\
        --variants default: linalg:STMAX_SMALL_LINALG=1 triton:XLA_FLAGS=--xla_gpu_triton_gemm_any=true
    python benchmarks/train_speed.py --seeds 1 --profile /tmp/prof --envs 16 \\
        --set ppo.num_epochs=1                                    # a quick CPU check
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import pathlib
import subprocess
import sys
import time
import traceback
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
from _common import (  # noqa: E402
    FORCE_HELP,
    claim_out,
    finish,
    header,
    initial_states,
    measure,
    on_accelerator,
    parse_ints,
    parse_names,
    task_rollout,
    write_json,
)

import tasks  # noqa: E402
from stmax_mjx import config  # noqa: E402
from stmax_mjx.ppo import PPO  # noqa: E402
from stmax_mjx.train import device_peak_bytes, enable_compile_cache  # noqa: E402
from tasks import small_linalg  # noqa: E402

PHASES = ("physics", "collect", "update", "iteration", "chain", "loop", "overlap", "scan")
COLUMNS = (
    ("variant", "variant", ""),
    ("task", "task", ""),
    ("seeds", "seeds", "d"),
    ("envs", "E", "d"),
    ("physics_ms", "physics ms", ".1f"),
    ("collect_ms", "collect ms", ".1f"),
    ("update_ms", "update ms", ".1f"),
    ("iteration_ms", "iteration ms", ".1f"),
    ("loop_ms", "loop ms/iter", ".1f"),
    ("chain_ms", "chain ms/iter", ".1f"),
    ("overlap_ms", "overlap ms/iter", ".1f"),
    ("scan_ms", "scan ms/iter", ".1f"),
    ("iteration_sps", "iteration env steps/s", ",.0f"),
    ("loop_sps", "loop env steps/s", ",.0f"),
    ("overlap_sps", "overlap env steps/s", ",.0f"),
    ("scan_sps", "scan env steps/s", ",.0f"),
    ("speedup", "speed-up vs first variant", ".3f"),
    ("kernels_per_iteration", "kernels/iter", ",.0f"),
    ("busy_fraction", "device busy", ".2f"),
    ("device_peak_bytes", "device peak MiB", ".1f"),
)


def _loop(it, ts, n: int, overlap: bool = False, fetch: bool = True) -> tuple[Any, float]:
    """``n`` iterations, the metrics fetched after each (``overlap``: one iteration behind; not
    ``fetch``: only the last state is waited for): seconds per iteration."""
    t0 = time.perf_counter()
    pending = None
    for _ in range(n):
        ts, metrics = it(ts)
        if not fetch:
            continue
        if not overlap:
            jax.device_get(metrics)
            continue
        if pending is not None:
            jax.device_get(pending)
        pending = metrics
    if pending is not None:
        jax.device_get(pending)
    jax.block_until_ready(ts)
    return ts, (time.perf_counter() - t0) / n


def summarize_trace(trace_dir: pathlib.Path, iterations: int, wall_s: float,
                    top: int = 15) -> dict[str, Any]:
    """Kernel counts, busy seconds and the heaviest kernels of the device planes of the newest
    ``*.xplane.pb`` under ``trace_dir`` (``wall_s``: the traced loop's wall-clock)."""
    from jax.profiler import ProfileData

    files = sorted(trace_dir.rglob("*.xplane.pb"), key=lambda p: p.stat().st_mtime)
    if not files:
        return {"error": f"no *.xplane.pb under {trace_dir}"}
    data = ProfileData.from_file(str(files[-1]))
    lines, by_name = [], collections.Counter()
    count_by_name = collections.Counter()
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        for line in plane.lines:
            events = list(line.events)
            if not events:
                continue
            busy = sum(e.duration_ns for e in events) * 1e-9
            lines.append({"plane": plane.name, "line": line.name, "events": len(events),
                          "busy_s": busy})
            if "stream" in line.name.lower():
                for e in events:
                    by_name[e.name] += e.duration_ns * 1e-9
                    count_by_name[e.name] += 1
    streams = [x for x in lines if "stream" in x["line"].lower()]
    kernels = sum(x["events"] for x in streams)
    busy = max((x["busy_s"] for x in streams), default=0.0)
    return {
        "trace": str(files[-1]),
        "lines": lines,
        "kernels_per_iteration": kernels / iterations if streams else None,
        "busy_s_per_iteration": busy / iterations if streams else None,
        "busy_fraction": busy / wall_s if streams and wall_s > 0 else None,
        "top_kernels": [{"name": n[:160], "s_per_iteration": s / iterations,
                         "calls_per_iteration": count_by_name[n] / iterations}
                        for n, s in by_name.most_common(top)],
    }


def bench(name: str, seeds: int, envs: int | None, overrides: list[str], phases: list[str],
          repeats: int, loop: int, profile: pathlib.Path | None) -> dict[str, Any]:
    preset = "gpu" if on_accelerator() else "cpu"
    items = ([f"env.num_envs={envs}"] if envs else []) + ["eval.every=0", *overrides]
    cfg = config.load(name, overrides=items, preset=preset)
    ppo = PPO(cfg)
    E, T = cfg.env.num_envs, cfg.ppo.num_steps
    steps = seeds * E * T
    row: dict[str, Any] = {"task": name, "seeds": seeds, "envs": E, "num_steps": T,
                           "num_epochs": cfg.ppo.num_epochs,
                           "num_minibatches": cfg.ppo.num_minibatches,
                           "env_steps_per_iteration": steps,
                           "xla_flags": os.environ.get("XLA_FLAGS", ""),
                           "small_linalg": small_linalg.installed()}
    keys = jax.random.split(jax.random.key(0), seeds)
    ts = jax.block_until_ready(jax.jit(jax.vmap(ppo.init))(keys))
    fns: dict[str, tuple[Any, tuple]] = {}
    if "physics" in phases:
        fns["physics"] = (task_rollout(ppo.task, T),
                          (initial_states(ppo.task, seeds * E), jax.random.key(1)))
    if "collect" in phases or "update" in phases:
        collect = jax.jit(jax.vmap(ppo.collect))
        if "collect" in phases:
            fns["collect"] = (collect, (ts,))
        if "update" in phases:
            _, batch, _ = collect(ts)
            fns["update"] = (jax.jit(jax.vmap(ppo.update)), (ts, batch))
    if {"iteration", "chain", "loop", "overlap"} & set(phases):
        fns["iteration"] = (jax.jit(jax.vmap(ppo.iteration)), (ts,))
    if "scan" in phases:
        def scanned(ts):
            return jax.lax.scan(lambda s, _: jax.vmap(ppo.iteration)(s), ts, None, length=loop)
        fns["scan"] = (jax.jit(scanned), (ts,))
    compiled: dict[str, Any] = {}
    timed = measure(fns, repeats, compiled)  # compiled, warmed up, timed runs alternated
    row["compile_s"] = {label: t["compile_s"] for label, t in timed.items()}
    best = {label: t["best_s"] for label, t in timed.items()}
    if "scan" in best:
        best["scan"] /= loop  # per iteration
    for label, s in best.items():
        row[f"{label}_ms"] = 1e3 * s
    for label in ("iteration", "scan"):
        if label in best:
            row[f"{label}_sps"] = steps / best[label]
    it = compiled.get("iteration")  # it donates nothing here, so ts can be reused
    state = ts
    for phase, overlap, fetch in (("chain", False, False), ("loop", False, True),
                                  ("overlap", True, True)):
        if phase not in phases:
            continue
        state, _ = _loop(it, state, 2, overlap, fetch)  # warm-up
        per = float("inf")
        for _ in range(max(1, repeats // 2)):
            state, s = _loop(it, state, loop, overlap, fetch)
            per = min(per, s)
        row.update({f"{phase}_ms": 1e3 * per, f"{phase}_sps": steps / per})
    if profile is not None and it is not None:
        profile.mkdir(parents=True, exist_ok=True)
        with jax.profiler.trace(str(profile)):
            state, s = _loop(it, state, loop, overlap=True)
        row["profile"] = summarize_trace(profile, loop, s * loop)
        for k in ("kernels_per_iteration", "busy_fraction", "busy_s_per_iteration"):
            row[k] = row["profile"].get(k)
    for a, b in (("physics", "iteration"), ("collect", "iteration"), ("update", "iteration")):
        if a in best and b in best:
            row[f"{a}_share"] = best[a] / best[b]
    row["device_peak_bytes"] = device_peak_bytes()
    return row


def _show(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    if out.get("device_peak_bytes") is not None:
        out["device_peak_bytes"] = out["device_peak_bytes"] / 2**20
    return out


def main(argv: list[str] | None = None) -> int:
    from stmax_mjx import runtime

    runtime.setup()  # before anything is lowered (see stmax_mjx/runtime.py)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="cartpole-swingup", help="comma-separated task names, or all")
    p.add_argument("--seeds", default="1,5", help="comma-separated numbers of vmapped seeds")
    p.add_argument("--envs", type=int, default=None, help="envs per seed (default: the config's)")
    p.add_argument("--phases", default=",".join(PHASES),
                   help=f"comma-separated subset of {','.join(PHASES)}")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each (the best is reported)")
    p.add_argument("--loop", type=int, default=10, help="iterations per timed loop")
    p.add_argument("--profile", type=pathlib.Path, metavar="DIR",
                   help="trace --loop iterations with jax.profiler into DIR and summarise it")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. ppo.num_epochs=2")
    p.add_argument("--variants", nargs="*", metavar="NAME:VAR=VALUE;...",
                   help="run everything once per entry, in a child process with those environment "
                        "variables (e.g. XLA_FLAGS, STMAX_SMALL_LINALG)")
    p.add_argument("--compile-cache", metavar="DIR", help="JAX persistent compilation cache directory")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="JSON file (default: benchmarks/results/train_speed-<device>.json)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    phases = [x.strip() for x in args.phases.split(",") if x.strip()]
    bad = [x for x in phases if x not in PHASES]
    if bad:
        p.error(f"unknown phases {bad}; known: {', '.join(PHASES)}")
    variants: list[tuple[str, dict[str, str]]] = []
    for entry in args.variants or []:
        name, colon, spec = entry.partition(":")
        pairs = [x.partition("=") for x in spec.split(";") if x.strip()]
        if not colon or not name or any(not k or not eq for k, eq, _ in pairs):
            p.error(f"--variants entries are NAME:VAR=VALUE;VAR=VALUE, got {entry!r}")
        variants.append((name, {k: v for k, _, v in pairs}))
    names = parse_names(args.tasks, tasks.names())
    seeds = parse_ints(args.seeds)

    if variants and not args.child:
        return run_variants(args, variants, argv)
    if args.compile_cache:
        enable_compile_cache(args.compile_cache)
    out = None if args.child else claim_out(args, "train_speed")  # a variant's child writes nothing
    payload = {**header(argv), "repeats": args.repeats, "loop": args.loop, "overrides": args.set,
               "rows": []}
    if not args.child:
        print(f"device: {payload['device']}  repeats: {args.repeats}", flush=True)
    for name in names:
        for s in seeds:
            try:
                row = bench(name, s, args.envs, args.set, phases, args.repeats, args.loop,
                            args.profile / f"{name}-seeds{s}" if args.profile else None)
            except Exception as e:  # a failing row is recorded and the run goes on
                traceback.print_exc()
                row = {"task": name, "seeds": s, "error": f"{type(e).__name__}: {e}"}
            payload["rows"].append(row)
            if args.child:
                print(json.dumps(row), flush=True)
                continue
            write_json(out, payload)
            print(json.dumps({k: v for k, v in row.items() if not isinstance(v, dict)}), flush=True)
    if args.child:
        return 0
    return _finish(payload, out)


def run_variants(args, variants: list[tuple[str, dict[str, str]]], argv: list[str] | None) -> int:
    """The measurement once per variant (environment variables), each in a child process;
    speed-ups against the first variant's rows."""
    out = claim_out(args, "train_speed")
    payload = {**header(argv), "repeats": args.repeats, "loop": args.loop, "overrides": args.set,
               "variants": dict(variants), "rows": []}
    print(f"device: {payload['device']}  variants: {[v for v, _ in variants]}", flush=True)
    child_argv, skip = [], False
    for a in (sys.argv[1:] if argv is None else list(argv)):
        if skip and ":" in a and not a.startswith("--"):
            continue  # an entry of --variants
        skip = a == "--variants"
        if not skip:
            child_argv.append(a)
    base: dict[tuple, dict] = {}
    for vname, extra in variants:
        env = {**os.environ, **extra}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, *child_argv, "--child"], env=env,
                              capture_output=True, text=True)
        rows = []
        for line in proc.stdout.splitlines():
            if line.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    rows.append(json.loads(line))
        if proc.returncode or not rows:
            tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
            rows = [{"task": args.tasks, "error": f"child exited {proc.returncode}: {tail}"}]
        for r in rows:
            r["variant"] = vname
            key = (r.get("task"), r.get("seeds"))
            ms = _headline_ms(r)
            if vname == variants[0][0] and ms:
                base[key] = r
            elif key in base and ms:
                r["speedup"] = _headline_ms(base[key]) / ms
            payload["rows"].append(r)
            print(json.dumps({k: v for k, v in r.items() if not isinstance(v, dict)}), flush=True)
        print(f"variant {vname}: {time.perf_counter() - t0:.0f} s", flush=True)
        write_json(out, payload)
    for r in base.values():
        r["speedup"] = 1.0
    write_json(out, payload)
    return _finish(payload, out)


def _headline_ms(row: dict[str, Any]) -> float | None:
    """The row's time per iteration that variants are compared on: the overlapped loop, else the
    plain loop, else the bare iteration (whichever was measured)."""
    return row.get("overlap_ms") or row.get("loop_ms") or row.get("iteration_ms")


def _finish(payload: dict[str, Any], out: pathlib.Path) -> int:
    for r in payload["rows"]:
        if r.get("profile", {}).get("top_kernels"):
            print(f"\nheaviest kernels, {r.get('variant', '')} {r['task']} seeds {r['seeds']} "
                  "(ms per iteration, calls per iteration):")
            for k in r["profile"]["top_kernels"][:10]:
                print(f"  {1e3 * k['s_per_iteration']:8.2f}  {k['calls_per_iteration']:7.0f}  "
                      f"{k['name'][:100]}")
    shown = {"rows": [r if "error" in r else _show(r) for r in payload["rows"]]}
    return finish(shown, COLUMNS, out,
                  lambda r: f"{r.get('variant', '')} {r.get('task')} seeds {r.get('seeds')}")


if __name__ == "__main__":
    sys.exit(main())
