"""The figures: an episode's redistributed reward, rr_score against the
training-set size, and the live learning curve of a recorded run
(``python -m hrudder_core.plot`` draws them from the command line).

* :func:`episode_figure` (the analogue of the paper's Fig. 3): for one
  random-agent episode, the reward the online redistributor gives every step,
  ``r_t = ĝ_t − ĝ_{t−1}`` with ``ĝ_{−1}`` the memory's mean return
  (:func:`redistribute`, a frozen :class:`hrudder_core.online.OnlineRedistributor`,
  exactly as the node computes it), under the agent's track through the
  key-chest positions, with key pick-ups, key losses and the chest opening
  marked and the environment's delayed reward at the last step for contrast.
* :func:`sizes_figure`: mean rr_score ± std over folds against n (log2 axis),
  one line per method and one panel per version, from ``by_size.csv``; the
  perfect-predictor ceiling dashed.  Cells with fewer runs than ``folds`` are
  annotated with their count.
* :func:`learning_figure`: greedy success rate of learning agents against
  episodes, per reward, over seeds (``bench/rl_speedup.py``'s runs).
* :func:`curve_figure`: rr_score per window of episodes of a recorded run
  (:mod:`hrudder_core.bags.recorded_run`, :mod:`hrudder_core.evaluation.live_score`),
  the ceiling, and the node's memory size where the bag has diagnostics.

Figures are drawn on ``matplotlib.figure.Figure`` objects (the Agg renderer,
no pyplot and no global state); every randomness comes from explicit seeds.
:func:`save` writes one in the format its file name's extension names.
"""

from __future__ import annotations

import csv
import json
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backend_bases import FigureCanvasBase
from matplotlib.figure import Figure

from hrudder_core.bags.recorded_run import RecordedRun
from hrudder_core.datasets import Episodes, sample_random_episodes
from hrudder_core.envs.keychest import KeyChestConfig, make_config, transition
from hrudder_core.evaluation.convergence import ConvergencePoint, summarise
from hrudder_core.evaluation.live_score import episode_scores, window_means
from hrudder_core.evaluation.protocol import N_FOLDS
from hrudder_core.models import resolve_configs
from hrudder_core.online import checkpoint
from hrudder_core.scoring import ceiling, rr_score, step_labels

DPI = 110
PICKS = ("auto", "success", "success-loss", "failure")
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
          "tab:olive", "tab:cyan")  # fmt: skip


# --------------------------------------------------------------------------
# episode: the redistributed reward of one episode


@dataclass(frozen=True)
class EpisodeEvents:
    """``(T,)`` bool masks of the steps whose action caused an event."""

    pickup: np.ndarray
    loss: np.ndarray
    opening: np.ndarray


def episode_events(cfg: KeyChestConfig, episodes: Episodes) -> list[EpisodeEvents]:
    """Key pick-ups, key losses (keys drop to 0 on entering the start) and the
    chest opening, at the step whose action caused them.

    The state after the last step is not recorded: its opening is read from
    the return, and a key loss on the very last step is not seen.
    """
    e = len(episodes)
    _, k_last, _ = transition(cfg, episodes.pos[:, -1], episodes.keys[:, -1], episodes.opened[:, -1],
                              episodes.actions[:, -1], np.ones(e))  # fmt: skip
    keys_after = np.concatenate([episodes.keys[:, 1:], k_last[:, None]], axis=1)
    opened_after = np.concatenate([episodes.opened[:, 1:], (episodes.returns > 0.5)[:, None]], axis=1)
    pickup = keys_after > episodes.keys
    loss = (keys_after == 0) & (episodes.keys > 0)
    opening = opened_after & ~episodes.opened
    return [EpisodeEvents(pickup[i], loss[i], opening[i]) for i in range(e)]


def pick_episode(cfg: KeyChestConfig, rng: np.random.Generator, pick: str = "auto", batches: int = 200) -> Episodes:
    """One random-agent episode of the kind ``pick``: ``success``,
    ``success-loss`` (a success after a key loss before the chest opened), ``failure``, or ``auto``
    (``success-loss`` when keys can be lost, else ``success``); the first such
    episode drawn from ``rng``, as a one-episode :class:`Episodes`."""
    if pick not in PICKS:
        raise ValueError(f"pick={pick!r}: must be one of {', '.join(PICKS)}")
    if pick == "auto":
        pick = "success-loss" if cfg.p_loss > 0 else "success"
    if pick == "success-loss" and cfg.p_loss == 0:
        raise ValueError(f"pick=success-loss needs p_loss > 0, the environment has p_loss={cfg.p_loss}")
    for _ in range(batches):
        chunk = sample_random_episodes(cfg, 256, rng)
        won = chunk.returns > 0.5
        if pick == "success-loss":
            # A loss before the chest opens (one after it changes nothing).
            lost = np.array([(ev.loss & ~np.cumsum(ev.opening).astype(bool)).any() for ev in episode_events(cfg, chunk)])
            ok = won & lost
        else:
            ok = won if pick == "success" else ~won
        if ok.any():
            return chunk[np.flatnonzero(ok)[:1]]
    raise ValueError(f"no {pick} episode in {batches * 256} random episodes of {cfg.to_json()}")


def redistribute(ckpt: checkpoint.Checkpoint, features: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``r_t``, ``ĝ_t(a_t)``, ``ĝ_t(ā_t)`` (each ``(T,)``) of one episode's
    state-action features ``(T, K)`` (action one-hot last), computed step by
    step by a frozen :class:`OnlineRedistributor` loaded from ``ckpt``."""
    from hrudder_core.online import OnlineConfig, OnlineRedistributor

    k = features.shape[1]
    if k != ckpt.pattern_dim:
        raise ValueError(f"the checkpoint expects {ckpt.pattern_dim} features per step, the episode has {k}")
    online = OnlineRedistributor(
        OnlineConfig(method=ckpt.method, feature_dim=k, action_slice=(k - 2, k), n_actions=2, background=False), ckpt
    )
    if online.cold_reason:
        raise ValueError(f"the checkpoint cannot redistribute: {online.cold_reason} (train it with --with-memory)")
    out = np.array([online.step(0, t, features[t]) for t in range(features.shape[0])], dtype=np.float64)
    return out[:, 0], out[:, 1], out[:, 2]


def episode_figure(
    cfg: KeyChestConfig, episode: Episodes, rewards: np.ndarray, g_hat: np.ndarray, g_hat_alt: np.ndarray, title: str
) -> Figure:
    """The agent's track (top) and the redistributed reward per step (bottom)
    of a one-episode ``episode``, events marked on both."""
    t_max = episode.horizon
    steps = np.arange(t_max)
    events = episode_events(cfg, episode)[0]
    labels = step_labels(cfg, episode.pos, episode.keys, episode.opened)
    score = float(rr_score(g_hat[None], g_hat_alt[None], episode.actions, labels)[0])
    top = float(ceiling(labels)[0])

    fig = Figure(figsize=(8.5, 5.4), layout="constrained")
    track, reward = fig.subplots(2, 1, sharex=True, height_ratios=(1.0, 1.5))
    keys = episode.keys[0]
    track.plot(steps, episode.pos[0], color="0.6", lw=1, zorder=1)
    points = track.scatter(steps, episode.pos[0], c=keys, cmap="viridis", vmin=0, vmax=cfg.n_keys, s=18, zorder=2)
    fig.colorbar(points, ax=track, label="keys held", ticks=range(cfg.n_keys + 1), pad=0.01, aspect=12)
    for where, name in ((cfg.key_pos, "key"), (cfg.start_pos, "start"), (cfg.chest_pos, "chest")):
        track.axhline(where, color="0.85", lw=0.8, zorder=0)
        track.annotate(name, (1.0, where), xycoords=("axes fraction", "data"), xytext=(3, 0),
                       textcoords="offset points", va="center", fontsize=8, color="0.4")  # fmt: skip
    track.set_ylabel("position")
    track.set_ylim(-0.7, cfg.n_positions - 0.3)
    track.set_title(title, fontsize=10, pad=14)

    colors = np.where(rewards >= 0, "tab:green", "tab:red")
    reward.bar(steps, rewards, color=colors, width=0.8, label=r"redistributed $r_t = \hat g_t - \hat g_{t-1}$")
    reward.step(steps, g_hat, where="mid", color="0.35", lw=1, label=r"$\hat g_t$ (predicted return)")
    ret = float(episode.returns[0])
    reward.bar([t_max - 1], [ret], width=0.8, fill=False, hatch="///", edgecolor="black",
               label=f"environment reward (delayed): {ret:g}")  # fmt: skip
    reward.axhline(0, color="black", lw=0.6)
    reward.set_xlabel("step t")
    reward.set_ylabel("reward")
    reward.set_xlim(-1, t_max)
    reward.legend(loc="upper left", fontsize=8, frameon=False)
    reward.text(0.99, 0.02, f"episode rr_score {100 * score:.1f} % (ceiling {100 * top:.1f} %)",
                transform=reward.transAxes, ha="right", va="bottom", fontsize=8)  # fmt: skip

    marks = (("key", events.pickup, "tab:blue"), ("key lost", events.loss, "tab:orange"),
             ("chest", events.opening, "tab:purple"))  # fmt: skip
    for name, mask, color in marks:
        for t in np.flatnonzero(mask):
            for ax in (track, reward):
                ax.axvline(t, color=color, lw=1, ls="--", alpha=0.8, zorder=0)
            track.annotate(name, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(0, 2),
                           textcoords="offset points", ha="center", va="bottom", fontsize=7, color=color)  # fmt: skip
    return fig


# --------------------------------------------------------------------------
# sizes: rr_score against the training-set size


@dataclass(frozen=True)
class SizeRow:
    version: str
    method: str
    size: int
    mean: float
    std: float
    runs: int


BY_SIZE_NEEDED = ("version", "method", "size", "mean", "std", "runs")


def read_by_size(path: str | os.PathLike) -> list[SizeRow]:
    """The rows of a ``by_size.csv`` (:func:`hrudder_core.evaluation.table.write_by_size`)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in BY_SIZE_NEEDED if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a by_size.csv, missing column(s) {missing}; has {reader.fieldnames}")
        rows = [SizeRow(r["version"], r["method"], int(r["size"]), float(r["mean"]), float(r["std"]), int(r["runs"]))
                for r in reader]  # fmt: skip
    if not rows:
        raise ValueError(f"{path}: no rows")
    return rows


def read_ceilings(paths: list[Path]) -> dict[tuple, float]:
    """Perfect-predictor ceilings (%) by ``(observability, n_k, p_l, n_random)``
    from table CSVs (``table1.csv``, ``tableA2.csv``) that exist among ``paths``."""
    out: dict[tuple, float] = {}
    for path in paths:
        if not path.is_file():
            continue
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                if "ceiling" in r:
                    out[(r["observability"], int(r["n_k"]), float(r["p_l"]), int(r["n_random"]))] = float(r["ceiling"])
    return out


def _version_key(version: str) -> tuple:
    cfg = make_config(version)
    return (cfg.observability, cfg.n_keys, float(cfg.p_loss), cfg.n_random)


def sizes_figure(rows: list[SizeRow], ceilings: dict[tuple, float], folds: int = N_FOLDS) -> Figure:
    """One panel per version, one line per method (mean ± std over folds)."""
    versions = list(dict.fromkeys(r.version for r in rows))
    methods = sorted({r.method for r in rows})
    color = {m: COLORS[i % len(COLORS)] for i, m in enumerate(methods)}
    ncols = min(4, len(versions))
    nrows = -(-len(versions) // ncols)
    fig = Figure(figsize=(3.3 * ncols + 0.4, 2.7 * nrows + 0.9), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharey=True, squeeze=False)).ravel()
    by_cell: dict[tuple[str, str], list[SizeRow]] = defaultdict(list)
    for r in rows:
        by_cell[(r.version, r.method)].append(r)
    sizes = sorted({r.size for r in rows})
    for ax, version in zip(axes, versions):
        for method in methods:
            cell = sorted(by_cell.get((version, method), []), key=lambda r: r.size)
            if not cell:
                continue
            x = [r.size for r in cell]
            ax.errorbar(x, [r.mean for r in cell], yerr=[r.std for r in cell], color=color[method], marker="o",
                        ms=3.5, lw=1.2, capsize=2, label=method)  # fmt: skip
            for r in cell:
                if r.runs < folds:
                    ax.annotate(f"{r.runs}", (r.size, r.mean), xytext=(3, 3), textcoords="offset points",
                                fontsize=6, color=color[method])  # fmt: skip
        top = ceilings.get(_version_key(version))
        if top is not None:
            ax.axhline(top, color="black", ls="--", lw=0.9, label="perfect predictor")
        ax.axhline(50, color="0.7", ls=":", lw=0.8)
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes, [str(s) for s in sizes], fontsize=7)
        ax.set_title(version, fontsize=9)
        ax.grid(alpha=0.3, lw=0.5)
    for ax in axes[len(versions):]:
        ax.set_visible(False)
    for ax in axes[::ncols]:
        ax.set_ylabel("rr_score (%)")
    for ax in axes[(nrows - 1) * ncols :]:
        ax.set_xlabel("training episodes n")
    handles, names = {}, []
    for ax in axes[: len(versions)]:
        for h, name in zip(*ax.get_legend_handles_labels()):
            if name not in handles:
                handles[name] = h
                names.append(name)
    note = f"; small numbers: runs, where fewer than {folds}" if any(r.runs < folds for r in rows) else ""
    fig.legend([handles[n] for n in names], names, loc="outside lower center", ncols=min(4, len(names)), fontsize=8,
               frameon=False, title=f"mean ± std over folds{note}", title_fontsize=8)  # fmt: skip
    return fig


# --------------------------------------------------------------------------
# curve: the live learning curve of a recorded run


def curve_figure(label: str, cfg: KeyChestConfig, run: RecordedRun, window: int) -> Figure:
    """rr_score per window of episodes of a recorded run in environment ``cfg``,
    the ceiling and (where recorded) the node's memory size on a second axis."""
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = fig.subplots()
    scores, ceilings = episode_scores(cfg, run.g_hat, run.g_hat_alt, run.actions, run.pos, run.keys, run.opened)
    means = window_means(scores, ceilings, window)
    ax.scatter(np.arange(1, len(scores) + 1), 100 * scores, s=4, color="tab:blue", alpha=0.2, lw=0,
               label="single episodes")  # fmt: skip
    ax.plot(means.end, means.score, marker="o", ms=4, color="tab:blue", label=f"rr_score, mean of the last {window}")
    ax.plot(means.end, means.ceiling, ls="--", color="black", lw=1, label="perfect predictor")
    ax.axhline(50, color="0.7", ls=":", lw=0.8)
    ax.set_xlabel("episodes ended")
    ax.set_ylabel("live rr_score (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{label}: live rr_score over {len(scores)} episodes "
                 f"(last {means.size[-1]}: {means.score[-1]:.1f} %)", fontsize=10)  # fmt: skip
    handles, names = ax.get_legend_handles_labels()
    if run.memory_patterns.size:
        mem = ax.twinx()
        (line,) = mem.step(run.memory_episodes, run.memory_patterns, where="post", color="tab:gray", lw=1)
        mem.set_ylabel("memory (stored patterns)", color="tab:gray")
        mem.set_ylim(bottom=0)
        handles.append(line)
        names.append("memory size (diagnostics)")
    ax.legend(handles, names, loc="lower right", fontsize=8, frameon=False)
    return fig


# --------------------------------------------------------------------------
# learning: success rate of learning agents against episodes (bench/rl_speedup.py)


def read_learning_runs(path: str | os.PathLike) -> list[dict]:
    """The runs of ``bench/rl_speedup.py`` (one JSON object a line: ``task``, ``reward``, ``seed``,
    ``eval_every``, ``budget``, ``greedy_success`` per evaluation)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    if not rows:
        raise ValueError(f"{path}: no runs")
    return rows


def learning_figure(rows: list[dict], tasks: list[str], threshold: float = 0.9) -> Figure:
    """Greedy success rate against episodes, one line per reward (and ``tag``: a variant) as the
    median over seeds, shaded between the quartiles, one panel per task.  A run stopped early (its success held above
    ``threshold``) is held at its last value up to the budget."""
    fig = Figure(figsize=(5.0 * len(tasks), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(tasks), sharey=True))
    for ax, task in zip(axes, tasks):
        runs = [r for r in rows if r["task"] == task]
        if not runs:
            raise ValueError(f"no runs of task {task!r}; tasks: {sorted({r['task'] for r in rows})}")
        for reward, tag in dict.fromkeys((r["reward"], r.get("tag", "")) for r in runs):
            sel = [r for r in runs if r["reward"] == reward and r.get("tag", "") == tag]
            n_eval = max(r["budget"] // r["eval_every"] for r in sel)
            curves = np.array([np.pad(r["greedy_success"], (0, n_eval - len(r["greedy_success"])), mode="edge")
                               for r in sel])  # fmt: skip
            x = sel[0]["eval_every"] * np.arange(1, n_eval + 1)
            q1, med, q3 = np.percentile(100 * curves, [25, 50, 75], axis=0)
            label = f"{reward} [{tag}]" if tag else reward
            (line,) = ax.plot(x, med, lw=1.5, label=f"{label} ({len(sel)} seeds)")
            ax.fill_between(x, q1, q3, color=line.get_color(), alpha=0.2, lw=0)
        ax.axhline(100 * threshold, color="0.6", ls=":", lw=0.8)
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("episodes")
        ax.legend(fontsize=8, frameon=False, loc="lower right")
    axes[0].set_ylabel("greedy success (%), median and IQR over seeds")
    axes[0].set_ylim(-2, 102)
    return fig


def convergence_figure(curves: list[list[ConvergencePoint]]) -> Figure:
    """One column per curve (a method on a version, :mod:`hrudder_core.evaluation.convergence`):
    above, the held-out rr_score against updates, one line per training-set size (mean
    over folds, shaded ± the std over folds); below, the training loss (log scale); dashed,
    the method's default number of updates."""
    fig = Figure(figsize=(4.2 * len(curves), 6.0), layout="constrained")
    axes = np.array(fig.subplots(2, len(curves), sharex="col", squeeze=False))
    for column, points in enumerate(curves):
        if not points:
            raise ValueError("an empty convergence curve")
        top, bottom = axes[0, column], axes[1, column]
        summary = summarise(points)
        for size in sorted({n for n, _ in summary}):
            rows = [(u, *v) for (n, u), v in summary.items() if n == size]
            x, loss, mean, spread = (np.array(c) for c in zip(*rows))
            (line,) = top.plot(x, mean, marker=".", lw=1.2, label=f"n = {size}")
            top.fill_between(x, mean - spread, mean + spread, color=line.get_color(), alpha=0.15, lw=0)
            bottom.plot(x, loss, marker=".", lw=1.2, color=line.get_color())
        budget = resolve_configs(points[0].method)[1].updates
        for ax in (top, bottom):
            ax.axvline(budget, color="0.5", ls="--", lw=0.8)
        top.set_title(f"{points[0].method}\n{points[0].version} (validation; dashed: default budget)", fontsize=9)
        bottom.set_xscale("log")
        bottom.set_yscale("log")
        bottom.set_xlabel("updates")
    axes[0, 0].set_ylabel("held-out rr_score (%)")
    axes[1, 0].set_ylabel("training loss (mean since the last point)")
    axes[0, -1].legend(fontsize=7, frameon=False, loc="lower right")
    return fig


# --------------------------------------------------------------------------
# files

#: Every format matplotlib writes, by file name extension (no dot).
FORMATS = tuple(sorted(FigureCanvasBase.get_supported_filetypes()))


def figure_format(path: str | os.PathLike) -> str:
    """The format of a figure file, from its extension (``png``, ``pdf``, ``svg``, ...).

    Example:
        >>> figure_format("results/figures/sizes.PDF")
        'pdf'
        >>> figure_format("sizes.xyz")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ValueError: sizes.xyz: unknown figure format '.xyz'; known: ...pdf, ..., png, ..., svg, ...
    """
    suffix = Path(path).suffix
    if suffix[1:].lower() not in FORMATS:
        what = f"unknown figure format {suffix!r}" if suffix else "no extension to take the figure format from"
        raise ValueError(f"{path}: {what}; known: {', '.join(FORMATS)}")
    return suffix[1:].lower()


def save(fig: Figure, out: str | os.PathLike, dpi: int = DPI) -> Path:
    """Write ``fig`` in the format of ``out``'s extension (parent folders made); the path."""
    out = Path(out)
    fmt = figure_format(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format=fmt)
    return out
