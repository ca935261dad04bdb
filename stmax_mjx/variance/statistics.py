"""Figures of a policy-gradient variance measurement from Gram matrices of batch gradients (pure
NumPy): point estimates, percentile bootstrap intervals, paired ratios between configurations
(see `stmax_mjx.variance` for the definitions)."""

from __future__ import annotations

from typing import Any

import numpy as np

FIGURES = ("variance", "mean_sq_norm", "signal", "normalized_variance", "normalized_variance_plain",
           "cosine")


def gram(g: np.ndarray) -> np.ndarray:
    """(S, N, N) Gram matrices of (S, N, P) gradients, in float64."""
    g = np.asarray(g, np.float64)
    return np.einsum("snp,smp->snm", g, g)


def bootstrap_indices(seeds: int, batches: int, replicates: int, seed: int = 0) -> np.ndarray:
    """(S, B, N) resampled batch indices (each seed apart); the same arrays for every configuration
    of a measurement, so that ratios between configurations are paired."""
    return np.random.default_rng(seed).integers(0, batches, size=(seeds, replicates, batches))


def counts(idx: np.ndarray, n: int) -> np.ndarray:
    """(S, R, N) times each batch is drawn in each replicate of ``idx`` (S, R, N)."""
    return (idx[..., None] == np.arange(n)).sum(-2).astype(np.float64)


def _figures(K: np.ndarray, w: np.ndarray) -> dict[str, np.ndarray]:
    """Figures of Gram matrices K (S, N, N) under batch weights w (S, R, N) (counts summing to N;
    all ones: the sample itself). Returns arrays (S, R)."""
    n = K.shape[-1]
    d = np.einsum("snn->sn", K)
    q = np.einsum("srn,snm,srm->sr", w, K, w)
    w2 = w * w
    sw2 = w2.sum(-1)
    pairs = np.maximum(n * n - sw2, 1e-12)  # weight of pairs of distinct batches
    norm = np.sqrt(np.maximum(d, 0.0))
    denom = norm[:, :, None] * norm[:, None, :]
    C = np.where(denom > 0, K / np.where(denom > 0, denom, 1.0), 0.0)
    cd = np.einsum("snn->sn", C)
    qc = np.einsum("srn,snm,srm->sr", w, C, w)
    mean_sq = q / n**2
    signal = (q - np.einsum("srn,sn->sr", w2, d)) / pairs
    # tr Cov = mean_i |g_i|^2 - mean_{i != j} g_i . g_j (the unbiased covariance's trace when all
    # weights are 1); in this form a resample's expectation is the sample's own figure
    variance = np.einsum("srn,sn->sr", w, d) / n - signal
    cosine = (qc - np.einsum("srn,sn->sr", w2, cd)) / pairs
    return {"variance": variance, "mean_sq_norm": mean_sq, "signal": signal, "cosine": cosine}


def _aggregate(f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Over seeds (axis 0): means, and normalised variance as the ratio of the means."""
    out = {k: f[k].mean(0) for k in ("variance", "mean_sq_norm", "signal", "cosine")}
    with np.errstate(divide="ignore", invalid="ignore"):
        out["normalized_variance"] = np.where(out["signal"] > 0, out["variance"] / out["signal"], np.inf)
        out["normalized_variance_plain"] = out["variance"] / out["mean_sq_norm"]
    return out


def _per_seed_ratios(f: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"normalized_variance": np.where(f["signal"] > 0, f["variance"] / f["signal"], np.inf),
                "normalized_variance_plain": f["variance"] / f["mean_sq_norm"]}


def _interval(x: np.ndarray, level: float = 0.95) -> list[float]:
    """Percentile interval; an infinite replicate (a ratio whose resampled signal is <= 0) counts as
    larger than every finite one, and an end among them is inf (None in the JSON: unbounded)."""
    big = np.finfo(np.float64).max
    x = np.where(np.isnan(x), big, np.clip(x, -big, big))
    lo, hi = np.quantile(x, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return [float(v) if abs(v) < big else float("inf") for v in (lo, hi)]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def stats_from_gram(K: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    """Every figure of one group: point estimates over seeds, 95% intervals from the bootstrap
    indices ``idx`` (S, R, N), and each seed's own point estimates (``per_seed``)."""
    s, n, _ = K.shape
    point = _figures(K, np.ones((s, 1, n)))
    w = counts(idx, n)
    boot = _aggregate(_figures(K, w))
    agg = _aggregate(point)
    out: dict[str, Any] = {"params": None, "seeds": s, "batches": n}
    for name in FIGURES:
        out[name] = _finite(agg[name][0])
        out[f"{name}_ci"] = [_finite(v) for v in _interval(boot[name])]
    per = {k: point[k][:, 0] for k in ("variance", "mean_sq_norm", "signal", "cosine")}
    per.update({k: v[:, 0] for k, v in _per_seed_ratios(point).items()})
    out["per_seed"] = {k: [_finite(x) for x in v] for k, v in per.items()}
    return out


def _div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ok = np.isfinite(a) & np.isfinite(b) & (b > 0)
    return np.where(ok, a / np.where(ok, b, 1.0), np.nan)


def ratio(K_num: np.ndarray, K_den: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    """Ratios of the seed-aggregated figures of two configurations measured with the same seeds
    and bootstrap indices (e.g. depth d over depth 0), with paired bootstrap 95% intervals."""
    s, n, _ = K_num.shape
    w = counts(idx, n)
    one = np.ones((s, 1, n))
    out: dict[str, Any] = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        pa, pb = _aggregate(_figures(K_num, one)), _aggregate(_figures(K_den, one))
        ba, bb = _aggregate(_figures(K_num, w)), _aggregate(_figures(K_den, w))
        for name in ("variance", "mean_sq_norm", "normalized_variance"):
            # a ratio of an unbounded figure (signal <= 0) is undefined: None, an end of inf
            out[name] = _finite(_div(pa[name], pb[name])[0])
            out[f"{name}_ci"] = [_finite(v) for v in _interval(_div(ba[name], bb[name]))]
    return out


def load_gram(result: dict[str, Any], group: str) -> np.ndarray:
    """The (S, N, N) Gram matrices of one group of a configuration's JSON result."""
    K = np.asarray(result["gram"][group], np.float64)
    return K.reshape(result["gram_shape"]) if "gram_shape" in result else K


def add_ratios(results: list[dict[str, Any]], gamma: float, bootstrap: int) -> None:
    """Beside each configuration of depth d > 0: ratios of its figures to the depth-0 one's (same
    seeds and batches) for the proposal group, and the paper's gamma^(2d) (``ratio_to_depth0``,
    ``gamma_2d``). The leaf group exists from depth 1: beside each configuration above the lowest
    depth measured with a leaf group, its leaf figures' ratios to that depth's (``ratio_to_base``:
    with ``base_depth`` and the bound's gamma^(2(d - base_depth))).

    The discount is per control step: with held edges (``tree.edge_steps`` m in a configuration's
    ``tree``) a leaf at depth d lies d * m control steps below the root, so ``gamma_2d`` is
    gamma^(2 d m), and the leaf's ratio carries gamma^(2 (d - base_depth) m)."""
    def steps(r: dict[str, Any]) -> int:  # control steps from the root to a leaf
        return r["depth"] * int((r.get("tree") or {}).get("edge_steps", 1))

    for r in results:
        r["gamma_2d"] = gamma ** (2 * steps(r))
    base = next((r for r in results if r["depth"] == 0), None)
    if base is not None:
        for r in results:
            if r is base:
                continue
            r["ratio_to_depth0"] = {}
            for group in ("proposal",):
                Kn, Kd = load_gram(r, group), load_gram(base, group)
                idx = bootstrap_indices(Kn.shape[0], Kn.shape[1], bootstrap)
                r["ratio_to_depth0"][group] = ratio(Kn, Kd, idx)
    for group in ("leaf",):
        have = [r for r in results if group in r.get("gram", {})]
        if len({r["depth"] for r in have}) < 2:
            continue
        low = min(have, key=lambda r: r["depth"])
        for r in have:
            if r["depth"] == low["depth"]:
                continue
            Kn, Kd = load_gram(r, group), load_gram(low, group)
            idx = bootstrap_indices(Kn.shape[0], Kn.shape[1], bootstrap)
            r.setdefault("ratio_to_base", {})[group] = {
                **ratio(Kn, Kd, idx), "base_depth": low["depth"],
                "gamma_2d": gamma ** (2 * (steps(r) - steps(low)))}
