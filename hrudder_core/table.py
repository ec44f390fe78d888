"""The sweep behind Table 1 and Table A2 (evaluation spec §5): a resumable
store of finished runs, a parallel runner and the aggregation into tables.

The store is a folder with one small JSON file per finished run, written
atomically (write, then rename), so a rerun skips what is done and an
interrupted sweep loses at most the runs in flight.  Several processes (or
machines sharing the folder) may fill one store.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from hrudder_core.envs.keychest import make_config
from hrudder_core.models import Method, resolve_configs
from hrudder_core.protocol import TEST_EPISODES, run

#: The headline columns: our method and the four LSTM-RUDDER baselines.
HEADLINE_METHODS = (
    "hopfield:reset-max:linear",
    "lstm-rudder:reset-max@1e-4",
    "lstm-rudder:reset-max@1e-3",
    "lstm-rudder:none@1e-4",
    "lstm-rudder:none@1e-3",
)
CSV_COLUMNS = ("observability", "n_k", "p_l", "n_random", "method", "mean", "std", "ceiling", "runs")


@dataclass(frozen=True)
class RunKey:
    """One cell entry of the sweep.  ``hyperparameters`` (the resolved model
    and training configuration, as JSON) is part of the key, so a run stored
    under other defaults is not mistaken for a finished one."""

    version: str
    method: str
    size: int
    fold: int
    test_episodes: int = TEST_EPISODES
    hyperparameters: str = ""

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:20]


class RunStore:
    """Finished runs as ``<root>/<digest>.json``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: RunKey) -> Path:
        return self.root / f"{key.digest}.json"

    def __contains__(self, key: RunKey) -> bool:
        return self.path(key).exists()

    def put(self, key: RunKey, row: dict) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.root, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"key": asdict(key), **row}, f, sort_keys=True)
        os.replace(tmp, self.path(key))

    def rows(self) -> Iterator[dict]:
        for path in sorted(self.root.glob("*.json")):
            with open(path) as f:
                yield json.load(f)


def sweep_keys(
    versions: Iterable[str], methods: Iterable[str], sizes: Iterable[int], folds: int, test_episodes: int
) -> list[RunKey]:
    versions, methods = list(versions), [str(Method.parse(m)) for m in methods]
    for v in versions:
        make_config(v)  # raises on an unknown version
    hyper = {m: hyperparameter_json(m) for m in methods}
    return [
        RunKey(v, m, int(n), f, test_episodes, hyper[m])
        for v in versions
        for m in methods
        for n in sizes
        for f in range(folds)
    ]


def hyperparameter_json(method: str) -> str:
    model, train = resolve_configs(method)
    return json.dumps({"model": model.to_dict(), "train": train.to_dict()}, sort_keys=True)


def execute(key: RunKey) -> dict:
    """Run one sweep entry (in a worker process) and return its stored row."""
    import torch

    torch.set_num_threads(1)  # parallelism comes from processes
    if hyperparameter_json(key.method) != key.hyperparameters:
        raise RuntimeError(f"{key.method}: this worker's defaults differ from the sweep's hyper-parameters")
    env = make_config(key.version)
    result = run(env, key.method, key.size, key.fold, key.test_episodes, version=key.version)
    return {"score": result.score, "ceiling": result.ceiling, "seconds": result.seconds}


def run_sweep(keys: list[RunKey], store: RunStore, jobs: int = 1, progress: bool = True) -> int:
    """Run every key not yet in ``store``; returns how many ran."""
    from tqdm import tqdm

    todo = [k for k in keys if k not in store]
    bar = tqdm(total=len(keys), initial=len(keys) - len(todo), disable=not progress, unit="run", desc="sweep")
    if jobs <= 1:
        for key in todo:
            store.put(key, execute(key))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(execute, key): key for key in todo}
            for future in as_completed(futures):
                store.put(futures[future], future.result())
                bar.update()
    bar.close()
    return len(todo)


@dataclass(frozen=True)
class Cell:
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
        stds = [float(np.std([s for s, _ in runs])) for runs in by_size.values()]
        cells.append(
            Cell(
                env.observability,
                env.n_keys,
                env.p_loss,
                env.n_random,
                method,
                float(np.mean(scores)),
                float(np.mean(stds)),
                float(np.mean(ceilings)),
                len(scores),
            )
        )
    return sorted(cells, key=lambda c: (c.observability != "pomdp", c.n_k, c.p_l, c.n_random, c.method))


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
                        f"{c.std:.2f}",
                        f"{c.ceiling:.2f}",
                        c.runs,
                    ]
                )
        md_path = out_dir / f"{name}.md"
        md_path.write_text(render_markdown(part, obs))
        written += [csv_path, md_path]
    return written


def render_markdown(cells: list[Cell], observability: str) -> str:
    """One row per version, one column per method: ``mean ± std (runs)``."""
    headline = {m: i for i, m in enumerate(HEADLINE_METHODS)}
    methods = sorted({c.method for c in cells}, key=lambda m: (headline.get(m, len(headline)), m))
    rows: dict[tuple, dict[str, Cell]] = {}
    for c in cells:
        rows.setdefault((c.n_k, c.p_l, c.n_random), {})[c.method] = c
    lines = [
        f"rr_score in percent ({observability.upper()}): mean over training sizes and folds ± mean over sizes "
        "of the std over folds; in brackets the number of (size, fold) runs.",
        "",
        "| n_k | p_l | n_random | ceiling | " + " | ".join(f"`{m}`" for m in methods) + " |",
        "|---|---|---|---|" + "---|" * len(methods),
    ]
    for (n_k, p_l, n_random), by_method in sorted(rows.items()):
        ceil = np.mean([c.ceiling for c in by_method.values()])
        vals = [
            f"{by_method[m].mean:.2f} ± {by_method[m].std:.2f} ({by_method[m].runs})" if m in by_method else "–"
            for m in methods
        ]
        lines.append(f"| {n_k} | {p_l:.0%} | {n_random} | {ceil:.2f} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"
