"""Figures: each subcommand writes a non-empty PNG, ``--out`` takes the format
from its extension; the windowed live rr_score; episode events; reading a
recorded run from a real MCAP bag."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from hrudder_core.bags.recorded_run import read_run
from hrudder_core.datasets import sample_random_episodes
from hrudder_core.envs import make_config
from hrudder_core.evaluation.figures import episode_events, pick_episode
from hrudder_core.evaluation.live_score import episode_scores, window_means
from hrudder_core.online import checkpoint
from hrudder_core.plot import main
from hrudder_core.scoring import IRRELEVANT, step_labels
from hrudder_core.train import train_checkpoint

sys.path.insert(0, str(Path(__file__).parent))
from simulated_bag import write_simulated_run  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ENV = make_config("pomdp-k1-p0-r0")


def assert_png(path: Path) -> None:
    assert path.is_file(), f"{path} was not written"
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == PNG_MAGIC


# ---------------------------------------------------------------- live rr_score


@pytest.fixture(scope="module")
def scored_episodes():
    eps = sample_random_episodes(make_config("pomdp-k1-p50-r0"), 40, np.random.default_rng(1))
    labels = step_labels(make_config("pomdp-k1-p50-r0"), eps.pos, eps.keys, eps.opened)
    return eps, labels


def test_perfect_predictor_scores_the_ceiling(scored_episodes):
    eps, labels = scored_episodes
    cfg = make_config("pomdp-k1-p50-r0")
    correct = eps.actions == labels
    g, g_alt = correct.astype(float), (~correct).astype(float)
    scores, ceilings = episode_scores(cfg, g, g_alt, eps.actions, eps.pos, eps.keys, eps.opened)
    np.testing.assert_allclose(scores, ceilings)
    means = window_means(scores, ceilings, 15)
    np.testing.assert_allclose(means.score, means.ceiling)
    assert (labels != IRRELEVANT).any() and (means.ceiling > 50).all()


def test_constant_predictor_scores_50(scored_episodes):
    eps, _ = scored_episodes
    cfg = make_config("pomdp-k1-p50-r0")
    g = np.full(eps.actions.shape, 0.5)
    scores, _ = episode_scores(cfg, g, g, eps.actions, eps.pos, eps.keys, eps.opened)
    means = window_means(scores, scores, 15)
    np.testing.assert_allclose(means.score, 50.0)
    # 40 episodes in windows of 15: two full windows and a last one of 10.
    assert means.end.tolist() == [15, 30, 40] and means.size.tolist() == [15, 15, 10]


def test_window_means_refuses_bad_input():
    with pytest.raises(ValueError, match="window"):
        window_means(np.zeros(3), np.zeros(3), 0)
    with pytest.raises(ValueError, match="equal"):
        window_means(np.zeros(3), np.zeros(4), 2)
    with pytest.raises(ValueError, match="shapes"):
        episode_scores(ENV, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 4)), *np.zeros((3, 2, 3)))


# ---------------------------------------------------------------- episode


def test_a_picked_episode_has_its_events_in_order():
    cfg = make_config("pomdp-k1-p50-r0")
    ep = pick_episode(cfg, np.random.default_rng(0), "auto")
    ev = episode_events(cfg, ep)[0]
    assert ep.returns[0] == 1 and ev.opening.sum() == 1 and ev.loss.any() and ev.pickup.any()
    first_pickup, last_loss, opening = np.flatnonzero(ev.pickup)[0], np.flatnonzero(ev.loss)[-1], np.flatnonzero(ev.opening)[0]
    assert first_pickup < last_loss < opening
    for t in np.flatnonzero(ev.loss):  # a loss: keys drop to 0 on entering the start position
        assert ep.pos[0, t + 1] == cfg.start_pos and ep.keys[0, t + 1] == 0 < ep.keys[0, t]
    with pytest.raises(ValueError, match="p_loss"):
        pick_episode(ENV, np.random.default_rng(0), "success-loss")


def test_episode_figure_trained_here(tmp_path):
    out = tmp_path / "episode.png"
    main(["episode", "--env", "pomdp-k1-p50-r0", "--train-size", "8", "--train", "updates=2", "--out", str(out)])
    assert_png(out)


def test_episode_figure_from_a_checkpoint(tmp_path):
    path = tmp_path / "model.safetensors"
    checkpoint.save(path, train_checkpoint("pomdp-k1-p0-r0", "hopfield:reset-max:linear", 8, 0, {}, True, {"updates": 2}))
    out = tmp_path / "episode.png"
    main(["episode", "--model", str(path), "--pick", "failure", "--out", str(out)])
    assert_png(out)
    bare = tmp_path / "bare.safetensors"
    checkpoint.save(bare, train_checkpoint("pomdp-k1-p0-r0", "hopfield:reset-max:linear", 8, 0, {}, False, {"updates": 1}))
    with pytest.raises(SystemExit):  # no memory: nothing to redistribute with
        main(["episode", "--model", str(bare), "--out", str(tmp_path / "no.png")])


# ---------------------------------------------------------------- sizes


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def test_sizes_figure_from_a_partial_csv(tmp_path):
    header = ["version", "observability", "n_k", "p_l", "n_random", "method", "size", "mean", "std", "runs"]
    rows = [
        ["pomdp-k1-p0-r0", "pomdp", 1, 0.0, 0, "hopfield:reset-max:linear", 8, 70.1, 5.0, 10],
        ["pomdp-k1-p0-r0", "pomdp", 1, 0.0, 0, "hopfield:reset-max:linear", 32, 81.0, 3.2, 10],
        ["pomdp-k1-p0-r0", "pomdp", 1, 0.0, 0, "lstm-rudder:none@1e-3", 8, 55.0, 8.1, 3],  # partial cell
        ["mdp-k3-p50-rn", "mdp", 3, 0.5, 17, "hopfield:max:none", 512, 60.0, 1.0, 2],  # one point only
    ]
    write_csv(tmp_path / "by_size.csv", header, rows)
    write_csv(tmp_path / "table1.csv", ["observability", "n_k", "p_l", "n_random", "method", "mean", "std", "ceiling", "runs"],
              [["pomdp", 1, 0.0, 0, "hopfield:reset-max:linear", 75.5, 4.1, 95.16, 20]])  # fmt: skip
    out = tmp_path / "sizes.png"
    main(["sizes", "--csv", str(tmp_path / "by_size.csv"), "--out", str(out)])
    assert_png(out)
    main(["sizes", "--csv", str(tmp_path / "by_size.csv"), "--versions", "mdp-k3-p50-rn", "--out", str(out)])
    assert_png(out)
    with pytest.raises(SystemExit):
        main(["sizes", "--csv", str(tmp_path / "by_size.csv"), "--versions", "pomdp-k3-p0-r0", "--out", str(out)])
    write_csv(tmp_path / "bad.csv", ["version", "size"], [["pomdp-k1-p0-r0", 8]])
    with pytest.raises(SystemExit):
        main(["sizes", "--csv", str(tmp_path / "bad.csv"), "--out", str(out)])


def test_out_takes_the_format_from_its_extension(tmp_path, capsys):
    header = ["version", "observability", "n_k", "p_l", "n_random", "method", "size", "mean", "std", "runs"]
    write_csv(tmp_path / "by_size.csv", header, [["pomdp-k1-p0-r0", "pomdp", 1, 0.0, 0, "hopfield:max:none", 8, 70.1, 5.0, 10]])
    magic = {"png": PNG_MAGIC, "pdf": b"%PDF-", "svg": b"<?xml", "PDF": b"%PDF-"}
    for ext, start in magic.items():
        out = tmp_path / f"sizes.{ext}"
        assert main(["sizes", "--csv", str(tmp_path / "by_size.csv"), "--out", str(out)]) == 0
        assert out.read_bytes().startswith(start), ext
    assert b"<svg" in (tmp_path / "sizes.svg").read_bytes()[:400]
    capsys.readouterr()
    for bad, named in (("sizes.xyz", "unknown figure format '.xyz'"), ("sizes", "no extension")):
        with pytest.raises(SystemExit) as stop:
            main(["sizes", "--csv", str(tmp_path / "by_size.csv"), "--out", str(tmp_path / bad)])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        assert named in err and "png" in err and "pdf" in err and "svg" in err
        assert not (tmp_path / bad).exists()


# ---------------------------------------------------------------- curve (a real .mcap)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bag") / "run.mcap"
    # 24 random episodes (successes at 13, 17, 21, 22 with this seed), retrained every 8.
    write_simulated_run(path, ENV, 24, seed=0, retrain_every=8, train_updates=3, namespace="robot1")
    return path


def test_read_run_gives_the_episodes_and_memory(bag):
    run = read_run(bag, ENV)
    assert len(run) == 24 and run.g_hat.shape == (24, ENV.horizon)
    assert run.episode_ids.tolist() == list(range(24))
    assert np.isfinite(run.g_hat).all() and np.isfinite(run.g_hat_alt).all()
    np.testing.assert_array_equal(run.memory_episodes, [5, 10, 15, 20])
    np.testing.assert_array_equal(run.memory_patterns, 32 * run.memory_episodes)
    assert read_run(bag, ENV, namespace="robot1").episode_ids.size == 24
    with pytest.raises(ValueError, match="lacks topic"):
        read_run(bag, ENV, namespace="robot2")
    with pytest.raises(ValueError, match="features per step"):
        read_run(bag, make_config("mdp-k1-p0-r0"))


def test_curve_figure(bag, tmp_path):
    out = tmp_path / "curve.png"
    main(["curve", str(bag), "--env", "pomdp-k1-p0-r0", "--window", "8", "--out", str(out)])
    assert_png(out)


def test_curve_names_the_missing_topics(tmp_path):
    path = tmp_path / "partial.mcap"
    write_simulated_run(path, ENV, 2, retrain_every=0, topics=("state_action", "episode_return"))
    with pytest.raises(ValueError, match=r"lacks topic\(s\) \[.keychest/true_state., .redistributed_reward/indexed.\]"):
        read_run(path, ENV)


def test_curve_refuses_a_file_that_is_not_mcap(tmp_path):
    path = tmp_path / "bad.mcap"
    path.write_bytes(b"not a bag")
    with pytest.raises(ValueError, match="not a readable MCAP"):
        read_run(path, ENV)


def test_read_run_recovers_a_bag_cut_short(tmp_path):
    path = tmp_path / "run.mcap"
    write_simulated_run(path, ENV, 12, retrain_every=0, chunk_size=4096)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="recover"):
        read_run(cut, ENV)
    run, full = read_run(cut, ENV, recover=True), read_run(path, ENV)
    assert 0 < len(run) < len(full)
    np.testing.assert_array_equal(run.g_hat, full.g_hat[: len(run)])
    np.testing.assert_array_equal(run.memory_patterns, full.memory_patterns[: run.memory_patterns.size])
