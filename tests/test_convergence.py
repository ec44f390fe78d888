"""Convergence curves: checkpoints observe the training without changing it,
and the row at update u is what a budget of u updates gives."""

import numpy as np
import pytest
import torch

from hrudder_core.envs.keychest import make_config
from hrudder_core.evaluate import main
from hrudder_core.evaluation.convergence import convergence_curve, read_convergence, summarise
from hrudder_core.evaluation.protocol import prepare_many
from hrudder_core.models import fit_ensemble
from hrudder_core.plot import main as plot_main

ENV = make_config("pomdp-k1-p0-r0")
RUNS = [(8, 0), (16, 0), (8, 1)]


def _trained(method: str, updates: int, record=None):
    models, train, gens, _ = prepare_many(ENV, method, RUNS, "validation", train_overrides={"updates": updates})
    checkpoint = None if record is None else ([3, 6], lambda update, members: record(models, update, members))
    fit_ensemble(models, train, gens, checkpoint=checkpoint)
    return models


@pytest.mark.parametrize("method", ["lstm-rudder:reset-max@1e-3", "hopfield:reset-max:linear", "hopfield:lstm-full:none"])
def test_checkpoints_do_not_change_the_trajectory_and_match_a_shorter_budget(method):
    seen = {}

    def record(models, update, members):
        for i in members:
            seen[(i, update)] = [p.detach().clone() for p in models[i].model.parameters()]

    models = _trained(method, 6, record)
    plain = _trained(method, 6)
    short = _trained(method, 3)
    assert sorted(seen) == [(i, u) for i in range(len(RUNS)) for u in (3, 6)]
    for i in range(len(RUNS)):
        assert models[i].losses == plain[i].losses
        for a, b, c in zip(models[i].model.parameters(), plain[i].model.parameters(), seen[(i, 6)]):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
            torch.testing.assert_close(a, c, rtol=0, atol=0)
        # A shorter budget is the same trajectory cut early (batched kernels round alike).
        for a, b in zip(short[i].model.parameters(), seen[(i, 3)]):
            torch.testing.assert_close(a, b)


def test_the_command_writes_rows_per_run_and_checkpoint(tmp_path, capsys):
    out = tmp_path / "curve.csv"
    args = ["convergence", "--method", "lstm-rudder:none", "--sizes", "8,16", "--folds", "2", "--episodes", "40",
            "--at", "2,5", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    points = read_convergence(out)
    assert [(p.size, p.fold, p.update) for p in points] == [
        (n, f, u) for n in (8, 16) for f in (0, 1) for u in (2, 5)
    ]
    assert all(np.isfinite(p.loss) and 0 <= p.heldout <= 100 for p in points)
    assert set(summarise(points)) == {(8, 2), (8, 5), (16, 2), (16, 5)}
    assert "held-out" in capsys.readouterr().out
    figure = tmp_path / "curve.png"
    assert plot_main(["convergence", str(out), str(out), "--out", str(figure)]) == 0
    assert figure.read_bytes().startswith(b"\x89PNG")


def test_bad_checkpoints_are_refused_with_the_value():
    with pytest.raises(ValueError, match=r"\[0\]"):
        convergence_curve(ENV, "lstm-rudder:none", [8], 1, [0], 10)
    with pytest.raises(ValueError, match="hopfield:max:none has nothing to train"):
        convergence_curve(ENV, "hopfield:max:none", [8], 1, [5], 10)
