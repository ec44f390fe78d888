"""The export contract (spec §6), reproducibility, the table sweep and the CLI."""

import csv
import dataclasses
import json

import numpy as np
import pytest

from hrudder_core import evaluate
from hrudder_core.envs import KeyChestConfig
from hrudder_core.evaluation.table import RunStore, aggregate, render_markdown, run_sweep, sweep_keys, write_tables
from hrudder_core.scoring import rr_score, step_labels

EXPORT_DTYPES = {
    "obs": np.float32,
    "actions": np.int8,
    "pos": np.int16,
    "keys": np.int16,
    "opened": np.bool_,
    "returns": np.float32,
    "g_hat": np.float32,
    "g_hat_alt": np.float32,
    "rr_score": np.float32,
}


def export(tmp_path, *args, name="run.npz"):
    out = tmp_path / name
    assert evaluate.main(["export", *args, "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_export_contract_on_a_layout_outside_the_16_versions(tmp_path):
    data = export(
        tmp_path,
        "--env",
        "mdp-k3-p50-rn",
        "--set",
        "n_positions=11",
        "--set",
        "chest_pos=10",
        "--set",
        "start_pos=5",
        "--set",
        "horizon=40",
        "--set",
        "obs_encoding=onehot",  # the spec's default encoding, reachable from every version
        "--method",
        "hopfield:max:none",
        "--train-size",
        "8",
        "--fold",
        "1",
        "--test-episodes",
        "20",
    )
    for key, dtype in EXPORT_DTYPES.items():
        assert data[key].dtype == dtype, key
    config = json.loads(str(data["config"]))
    env = KeyChestConfig.from_dict(config["env"])
    assert {"obs_encoding", "key_rule"} <= set(config["env"])  # the reconstruction is named in every export
    assert (env.n_positions, env.chest_pos, env.start_pos, env.horizon, env.n_random) == (11, 10, 5, 40, 16)
    assert env.n_features == 11 + 3 + 2 + 16
    assert data["obs"].shape == (20, 40, env.n_features)
    for key in ("actions", "pos", "keys", "opened", "g_hat", "g_hat_alt"):
        assert data[key].shape == (20, 40), key
    assert data["returns"].shape == data["rr_score"].shape == (20,)
    assert (data["returns"] == 1).sum() == 10
    assert config["method"] == "hopfield:max:none" and config["train_size"] == 8 and config["fold"] == 1
    assert isinstance(config["seed"], int) and config["hyperparameters"]["model"]["beta"] > 0
    # Another program recomputes the score from the file alone.
    labels = step_labels(env, data["pos"], data["keys"], data["opened"])
    np.testing.assert_allclose(
        rr_score(data["g_hat"], data["g_hat_alt"], data["actions"], labels), data["rr_score"], atol=1e-7
    )
    # The hidden state is the one o_t encodes.
    np.testing.assert_array_equal(data["obs"][..., :11].argmax(-1), data["pos"])
    np.testing.assert_array_equal(data["obs"][..., 11:15].argmax(-1), data["keys"])


def test_runs_are_reproducible_from_their_seed(tmp_path):
    args = [
        "--env",
        "pomdp-k1-p50-rn",
        "--method",
        "lstm-rudder:reset-max@1e-3",
        "--train-size",
        "8",
        "--fold",
        "0",
        "--test-episodes",
        "10",
        "--train",
        "updates=20",
    ]
    a, b = export(tmp_path, *args, name="a.npz"), export(tmp_path, *args, name="b.npz")
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    c = export(tmp_path, *[("1" if a == "0" else a) for a in args], name="c.npz")  # another fold
    assert json.loads(str(c["config"]))["seed"] != json.loads(str(a["config"]))["seed"]
    np.testing.assert_array_equal(c["obs"], a["obs"])  # the same test set


def test_short_training_run_scores_clearly_above_chance(tmp_path):
    data = export(
        tmp_path,
        "--env",
        "pomdp-k1-p0-r0",
        "--method",
        "hopfield:reset-max:linear",
        "--train-size",
        "64",
        "--fold",
        "0",
        "--test-episodes",
        "200",
    )
    assert data["rr_score"].mean() > 0.75


def cli(argv):
    """The CLI's exit code, whether argparse or the command itself refused."""
    try:
        return evaluate.main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "pomdp-k9-p0-r0"], "unknown key-chest version 'pomdp-k9-p0-r0'"),
        (["--method", "hopfield:magic:linear"], "unknown history 'magic'"),
        (["--train-size", "7"], "even integer >= 2"),
        (["--set", "p_loss=2"], "p_loss=2.0"),
        (["--set", "speed=3"], "unknown key-chest parameter 'speed'"),
        (["--set", "start_pos=0"], "start_pos=0"),
        (["--fold", "-1"], "fold must be an integer >= 0"),
        (["--model", "beta=-1"], "beta=-1 must be > 0"),
        (["--train", "speed=1"], "unknown training hyper-parameter(s) ['speed']"),
    ],
)
def test_bad_arguments_name_the_problem(tmp_path, capsys, args, message):
    base = {"--env": "pomdp-k1-p0-r0", "--method": "hopfield:none:none", "--train-size": "8", "--fold": "0"}
    argv = ["export", "--out", str(tmp_path / "x.npz"), "--test-episodes", "10"]
    argv += [part for flag, value in base.items() if flag not in args for part in (flag, value)] + args
    assert cli(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("flag,value", [("--folds", "0"), ("--jobs", "0"), ("--batch-folds", "0")])
def test_table_refuses_counts_below_one_before_any_work(tmp_path, capsys, flag, value):
    store = tmp_path / "runs.jsonl"
    assert cli(["table", flag, value, "--store", str(store), "--out-dir", str(tmp_path)]) == 2
    assert f"argument {flag}: must be >= 1, got {value}" in capsys.readouterr().err
    assert not store.exists()


def test_batches_put_low_folds_first_and_never_mix_methods():
    from hrudder_core.evaluation.table import batches

    keys = sweep_keys(["pomdp-k1-p0-r0", "mdp-k1-p0-r0"], ["hopfield:max:none", "lstm-rudder:none"], [8, 16], 4, 20)
    groups = batches(keys, batch_folds=2)
    assert len(groups) == 2 * 2 * 2 and sum(len(g) for g in groups) == len(keys)
    assert {k for g in groups for k in g} == set(keys)
    assert [g[0].fold // 2 for g in groups] == [0, 0, 0, 0, 1, 1, 1, 1]
    for group in groups:
        assert len({(k.version, k.method, k.fold // 2) for k in group}) == 1 and len(group) == 2 * 2


def test_batches_default_to_each_familys_folds_per_batch():
    from hrudder_core.evaluation.table import BATCH_FOLDS, batches

    keys = sweep_keys(["pomdp-k1-p0-r0"], ["hopfield:max:none", "lstm-rudder:none@1e-3"], [8, 16], 4, 20)
    assert BATCH_FOLDS == {"hopfield": 1, "lstm-rudder": 2}
    ordered = [(g[0].method, tuple(sorted({k.fold for k in g}))) for g in batches(keys)]
    assert [folds[0] for _, folds in ordered] == sorted(folds[0] for _, folds in ordered)  # low folds first
    groups = set(ordered)
    assert groups == {("hopfield:max:none", (f,)) for f in range(4)} | {
        ("lstm-rudder:none@1e-3", (0, 1)),
        ("lstm-rudder:none@1e-3", (2, 3)),
    }
    with pytest.raises(ValueError, match="batch_folds=0"):
        batches(keys, batch_folds=0)


def test_the_sweep_runs_on_a_local_ray_instance_into_the_same_store(tmp_path):
    ray = pytest.importorskip("ray")
    keys = sweep_keys(["pomdp-k1-p0-r0"], ["hopfield:max:none"], [8, 16], 2, 20)
    local, remote = RunStore(tmp_path / "local"), RunStore(tmp_path / "ray")
    run_sweep(keys, local, jobs=1, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert run_sweep(keys[:2], remote, progress=False, batch_folds=1, ray_address="local") == 2
        assert run_sweep(keys, remote, progress=False, batch_folds=1, ray_address="local") == 2  # resumed
    finally:
        ray.shutdown()
    score = lambda store: {json.dumps(r["key"], sort_keys=True): r["score"] for r in store.rows()}  # noqa: E731
    assert score(local) == score(remote)


def test_table_sweep_is_resumable_and_aggregates_per_protocol(tmp_path):
    keys = sweep_keys(["pomdp-k1-p0-r0", "mdp-k1-p0-r0"], ["hopfield:max:none"], [8, 16], 2, 20)
    store = RunStore(tmp_path / "runs")
    assert run_sweep(keys[:3], store, jobs=1, progress=False) == 3
    assert run_sweep(keys, store, jobs=2, progress=False) == len(keys) - 3  # skips what is stored
    assert run_sweep(keys, store, jobs=1, progress=False) == 0
    rows = list(store.rows())
    cells = aggregate(rows, keys)
    assert {c.observability for c in cells} == {"pomdp", "mdp"} and all(c.runs == 4 for c in cells)
    pomdp = [r for r in rows if r["key"]["version"] == "pomdp-k1-p0-r0"]
    by_size = {n: [r["score"] for r in pomdp if r["key"]["size"] == n] for n in (8, 16)}
    cell = next(c for c in cells if c.observability == "pomdp")
    assert cell.mean == pytest.approx(np.mean(by_size[8] + by_size[16]))
    assert cell.std == pytest.approx(np.mean([np.std(by_size[8]), np.std(by_size[16])]))
    paths = write_tables(cells, tmp_path)
    assert sorted(p.name for p in paths) == ["table1.csv", "table1.md", "tableA2.csv", "tableA2.md"]
    with open(tmp_path / "table1.csv") as f:
        row = next(csv.DictReader(f))
    assert list(row) == ["observability", "n_k", "p_l", "n_random", "method", "mean", "std", "ceiling", "runs"]
    assert row["runs"] == "4" and float(row["ceiling"]) > 90
    # One fold has no spread: the std is undefined, not 0.
    single = aggregate(rows, [k for k in keys if k.fold == 0])
    assert all(np.isnan(c.std) and c.runs == 2 for c in single)
    assert "± – (2)" in render_markdown([c for c in single if c.observability == "pomdp"], "pomdp")


def test_validation_stream_shares_no_data_with_the_test_stream():
    from hrudder_core.envs import make_config
    from hrudder_core.evaluation.protocol import heldout_set, run_seed

    env = make_config("pomdp-k1-p0-r0")
    test, val = heldout_set(env, 20, "test"), heldout_set(env, 20, "validation")
    assert not np.array_equal(test.actions, val.actions)
    assert run_seed(env, 8, 0, "test") != run_seed(env, 8, 0, "validation")
    assert run_seed(env, 8, 0) != run_seed(env.replace(gamma=0.9), 8, 0)  # every parameter is in the key


def test_table_command_writes_both_tables(tmp_path, capsys):
    def table(versions: str, folds: str, *extra: str) -> list[str]:
        return ["table", "--versions", versions, "--methods", "hopfield:sum:none", "--sizes", "8",
                "--folds", folds, "--test-episodes", "20", "--jobs", "1", "--no-progress",
                "--store", str(tmp_path / "runs"), "--out-dir", str(tmp_path), *extra]  # fmt: skip

    assert evaluate.main(table("mdp-k3-p0-r0", "1")) == 0  # one of the four runs below
    argv = table("pomdp-k1-p50-r0,mdp-k3-p0-r0", "2")
    (tmp_path / "tableA2.csv").unlink()
    capsys.readouterr()
    assert evaluate.main(argv + ["--no-run"]) == 0  # tabulates what is stored, runs nothing
    assert "0 new runs of 4" in capsys.readouterr().out
    assert not (tmp_path / "table1.csv").exists()
    with open(tmp_path / "tableA2.csv") as f:
        assert next(csv.DictReader(f))["runs"] == "1"  # the one stored run, honestly counted
    assert evaluate.main(argv) == 0
    assert "3 new runs of 4" in capsys.readouterr().out
    assert "hopfield:sum:none" in (tmp_path / "table1.md").read_text()
    assert "margin" in (tmp_path / "claims.md").read_text()  # no run of the claims' methods: header only
    # every POMDP cell beside the paper's figure: ours (runs), paper, Δ
    table1 = {r["method"]: r for r in csv.DictReader(open(tmp_path / "table1.csv"))}
    ours = float(table1["hopfield:sum:none"]["mean"])
    assert f"| pomdp-k1-p50-r0 | `hopfield:sum:none` | {ours:.2f} (2) | 49.28 | {ours - 49.28:+.2f} |" in (
        tmp_path / "vs_paper.md").read_text()
    with open(tmp_path / "tableA2.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["observability"], r["n_k"], r["p_l"], r["runs"]) for r in rows] == [("mdp", "3", "0.0", "2")]
    assert evaluate.main(argv) == 0 and "0 new runs of 4" in capsys.readouterr().out


def test_demo_command_prints_a_small_table(capsys):
    argv = ["demo", "--versions", "pomdp-k1-p0-r0", "--methods", "hopfield:none:none", "--sizes", "8",
            "--folds", "1", "--test-episodes", "20", "--jobs", "1"]  # fmt: skip
    assert evaluate.main(argv) == 0
    out = capsys.readouterr().out
    assert "`hopfield:none:none`" in out and "1 runs in" in out


def test_the_claims_pair_an_incomplete_lstm_column_with_the_same_runs():
    from hrudder_core.evaluation.claims import HOPFIELD, render_claims

    version = "pomdp-k1-p0-r0"
    # H: 80 on fold 0, 100 on folds 1-9 at every size; the LSTM columns ran fold 0 only.
    h = {(n, f): (80.0 if f == 0 else 100.0) for n in (8, 512) for f in range(10)}
    scores = {(version, HOPFIELD): h,
              (version, "lstm-rudder:none@1e-3"): {(8, 0): 60.0, (512, 0): 75.0},
              (version, "lstm-rudder:none@1e-4"): {(8, 0): 50.0, (512, 0): 60.0}}  # fmt: skip
    report = render_claims(scores, [version, "pomdp-k3-p0-r0"])
    # best L: mean 67.5 (none@1e-3); H on its two runs is 80, not H's mean 98 over all twenty
    row = f"| {version} | 98.00 (20) | 93.08 | +4.92 met | `lstm-rudder:none@1e-3` | 67.50 (2) | 80.00 (2) | +12.50 met |"
    assert row in report
    # few-shot: H at n = 8 on each L's folds at n = 512 (fold 0: 80, not 98 over ten folds)
    # against that L; the closest is none@1e-3 (75.00), not none@1e-4 (60.00)
    assert "| 80.00 (1) | 75.00 (1) | +5.00 met |" in report
    complete = {(version, HOPFIELD): h, (version, "lstm-rudder:none@1e-3"): {(512, f): 75.0 for f in range(10)}}
    assert "| 98.00 (10) | 75.00 (10) | +23.00 met |" in render_claims(complete, [version])
    assert "pomdp-k3-p0-r0" not in report.split("\n\n")[1]  # no runs of H there: no row
    assert "H mean 98.00 over 10 folds, worst fold 80.00 (target ≥ 85 and no fold below 70: met)" in report
    # without LSTM-RUDDER runs the comparison is open, not passed
    alone = render_claims({(version, HOPFIELD): {(8, 0): 60.0}}, [version])
    assert f"| {version} | 60.00 (1) | 93.08 | -33.08 **missed** | – | – | – | – | 60.00 (1) | – | – |" in alone
    assert "worst fold 60.00" in alone and "**missed**)." in alone
    # a margin just short of the target is not printed as the target
    edge = {(version, HOPFIELD): {(8, 0): 69.996}, (version, "lstm-rudder:none@1e-3"): {(8, 0): 60.0}}
    assert "| +9.996 **missed** |" in render_claims(edge, [version])


def test_a_run_stored_under_another_environment_of_its_version_does_not_count(tmp_path):
    from hrudder_core.envs import make_config
    from hrudder_core.evaluation.table import execute_batch
    from hrudder_core.models import json_key

    keys = sweep_keys(["pomdp-k1-p0-r0"], ["hopfield:max:none"], [8], 1, 20)
    assert json.loads(keys[0].env) == make_config("pomdp-k1-p0-r0").to_dict()
    # e.g. a run of the version's former horizon, from before a calibration changed its default
    stale = dataclasses.replace(keys[0], env=json_key(make_config("pomdp-k1-p0-r0", horizon=40).to_dict()))
    store = RunStore(tmp_path / "runs")
    store.put(stale, {"score": 99.0, "ceiling": 99.0, "seconds": 0.0})
    assert keys[0] not in store and aggregate(store.rows(), keys) == []
    with pytest.raises(RuntimeError, match="pomdp-k1-p0-r0: this worker's environment differs"):
        execute_batch([stale])
    assert run_sweep(keys, store, jobs=1, progress=False) == 1
    assert [c.runs for c in aggregate(store.rows(), keys)] == [1]
