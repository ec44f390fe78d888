"""The sweep behind Table 1 and Table A2 (evaluation spec §5): a resumable
store of finished runs, a parallel runner and the aggregation into tables.

The store is one JSON-lines file (``results/runs.jsonl``), a line per
finished run appended as it finishes (:class:`hrudder_core.files.JsonLines`),
so a rerun skips what is done, an interrupted sweep loses at most the runs in
flight, and the file is small enough to commit: any machine resumes and
re-tabulates from it.  Only the driver writes it; workers (processes or Ray
tasks) return their rows.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from hrudder_core.envs.keychest import make_config
from hrudder_core.evaluation.paper import render_comparison, version_name
from hrudder_core.evaluation.protocol import TEST_EPISODES, run_many
from hrudder_core.files import JsonLines
from hrudder_core.models import Method, json_key, resolve_configs

#: The headline columns: our method and the four LSTM-RUDDER baselines.
HEADLINE_METHODS = (
    "hopfield:reset-max:linear",
    "lstm-rudder:reset-max@1e-4",
    "lstm-rudder:reset-max@1e-3",
    "lstm-rudder:none@1e-4",
    "lstm-rudder:none@1e-3",
)
#: Every column of the paper's Table 1 / A2: the headline ones, then Hopfield-RUDDER's
#: other histories (none, max, sum, reset-max, LSTMf, LSTMs) with and without the mapping.
TABLE_METHODS = HEADLINE_METHODS + tuple(
    f"hopfield:{history}:{mapping}"
    for history in ("none", "max", "sum", "reset-max", "lstm-full", "lstm-sparse")
    for mapping in ("linear", "none")
    if (history, mapping) != ("reset-max", "linear")
)
#: Folds per batch (:func:`batches`) by model family, unless a sweep sets one for all.
#: A Hopfield run's last bit depends on its batch (trained beside another fold, the
#: weights differ by ~1e-7), so each Hopfield fold trains alone and every stored run
#: reproduces from its key under the default command; an LSTM-RUDDER run does not
#: depend on its batch, and two folds cost per update what one fold costs.
BATCH_FOLDS = {"hopfield": 1, "lstm-rudder": 2}
CSV_COLUMNS = ("observability", "n_k", "p_l", "n_random", "method", "mean", "std", "ceiling", "runs")


@dataclass(frozen=True)
class RunKey:
    """One cell entry of the sweep.  ``hyperparameters`` (the resolved model
    and training configuration, as JSON) and ``env`` (the version's resolved
    environment, as JSON) are part of the key, so a run stored under other
    defaults, of the method or of the version, is not mistaken for a finished one."""

    version: str
    method: str
    size: int
    fold: int
    test_episodes: int = TEST_EPISODES
    hyperparameters: str = ""
    env: str = ""

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:20]


class RunStore:
    """Finished runs, one JSON line each (``{"key": RunKey fields, "score": …, "ceiling": …, "seconds": …}``)."""

    def __init__(self, path: str | os.PathLike):
        self.lines = JsonLines(path)

    def __contains__(self, key: RunKey) -> bool:
        return asdict(key) in self.lines

    def put(self, key: RunKey, row: dict) -> None:
        self.lines.put(asdict(key), row)

    def rows(self) -> Iterator[dict]:
        return self.lines.rows()


def sweep_keys(
    versions: Iterable[str], methods: Iterable[str], sizes: Iterable[int], folds: int, test_episodes: int
) -> list[RunKey]:
    """Every run of the sweep ``versions × methods × sizes × range(folds)``, each
    keyed with its method's resolved hyper-parameters and its version's environment."""
    versions, methods = list(versions), [str(Method.parse(m)) for m in methods]
    hyper = {m: hyperparameter_json(m) for m in methods}
    envs = {v: env_json(v) for v in versions}
    return [
        RunKey(v, m, int(n), f, test_episodes, hyper[m], envs[v])
        for v in versions
        for m in methods
        for n in sizes
        for f in range(folds)
    ]


def env_json(version: str) -> str:
    """The resolved environment of ``version`` under the current reconstruction, as canonical JSON."""
    return json_key(make_config(version).to_dict())


def hyperparameter_json(method: str) -> str:
    """The resolved model and training configuration of ``method``, as canonical JSON."""
    model, train = resolve_configs(method)
    return json_key({"model": model.to_dict(), "train": train.to_dict()})


def batch_folds_of(method: str) -> int:
    """The folds per batch that ``method``'s family trains with by default (:data:`BATCH_FOLDS`)."""
    return BATCH_FOLDS[Method.parse(method).family]


def batches(keys: Iterable[RunKey], batch_folds: int | None = None) -> list[list[RunKey]]:
    """Group sweep entries into batches trained as one model: one version,
    method, test set, hyper-parameters and environment, all sizes, ``batch_folds``
    folds (``None``: each method's family default, :func:`batch_folds_of`).
    Batches of low folds come first, so a sweep cut short still covers every
    cell with its first folds."""
    if batch_folds is not None and batch_folds < 1:
        raise ValueError(f"batch_folds={batch_folds!r} must be >= 1")
    per_method = {m: batch_folds or batch_folds_of(m) for m in {key.method for key in keys}}
    groups: dict[tuple, list[RunKey]] = {}
    for key in keys:
        folds = per_method[key.method]
        first_fold = key.fold // folds * folds  # ranks batches of different sizes by their lowest fold
        group = (first_fold, key.version, key.method, key.test_episodes, key.hyperparameters, key.env)
        groups.setdefault(group, []).append(key)
    return [groups[g] for g in sorted(groups, key=lambda g: g[0])]


def execute_batch(keys: list[RunKey]) -> list[dict]:
    """Run one batch (in a worker process or a Ray task) and return the stored row of each key."""
    import torch

    torch.set_num_threads(1)  # parallelism comes from processes
    first = keys[0]
    if {(k.version, k.method, k.test_episodes, k.hyperparameters, k.env) for k in keys} != {
        (first.version, first.method, first.test_episodes, first.hyperparameters, first.env)
    }:
        raise ValueError("a batch needs one version, method, test set, hyper-parameters and environment")
    if hyperparameter_json(first.method) != first.hyperparameters:
        raise RuntimeError(f"{first.method}: this worker's defaults differ from the sweep's hyper-parameters")
    if env_json(first.version) != first.env:
        raise RuntimeError(f"{first.version}: this worker's environment differs from the sweep's")
    env = make_config(first.version)
    results = run_many(env, first.method, [(k.size, k.fold) for k in keys], first.test_episodes, version=first.version)
    return [{"score": r.score, "ceiling": r.ceiling, "seconds": r.seconds} for r in results]


def run_sweep(
    keys: list[RunKey],
    store: RunStore,
    jobs: int = 1,
    progress: bool = True,
    batch_folds: int | None = None,
    ray_address: str | None = None,
) -> int:
    """Run every key not yet in ``store``, in batches (:func:`batches`):
    in this process (``jobs`` 1), in ``jobs`` worker processes, or as tasks
    on a Ray cluster (``ray_address``: ``auto`` for the cluster this machine
    belongs to, ``ray://host:port``, or ``local`` to start one here; if Ray is
    already initialised in this process, that instance is used).  Results
    always come back to this process, which alone writes the store.
    Returns how many runs ran."""
    from tqdm import tqdm

    todo = [k for k in keys if k not in store]
    groups = batches(todo, batch_folds)
    bar = tqdm(total=len(keys), initial=len(keys) - len(todo), disable=not progress, unit="run", desc="sweep")

    def finished(group: list[RunKey], rows: list[dict]) -> None:
        for key, row in zip(group, rows):
            store.put(key, row)
        bar.update(len(group))

    if ray_address is not None:
        _run_on_ray(groups, ray_address, finished)
    elif jobs <= 1:
        for group in groups:
            finished(group, execute_batch(group))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(execute_batch, group): group for group in groups}
            for future in as_completed(futures):
                finished(futures[future], future.result())
    bar.close()
    return len(todo)


def _run_on_ray(groups: list[list[RunKey]], address: str, finished) -> None:
    """One Ray task per batch, one CPU each; results are stored as they arrive."""
    import ray

    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, include_dashboard=False)
    task = ray.remote(num_cpus=1)(execute_batch)
    pending = {task.remote(group): group for group in groups}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        finished(pending.pop(done[0]), ray.get(done[0]))


@dataclass(frozen=True)
class Cell:
    """One table entry: a version's row (``observability, n_k, p_l, n_random``) and a method's column."""

    observability: str
    n_k: int
    p_l: float
    n_random: int
    method: str
    mean: float
    std: float
    ceiling: float
    runs: int


def aggregate(rows: Iterable[dict], keys: list[RunKey] | None = None) -> list[Cell]:
    """Cells of the tables: mean over all (size, fold) runs; ``std`` is the mean
    over sizes of the standard deviation (ddof = 0) over folds.  With ``keys``,
    only those runs count."""
    wanted = None if keys is None else {k.digest for k in keys}
    groups: dict[tuple[str, str], dict[int, list[tuple[float, float]]]] = {}
    for row in rows:
        key = RunKey(**row["key"])
        if wanted is not None and key.digest not in wanted:
            continue
        groups.setdefault((key.version, key.method), {}).setdefault(key.size, []).append((row["score"], row["ceiling"]))
    cells = []
    for (version, method), by_size in groups.items():
        env = make_config(version)
        scores = [s for runs in by_size.values() for s, _ in runs]
        ceilings = [c for runs in by_size.values() for _, c in runs]
        # A single fold has no spread: such sizes do not enter the std (NaN if none has two).
        stds = [float(np.std([s for s, _ in runs])) for runs in by_size.values() if len(runs) > 1]
        cells.append(
            Cell(
                env.observability,
                env.n_keys,
                env.p_loss,
                env.n_random,
                method,
                float(np.mean(scores)),
                float(np.mean(stds)) if stds else float("nan"),
                float(np.mean(ceilings)),
                len(scores),
            )
        )
    return sorted(cells, key=lambda c: (c.observability != "pomdp", c.n_k, c.p_l, c.n_random, c.method))


BY_SIZE_COLUMNS = ("version", "observability", "n_k", "p_l", "n_random", "method", "size", "mean", "std", "runs")


def write_by_size(rows: Iterable[dict], keys: list[RunKey], out_dir: str | os.PathLike) -> Path:
    """``by_size.csv``: per version, method and training size the mean and
    std (ddof = 0) of rr_score over the stored folds, for plots against n."""
    wanted = {k.digest for k in keys}
    scores: dict[tuple[str, str, int], list[float]] = {}
    for row in rows:
        key = RunKey(**row["key"])
        if key.digest in wanted:
            scores.setdefault((key.version, key.method, key.size), []).append(row["score"])
    path = Path(out_dir) / "by_size.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(BY_SIZE_COLUMNS)
        for (version, method, size), values in sorted(scores.items()):
            env = make_config(version)
            writer.writerow([version, env.observability, env.n_keys, env.p_loss, env.n_random, method, size,
                             f"{np.mean(values):.2f}", f"{np.std(values):.2f}", len(values)])  # fmt: skip
    return path


def write_tables(cells: list[Cell], out_dir: str | os.PathLike) -> list[Path]:
    """``table1.csv`` (POMDP) and ``tableA2.csv`` (MDP) with markdown renderings."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, obs in (("table1", "pomdp"), ("tableA2", "mdp")):
        part = [c for c in cells if c.observability == obs]
        if not part:
            continue
        csv_path = out_dir / f"{name}.csv"
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(CSV_COLUMNS)
            for c in part:
                writer.writerow(
                    [
                        c.observability,
                        c.n_k,
                        c.p_l,
                        c.n_random,
                        c.method,
                        f"{c.mean:.2f}",
                        "" if np.isnan(c.std) else f"{c.std:.2f}",
                        f"{c.ceiling:.2f}",
                        c.runs,
                    ]
                )
        md_path = out_dir / f"{name}.md"
        md_path.write_text(render_markdown(part, obs))
        written += [csv_path, md_path]
    return written


def write_vs_paper(cells: list[Cell], out_dir: str | os.PathLike) -> Path:
    """``vs_paper.md``: every POMDP cell beside the paper's Table 1 figure, with Δ."""
    ours = {
        (version_name(c.n_k, c.p_l, "n_obs" if c.n_random else "0"), c.method): (c.mean, c.runs)
        for c in cells
        if c.observability == "pomdp"
    }
    path = Path(out_dir) / "vs_paper.md"
    path.write_text(render_comparison(ours))
    return path


def _entry(cell: Cell) -> str:
    spread = "–" if np.isnan(cell.std) else f"{cell.std:.2f}"
    return f"{cell.mean:.2f} ± {spread} ({cell.runs})"


def render_markdown(cells: list[Cell], observability: str) -> str:
    """One row per version, one column per method: ``mean ± std (runs)``."""
    headline = {m: i for i, m in enumerate(HEADLINE_METHODS)}
    methods = sorted({c.method for c in cells}, key=lambda m: (headline.get(m, len(headline)), m))
    rows: dict[tuple, dict[str, Cell]] = {}
    for c in cells:
        rows.setdefault((c.n_k, c.p_l, c.n_random), {})[c.method] = c
    lines = [
        f"rr_score in percent ({observability.upper()}): mean over training sizes and folds ± mean over sizes "
        "of the std over folds (– where no size has two folds yet); in brackets the number of (size, fold) runs.",
        "",
        "| n_k | p_l | n_random | ceiling | " + " | ".join(f"`{m}`" for m in methods) + " |",
        "|---|---|---|---|" + "---|" * len(methods),
    ]
    for (n_k, p_l, n_random), by_method in sorted(rows.items()):
        ceil = np.mean([c.ceiling for c in by_method.values()])
        vals = [
            _entry(by_method[m]) if m in by_method else "–"
            for m in methods
        ]
        lines.append(f"| {n_k} | {p_l:.0%} | {n_random} | {ceil:.2f} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
