"""The paper's claims, checked on the stored runs of the sweep: Hopfield-RUDDER
(``reset-max``, linear mapping) above LSTM-RUDDER, and its few-sample claim
(evaluation spec §5: the ordering is the claim to reproduce).

With ``H`` the scores of ``hopfield:reset-max:linear`` and ``L`` those of one
LSTM-RUDDER column, per version:

    best L    = argmax_L mean(L)                      over the LSTM-RUDDER columns that have runs
    margin    = mean(H on R_L) − mean(L)              R_L: the (size, fold) runs that L has (paired)
    few-shot  = min_L [mean(H at n = 8 on F_L) − mean(L at n = 512)]   F_L: the folds L has at n = 512
    vs paper  = mean(H) − the paper's figure           (POMDP rows; Table A2 is not published)

Pairing matters while a column is incomplete: an LSTM-RUDDER column with
folds 0–1 only is compared with H on those folds, not on all ten, in the
margin and in the few-shot claim alike.  Once every column has all ten
folds the few-shot claim is ``mean(H at n = 8) − max_L mean(L at n = 512)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from hrudder_core.evaluation.paper import paper_table1
from hrudder_core.evaluation.table import RunKey

#: The method whose claims are checked and the baselines it is checked against.
HOPFIELD = "hopfield:reset-max:linear"
LSTM_PREFIX = "lstm-rudder:"
#: The smallest and the largest training set of the protocol (spec §5).
FEW, MANY = 8, 512
#: The targets (issue 10): margin over the best LSTM-RUDDER, and the few-shot cell.
MARGIN_TARGET = 10.0
FEW_SHOT_VERSION, FEW_SHOT_MEAN, FEW_SHOT_WORST = "pomdp-k1-p0-r0", 85.0, 70.0

Scores = dict[tuple[int, int], float]  # (size, fold) -> rr_score


def collect(rows: Iterable[dict], wanted: set[str] | None = None) -> dict[tuple[str, str], Scores]:
    """``(version, method) -> {(size, fold): score}`` from stored rows (with
    ``wanted``, only the rows whose key digest is in it)."""
    out: dict[tuple[str, str], Scores] = {}
    for row in rows:
        key = RunKey(**row["key"])
        if wanted is None or key.digest in wanted:
            out.setdefault((key.version, key.method), {})[(key.size, key.fold)] = float(row["score"])
    return out


def _mean(scores: Scores, runs: Iterable[tuple[int, int]] | None = None) -> tuple[float, int]:
    values = [scores[r] for r in (scores if runs is None else runs) if r in scores]
    return (float(np.mean(values)) if values else float("nan")), len(values)


def _at(scores: Scores, size: int) -> Scores:
    return {r: s for r, s in scores.items() if r[0] == size}


def check_version(scores: dict[tuple[str, str], Scores], version: str) -> dict | None:
    """The claims of one version (None without runs of ``HOPFIELD``): every
    quantity of the module docstring, with the runs behind it.

    Example:
        >>> s = {("v", HOPFIELD): {(8, 0): 90.0, (8, 1): 80.0, (512, 0): 92.0, (512, 1): 94.0},
        ...      ("v", "lstm-rudder:none@1e-3"): {(512, 0): 70.0}}
        >>> c = check_version(s, "v")
        >>> c["best_lstm"], c["margin"], c["few_shot"]
        ('lstm-rudder:none@1e-3', 22.0, 20.0)
    """
    h = scores.get((version, HOPFIELD))
    if not h:
        return None
    out = {"version": version, "hopfield": _mean(h), "best_lstm": None, "margin": float("nan"),
           "few_shot": float("nan"), "hopfield_few": _mean(_at(h, FEW))}  # fmt: skip
    lstm = {m: s for (v, m), s in scores.items() if v == version and m.startswith(LSTM_PREFIX) and s}
    if lstm:
        means = {m: _mean(s) for m, s in lstm.items()}
        best = max(means, key=lambda m: means[m][0])
        out["best_lstm"], out["lstm"] = best, means[best]
        out["hopfield_paired"] = _mean(h, lstm[best])
        out["margin"] = out["hopfield_paired"][0] - out["lstm"][0]
        few_h = _at(h, FEW)
        for s in lstm.values():
            many = _at(s, MANY)
            paired = _mean(few_h, [(FEW, fold) for _, fold in many])
            if not paired[1]:
                continue
            lstm_many = _mean(many)
            gap = paired[0] - lstm_many[0]
            if np.isnan(out["few_shot"]) or gap < out["few_shot"]:
                out["hopfield_few"], out["lstm_many"], out["few_shot"] = paired, lstm_many, gap
    return out


def _fmt(value: tuple[float, int] | None) -> str:
    return "–" if value is None or value[1] == 0 else f"{value[0]:.2f} ({value[1]})"


def _verdict(value: float, target: float) -> str:
    """``value`` against ``target``, printed to 2 decimals, or to as many more as
    it takes for the printed number to agree with the verdict (9.996 against 10
    prints ``+9.996 **missed**``, not ``+10.00 **missed**``)."""
    if np.isnan(value):
        return "–"
    met = value >= target
    digits = 2
    while digits < 6 and (round(value, digits) >= target) != met:
        digits += 1
    return f"{value:+.{digits}f} {'met' if met else '**missed**'}"


def render_claims(scores: dict[tuple[str, str], Scores], versions: Iterable[str]) -> str:
    """A markdown report: one row per version, then the few-shot cell."""
    paper = paper_table1()
    lines = [
        f"The paper's claims on the stored runs: `{HOPFIELD}` (H) against the best LSTM-RUDDER column (L, "
        f"the highest mean among those with runs), paired on L's (size, fold) runs; in brackets the runs. "
        f"The few-shot claim pairs H at n = {FEW} with each L at n = {MANY} on that L's folds and shows the "
        f"closest L. Targets: margin ≥ {MARGIN_TARGET:g}, H at n = {FEW} ≥ every L at n = {MANY}, H ≥ the paper.",
        "",
        f"| version | H (runs) | paper | H − paper | best L | L (runs) | H on L's runs | margin | "
        f"H at n = {FEW} (on L's folds) | closest L at n = {MANY} | few-shot |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    checked = [c for v in versions if (c := check_version(scores, v)) is not None]
    for c in checked:
        ref = paper.get((c["version"], HOPFIELD))
        versus = "–" if ref is None else f"{ref[0]:.2f}"
        delta = "–" if ref is None else _verdict(c["hopfield"][0] - ref[0], 0.0)
        best = "–" if c["best_lstm"] is None else f"`{c['best_lstm']}`"
        lines.append(
            f"| {c['version']} | {_fmt(c['hopfield'])} | {versus} | {delta} | {best} | {_fmt(c.get('lstm'))} | "
            f"{_fmt(c.get('hopfield_paired'))} | {_verdict(c['margin'], MARGIN_TARGET)} | "
            f"{_fmt(c['hopfield_few'])} | {_fmt(c.get('lstm_many'))} | {_verdict(c['few_shot'], 0.0)} |"
        )
    few = _at(scores.get((FEW_SHOT_VERSION, HOPFIELD), {}), FEW)
    if few:
        mean, worst = float(np.mean(list(few.values()))), min(few.values())
        met = mean >= FEW_SHOT_MEAN and worst >= FEW_SHOT_WORST
        lines += ["", f"`{FEW_SHOT_VERSION}` at n = {FEW}: H mean {mean:.2f} over {len(few)} folds, worst fold "
                      f"{worst:.2f} (target ≥ {FEW_SHOT_MEAN:g} and no fold below {FEW_SHOT_WORST:g}: "
                      f"{'met' if met else '**missed**'})."]  # fmt: skip
    return "\n".join(lines) + "\n"


def write_claims(rows: Iterable[dict], wanted: set[str], versions: Iterable[str],
                 out_dir: str | os.PathLike) -> Path:
    """``claims.md`` (:func:`render_claims`) of the stored runs whose key digest is in ``wanted``."""
    path = Path(out_dir) / "claims.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_claims(collect(rows, wanted), versions))
    return path
