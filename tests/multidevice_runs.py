"""Training runs on simulated CPU devices, for tests/test_sharding.py and tests/test_distributed.py
(run once per test session as a child process, the ``multidevice`` fixture of tests/conftest.py:
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before JAX creates its CPU
client, which the test process has done already).

    python -m tests.multidevice_runs OUT_DIR

writes run directories under OUT_DIR (``<name>/``) and ``OUT_DIR/runs.json``: per run, its config
overrides, the summary and, for a run that had to fail, the error. ``d0-n4`` is the reference of
the multi-process runs too, and ``c`` (2 iterations on 4 devices) the run they resume in 2
processes (tests/distributed_runs.py).
"""

from __future__ import annotations

import json
import os
import pathlib
import sys

DEVICES = 4
_FLAGS = (f"--xla_force_host_platform_device_count={DEVICES} "
          "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false")  # as conftest.py

# Tiny runs of cartpole-balance: 8 envs x 8 steps, 4 iterations, 2 epochs x 2 minibatches.
TINY = ["env.num_envs=8", "env.reset_pool=16", "ppo.num_steps=8", "ppo.num_epochs=2",
        "ppo.num_minibatches=2", "network.policy_hidden=[16]", "network.value_hidden=[16]",
        "train.checkpoint_every=2", "train.total_env_steps=256"]
# depth 0, 2 seeds: on 2 devices the seeds are split, on 4 the envs; evaluated every 2 iterations
DEPTH0 = [*TINY, "train.num_seeds=2", "eval.every=2", "eval.num_envs=2"]
# depth 1 (4 root candidates), 1 seed: the envs are split; no evaluation
DEPTH1 = [*TINY, "train.num_seeds=1", "eval.every=0", "tree.depth=1", "tree.branching=[4]"]
# (name, overrides, devices, devices to resume on after 2 iterations, None: not stopped, 0: stopped
# after 2 iterations and not resumed here)
# (only d0-n4 evaluates beside the reference: the 2-device runs' seeds evaluate apart, as on one
# device, and each evaluation compiles for as long as the iteration)
NO_EVAL = [*DEPTH0, "eval.every=0"]
RUNS = [
    ("d0-n1", DEPTH0, 1, None),
    ("d0-n2", NO_EVAL, 2, None),
    ("d0-n4", DEPTH0, 4, None),
    ("d0-n2-resume-n1", NO_EVAL, 2, 1),
    ("d0-n1-resume-n4", NO_EVAL, 1, 4),
    ("d1-n1", DEPTH1, 1, None),
    ("d1-n2", DEPTH1, 2, None),
    ("c", NO_EVAL, 4, 0),
]
# (name, overrides, devices): must fail before anything is written or compiled
BAD = [("d0-envs6-n4", [*DEPTH0, "env.num_envs=6", "train.num_seeds=1"], 4),
       ("d0-n8", DEPTH0, 8)]


def start_jax(flags: str) -> None:
    """A child's JAX: ``flags`` added to XLA_FLAGS before JAX creates its CPU client (set here, not on
    import: tests import the configs above), the test run's persistent compilation cache
    (``STMAX_TEST_JAX_CACHE``) where given, and the runtime set-up of the entry points."""
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()
    import jax

    cache = os.environ.get("STMAX_TEST_JAX_CACHE")
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from stmax_mjx import runtime

    runtime.setup()


def main(out: pathlib.Path) -> None:
    start_jax(_FLAGS)
    import jax

    from stmax_mjx import config, sharding, train

    assert jax.device_count() == DEVICES, jax.devices()
    report = {}
    for name, overrides, n, resume_on in RUNS:
        cfg = config.load("cartpole-balance", overrides=[*overrides, f"train.devices={n}"],
                          preset="none")
        if resume_on is None:
            summary = train.train(cfg, out / name, progress=False)
        elif resume_on == 0:
            summary = train.train(cfg, out / name, progress=False, stop_after=2)
        else:
            train.train(cfg, out / name, progress=False, stop_after=2)
            summary = train.train(cfg, out / name, progress=False, resume=True, devices=resume_on)
        report[name] = {"overrides": overrides, "summary": summary}
    for name, overrides, n in BAD:
        cfg = config.load("cartpole-balance", overrides=[*overrides, f"train.devices={n}"],
                          preset="none")
        try:
            train.train(cfg, out / name, progress=False)
            report[name] = {"error": None}
        except sharding.DeviceError as e:
            report[name] = {"error": str(e), "wrote": (out / name).exists()}
    (out / "runs.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1]))
