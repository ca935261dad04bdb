"""Render the results tables of docs/benchmarks.md, docs/learning.md and README.md from the data in
benchmarks/results/.

    python benchmarks/report.py            # rewrite every table in the docs from the data
    python benchmarks/report.py --check    # exit 1, naming each table, where the docs differ from the data

A table sits in a doc between two marker comments; the script owns what is between them:

    <!-- report:NAME -->
    ...rendered Markdown...
    <!-- /report -->

``NAME`` is a key of `BLOCKS`. Each block starts with the numbered commands that produced its data,
each with its card (device kind), JAX version and date; its tables refer to them by number.

The script names no results folder: it finds every ``manifest.json`` under the results folder, and
a manifest says what its folder holds and which blocks render it::

    {"card": "NVIDIA H100 80GB HBM3" | "cpu", "host": "host CPU", "jax": "0.11.2",
     "date": "...", "note": "...",                      # optional: defaults for every run
     "render": [{"block": "distill"}],                  # optional: the whole folder renders in a block
     "runs": {"<path below the folder>": {"date": "...", "command": "...", "note": "...",
                                          "render": [{"block": "NAME", "order": 1, ...}]}}}

A run is a learning run's folder (``config.yaml``, ``metrics.jsonl``: one line per iteration and per
evaluation; ``summary.json`` where the run completed) or a speed benchmark's JSON
(``env_throughput.py``, ``tree_throughput.py``, ...; ``FILE.json#NAME`` for one run of a file that
holds several under ``runs``). A speed JSON describes itself: its header (``device``, ``host``,
``jax``, ``date``, ``command``) gives the card, host, JAX version, date and command, and its
``rows`` the figures (a row with a ``superseded`` note is kept but not rendered); its manifest entry
holds only ``render``. Each ``render`` entry places the run in one block: ``order`` sorts the
block's runs; the other keys are the block's own (``group``, ``column``, ``row``, ``label``,
``table``, ``max_steps``; see each block's function). The command is shown as the manifest records
it.

Returns are the deterministic evaluation (``mode: mean``): mean ± std over seeds of each seed's mean
return. The script needs no JAX; it reads files only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any

import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = (ROOT / "docs" / "benchmarks.md", ROOT / "docs" / "learning.md", ROOT / "docs" / "variance.md",
        ROOT / "README.md")
MIB = 2**20
MANIFEST = "manifest.json"
_BLOCK = re.compile(r"(<!-- report:([\w.-]+) -->\n)(.*?)(<!-- /report -->)", re.S)


class ReportError(Exception):
    """Missing or malformed data, or a doc whose markers do not match the blocks."""


# --------------------------------------------------------------------------------------------- formats

def sig3(x: float | None) -> str:
    """``x`` to three significant figures with k/M suffixes: 1.50M, 438k, 37.9k, 939."""
    if x is None:
        return "-"
    units = ((1e6, "M"), (1e3, "k"), (1.0, ""))
    for i, (scale, suffix) in enumerate(units):
        v = abs(x) / scale
        if v >= 1 or scale == 1.0:
            digits = max(0, 2 - math.floor(math.log10(v))) if v else 0
            text = f"{v:.{digits}f}"
            if float(text) >= 1000 and i > 0:  # 999.7k rounds to 1.00M
                text, suffix = f"{v / 1000:.2f}", units[i - 1][1]
            return ("-" if x < 0 else "") + text + suffix
    raise AssertionError("unreachable")


def steps(x: float) -> str:
    """Env steps: 41k, 492k, 1.84M, 30.04M."""
    return f"{x / 1e3:.0f}k" if x < 1e6 else f"{x / 1e6:.2f}M"


def num(x: float | None, digits: int = 0) -> str:
    return "-" if x is None else f"{x:,.{digits}f}"


def mib(b: float | None) -> str:
    return "-" if not b else f"{b / MIB:,.0f}"


def when(date: str) -> str:
    """ISO timestamps as ``2026-12-14 05:56 UTC``; other text as it is."""
    m = re.fullmatch(r"(\d{4}-\d\d-\d\d)T(\d\d:\d\d):\d\d(?:\.\d+)?\+00:00", date)
    return f"{m[1]} {m[2]} UTC" if m else date


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *("| " + " | ".join(r) + " |" for r in rows)]


# ----------------------------------------------------------------------------------------------- data

def read_json(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReportError(f"{path} not found") from None
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not JSON ({e})") from None


@dataclasses.dataclass
class Source:
    """One command and what it ran on: the numbered entries at the top of a block."""

    command: str
    card: str
    jax: str
    date: str
    host: str = ""
    note: str = ""

    def card_text(self, short: bool = False) -> str:
        if self.card != "cpu":
            return self.card
        return "CPU, " + (self.host.split(" (")[0] if short else self.host)

    def line(self) -> str:
        text = f"`{self.command}`: {self.card_text()}, JAX {self.jax}, {when(self.date)}"
        return f"{text}. {self.note}" if self.note else text


def speed_run(results: pathlib.Path, rel: str) -> tuple[Source, list[dict]]:
    """The header and rendered rows of a speed benchmark's JSON (``FILE.json#NAME``: one run of a
    file that holds several under ``runs``)."""
    rel, _, name = rel.partition("#")
    data = read_json(results / rel)
    if name:
        if name not in data.get("runs", {}):
            raise ReportError(f"{results / rel}: no run {name!r}")
        data = data["runs"][name]
    try:
        src = Source(data["command"], data["device"], data["jax"], data["date"], data.get("host", ""),
                     data.get("note", ""))
    except KeyError as e:
        raise ReportError(f"{results / rel}: header has no {e}") from None
    return src, [r for r in data["rows"] if "superseded" not in r and "error" not in r]


@dataclasses.dataclass
class Eval:
    env_steps: int
    time: float
    mean: float
    std: float
    per_seed: list[float] | None


def read_jsonl(path: pathlib.Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        raise ReportError(f"{path} not found") from None
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not JSON lines ({e})") from None


def to_eval(r: dict) -> Eval:
    """An evaluation row: mean ± population std over the seeds' means (``per_seed_mean``); a row
    without per-seed means gives its ``return_mean`` and ``seed_std``."""
    seeds = r.get("per_seed_mean")
    if seeds:
        m = sum(seeds) / len(seeds)
        s = math.sqrt(sum((x - m) ** 2 for x in seeds) / len(seeds))
    else:
        m, s = float(r["return_mean"]), float(r["seed_std"])
    return Eval(int(r["env_steps"]), float(r["time"]), m, s, seeds)


def source(man: dict, run: dict, where: pathlib.Path) -> Source:
    """A run's `Source` from its manifest entry, with the manifest's top level as defaults."""
    try:
        return Source(run["command"], man["card"], man["jax"], run.get("date", man.get("date", "")),
                      man.get("host", ""), run.get("note", man.get("note", "")))
    except KeyError as e:
        raise ReportError(f"{where}: no {e}") from None


@dataclasses.dataclass
class Entry:
    """One ``render`` entry of a manifest: a run (``rel``, below the results folder) placed in a block."""

    rel: str
    spec: dict

    def __getitem__(self, key: str) -> Any:
        return self.spec[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.spec.get(key, default)


def manifests(results: pathlib.Path) -> list[tuple[pathlib.Path, dict]]:
    """Every manifest under ``results`` (folder, contents), in path order."""
    return [(p.parent, read_json(p)) for p in sorted(results.rglob(MANIFEST))]


def entries(results: pathlib.Path, block: str) -> list[Entry]:
    """The runs that the manifests place in ``block``, sorted by their ``order``."""
    out = []
    for folder, man in manifests(results):
        base = folder.relative_to(results).as_posix()
        for key, run in man.get("runs", {}).items():
            out += [Entry(f"{base}/{key}", spec) for spec in run.get("render", []) if spec["block"] == block]
    return sorted(out, key=lambda e: e.get("order", 0))


def folders(results: pathlib.Path, block: str) -> list[tuple[str, dict]]:
    """The folders whose manifest places the whole folder in ``block``: (folder below ``results``,
    manifest)."""
    return [(folder.relative_to(results).as_posix() + "/", man) for folder, man in manifests(results)
            if any(spec["block"] == block for spec in man.get("render", []))]


class Run:
    """A learning run's folder: its config, evaluations (deterministic mode), training rows, summary."""

    def __init__(self, results: pathlib.Path, rel: str):
        self.rel, self.dir = rel, results / rel
        if not (self.dir / "config.yaml").is_file():
            raise ReportError(f"{self.dir}: no config.yaml")
        self.cfg = yaml.safe_load((self.dir / "config.yaml").read_text())
        tree, train = self.cfg.get("tree", {}), self.cfg.get("train", {})
        self.task = self.cfg["task"]
        self.depth = int(tree.get("depth", 0))
        self.variant = tree.get("variant", "C") if self.depth else ""
        self.seeds = int(train.get("num_seeds", 1))
        self.iterations_per_call = int(train.get("iterations_per_call", 1))
        b = list(tree.get("branching", [8])) if self.depth else []
        self.branching = (b + b[-1:] * self.depth)[: self.depth]
        self.max_width = int(tree.get("max_width", 0))
        self.distill_coef = float(tree.get("distill_coef", 0.0))  # a config without it: no distillation
        self.evals, self.trains = self._metrics()
        path = self.dir / "summary.json"
        self.summary = read_json(path) if path.is_file() else None
        self.source = self._source(results)

    def _metrics(self) -> tuple[list[Eval], list[dict]]:
        self.rows = read_jsonl(self.dir / "metrics.jsonl")
        trains = [r for r in self.rows if r["kind"] == "train"]
        return self.mode_evals("mean"), trains

    def mode_evals(self, mode: str) -> list[Eval]:
        """The evaluations of one mode (``mean``, ``sample``, ``proposal``), in their order."""
        return [to_eval(r) for r in self.rows if r["kind"] == "eval" and r["mode"] == mode]

    def _source(self, results: pathlib.Path) -> Source:
        for parent in self.dir.parents:
            if (parent / MANIFEST).is_file():
                man = read_json(parent / MANIFEST)
                key = self.dir.relative_to(parent).as_posix()
                if key not in man.get("runs", {}):
                    raise ReportError(f"{parent / MANIFEST} says nothing of run {key}")
                return source(man, man["runs"][key], parent / MANIFEST)
            if parent == results:
                break
        raise ReportError(f"{self.dir}: no {MANIFEST} above it")

    @property
    def name(self) -> str:
        return self.dir.name

    def task_steps_per_decision(self) -> int:
        """Tree edges (level widths capped at ``max_width``, each node stepped once per child) + the
        executed step."""
        edges, width = 0, 1
        for b in self.branching:
            edges += width * b
            width = min(width * b, self.max_width) if self.max_width else width * b
        return edges + 1

    def shape(self) -> str:
        return "x".join(map(str, self.branching)) if self.depth else "-"

    @property
    def complete(self) -> bool:
        return self.summary is not None

    def decisions_per_s(self) -> float | None:
        """The summary's rate (all seeds), else the harmonic mean of the logged rates after the first."""
        if self.summary:
            return self.summary.get("steps_per_s")
        rates = [float(r["sps"]) for r in self.trains[1:]]
        return len(rates) / sum(1 / r for r in rates) if rates else None

    def first_call_s(self) -> float | None:
        s = self.summary or {}
        return s.get("first_iteration_s") or s.get("first_call_s")

    def env_steps(self) -> int:
        if self.summary:
            return self.summary["env_steps_per_seed"]
        return int(float(self.trains[-1]["env_steps"])) if self.trains else 0

    def wall_s(self) -> float | None:
        if self.summary:
            return self.summary["wall_time_s"]
        return float(self.trains[-1]["time"]) if self.trains else None

    def final(self) -> Eval | None:
        return self.evals[-1] if self.evals else None

    def final_sample(self) -> Eval | None:
        """The last evaluation of the stochastic policy (mode ``sample``), mean and std over seeds."""
        rows = self.mode_evals("sample")
        return rows[-1] if rows else None


# --------------------------------------------------------------------------------------------- tables

class Sources:
    """The numbered commands at the top of a block, in the order the tables first cite them."""

    def __init__(self) -> None:
        self.items: list[tuple[Source, list[str]]] = []

    def ref(self, src: Source, run: str = "") -> str:
        """The number of ``src`` (listed now if it is new); ``run`` (a run folder) is listed under it."""
        for i, (s, runs) in enumerate(self.items):
            if s == src:
                if run:
                    runs.append(run)
                return str(i + 1)
        self.items.append((src, [run] if run else []))
        return str(len(self.items))

    def lines(self) -> list[str]:
        out = []
        for i, (s, runs) in enumerate(self.items):
            folders: dict[str, list[str]] = {}
            for r in runs:
                folder, _, name = r.rpartition("/")
                folders.setdefault(folder, []).append(name)
            where = "; ".join(f"`{f}/`: {', '.join(n)}" for f, n in folders.items())
            line = s.line() + ("" if s.line().endswith(".") else ".")
            out.append(f"{i + 1}. {line}" + (f" Data: {where}." if runs else ""))
        return out


def cell(e: Eval | None, seeds: int, time: bool = True, at: bool = False) -> str:
    """``mean ± std`` over seeds (the mean alone for one seed), with env steps and/or time after it."""
    if e is None:
        return "-"
    text = f"{e.mean:.1f}" if seeds == 1 else f"{e.mean:.1f} ± {e.std:.1f}"
    extra = ([steps(e.env_steps)] if at else []) + ([f"{e.time:.0f} s"] if time else [])
    return f"{text} ({', '.join(extra)})" if extra else text


def runs_table(runs: Sequence[Run], srcs: Sources, memory: bool = True) -> list[str]:
    """One row per run: what it cost and where it ended."""
    head = ["run", "cmd", "seeds", "tree", "task steps / decision", "decisions/s (all seeds)",
            "first call (s)", "compile (s): iteration, eval", *(["peak MiB"] if memory else []),
            "wall-clock (s)", "env steps per seed", "final return per seed (`mean`, deterministic)",
            "final return (`sample`, stochastic)"]
    rows = []
    for r in runs:
        f = r.final()
        comp = (r.summary or {}).get("compile_s") or {}
        rows.append([r.name, srcs.ref(r.source, r.rel), str(r.seeds),
                     f"{r.variant} {r.shape()}" if r.depth else "-", str(r.task_steps_per_decision()),
                     sig3(r.decisions_per_s()), num(r.first_call_s()),
                     f"{comp['iteration']:.0f}, {comp['evaluate']:.0f}" if comp else "-",
                     *([mib((r.summary or {}).get("peak_device_bytes"))] if memory else []),
                     num(r.wall_s()), steps(r.env_steps()) + ("" if r.complete else " (cut)"),
                     ", ".join(f"{x:.0f}" for x in f.per_seed) if f and f.per_seed else "-",
                     cell(r.final_sample(), r.seeds, time=False)])
    return markdown_table(head, rows)


@dataclasses.dataclass
class Group:
    """Rows of a curve table: ``columns`` maps a column title to the runs whose evaluations fill it."""

    label: str
    columns: dict[str, list[str]]
    max_steps: float = math.inf


def curve_table(results: pathlib.Path, groups: Sequence[Group], titles: Sequence[str]) -> list[str]:
    """Evaluations side by side: per group, one row per env-step count that any of its runs evaluated at."""
    rows = []
    for g in groups:
        cols = {t: [Run(results, rel) for rel in g.columns.get(t, [])] for t in titles}
        points = sorted({e.env_steps for runs in cols.values() for r in runs for e in r.evals
                         if e.env_steps <= g.max_steps})
        for i, p in enumerate(points):
            hits = {t: [(e, r.seeds) for r in cols[t] for e in r.evals if e.env_steps == p] for t in titles}
            rows.append([g.label if i == 0 else "", steps(p),
                         *(cell(*hits[t][0]) if hits[t] else "" for t in titles)])
    return markdown_table(["task", "env steps per seed", *titles], rows)


def index_table(results: pathlib.Path, columns: dict[str, str]) -> list[str]:
    """Runs side by side (``{title: run}``), one row per evaluation in its order."""
    runs = {t: Run(results, rel) for t, rel in columns.items()}
    rows = [[str(i + 1), *(cell(r.evals[i], r.seeds, at=True) if i < len(r.evals) else ""
                           for r in runs.values())] for i in range(max(len(r.evals) for r in runs.values()))]
    return markdown_table(["evaluation", *(f"{t}: return (env steps, time)" for t in columns)], rows)


def block_text(srcs: Sources, *tables: list[str]) -> str:
    out = srcs.lines()
    for t in tables:
        out += ["", *t]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------- blocks

def one(results: pathlib.Path, block: str, **match: Any) -> Entry:
    """The one run that the manifests place in ``block`` (with ``match``'s keys equal)."""
    found = [e for e in entries(results, block) if all(e.get(k) == v for k, v in match.items())]
    if len(found) != 1:
        what = ", ".join(f"{k}={v}" for k, v in match.items())
        raise ReportError(f"{len(found)} runs for block {block}{' (' + what + ')' if what else ''} in the "
                          f"manifests under {results} (want one)")
    return found[0]


def some(results: pathlib.Path, block: str, **match: Any) -> list[Entry]:
    found = [e for e in entries(results, block) if all(e.get(k) == v for k, v in match.items())]
    if not found:
        raise ReportError(f"no run for block {block} in the manifests under {results}")
    return found


def _env_table(results: pathlib.Path, block: str) -> str:
    srcs, rows = Sources(), []
    for e in some(results, block):
        src, data = speed_run(results, e.rel)
        ref = srcs.ref(src)
        rows += [[ref, r["task"], str(r["batch_size"]), str(r["n_substeps"]), num(r["task_sps"]),
                  num(r["mjx_sps"]), f"{r['ratio']:.3f}", f"{r['task_compile_s']:.1f}",
                  f"{r['mjx_compile_s']:.1f}"] for r in data]
    return block_text(srcs, markdown_table(
        ["cmd", "task", "batch", "substeps", "task steps/s", "mjx steps/s (x substeps)", "ratio task/mjx",
         "compile task (s)", "compile mjx (s)"], rows))


def env_gpu(results: pathlib.Path) -> str:
    """`env_throughput.py` on a GPU: one row per task and batch, files in their ``order``."""
    return _env_table(results, "env-gpu")


def env_cpu(results: pathlib.Path) -> str:
    """The CPU rows, as `env_gpu` renders the GPU ones."""
    return _env_table(results, "env-cpu")


def model_edits_cpu(results: pathlib.Path) -> str:
    srcs = Sources()
    src, data = speed_run(results, one(results, "model-edits-cpu").rel)
    ref = srcs.ref(src)
    rows = [[ref, r["task"], f"`{r['edit']}`", str(r["batch_size"]), num(r["with_sps"]),
             num(r["without_sps"]), f"{r['speedup']:.2f}"] for r in data]
    return block_text(srcs, markdown_table(["cmd", "task", "edit", "batch", "steps/s with all edits",
                                            "steps/s without this edit", "speed-up from the edit"], rows))


def tree_gpu(results: pathlib.Path) -> str:
    srcs, rows = Sources(), []
    for e in some(results, "tree-gpu"):
        src, data = speed_run(results, e.rel)
        ref = srcs.ref(src)
        for r in data:
            tree = "edges" in r  # the depth-0 row times training only
            ratio = f"{r['ratio']:.3f}" if tree else "-"
            rows.append([ref, str(r["depth"]), "x".join(map(str, r["branching"])) or "-",
                         str(r["max_width"] or "-"), "x".join(map(str, r.get("widths", []))) or "-",
                         str(r.get("edges", "-")), num(r.get("tree_eps")), num(r.get("mjx_eps")),
                         f"**{ratio}**" if tree and r["ratio"] >= 0.8 else ratio,
                         num(r.get("train_dps")), num(r["expand_bytes"] / MIB, 1) if tree else "-",
                         num(r["iteration_bytes"] / MIB, 1) if "iteration_bytes" in r else "-",
                         num(r["device_peak_bytes"] / MIB, 1)])
    return block_text(srcs, markdown_table(
        ["cmd", "d", "branching", "max width", "level widths", "edges / decision", "tree edges/s",
         "bare mjx edges/s", "ratio", "train decisions/s", "expand MiB", "iteration MiB",
         "device peak MiB (running max)"], rows))


PHASES = ("physics", "collect", "update", "iteration", "loop", "overlap")


def train_speed_gpu(results: pathlib.Path) -> str:
    """``table: profile``: the profiled run (its phases and heaviest kernels); ``table: variants``:
    the runs of ``--variants``."""
    srcs = Sources()
    src, (prof,) = speed_run(results, one(results, "train-speed-gpu", table="profile").rel)
    src2, variants = speed_run(results, one(results, "train-speed-gpu", table="variants").rel)
    rows = []
    for ref, label, r in [(srcs.ref(src), "default (profiled)", prof),
                          *((srcs.ref(src2), f"`{v['xla_flags']}`" if v["xla_flags"] else "default", v)
                            for v in variants)]:
        rows.append([ref, label, *(num(r.get(f"{k}_ms"), 1) for k in PHASES), num(r["iteration_sps"]),
                     num(r["overlap_sps"]), num(r.get("kernels_per_iteration")),
                     num(r["device_peak_bytes"] / MIB)])
    kernels = []
    for k in prof["profile"]["top_kernels"][:13]:
        name = re.sub(r"^void |\(anonymous namespace\)::", "", k["name"]).split("(")[0].split("<")[0]
        name = name[:48] + "..." if len(name) > 48 else name
        kernels.append([f"{k['s_per_iteration'] * 1e3:.2f}", num(k["calls_per_iteration"]), f"`{name}`"])
    return block_text(srcs, markdown_table(
        ["cmd", "variant", *(f"{k} ms" for k in PHASES[:4]), "loop ms/iter", "overlap ms/iter",
         "iteration env steps/s", "overlap env steps/s", "kernels/iter", "device peak MiB"], rows),
        markdown_table(["kernel ms / iteration (cmd 1)", "launches / iteration", "kernel"], kernels))


def train_speed_cpu(results: pathlib.Path) -> str:
    """``table: phases`` (the phases by seeds), ``scan`` (``--loop`` runs with the scan phase) and
    ``calls`` (`stmax train` by ``train.iterations_per_call``)."""
    srcs = Sources()
    src, data = speed_run(results, one(results, "train-speed-cpu", table="phases").rel)
    ref = srcs.ref(src)
    phases = [[ref, str(r["seeds"]), str(r["envs"]), *(num(r[f"{k}_ms"], 1) for k in PHASES),
               num(r["iteration_sps"])] for r in data]
    scans = []
    for e in some(results, "train-speed-cpu", table="scan"):
        src, data = speed_run(results, e.rel)
        ref = srcs.ref(src)
        scans += [[ref, str(r["loop"]), *(num(r.get(f"{k}_ms"), 1)
                                          for k in ("iteration", "chain", "loop", "overlap", "scan")),
                   num(r["scan_sps"])] for r in data]
    src, data = speed_run(results, one(results, "train-speed-cpu", table="calls").rel)
    ref = srcs.ref(src)
    calls = [[ref, str(r["iterations_per_call"]), num(r["steps_per_s"]), num(r["first_call_s"], 1)]
             for r in data]
    return block_text(srcs,
                      markdown_table(["cmd", "seeds", "envs per seed", *(f"{k} ms" for k in PHASES[:4]),
                                      "loop ms/iter", "overlap ms/iter", "iteration env steps/s"], phases),
                      markdown_table(["cmd", "--loop", "iteration ms", "chain ms/iter", "loop ms/iter",
                                      "overlap ms/iter", "scan ms/iter", "scan env steps/s"], scans),
                      markdown_table(["cmd", "K (train.iterations_per_call)", "env steps/s",
                                      "first call (s)"], calls))


def scaling_cpu(results: pathlib.Path) -> str:
    """The sharded training iteration on simulated CPU devices: `benchmarks/scaling.py`'s rows."""
    srcs = Sources()
    rel = one(results, "scaling-cpu").rel
    src, data = speed_run(results, rel)
    src.note = src.note[:1].upper() + src.note[1:]
    flags = read_json(results / rel).get("xla_flags")
    if flags:
        src.note = f"{src.note}; XLA_FLAGS `{flags}`" if src.note else f"XLA_FLAGS `{flags}`"
    ref = srcs.ref(src)
    rows = [[ref, r["task"], str(r["depth"]), r["branching"] or "-",
             f"{r['distill_coef']:g}" if r["depth"] else "-", str(r["devices"]), str(r["envs"]),
             num(r["decisions_per_s"]), num(r["env_steps_per_s"]), f"{r['efficiency']:.3f}",
             f"{r['iteration_s']:.4f}", num(r["compile_s"], 1)] for r in data]
    return block_text(srcs, markdown_table(
        ["cmd", "task", "d", "branching", "`tree.distill_coef`", "devices", "E", "decisions/s",
         "env steps/s", "efficiency", "iteration (s)", "compile (s)"], rows))


def noted_rows(results: pathlib.Path, block: str, row: Callable[[str, dict], list[str]]
               ) -> tuple[Sources, list[list[str]]]:
    """The rows (``row(ref, record)``) of every file of ``block``, in their ``order``, each file's
    source with its manifest entry's ``note`` (e.g. how its run was trained) added."""
    srcs, rows = Sources(), []
    for e in some(results, block):
        src, data = speed_run(results, e.rel)
        if e.get("note"):
            src.note = f"{src.note} {e['note']}".strip()
        ref = srcs.ref(src)
        rows += [row(ref, r) for r in data]
    return srcs, rows


def lookahead(results: pathlib.Path) -> str:
    """`benchmarks/lookahead.py`: a tree at evaluation on trained runs, one row per (run, shape),
    files in their ``order``; each file's manifest entry names how its run was trained (``note``)."""
    srcs, rows = noted_rows(results, "lookahead", lambda ref, r: [
        ref, r["task"], r["mode"], r["factor"], r["shape"], str(r["task_steps_per_decision"]),
        f"{r['lookahead_s']:.2f}", f"{r['return_mean']:.1f} ± {r['return_std']:.1f}",
        f"{r['return_iqm']:.1f}"])
    return block_text(srcs, markdown_table(
        ["cmd", "task", "mode", "factor", "tree at evaluation (K, edge steps m, beta)",
         "task steps / decision", "look-ahead (s)", "return (mean ± std over episodes)", "IQM"], rows))


def mixing(results: pathlib.Path) -> str:
    """`benchmarks/mixing.py`: the behaviour's mixing on trained runs, one row per (run, behaviour,
    hold, feature), files in their ``order``; each file's manifest entry names how its run was
    trained (``note``)."""
    srcs, rows = noted_rows(results, "mixing", lambda ref, r: [
        ref, r["task"], r["behaviour"], str(r["hold"]), r["feature"], f"{r['peak_s']:.2f}",
        f"{r['rate']:.3f} [{r['rate_ci'][0]:.3f}, {r['rate_ci'][1]:.3f}]", f"{r['half_s']:.3f}",
        *(f"{r[f'b{d}']:.3f}" for d in (1, 2, 4))])
    return block_text(srcs, markdown_table(
        ["cmd", "task", "behaviour", "hold m", "feature", "peak (s)", "lambda per control step [95%]",
         "half-life (s)", "(gamma lambda)^(2 d m), d = 1", "d = 2", "d = 4"], rows))


def learning_gpu_depth0(results: pathlib.Path) -> str:
    """Depth 0 on the GPU: a runs table of every run, in ``order``, and the evaluations side by side
    of the runs with a ``column`` (its title)."""
    found = some(results, "learning-gpu-depth0")
    srcs = Sources()
    table = runs_table([Run(results, e.rel) for e in found], srcs)
    columns = {e["column"]: e.rel for e in found if e.get("column")}
    return block_text(srcs, table, index_table(results, columns))


def _groups(found: Sequence[Entry]) -> list[Group]:
    """Curve-table groups from render entries: ``group`` (row label), ``column`` (its title),
    ``max_steps`` (optional), in the entries' order."""
    groups: dict[str, Group] = {}
    for e in found:
        g = groups.setdefault(e["group"], Group(e["group"], {}, e.get("max_steps", math.inf)))
        g.columns.setdefault(e["column"], []).append(e.rel)
    return list(groups.values())


def _by_depth(results: pathlib.Path, groups: Sequence[Group], memory: bool = True) -> str:
    titles = list(dict.fromkeys(t for g in groups for t in g.columns))
    srcs = Sources()
    runs = [Run(results, rel) for g in groups for t in titles for rel in g.columns.get(t, [])]
    return block_text(srcs, runs_table(runs, srcs, memory), curve_table(results, groups, titles))


def learning_gpu_depth(results: pathlib.Path) -> str:
    """Learning by depth on the GPU: a group per task, a column per depth."""
    return _by_depth(results, _groups(some(results, "learning-gpu-depth")))


def learning_cpu_depth(results: pathlib.Path) -> str:
    """Learning by depth with the CPU preset (no device memory column)."""
    return _by_depth(results, _groups(some(results, "learning-cpu-depth")), memory=False)


def smoke_cpu(results: pathlib.Path) -> str:
    """Short CPU-preset runs of the new tasks: the training reward per step and the evaluation returns,
    first against last."""
    srcs, rows = Sources(), []

    def span(evals: Sequence[Eval]) -> str:
        if not evals:
            return "-"
        a, b = evals[0], evals[-1]
        return f"{a.mean:.1f} ({steps(a.env_steps)}) -> {b.mean:.1f} ({steps(b.env_steps)})"

    for e in some(results, "smoke-cpu"):
        run = Run(results, e.rel)
        if not run.trains:
            raise ReportError(f"{run.dir}: no training rows")
        reward = [float(r["reward_mean"]) for r in run.trains]
        tenth = max(1, len(reward) // 10)
        rows.append([run.task, srcs.ref(run.source, run.rel), steps(run.env_steps()), num(run.wall_s()),
                     sig3(run.decisions_per_s()),
                     f"{sum(reward[:tenth]) / tenth:.3f} -> {sum(reward[-tenth:]) / tenth:.3f}",
                     span(run.evals), span(run.mode_evals("sample"))])
    head = ["task", "cmd", "env steps", "wall-clock (s)", "env steps/s",
            "training reward per step, first -> last tenth of the iterations",
            "`mean` return (env steps), first -> last evaluation", "`sample` return, first -> last"]
    return block_text(srcs, markdown_table(head, rows))


def readme_runs(results: pathlib.Path) -> str:
    """The README's command: a learning run (its folder) and speed runs (rows of ``preset``,
    ``env_steps_per_seed``, ``wall_time_s``, ``final_return``), in ``order``."""
    srcs, rows = Sources(), []
    for e in some(results, "readme-commands"):
        if (results / e.rel).is_dir():
            gpu = Run(results, e.rel)
            best = max(gpu.evals, key=lambda x: x.mean)
            preset = "cpu" if gpu.source.card == "cpu" else "gpu"
            rows.append([srcs.ref(gpu.source, gpu.rel), preset, steps(gpu.env_steps()),
                         num(gpu.first_call_s()), num(gpu.wall_s()), sig3(gpu.decisions_per_s()),
                         f"{gpu.evals[-1].mean:.1f}", f"{best.mean:.1f} ({steps(best.env_steps)})"])
            continue
        src, data = speed_run(results, e.rel)
        ref = srcs.ref(src)
        rows += [[ref, r["preset"], steps(r["env_steps_per_seed"]), "-", num(r["wall_time_s"]), "-",
                  f"{r['final_return']:.0f}", "-"] for r in data]
    return block_text(srcs, markdown_table(["cmd", "preset", "env steps", "first call (s)",
                                            "training wall-clock (s)", "env steps/s", "final return",
                                            "best return (at)"], rows))


# the equal-compute study's arms (benchmarks/compute_study.py) as the tables name them
STUDY_ARMS = {"ppo": "PPO", "ppo-wide": "PPO, more envs (the tree's task steps)",
              "ppo-wide1": "PPO, more envs (tree m = 1's task steps)",
              "tree-m1": "tree, m = 1", "tree-m": "tree, m", "tree-random": "tree, beta 0.001",
              "ppo+tree": "PPO + tree at evaluation"}


def _iqm(v: Sequence[float]) -> str:
    return f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}]"


def _versus(v: dict) -> str:
    """PPO's IQM [CI]; P(arm > PPO) [CI]; "not separated" where the arm's and PPO's intervals overlap."""
    p = v["p_improvement"]
    return (f"{_iqm(v['ppo_iqm'])}; {p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}]"
            + ("" if v["separated"] else "; not separated"))


def _study(results: pathlib.Path, block: str) -> tuple[Sources, list[tuple[Source, dict]]]:
    srcs, found = Sources(), []
    for e in some(results, block):
        data = read_json(results / e.rel)
        try:
            # the card is the one the arms trained on (the report may run elsewhere)
            trained = sorted({c for cards in data.get("trained_on", {}).values() for c in cards})
            card, host = ((", ".join(trained), "") if trained and trained != ["cpu"]
                          else (data["device"], data.get("host", "")))  # CPU arms: the report's host
            src = Source(data["command"], card, data["jax"], data["date"], host, e.get("note", ""))
            data["modes"]["mean"]["tasks"]
        except KeyError as err:
            raise ReportError(f"{results / e.rel}: no {err}") from None
        srcs.ref(src)
        found.append((src, data))
    return srcs, found


def compute_study(results: pathlib.Path) -> str:
    """`benchmarks/compute_study.py --report --json`: per task and evaluation mode, every arm's IQM
    over seeds with its 95% interval, and against PPO at equal env steps (the ppo arm) and at equal
    task steps (ppo-wide at the arm's task steps): PPO's IQM there and P(arm > PPO), "not
    separated" where the two intervals overlap."""
    srcs, found = _study(results, "compute-study")
    tables = []
    for src, data in found:
        ref = srcs.ref(src)
        for mode, what in (("mean", "deterministic"), ("sample", "stochastic")):
            for task, rows in data["modes"].get(mode, {}).get("tasks", {}).items():
                a = data["arms"][task]
                views = ("env", "task", "time") if any("vs_ppo_time" in r for r in rows) else ("env", "task")
                body = []
                for r in rows:
                    cells = [ref, STUDY_ARMS.get(r["arm"], r["arm"]), str(r["seeds"]),
                             steps(r["env_steps"]), steps(r["task_steps"]), _iqm(r["iqm"])]
                    for view in views:
                        v = r.get(f"vs_ppo_{view}")
                        cells.append("-" if v is None else _versus(v))
                    body.append(cells)
                shape = f"K = {'x'.join(map(str, a['branching']))}, m = {a['edge_steps']}"
                tables.append([f"{task}, {what} evaluation (tree: {shape})", "",
                               *markdown_table(["cmd", "arm", "seeds", "env steps", "task steps",
                                                "IQM [95% CI]", "PPO at equal env steps; P(arm > PPO)",
                                                "PPO at equal task steps; P(arm > PPO)",
                                                *(["PPO at equal seconds; P(arm > PPO)"]
                                                  if len(views) == 3 else [])], body)])
    return block_text(srcs, *tables)


def ratio_study(results: pathlib.Path) -> str:
    """`benchmarks/ratio_study.py --report`: per task, every arm's deterministic return at the
    study's budget, IQM over seeds with its 95% interval, and P(arm > the defaults' arm of its
    estimator) with its interval, "not separated" where the two IQM intervals overlap."""
    srcs, tables = Sources(), []
    for e in some(results, "ratio"):
        data = read_json(results / e.rel)
        try:
            trained = [c for c in data["trained_on"] if c != "cpu"]
            src = Source(data["command"], ", ".join(trained) or data["device"], data["jax"],
                         data["date"], "" if trained else data.get("host", ""), e.get("note", ""))
            by_task = data["tasks"]
        except KeyError as err:
            raise ReportError(f"{results / e.rel}: no {err}") from None
        ref = srcs.ref(src)
        for task, rows in by_task.items():
            body = []
            for r in rows:
                v = r.get("vs_defaults")
                vs = "(defaults)" if v is None else (
                    "{:.2f} [{:.2f}, {:.2f}]".format(*v["p_improvement"])
                    + ("" if v["separated"] else "; not separated"))
                body.append([ref, r["estimator"], r["ratio_clip"], r["update_leaf"], str(r["seeds"]),
                             steps(r["env_steps"]), _iqm(r["iqm"]), vs])
            tables.append([f"{task}, deterministic evaluation at the budget (depth 2, "
                           "K = 8x2)", "",
                           *markdown_table(["cmd", "estimator", "ppo.ratio_clip", "tree.update_leaf",
                                            "seeds", "env steps", "IQM [95% CI]",
                                            "P(arm > parts, current) [95% CI]"], body)])
    return block_text(srcs, *tables)


def headline(results: pathlib.Path) -> str:
    """The README's results: per task of the equal-compute study (`compute_study`), the final
    deterministic return's IQM [95% CI] over seeds of PPO, the tree trained with one control step
    per edge and with held edges, PPO given the held-edge tree's task steps (more envs) and PPO
    planning with the tree at evaluation, each at the study's budget. A tree cell compares with PPO
    at equal env steps and at equal task steps: above, below, or "=" where the intervals overlap
    (not separated)."""
    _, found = _study(results, "compute-study")

    def versus(arm: dict, view: str) -> str:
        v = arm.get(f"vs_ppo_{view}")
        if v is None:
            return "-"
        if not v["separated"]:
            return "="
        return "above" if arm["iqm"][0] > v["ppo_iqm"][0] else "below"

    def tree_cell(arm: dict | None) -> str:
        if arm is None:
            return "-"
        return (f"{_iqm(arm['iqm'])} ({steps(arm['task_steps'])}); env: {versus(arm, 'env')}, "
                f"task: {versus(arm, 'task')}")

    def plan_cell(task: str, src: Source, by: dict) -> str:
        """PPO + tree at evaluation: this study's arm, else one of another study of the task on the
        same card with a PPO run of its own, against which it is then compared."""
        if "ppo+tree" in by:
            return f"{_iqm(by['ppo+tree']['iqm'])}; env: {versus(by['ppo+tree'], 'env')}"
        for other, data in found:
            arms = {r["arm"]: r for r in data["modes"]["mean"]["tasks"].get(task, [])}
            if other is not src and other.card == src.card and {"ppo", "ppo+tree"} <= set(arms):
                return (f"{_iqm(arms['ppo+tree']['iqm'])}; env: {versus(arms['ppo+tree'], 'env')} "
                        f"against its own PPO run, {_iqm(arms['ppo']['iqm'])} ({other.date[:10]})")
        return "-"

    rows = []
    for src, data in found:
        for task, arms in data["modes"]["mean"]["tasks"].items():
            by = {r["arm"]: r for r in arms}
            if not {"ppo", "tree-m", "ppo-wide"} <= set(by):
                continue
            a = data["arms"][task]
            rows.append([task, src.card_text(short=True), src.date[:10], str(by["tree-m"]["seeds"]),
                         steps(by["ppo"]["env_steps"]),
                         f"K = {'x'.join(map(str, a['branching']))}, m = {a['edge_steps']}",
                         _iqm(by["ppo"]["iqm"]), tree_cell(by.get("tree-m1")), tree_cell(by["tree-m"]),
                         f"{_iqm(by['ppo-wide']['iqm'])} ({steps(by['ppo-wide']['task_steps'])})",
                         plan_cell(task, src, by)])
    return "\n".join(markdown_table(
        ["task", "card", "date", "seeds", "env steps per seed", "tree", "PPO", "tree, m = 1, trained",
         "tree, m, trained", "PPO, more envs", "PPO + tree at evaluation"], rows)) + "\n"


def estimators_gpu(results: pathlib.Path) -> str:
    """The tree's estimators and ablations at the CPU preset, 5 seeds: return by evaluation mode."""
    return _estimator_tables(results, "estimators-gpu", "16")


def estimators_gpu_config(results: pathlib.Path) -> str:
    """The estimators at depth 1 with the GPU configs, 5 seeds."""
    return _estimator_tables(results, "estimators-gpu-config", "128")


def _estimator_tables(results: pathlib.Path, name: str, episodes: str) -> str:
    """A table per ``group`` (the task), a row per run (``label``), in ``order``."""
    srcs, groups = Sources(), {}
    for e in some(results, name):
        groups.setdefault(e["group"], []).append(e)
    tables = []
    for task, found in groups.items():
        body = []
        for e in found:
            run = Run(results, e.rel)
            ref = srcs.ref(run.source, run.rel)
            det, sto, alone = (run.mode_evals(m) for m in ("mean", "sample", "proposal"))
            if not det:
                raise ReportError(f"{run.dir}: no evaluation")
            half = min(det, key=lambda x: abs(x.env_steps - det[-1].env_steps / 2))
            ent = [float(r["candidate_entropy"]) for r in run.trains
                   if r.get("candidate_entropy") is not None]
            body.append([e["label"], ref, cell(half, run.seeds, time=False, at=True),
                         cell(det[-1], run.seeds, time=False, at=True),
                         cell(sto[-1] if sto else None, run.seeds, time=False),
                         cell(alone[-1] if alone else None, run.seeds, time=False),
                         f"{ent[-1]:.2f}" if ent else "-",
                         str((run.summary or {}).get("task_steps_per_decision", "-")),
                         steps(run.env_steps()) + ("" if run.complete else " (cut)")])
        tables.append([f"**{task}** (return, mean ± std over 5 seeds of each seed's {episodes} episodes)", "",
                       *markdown_table(["run", "cmd", "`mean`, at ½ budget", "`mean`, at the end",
                                        "`sample`, at the end", "`proposal` alone, at the end",
                                        "candidate entropy (last iteration)", "task steps / decision",
                                        "env steps per seed"],
                                       body)])
    return block_text(srcs, *tables)


# The distillation plan's results (`python benchmarks/gpu_plan.py distill --runs RUNS`): each folder
# whose manifest renders the whole folder in ``distill`` (``"render": [{"block": "distill"}]``), and
# RUNS unpacked as DISTILL[0] with or without a manifest. A folder holds ``JOB/learning.json`` per
# job; a run's command is its manifest entry's (``JOB/RUN``), else the one plan.json records.
DISTILL = ("gpu/distill/",)


def _plan_runs(task: str, best: int) -> list[tuple[str, str, str]]:
    """(row label, job, run folder) of one task of the distillation plan, in table order."""
    import gpu_plan

    name, shape = task.split("-")[0], "x".join(["8", "2", "2"][:best])
    rows = [("depth 0 (PPO)", f"{name}-base", f"{task}-depth0")]
    for depth, label in ((1, "depth 1, K=8"), (best, f"depth {best}, {shape}")):
        rows.append((label, f"{name}-base", f"{task}-depth{depth}"))
        rows += [(f"{label}, distill {c:g}", f"{name}-distill{c:g}", f"{task}-depth{depth}-distill{c:g}")
                 for c in gpu_plan.DISTILL_COEFS]
    return rows


def _curve_cell(c: dict | None, at: bool = False) -> str:
    """A learning.json curve's last evaluation, mean ± std over seeds (``at``: and its env steps)."""
    if not c or not c.get("mean"):
        return "-"
    text = f"{c['mean'][-1]:.1f} ± {c['std'][-1]:.1f}"
    return f"{text} ({steps(c['env_steps'][-1])})" if at else text


def _half(c: dict | None) -> dict | None:
    """``c`` cut at its evaluation nearest half of its last one's env steps."""
    if not c or not c.get("mean"):
        return None
    n = min(range(len(c["env_steps"])), key=lambda i: abs(c["env_steps"][i] - c["env_steps"][-1] / 2))
    return {k: c[k][: n + 1] for k in ("env_steps", "mean", "std")}


def distill(results: pathlib.Path) -> str:
    """Tree return and tree-free (proposal) return, with and without distillation, against depth 0
    at equal env steps: the distillation plan of `benchmarks/gpu_plan.py`."""
    present = [(d, read_json(results / d / MANIFEST) if (results / d / MANIFEST).is_file() else {})
               for d in DISTILL if (results / d).is_dir()]
    present += [f for f in folders(results, "distill") if f[0] not in DISTILL]
    if not present:
        return (f"No results yet: `python benchmarks/gpu_plan.py distill --runs RUNS` trains them; "
                f"RUNS unpacked as `benchmarks/results/{DISTILL[0]}` renders here.\n")
    srcs, tables = Sources(), []
    for folder, man in present:
        tables += _distill_tables(results, folder, man, srcs)
    return block_text(srcs, *tables)


def _distill_tables(results: pathlib.Path, folder: str, man: dict, srcs: Sources) -> list[list[str]]:
    """The distillation tables of one results folder, a table per task."""
    import gpu_plan

    base = results / folder
    # each job's learning.py arguments as run (plan.json), else as the plan defines them
    ran = read_json(base / "plan.json").get("jobs", {}) if (base / "plan.json").is_file() else {}
    plan = {**dict(gpu_plan.PLANS["distill"]), **ran}
    data = {job: read_json(base / job / "learning.json") for job in plan
            if (base / job / "learning.json").is_file()}
    tables = []
    for largs, best, _ in gpu_plan.DISTILL_TASKS:
        task, body = largs[0], []
        for label, job, run in _plan_runs(task, best):
            found = [r for r in data.get(job, []) if r["run"] == run]
            if not found:
                body.append([label, "-", *["-"] * 6, "not run"])
                continue
            r = found[0]
            s = r["summary"]
            devices = [x["summary"].get("device") for x in data[job]]
            entry = man.get("runs", {}).get(f"{job}/{run}", {})
            command = (entry.get("command")
                       or f"python benchmarks/learning.py {' '.join(plan[job])} --out RUNS/{job}")
            src = source({"card": next((d for d in devices if d not in (None, "?")), "?"),
                          "jax": "not recorded", "date": "not recorded", "host": "host not recorded", **man},
                         {**entry, "command": command}, base / MANIFEST)
            tree = r["depth"] > 0  # depth 0 has no tree: its policy is its proposal, `mean` tree-free
            alone = r.get("curve_proposal") if tree else r["curve"]
            loss = r.get("distill_loss")
            body.append([label, srcs.ref(src, f"{folder}{job}/{run}"),
                         _curve_cell(r["curve"]) if tree else "-",
                         _curve_cell(r.get("curve_sample")) if tree else "-",
                         _curve_cell(alone), _curve_cell(_half(alone), at=True),
                         "-" if loss is None else f"{loss:.3f}", str(r["task_steps_per_decision"]),
                         steps(s["env_steps_per_seed"]) + ("" if s.get("complete", True) else " (cut)")])
        tables.append([f"**{task}** (return, mean ± std over seeds of each seed's evaluation episodes)", "",
                       *markdown_table(["run", "cmd", "tree `mean`, at the end", "tree `sample`, at the end",
                                        "tree-free `proposal`, at the end",
                                        "tree-free `proposal`, at ½ budget",
                                        "`distill_loss` (last iteration)", "task steps / decision",
                                        "env steps per seed"], body)])
    return tables


BLOCKS: dict[str, Callable[[pathlib.Path], str]] = {
    "distill": distill,
    "estimators-gpu": estimators_gpu,
    "estimators-gpu-config": estimators_gpu_config,
    "env-gpu": env_gpu,
    "env-cpu": env_cpu,
    "model-edits-cpu": model_edits_cpu,
    "tree-gpu": tree_gpu,
    "train-speed-gpu": train_speed_gpu,
    "train-speed-cpu": train_speed_cpu,
    "scaling-cpu": scaling_cpu,
    "lookahead": lookahead,
    "mixing": mixing,
    "compute-study": compute_study,
    "ratio": ratio_study,
    "learning-gpu-depth0": learning_gpu_depth0,
    "learning-gpu-depth": learning_gpu_depth,
    "learning-cpu-depth": learning_cpu_depth,
    "smoke-cpu": smoke_cpu,
    "readme-commands": readme_runs,
    "headline": headline,
}


# ------------------------------------------------------------------------------------------------ docs

def render_doc(text: str, results: pathlib.Path,
               blocks: dict[str, Callable[[pathlib.Path], str]] = BLOCKS) -> tuple[str, list[str]]:
    """``text`` with every block re-rendered, and the names of the blocks whose content changed."""
    changed: list[str] = []

    def sub(m: re.Match) -> str:
        name = m[2]
        if name not in blocks:
            raise ReportError(f"unknown block {name!r} (known: {', '.join(blocks)})")
        try:
            new = blocks[name](results)
        except ReportError as e:
            raise ReportError(f"block {name}: {e}") from None
        except KeyError as e:
            raise ReportError(f"block {name}: the data has no field {e}") from None
        except (ValueError, TypeError, OSError, yaml.YAMLError) as e:
            raise ReportError(f"block {name}: unreadable data ({type(e).__name__}: {e})") from None
        if new != m[3]:
            changed.append(name)
        return m[1] + new + m[4]

    return _BLOCK.sub(sub, text), changed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true",
                   help="change nothing; exit 1 if a table differs from what the data renders")
    p.add_argument("--results", type=pathlib.Path, default=RESULTS,
                   help="results folder (default: %(default)s)")
    p.add_argument("--docs", type=pathlib.Path, nargs="+", default=list(DOCS),
                   help="docs holding the tables (default: docs/benchmarks.md docs/learning.md README.md)")
    args = p.parse_args(argv)
    stale, seen = [], set()
    try:
        for doc in args.docs:
            if not doc.is_file():
                raise ReportError(f"{doc} not found")
            text = doc.read_text()
            found = _BLOCK.findall(text)
            if text.count("<!-- report:") != len(found):
                raise ReportError(f"{doc}: a <!-- report:NAME --> marker without its <!-- /report -->")
            seen |= {f[1] for f in found}
            new, changed = render_doc(text, args.results)
            stale += [f"{doc}: {name}" for name in changed]
            if changed and not args.check:
                tmp = doc.with_suffix(doc.suffix + ".tmp")
                tmp.write_text(new)
                tmp.replace(doc)
    except ReportError as e:
        print(f"report: {e}", file=sys.stderr)
        return 2
    missing = [name for name in BLOCKS if name not in seen]
    for name in missing:
        print(f"report: block {name} is in no doc", file=sys.stderr)
    if args.check:
        for s in stale:
            print(f"report: {s} differs from the data (python benchmarks/report.py rewrites it)",
                  file=sys.stderr)
        return 1 if stale or missing else 0
    for s in stale:
        print(f"report: rewrote {s}")
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
