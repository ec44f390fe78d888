"""The Fig. 3 measurements on the crafting chain: the formulas on a hand-made
episode, the training-set streams, a real (small) fit, the CLI and the figure."""

import numpy as np
import pytest

from hrudder_core.envs.crafting import INDEX, N_ITEMS
from hrudder_core.envs.crafting_demos import Demonstrations
from hrudder_core.evaluate import main as evaluate_main
from hrudder_core.evaluation.crafting import (
    Arm,
    Protocol,
    consuming,
    fit,
    heldout_set,
    measure,
    near_events,
    redistribute,
    training_set,
)
from hrudder_core.plot import main as plot_main


def hand_made() -> Demonstrations:
    """Two episodes of T = 6: a success of 5 steps (log acquired at step 1, planks at 3, logs used up in
    o_3) and a failure of 6 steps."""
    e, t = 2, 6
    inventory = np.zeros((e, t, N_ITEMS), np.int16)
    inventory[0, 2:, INDEX["log"]] = 1
    inventory[0, 3:, INDEX["log"]] = 0
    acquired = np.zeros((e, t, N_ITEMS), bool)
    acquired[0, 1, INDEX["log"]] = acquired[0, 3, INDEX["planks"]] = True
    acquired[1, 0, INDEX["dirt"]] = True  # off the chain: no event
    obs = inventory.astype(np.float32)
    return Demonstrations(obs, inventory, np.zeros((e, t), np.int16), np.array([5, 6]), np.array([1.0, 0.0], np.float32),
                          acquired)  # fmt: skip


def test_the_measurements_follow_their_formulas():
    demos = hand_made()
    near = near_events(demos, 1)
    assert near[0].tolist() == [True, True, True, True, True, False]  # ±1 of steps 1 and 3, within L = 5
    assert not near[1].any()
    assert np.flatnonzero(consuming(demos)[0]).tolist() == [3]
    g = np.array([[0.5, 0.6, 0.5, 0.9, 1.0, np.nan], [0.5, 0.4, 0.3, 0.2, 0.1, 0.0]])
    r = np.array([[0.1, 0.1, -0.1, 0.4, 0.1, np.nan], [0.0, -0.1, -0.1, -0.1, -0.1, -0.1]])
    m = measure(g, r, demos, window=1)
    assert m["reward_share"] == pytest.approx(0.7 / 0.7)
    assert m["step_share"] == pytest.approx(5 / 5)
    assert m["consume_mean"] == pytest.approx(0.4)
    assert (m["g_last_success"], m["g_last_failure"]) == (1.0, 0.0)
    m0 = measure(g, r, demos, window=0)  # exactly at the events: steps 1 and 3
    assert m0["reward_share"] == pytest.approx(0.5 / 0.7) and m0["step_share"] == pytest.approx(2 / 5)


def test_a_larger_training_set_holds_the_smaller_and_heldout_is_separate():
    protocol = Protocol(heldout=4)
    small, large = training_set(protocol, 4, 0), training_set(protocol, 8, 0)
    for i, j in ((0, 0), (1, 1), (2, 4), (3, 5)):  # successes first in both
        assert np.array_equal(small.actions[i], large.actions[j])
    held = heldout_set(protocol, 0)
    assert not any(np.array_equal(held.actions[i], small.actions[j]) for i in range(4) for j in range(4))
    assert not np.array_equal(training_set(protocol, 4, 1).actions, small.actions)


def test_a_trained_model_predicts_successes_higher_and_rewards_sum_to_its_predictions():
    protocol = Protocol(heldout=8)
    train = training_set(protocol, 8, 0)
    model = fit(Arm("hopfield:reset-max:mlp", 8, {"gate_bias": 10.0}, {"updates": 20}), protocol.env, [train], [0])[0]
    assert len(model.losses) == 20
    held = heldout_set(protocol, 0)
    g, r = redistribute(model, held, protocol.env.n_actions, 0.5)
    last = held.lengths - 1
    np.testing.assert_allclose(np.nansum(r, axis=1), g[np.arange(8), last] - 0.5, atol=1e-6)  # telescoping
    assert np.isnan(r[~held.valid]).all() and not np.isnan(r[held.valid]).any()
    won = held.returns > 0.5
    assert g[np.arange(8), last][won].mean() > g[np.arange(8), last][~won].mean()


def test_the_cli_writes_the_table_and_the_figure(tmp_path, capsys):
    assert evaluate_main(["crafting", "--seeds", "1", "--heldout", "4", "--train", "updates=2",
                          "--out-dir", str(tmp_path)]) == 0  # fmt: skip
    text = (tmp_path / "crafting.md").read_text()
    assert "| hopfield:reset-max:mlp n=20 | 1 |" in text and "lstm-rudder:none@1e-3 n=200" in text
    assert "--train updates=2" in text
    rows = (tmp_path / "crafting.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[0].startswith("arm,seed,seconds,reward_share")
    assert evaluate_main(["crafting", "--arms", "3", "--out-dir", str(tmp_path)]) == 2
    assert "--arms [3]" in capsys.readouterr().err
    out = tmp_path / "fig.png"
    assert plot_main(["crafting", "--seed", "0", "--train", "updates=2", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        plot_main(["crafting", "--success", "99", "--out", str(out)])
    assert "success=99" in capsys.readouterr().err
