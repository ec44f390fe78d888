"""Calibration of the reconstructed environment against the paper's
training-free columns (``python -m hrudder_core.evaluate calibrate``).

The paper's App. A1 (observation encoding, key rule, horizons) is missing, so
the 16 versions are a reconstruction.  Its unmapped Hopfield columns
``none:none``, ``max:none`` and ``sum:none`` have nothing to train: their
scores depend only on the environment, the encoding, the read-out and the
score, which makes them a measurement of the reconstruction itself.  A
*candidate* reconstruction is scored on those 24 cells (8 POMDP rows × 3
columns of Table 1) with the protocol of spec §5 on the *validation* stream
(never the test set), and compared with the paper's figures::

    RMSE = sqrt(mean_c (ours_c − paper_c)²),   max error = max_c |ours_c − paper_c|

over the cells ``c``; the untrained ``reset-max:none`` column (its gate
initialisation is unknown) is reported beside it as a softer check, with
its own RMSE.  Each cell is the mean rr_score over sizes × folds, as in the
tables.

The candidate axes are the spec's ``obs_encoding`` and ``key_rule``, the
horizon set, the pattern normalisation and ``β`` of the unmapped read-out.
Per-cell results are kept in a JSON-lines store
(:class:`hrudder_core.files.JsonLines`, ``results/calibration_runs.jsonl``)
keyed by everything that determines them, so a grid resumes and grows
without recomputing.
"""

from __future__ import annotations

import csv
import itertools
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from hrudder_core.envs.keychest import HORIZONS, KeyChestConfig, Reconstruction, make_config, random_agent_success
from hrudder_core.evaluation.paper import paper_table1
from hrudder_core.evaluation.protocol import TEST_EPISODES, TRAIN_SIZES, run_many
from hrudder_core.files import JsonLines
from hrudder_core.models.hopfield import HopfieldConfig

#: The training-free columns the fit is measured on.
TRAINING_FREE = ("hopfield:none:none", "hopfield:max:none", "hopfield:sum:none")
#: Untrained, but with an unknown gate initialisation: reported, not fitted.
SOFT_CHECK = ("hopfield:reset-max:none",)
#: The reset gate's initial bias in the untrained ``reset-max:none`` check (σ(3) ≈ 0.95),
#: fixed here so the calibration does not move with the trained models' defaults.
UNTRAINED_GATE_BIAS = 3.0
#: Named horizon sets, ``T`` by ``(n_keys, p_loss)``; any other set is spelled out (:func:`horizon_set`).
HORIZON_SETS: dict[str, dict[tuple[int, float], int]] = {"spec": HORIZONS}


def horizon_set(name: str) -> dict[tuple[int, float], int]:
    """The horizons ``T`` by ``(n_keys, p_loss)`` of a set: a name in
    :data:`HORIZON_SETS`, or four horizons ``"T1-T2-T3-T4"`` in the order of
    :data:`hrudder_core.envs.keychest.HORIZONS` ((1, 0), (1, 0.5), (3, 0), (3, 0.5)).

    Example:
        >>> horizon_set("32-48-64-148")[(3, 0.0)]
        64
    """
    if name in HORIZON_SETS:
        return HORIZON_SETS[name]
    parts = name.split("-")
    if len(parts) != len(HORIZONS) or not all(p.isdigit() and int(p) >= 1 for p in parts):
        raise ValueError(
            f"horizons={name!r}: must be one of {tuple(HORIZON_SETS)} or {len(HORIZONS)} horizons >= 1 "
            f"joined by '-', in the order {list(HORIZONS)}"
        )
    return dict(zip(HORIZONS, map(int, parts)))


@dataclass(frozen=True)
class Candidate:
    """One reconstruction and read-out setting to score.

    Attributes:
        obs_encoding: one of :data:`hrudder_core.envs.keychest.OBS_ENCODINGS`.
        key_rule: one of :data:`hrudder_core.envs.keychest.KEY_RULES`.
        horizons: a horizon set (:func:`horizon_set`): ``spec`` or e.g. ``32-48-64-148``.
        normalization: the pattern normalisation of the unmapped read-out
            (:data:`hrudder_core.models.hopfield.NORMALIZATIONS`).
        beta: its inverse temperature.
    """

    obs_encoding: str = "onehot"
    key_rule: str = "enter"
    horizons: str = "spec"
    normalization: str = "layernorm"
    beta: float = 0.5

    def __post_init__(self) -> None:
        horizon_set(self.horizons)
        # The environment and the model validate their own parameters (one home each).
        KeyChestConfig(obs_encoding=self.obs_encoding, key_rule=self.key_rule)
        HopfieldConfig(history="max", mapping="none", normalization=self.normalization, beta=self.beta)

    @property
    def reconstruction(self) -> Reconstruction:
        return Reconstruction(self.obs_encoding, self.key_rule, tuple(horizon_set(self.horizons).items()))

    @property
    def label(self) -> str:
        return f"{self.obs_encoding}/{self.key_rule}/T={self.horizons}/{self.normalization}/β={self.beta:g}"


@dataclass(frozen=True)
class CalibrationProtocol:
    """How each cell is measured: spec §5's sizes and folds on the validation stream."""

    sizes: tuple[int, ...] = TRAIN_SIZES
    folds: int = 3
    heldout_episodes: int = TEST_EPISODES
    stream: str = "validation"


@dataclass(frozen=True)
class Cell:
    """One measured cell: a candidate's mean rr_score on a version and method, and the paper's."""

    candidate: Candidate
    version: str
    method: str
    ours: float
    paper: float
    runs: int

    @property
    def error(self) -> float:
        return self.ours - self.paper


def measure(candidate: Candidate, version: str, method: str, protocol: CalibrationProtocol) -> list[float]:
    """The rr_score (%) of every ``(size, fold)`` run of one untrained method.

    Shape:
        Output: ``len(protocol.sizes) * protocol.folds`` scores, sizes outer, folds inner.
    """
    env = make_config(version, candidate.reconstruction)
    results = run_many(
        env,
        method,
        [(n, fold) for n in protocol.sizes for fold in range(protocol.folds)],
        protocol.heldout_episodes,
        protocol.stream,
        model_overrides={"beta": candidate.beta, "normalization": candidate.normalization,
                         "gate_bias": UNTRAINED_GATE_BIAS},  # fmt: skip
        train_overrides={"updates": 0},  # the calibrated columns are the untrained ones
    )
    return [r.score for r in results]


def cell_key(candidate: Candidate, version: str, method: str, protocol: CalibrationProtocol) -> dict:
    """What determines a cell: its key in the store."""
    return {"candidate": asdict(candidate), "version": version, "method": method, "protocol": asdict(protocol)}


def stored_candidates(store: JsonLines, protocol: CalibrationProtocol) -> list[Candidate]:
    """Every candidate with a cell measured under ``protocol`` in ``store`` (for a report of all of them)."""
    wanted = JsonLines.canonical(asdict(protocol))
    found = {
        Candidate(**row["key"]["candidate"])
        for row in store.rows()
        if JsonLines.canonical(row["key"]["protocol"]) == wanted
    }
    return sorted(found, key=lambda c: (c.obs_encoding, c.key_rule, c.horizons, c.normalization, c.beta))


def _measure_job(job: tuple) -> tuple[dict, list[float]]:
    import torch

    torch.set_num_threads(1)
    key, candidate, version, method, protocol = job
    return key, measure(candidate, version, method, protocol)


@dataclass
class Calibration:
    """The cells of a grid of candidates, with the paper's figures."""

    protocol: CalibrationProtocol
    versions: tuple[str, ...]
    cells: list[Cell] = field(default_factory=list)

    def of(self, candidate: Candidate, methods: Iterable[str]) -> list[Cell]:
        methods = set(methods)
        return [c for c in self.cells if c.candidate == candidate and c.method in methods]

    def fit(self, candidate: Candidate, methods: Iterable[str] = TRAINING_FREE) -> tuple[float, float]:
        """``(RMSE, max |error|)`` of ``candidate`` over the cells of ``methods``."""
        errors = np.array([c.error for c in self.of(candidate, methods)])
        return float(np.sqrt(np.mean(errors**2))), float(np.abs(errors).max())

    @property
    def candidates(self) -> list[Candidate]:
        """Candidates from best to worst fit on the training-free cells."""
        return sorted({c.candidate for c in self.cells}, key=lambda c: self.fit(c)[0])


def calibrate(
    candidates: Iterable[Candidate],
    protocol: CalibrationProtocol,
    store: JsonLines,
    versions: Iterable[str] | None = None,
    methods: Iterable[str] = TRAINING_FREE + SOFT_CHECK,
    jobs: int = 1,
    progress=None,
) -> Calibration:
    """Measure every ``candidate × version × method`` cell not in ``store`` (in ``jobs``
    processes; one JSON line ``{"key": cell_key, "scores": [...]}`` each) and return the
    whole grid with the paper's figures."""
    paper = paper_table1()
    versions = tuple(versions or sorted({v for v, _ in paper}))
    grid = list(itertools.product(candidates, versions, methods))
    keyed = [(cell_key(c, v, m, protocol), c, v, m) for c, v, m in grid]
    missing = [(key, c, v, m, protocol) for key, c, v, m in keyed if key not in store]
    for done, (key, scores) in enumerate(_run(missing, jobs), 1):
        store.put(key, {"scores": scores})
        if progress:
            progress(len(keyed) - len(missing) + done, len(keyed))
    result = Calibration(protocol, versions)
    for key, c, v, m in keyed:
        scores = store.get(key)["scores"]
        result.cells.append(Cell(c, v, m, float(np.mean(scores)), paper[(v, m)][0], len(scores)))
    return result


def _run(jobs_list: list[tuple], jobs: int) -> Iterator[tuple[dict, list[float]]]:
    if jobs <= 1:
        yield from map(_measure_job, jobs_list)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(_measure_job, jobs_list)


def random_success_rates(candidate: Candidate, versions: Iterable[str]) -> dict[str, float]:
    """The exact random-agent success rate (%) of each version under ``candidate``'s reconstruction."""
    return {v: 100.0 * random_agent_success(make_config(v, candidate.reconstruction)) for v in versions}


def write_csv(result: Calibration, path: str | Path) -> None:
    """One row per candidate and cell: the candidate's axes, version, method, ours, paper, error, runs."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*asdict(Candidate()).keys(), "version", "method", "ours", "paper", "error", "runs"])
        for c in result.cells:
            writer.writerow([*asdict(c.candidate).values(), c.version, c.method, f"{c.ours:.3f}", c.paper,
                             f"{c.error:+.3f}", c.runs])  # fmt: skip


def render_markdown(result: Calibration, command: str) -> str:
    """The calibration report: every candidate's fit, the best one's cells, the random agent's rates."""
    p = result.protocol
    lines = [
        "# Calibration of the reconstruction against the paper's training-free columns",
        "",
        f"Regenerate: `{command}`",
        "",
        f"Protocol per cell: sizes {', '.join(map(str, p.sizes))} × {p.folds} folds, {p.heldout_episodes} held-out "
        f"episodes from the **{p.stream}** stream (never the test set); untrained models. Fit = RMSE and max |error| "
        f"over the {len(TRAINING_FREE) * len(result.versions)} cells of {', '.join(f'`{m}`' for m in TRAINING_FREE)}; "
        f"`{SOFT_CHECK[0]}` (gate initialisation unknown) is a softer check with its own RMSE.",
        "",
    ]
    return "\n".join(lines + _fit_table(result) + _best_cells(result) + _random_rates(result)) + "\n"


def _fit_table(result: Calibration) -> list[str]:
    lines = ["| rank | obs_encoding | key_rule | horizons | normalisation | β | RMSE | max error | RMSE reset-max:none |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for rank, c in enumerate(result.candidates, 1):
        rmse, worst = result.fit(c)
        soft = result.fit(c, SOFT_CHECK)[0] if result.of(c, SOFT_CHECK) else math.nan
        lines.append(f"| {rank} | {c.obs_encoding} | {c.key_rule} | {c.horizons} | {c.normalization} | {c.beta:g} "
                     f"| {rmse:.2f} | {worst:.2f} | {soft:.2f} |")  # fmt: skip
    return lines


def _best_cells(result: Calibration) -> list[str]:
    best = result.candidates[0]
    methods = TRAINING_FREE + SOFT_CHECK
    lines = ["", f"## Best candidate: {best.label}", "",
             "| version | " + " | ".join(f"`{m}` ours / paper (Δ)" for m in methods) + " |",
             "|---|" + "---|" * len(methods)]  # fmt: skip
    by_cell = {(c.version, c.method): c for c in result.of(best, methods)}
    for v in result.versions:
        cells = [by_cell.get((v, m)) for m in methods]
        lines.append(f"| {v} | " + " | ".join(
            "–" if c is None else f"{c.ours:.2f} / {c.paper:.2f} ({c.error:+.2f})" for c in cells) + " |")  # fmt: skip
    return lines


def _random_rates(result: Calibration) -> list[str]:
    rules = sorted({(c.key_rule, c.horizons) for c in result.candidates})
    rates = {r: random_success_rates(Candidate(key_rule=r[0], horizons=r[1]), result.versions) for r in rules}
    lines = ["", "## Random agent's success rate (exact) per version", "",
             "| version | " + " | ".join(f"key_rule {k}, horizons {h}" for k, h in rules) + " |",
             "|---|" + "---|" * len(rules)]  # fmt: skip
    for v in result.versions:
        lines.append(f"| {v} | " + " | ".join(f"{rates[r][v]:.2f} %" for r in rules) + " |")
    return lines
