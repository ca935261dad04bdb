"""Policy-gradient variance at fixed parameters (docs/variance.md).

At fixed parameters (a checkpoint of a run, or a task config's initial parameters) each
*configuration* (a tree depth, variant, behaviour, estimator, ...) draws N independent rollout
batches (fresh env states and keys; E envs x T steps each, as one training iteration collects) and
computes each batch's policy-gradient estimate, the gradient of the policy loss at ratio 1,

    L_pg = -mean_t(log pi(decision_t) * A_t)

with that batch's GAE advantages (raw: PPO's per-minibatch advantage normalisation is not applied;
no value loss, no entropy, no bonus). The gradient is split into parameter groups: ``proposal`` (the
actor phi), ``leaf`` (the leaf score theta where it has policy-gradient parameters: the learned leaf
head, or the critic with ``tree.leaf: value_pg``), ``log_beta`` (with ``tree.learn_beta``) and
``all`` (every group together). Per configuration and group, over the N batches g_1..g_N:

    variance              tr Cov(g), the unbiased sample covariance's trace
    mean_sq_norm          |mean_i g_i|^2, the squared norm of the mean gradient
    signal                mean_{i != j} g_i . g_j, an unbiased estimate of |E g|^2
                          (= mean_sq_norm - variance / N)
    normalized_variance   variance / signal: tr Cov(g) / |E g|^2, the inverse signal-to-noise ratio
                          (scale-free: unchanged when the gradient is multiplied by a constant)
    normalized_variance_plain   variance / mean_sq_norm (biased low by the noise in the mean: about
                          N when the noise dominates)
    cosine                mean_{i != j} cos(g_i, g_j) between independent batches' gradients

each with a percentile bootstrap 95% interval that resamples batches. The figures are written as
averages over pairs of distinct batches (``variance = mean_i |g_i|^2 - signal``), and a resample
pairs only distinct batches (a batch drawn twice is not paired with itself), so that a resample's
expected figure is the sample's own and the intervals are not shifted. Everything is
computed from each seed's Gram matrix ``G G^T`` of the N batch gradients, which the JSON keeps
(``gram``: rows of the (S, N, N) array of shape ``gram_shape``, 9 significant digits), so
figures and paired ratios between configurations (`ratio`) can be recomputed from it. Over seeds
(each seed its own parameters, vmapped), ``variance``, ``mean_sq_norm``, ``signal`` and ``cosine``
are averaged and ``normalized_variance`` is the ratio of the averages (each seed's own is under
``per_seed``); the bootstrap resamples each seed's batches apart.

A checkpoint of one depth is measured at another with its own proposal phi and critic: the
depth-d policy's proposal is the run's actor, its value leaf is the run's critic, and beta is the
run's (where it has one and ``tree.learn_beta`` is on) or ``tree.beta_init`` (``--set
tree.learn_beta=false tree.beta_init=B`` fixes it). A learned leaf needs a run that has one. The
measuring config is the run's (or the task's) with ``--set`` applied and ``tree.depth = d``; its
``tree.branching`` list is cut to d entries (a list [8, 2, 2, 2] measures 8, 8x2, 8x2x2, ...).

The batches of every configuration use the same keys (batch i of seed s: the same env resets and
warm-up), so configurations are compared on common random numbers. ``warmup`` W > 0 first rolls
each env a uniform random number of steps in [0, W] with the proposal (sampling), so that a batch
covers later parts of the episodes than its first T steps; the warm-up is the same at every depth.

The package: `stmax_mjx.variance.gradients` (the measurement), `stmax_mjx.variance.statistics` (the
figures, pure NumPy) and `stmax_mjx.variance.command` (`stmax variance` and the training hook); their
public names are importable from here.
"""

from stmax_mjx.variance.command import (
    MIN_BATCHES,
    TRAINING_BATCHES,
    Plan,
    VarianceError,
    at_return_checkpoints,
    check_compatible,
    depth_config,
    format_table,
    hook,
    hooks,
    initial_source,
    load_source,
    normaliser_of,
    plan,
    resolve_run,
    run_plan,
    training_record,
)
from stmax_mjx.variance.gradients import (
    DEFAULT_BOOTSTRAP,
    GROUPS,
    NORMALISERS,
    VARIANCE_SEED_OFFSET,
    Measurement,
    Source,
    batch_keys,
    groups_of,
    measure_config,
    params_for,
    pg_loss,
    with_visited_stats,
)
from stmax_mjx.variance.statistics import (
    FIGURES,
    add_ratios,
    bootstrap_indices,
    counts,
    gram,
    load_gram,
    ratio,
    stats_from_gram,
)

__all__ = [
    "DEFAULT_BOOTSTRAP", "FIGURES", "GROUPS", "MIN_BATCHES", "NORMALISERS", "TRAINING_BATCHES",
    "VARIANCE_SEED_OFFSET",
    "Measurement", "Plan", "Source", "VarianceError", "add_ratios", "at_return_checkpoints",
    "batch_keys", "bootstrap_indices", "check_compatible", "counts", "depth_config", "format_table",
    "gram", "groups_of", "hook", "hooks", "initial_source", "load_gram", "load_source",
    "measure_config", "normaliser_of", "params_for", "pg_loss", "plan", "ratio", "resolve_run", "run_plan",
    "stats_from_gram", "training_record", "with_visited_stats",
]
