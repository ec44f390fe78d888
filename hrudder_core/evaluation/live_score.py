"""The live rr_score of a run: per-episode scores from recorded predictions
and true states, and their means over windows of episodes.

This is what the simulator node (:mod:`hrudder_ros.keychest_sim`) logs as it
runs, computed again offline from what a run recorded: for each episode the
redistributor's ``ĝ_t(a_t)`` and ``ĝ_t(ā_t)``, the actions taken and the true
hidden state ``(pos, keys, opened)`` that gives the q* labels (evaluation
spec §3-4).  Pure functions of arrays; no ROS, no files.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hrudder_core.envs.keychest import KeyChestConfig
from hrudder_core.scoring import ceiling, rr_score, step_labels


class WindowMeans(NamedTuple):
    """Means over consecutive windows of episodes.

    Attributes:
        end: ``(W,)`` int, the number of episodes scored when the window closes
            (the episode index of the simulator's log line, 1-based).
        size: ``(W,)`` int, episodes in each window (the last may be shorter).
        score, ceiling: ``(W,)`` float, mean rr_score and mean perfect-predictor
            score of the window, in percent.
    """

    end: np.ndarray
    size: np.ndarray
    score: np.ndarray
    ceiling: np.ndarray


def episode_scores(
    cfg: KeyChestConfig,
    g_hat: np.ndarray,
    g_hat_alt: np.ndarray,
    actions: np.ndarray,
    pos: np.ndarray,
    keys: np.ndarray,
    opened: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode rr_score and perfect-predictor ceiling, both in [0, 1]::

        rr_score = 0.5 + (1 / 2T) · Σ_t scr_t,   ceiling = 0.5 + 0.5 · (relevant steps / T)

    (:func:`hrudder_core.scoring.rr_score`, :func:`hrudder_core.scoring.ceiling`)
    with the labels of the true state ``(pos, keys, opened)`` observed before
    step ``t``.  A missing prediction (NaN, e.g. a reward that never arrived)
    scores 0 at its step, as in the simulator.

    Shape:
        Inputs: ``g_hat``, ``g_hat_alt``, ``actions``, ``pos``, ``keys``, ``opened``: ``(E, T)``.
        Output: ``(scores, ceilings)``, both ``(E,)`` float64.
    """
    shapes = {name: np.shape(a) for name, a in
              (("g_hat", g_hat), ("g_hat_alt", g_hat_alt), ("actions", actions),
               ("pos", pos), ("keys", keys), ("opened", opened))}  # fmt: skip
    if len(set(shapes.values())) != 1 or len(shapes["g_hat"]) != 2:
        raise ValueError(f"episode_scores needs equal (episodes, steps) arrays, got shapes {shapes}")
    labels = step_labels(cfg, np.asarray(pos, np.intp), np.asarray(keys, np.intp), np.asarray(opened, bool))
    return rr_score(g_hat, g_hat_alt, actions, labels), ceiling(labels)


def window_means(scores: np.ndarray, ceilings: np.ndarray, window: int) -> WindowMeans:
    """Means of ``scores`` and ``ceilings`` (in [0, 1]) over consecutive windows
    of ``window`` episodes, in percent, as the simulator logs them every
    ``score_every`` episodes; a last, shorter window is kept (its ``size`` says so)::

        score_w = 100 · mean(scores[w · window : (w + 1) · window])

    Shape:
        Inputs: ``scores``, ``ceilings``: ``(E,)``.
        Output: :class:`WindowMeans` of ``W = ceil(E / window)`` windows.

    Example:
        >>> means = window_means(np.array([0.5, 1.0, 0.75, 1.0, 0.5]), np.ones(5), 2)
        >>> means.end.tolist(), means.size.tolist(), means.score.tolist()
        ([2, 4, 5], [2, 2, 1], [75.0, 87.5, 50.0])
    """
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window!r}")
    scores = np.asarray(scores, dtype=np.float64)
    ceilings = np.asarray(ceilings, dtype=np.float64)
    if scores.shape != ceilings.shape or scores.ndim != 1:
        raise ValueError(f"scores and ceilings must be equal 1-D arrays, got {scores.shape} and {ceilings.shape}")
    starts = np.arange(0, scores.size, window)
    ends = np.minimum(starts + window, scores.size)
    return WindowMeans(
        end=ends.astype(np.int64),
        size=(ends - starts).astype(np.int64),
        score=np.array([100.0 * scores[a:b].mean() for a, b in zip(starts, ends)]),
        ceiling=np.array([100.0 * ceilings[a:b].mean() for a, b in zip(starts, ends)]),
    )
