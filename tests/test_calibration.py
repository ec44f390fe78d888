"""Calibration of the reconstruction against the paper's training-free columns."""

import csv

import pytest

from hrudder_core import evaluate
from hrudder_core.evaluation import calibration as cal
from hrudder_core.evaluation.paper import paper_table1
from hrudder_core.files import JsonLines


def test_the_paper_table_is_transcribed_whole():
    table = paper_table1()
    assert len(table) == 8 * 16
    assert table[("pomdp-k1-p0-r0", "hopfield:reset-max:linear")] == (93.08, 4.87)
    assert table[("pomdp-k3-p50-rn", "lstm-rudder:none@1e-3")] == (49.93, 4.91)
    # the spec's reference column (best LSTM-RUDDER per row) follows from the transcription
    best = {v: max(m for (row, name), (m, _) in table.items() if row == v and name.startswith("lstm-rudder"))
            for v, _ in table}  # fmt: skip
    assert best["pomdp-k1-p50-rn"] == 51.80 and best["pomdp-k3-p0-r0"] == 66.62


def test_cells_are_untrained_validation_runs_and_the_store_resumes(tmp_path):
    protocol = cal.CalibrationProtocol(sizes=(8, 16), folds=1, heldout_episodes=40)
    store = JsonLines(tmp_path / "cells.jsonl")
    candidates = [cal.Candidate("landmarks", "enter", beta=1.0), cal.Candidate("onehot", "occupy", beta=0.5)]
    versions = ("pomdp-k1-p0-r0", "pomdp-k3-p50-r0")
    result = cal.calibrate(candidates, protocol, store, versions)
    assert len(result.cells) == 2 * 2 * 4 and all(c.runs == 2 for c in result.cells)
    cell = result.cells[0]
    stored = store.get(cal.cell_key(cell.candidate, cell.version, cell.method, protocol))["scores"]
    assert len(stored) == 2 and cell.ours == pytest.approx(sum(stored) / 2)
    assert cell.paper == paper_table1()[(cell.version, cell.method)][0]
    rmse, worst = result.fit(candidates[0])
    errors = [c.error for c in result.of(candidates[0], cal.TRAINING_FREE)]
    assert len(errors) == 6 and worst == pytest.approx(max(map(abs, errors)))
    assert rmse == pytest.approx((sum(e * e for e in errors) / 6) ** 0.5)
    # a second run measures nothing: every cell comes from the store, a cut-off last line is skipped
    with open(store.path, "a") as f:
        f.write('{"key": "cut sh')
    again = cal.calibrate(candidates, protocol, JsonLines(store.path), versions,
                          progress=lambda *_: pytest.fail("re-measured a stored cell"))  # fmt: skip
    assert [c.ours for c in again.cells] == [c.ours for c in result.cells]


def test_the_cli_writes_the_report_and_the_csv(tmp_path, capsys):
    code = evaluate.main(["calibrate", "--encodings", "landmarks", "--key-rules", "enter", "--betas", "1",
                          "--versions", "pomdp-k1-p0-r0", "--sizes", "8", "--folds", "1", "--heldout-episodes", "20",
                          "--store", str(tmp_path / "s.jsonl"), "--out-dir", str(tmp_path), "--jobs", "1"])  # fmt: skip
    assert code == 0
    report = (tmp_path / "calibration.md").read_text()
    assert "python -m hrudder_core.evaluate calibrate --encodings landmarks" in report
    assert "pomdp-k1-p0-r0 | 5.53 %" in report  # the random agent's exact success rate
    with open(tmp_path / "calibration.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == set(cal.TRAINING_FREE + cal.SOFT_CHECK)
    assert {r["obs_encoding"] for r in rows} == {"landmarks"} and len(rows) == 4
    # --all-stored reports every candidate measured under this protocol, the new one beside
    common = ["--versions", "pomdp-k1-p0-r0", "--sizes", "8", "--folds", "1", "--heldout-episodes", "20",
              "--store", str(tmp_path / "s.jsonl"), "--out-dir", str(tmp_path), "--jobs", "1"]  # fmt: skip
    assert evaluate.main(["calibrate", "--encodings", "onehot", "--key-rules", "enter", "--betas", "1", "--all-stored",
                          *common]) == 0  # fmt: skip
    report = (tmp_path / "calibration.md").read_text()
    assert "| 2 |" in report and "| onehot | enter |" in report and "| landmarks | enter |" in report
    assert "--all-stored" in report
    assert evaluate.main(["calibrate", "--encodings", "grid", "--versions", "pomdp-k1-p0-r0"]) == 2
    assert "obs_encoding='grid'" in capsys.readouterr().err


def test_a_result_store_that_is_a_directory_is_refused(tmp_path):
    with pytest.raises(ValueError, match="is a directory"):
        JsonLines(tmp_path)


def test_a_horizon_set_is_named_or_spelled_out():
    assert cal.horizon_set("spec") == cal.HORIZONS
    spelled = cal.horizon_set("32-48-64-148")
    assert spelled == {(1, 0.0): 32, (1, 0.5): 48, (3, 0.0): 64, (3, 0.5): 148}
    env = cal.make_config("pomdp-k3-p0-rn", cal.Candidate("landmarks", horizons="32-48-64-148").reconstruction)
    assert env.horizon == 64 and env.n_random == 3
    for bad in ("long", "32-48-64", "32-48-0-148", "32-48-x-148"):
        with pytest.raises(ValueError, match=f"horizons='{bad}'"):
            cal.Candidate(horizons=bad)
