"""How fast a trained run's behaviour policy forgets the root action (`stmax_mjx.variance.mixing`).

    python benchmarks/mixing.py RUN_DIR --out FILE.json [--behaviour proposal] [--hold 1] [--horizon 100]

At ``--states`` root states (fresh resets followed by ``--warmup`` control steps of the run's
proposal, sampled: visited states) the script draws ``--candidates`` root actions from the run's
proposal (the tree's root candidates), executes each (held ``--hold`` control steps, as a tree with
``tree.edge_steps = hold``), then follows the behaviour below the root on ``--replicates``
branches per candidate with independent random numbers: ``proposal`` (the run's actor, sampled)
or ``uniform`` (uniform in the action box), a new action every ``--hold`` steps. Per horizon h
(control steps after the root edge) it records the spread over the candidates of two features'
conditional means (`stmax_mjx.variance.mixing`: the branches' noise removed), averaged over root
states: the leaf score (the run's learned leaf where it has one, else its critic) and the
normalised observation (summed over its entries). The JSON and the table give each curve
relative to h = 0, its peak (a root action's effect can grow before it fades), the rate lambda per
control step fitted after the peak (spread ~ lambda^(2h); nan where the horizon shows no fall)
with a 95% bootstrap interval over root states, its half-life in control steps and
seconds, and the shape (gamma * lambda)^(2 d m) of the variance bound at depth d with m =
``--hold`` edge steps.
The parameters are those of ``--seed-index``'s seed in the run's newest readable checkpoint.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _common import FORCE_HELP, claim_out, header, table, write_json  # noqa: E402

from stmax_mjx import checkpoint, config, evaluate, runs, runtime  # noqa: E402
from stmax_mjx.variance import mixing  # noqa: E402

BEHAVIOURS = ("proposal", "uniform")


def measure(policy: evaluate.Policy, behaviour: str, hold: int, horizon: int, states: int,
            candidates: int, replicates: int, warmup: int, seed: int) -> dict[str, np.ndarray]:
    """``{feature: (states, horizon + 1) spreads}`` of `policy` (see the module docstring)."""
    task, model = policy.task, policy.model
    net, stats = policy.params["net"], policy.params["obs_stats"]
    lo, hi = model.action_low, model.action_high
    leaf = getattr(model, "leaf_score", None) or model.value

    def norm(obs):
        return model.normalize(stats, obs)

    def propose(state, key):
        return model.sample_proposal(net, norm(state.obs), key)[0]

    def behave(state, key):
        if behaviour == "uniform":
            return jax.random.uniform(key, (task.action_size,), minval=lo, maxval=hi)
        return propose(state, key)

    features = {"leaf": lambda s: jnp.atleast_1d(leaf(net, norm(s.obs))),
                "obs": lambda s: norm(s.obs)}

    @jax.jit
    def run(key):
        k_reset, k_warm, k_root, k_tree = jax.random.split(key, 4)
        s = jax.vmap(task.reset)(jax.random.split(k_reset, states))

        def warm(s, k):
            a = jax.vmap(propose)(s, jax.random.split(k, states))
            return jax.vmap(task.step)(s, a), None

        s, _ = jax.lax.scan(warm, s, jax.random.split(k_warm, warmup))
        roots = jax.vmap(lambda st, k: jax.vmap(lambda kk: propose(st, kk))(
            jax.random.split(k, candidates)))(s, jax.random.split(k_root, states))
        return {name: mixing.state_spreads(task.step, behave, f, s, roots, k_tree, horizon, hold,
                                           replicates)
                for name, f in features.items()}

    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(run(jax.random.key(seed))).items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=pathlib.Path)
    p.add_argument("--out", type=pathlib.Path, help="JSON of the curves")
    p.add_argument("--behaviour", choices=BEHAVIOURS, default="proposal")
    p.add_argument("--hold", type=int, default=1, help="control steps each action is held (edge steps)")
    p.add_argument("--horizon", type=int, default=100, help="control steps after the root edge")
    p.add_argument("--states", type=int, default=32, help="root states")
    p.add_argument("--candidates", type=int, default=8, help="root candidates per state")
    p.add_argument("--replicates", type=int, default=16, help="branches per candidate")
    p.add_argument("--warmup", type=int, default=100, help="control steps of the proposal before the roots")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    args = p.parse_args(argv)
    for name in ("hold", "horizon", "states"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.candidates < 2:
        p.error(f"--candidates must be at least 2 (a spread over candidates), got {args.candidates}")
    if args.replicates < 2:
        p.error(f"--replicates must be at least 2 (a within-candidate variance), got {args.replicates}")
    if args.warmup < 0:
        p.error(f"--warmup must be at least 0, got {args.warmup}")
    runtime.setup()
    out = claim_out(args, "mixing")
    try:
        policy = evaluate.load_policy(args.run_dir, seed_index=args.seed_index)
    except (evaluate.EvalError, checkpoint.CheckpointError, runs.RunError, config.ConfigError) as e:
        p.error(str(e))
    curves = measure(policy, args.behaviour, args.hold, args.horizon, args.states, args.candidates,
                     args.replicates, args.warmup, args.seed)
    dt = policy.control_timestep
    gamma = policy.cfg.ppo.gamma
    payload: dict[str, Any] = {
        **header(argv), "run_dir": str(args.run_dir), "checkpoint": str(policy.checkpoint),
        "seed_index": args.seed_index, "behaviour": args.behaviour, "hold": args.hold,
        "states": args.states, "candidates": args.candidates, "replicates": args.replicates,
        "warmup": args.warmup,
        "control_timestep": dt, "gamma": gamma, "features": {}}
    rows = []
    for name, per_state in curves.items():
        s = per_state.mean(0)
        fit = {**mixing.fit_rate(s), **mixing.rate_interval(per_state, seed=args.seed)}
        payload["features"][name] = {"spread": s.tolist(), "relative": (s / s[0]).tolist(), **fit,
                                     "half_life_s": fit["half_life"] * dt}
        bound = {d: (gamma * fit["rate"]) ** (2 * d * args.hold) for d in (1, 2, 4, 8)}
        payload["features"][name]["bound_shape"] = {str(d): v for d, v in bound.items()}
        rows.append({"task": policy.task.name, "behaviour": args.behaviour, "hold": args.hold,
                     "horizon": args.horizon, "feature": name, "peak": fit["peak_step"],
                     "peak_s": fit["peak_step"] * dt, "rate": fit["rate"],
                     "rate_ci": fit["rate_ci"], "found": fit["found"],
                     "rate_text": f"{fit['rate']:.4f} [{fit['rate_ci'][0]:.4f}, {fit['rate_ci'][1]:.4f}]",
                     "half": fit["half_life"],
                     "half_s": fit["half_life"] * dt,
                     **{f"rel{h}": s[h] / s[0] for h in (1, 10, args.horizon) if h <= args.horizon},
                     **{f"b{d}": v for d, v in bound.items()}})
    payload["rows"] = rows
    write_json(out, payload)
    cols = [("feature", "feature", ""), ("peak", "peak h", "d"), ("peak_s", "peak (s)", ".2f"),
            ("rate_text", "lambda per step [95%]", ""), ("found", "resamples with a fall", ".2f"),
            ("half", "half-life (steps)", ".1f"), ("half_s", "half-life (s)", ".3f"),
            *[(f"rel{h}", f"spread at h={h} / h=0", ".3g") for h in (1, 10, args.horizon)
              if h <= args.horizon],
            *[(f"b{d}", f"(gamma lambda)^(2 d m), d={d}", ".3f") for d in (1, 2, 4, 8)]]
    print(f"{policy.task.name}: behaviour {args.behaviour}, hold {args.hold}, {args.states} states x "
          f"{args.candidates} candidates x {args.replicates} branches, control step {dt:g} s")
    print(table(rows, cols))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
