"""The paper's published figures (Widrich et al., 2021, Table 1: the POMDP rows;
Table A2's MDP rows are in the missing appendix), transcribed into
``paper_table1.csv`` beside this module, and the comparison of our cells with them.

    Δ = ours − paper      (per cell: mean rr_score over sizes and folds, in points)
"""

from __future__ import annotations

import csv
from pathlib import Path

#: The paper's Table 1 (POMDP rows, all 16 columns), transcribed.
PAPER_TABLE1 = Path(__file__).with_name("paper_table1.csv")


def version_name(n_keys: int, p_loss: float, n_random: str) -> str:
    """The POMDP version name of a paper row (``n_random`` ``0`` or ``n_obs``)."""
    return f"pomdp-k{n_keys}-p{round(100 * p_loss)}-{'rn' if n_random == 'n_obs' else 'r0'}"


def paper_table1() -> dict[tuple[str, str], tuple[float, float]]:
    """``(version, method) -> (mean, std)`` of the paper's Table 1 (POMDP rows, 16 columns).

    Example:
        >>> paper_table1()[("pomdp-k1-p0-r0", "hopfield:max:none")]
        (89.96, 5.74)
    """
    with open(PAPER_TABLE1) as f:
        rows = csv.DictReader(line for line in f if not line.startswith("#"))
        return {
            (version_name(int(r["n_keys"]), float(r["p_loss"]), r["n_random"]), r["method"]): (
                float(r["mean"]), float(r["std"]))
            for r in rows
        }  # fmt: skip


def render_comparison(ours: dict[tuple[str, str], tuple[float, int]]) -> str:
    """A markdown table of every cell we have that the paper has: ours (runs), paper, Δ.

    ``ours`` maps ``(version, method)`` to ``(mean, runs)``.
    """
    paper = paper_table1()
    lines = ["rr_score in percent: ours (runs of the 70) against the paper's Table 1; Δ = ours − paper.", "",
             "| version | method | ours | paper | Δ |", "|---|---|---|---|---|"]  # fmt: skip
    for (version, method), (mean, runs) in sorted(ours.items()):
        if (version, method) in paper:
            ref = paper[(version, method)][0]
            lines.append(f"| {version} | `{method}` | {mean:.2f} ({runs}) | {ref:.2f} | {mean - ref:+.2f} |")
    return "\n".join(lines) + "\n"
