"""bench/rl_speedup.py end to end on a small budget: runs, the table, and the learning figure."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from hrudder_core.plot import main as plot_main

BENCH = Path(__file__).resolve().parents[1] / "bench" / "rl_speedup.py"


def bench(*args: str) -> str:
    return subprocess.run([sys.executable, str(BENCH), *args], check=True, capture_output=True, text=True).stdout


def test_runs_resume_tabulate_and_plot(tmp_path):
    out = tmp_path / "runs.jsonl"
    common = ["--tasks", "mdp", "--seeds", "0-1", "--budget", "20", "--out", str(out)]
    bench("run", "--rewards", "delayed", "uniform", "hopfield", "--retrain-every", "5", "--online", "train_updates=5",
          *common)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted((r["reward"], r["seed"]) for r in rows) == sorted(
        (w, s) for w in ("delayed", "uniform", "hopfield") for s in (0, 1))
    hopfield = [r for r in rows if r["reward"] == "hopfield"]
    assert all(r["model_version"] >= 1 and r["options"]["train_updates"] == 5 for r in hopfield)
    assert all(len(r["greedy_success"]) == r["stopped_at"] // 5 for r in rows)
    bench("run", "--rewards", "delayed", *common)  # resumed: nothing new
    assert len(out.read_text().splitlines()) == 6
    table = bench("table", "--out", str(out))
    assert table.count("| mdp (5.5 %) |") == 3 and "| hopfield | 2 |" in table
    figure = tmp_path / "rl.png"
    assert plot_main(["learning", str(out), "--task", "mdp", "--out", str(figure)]) == 0 and figure.stat().st_size > 0
