"""Is a training budget enough?  The loss and the held-out rr_score of a
method along its training, on the validation stream (never the test set).

Every ``(size, fold)`` run of the protocol (:func:`protocol.prepare_many`)
trains as one batched model for ``max(at)`` updates; after each update count
in ``at`` the models are scored on held-out validation episodes.  Per run and
checkpoint a row holds

    loss      = mean of the training loss over the updates since the previous checkpoint
    heldout   = 100 · mean_episodes rr_score(ĝ, ĝ_alt) on the held-out episodes
    train_fit = the same on the run's own training episodes

A budget is converged where ``heldout`` has stopped rising at every size.
Scoring at a checkpoint only observes the models: the trajectory is the one
trained without checkpoints, so the row at update ``u`` is what a budget of
``u`` updates gives (Adam and the minibatch draws do not depend on the budget).
"""

from __future__ import annotations

import csv
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hrudder_core.envs.keychest import KeyChestConfig
from hrudder_core.evaluation.protocol import heldout_set, prepare_many
from hrudder_core.models import fit_ensemble
from hrudder_core.scoring import rr_score, step_labels


@dataclass(frozen=True)
class ConvergencePoint:
    """One run ``(size, fold)`` of ``method`` on ``version`` after ``update`` updates."""

    version: str
    method: str
    size: int
    fold: int
    update: int
    loss: float
    heldout: float
    train_fit: float


def convergence_curve(
    env: KeyChestConfig,
    method: str,
    sizes: Sequence[int],
    folds: int,
    at: Sequence[int],
    heldout_episodes: int,
    version: str = "",
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> list[ConvergencePoint]:
    """Train ``sizes × range(folds)`` runs of ``method`` for ``max(at)`` updates
    on the validation stream and score them after each update count in ``at``.

    Example:
        >>> from hrudder_core.envs.keychest import make_config
        >>> points = convergence_curve(make_config("pomdp-k1-p0-r0"), "lstm-rudder:none", [8], 1, [2, 4], 20)
        >>> [(p.size, p.update) for p in points]
        [(8, 2), (8, 4)]
    """
    at = sorted({int(u) for u in at})
    if not at or at[0] < 1:
        raise ValueError(f"checkpoints {at!r} must be update counts >= 1")
    runs = [(int(n), f) for n in sizes for f in range(folds)]
    overrides = {**(train_overrides or {}), "updates": at[-1]}
    models, train_sets, generators, _ = prepare_many(env, method, runs, "validation", model_overrides, overrides)
    held_out = heldout_set(env, heldout_episodes, "validation")
    # The q* labels do not change along training: computed once per episode set, not per checkpoint.
    held_out_labels = _labels(env, held_out)
    train_labels = [_labels(env, episodes) for episodes in train_sets]
    scores: dict[tuple[int, int], tuple[float, float]] = {}

    def score(update: int, members: list[int]) -> None:
        for i in members:
            scores[(i, update)] = (_score(models[i], held_out, held_out_labels),
                                   _score(models[i], train_sets[i], train_labels[i]))  # fmt: skip

    fit_ensemble(models, train_sets, generators, checkpoint=(at, score))
    if not scores:
        raise ValueError(f"{method} has nothing to train, so it has no convergence curve")
    points = []
    for i, (n, fold) in enumerate(runs):
        losses = np.asarray(models[i].losses)
        for start, update in zip([0, *at[:-1]], at):
            heldout, train_fit = scores[(i, update)]
            window = losses[start:update]
            points.append(
                ConvergencePoint(version, str(method), n, fold, update, float(window.mean()), heldout, train_fit)
            )
    return points


def _labels(env: KeyChestConfig, episodes) -> np.ndarray:
    return step_labels(env, episodes.pos, episodes.keys, episodes.opened)


def _score(model, episodes, labels: np.ndarray) -> float:
    return float(100 * rr_score(*model.predict(episodes.obs, episodes.actions), episodes.actions, labels).mean())


CSV_FIELDS = tuple(f.name for f in fields(ConvergencePoint))


def write_convergence(points: Sequence[ConvergencePoint], path: str | os.PathLike) -> Path:
    """``points`` as CSV (one row each, columns :data:`CSV_FIELDS`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(asdict(p) for p in points)
    return path


def read_convergence(path: str | os.PathLike) -> list[ConvergencePoint]:
    """The rows of a CSV written by :func:`write_convergence`."""
    types = {f.name: f.type for f in fields(ConvergencePoint)}
    cast = {"int": int, "float": float, "str": str}
    with open(path, newline="") as f:
        return [ConvergencePoint(**{k: cast[types[k]](v) for k, v in row.items()}) for row in csv.DictReader(f)]


def summarise(points: Sequence[ConvergencePoint]) -> dict[tuple[int, int], tuple[float, float, float]]:
    """``(size, update) -> (mean loss, mean held-out, std held-out over folds)``."""
    groups: dict[tuple[int, int], list[ConvergencePoint]] = {}
    for p in points:
        groups.setdefault((p.size, p.update), []).append(p)
    return {
        key: (float(np.mean([p.loss for p in g])), float(np.mean([p.heldout for p in g])),
              float(np.std([p.heldout for p in g])))
        for key, g in sorted(groups.items())
    }  # fmt: skip
