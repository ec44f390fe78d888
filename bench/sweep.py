"""(c) The whole 16 x 16 sweep (16 versions, the paper's 16 method columns,
7 sizes x 10 folds, 1,000 test episodes), extrapolated from a timed sample,
against the one-model-at-a-time baseline.

For each horizon class (the four (n_k, p_l) pairs; observability and random
features change the input width only) and each cost class of method, the
script times a few Adam updates of the sweep's batch (all 70 runs of a
version and method as one batched model) and of single models the naive way,
and the scoring of one fold's 7 models on a slice of the test set; then it
scales by the full budgets:

    sweep = Σ_version Σ_method  updates · t_update + 10 folds · (1000 / test slice) · t_score(7 models)

Cost classes: a trained Hopfield variant costs what ``hopfield:reset-max:linear``
costs (all share the read-out; the recurrent histories dominate), an untrained
one (``none`` mapping with ``none``/``max``/``sum``) what ``hopfield:max:none``
costs, LSTM-RUDDER with and without reset-max features at each learning
rate's budget.  Prints per-class figures and both totals with their ratio.

    python bench/sweep.py            # about 5 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import time

import naive
import torch

from hrudder_core.envs.keychest import make_config
from hrudder_core.models import fit_ensemble, resolve_configs
from hrudder_core.protocol import N_FOLDS, TEST_EPISODES, TRAIN_SIZES, heldout_set, prepare
from hrudder_core.scoring import IRRELEVANT, step_labels

HORIZON_CLASSES = ("pomdp-k1-p0-r0", "pomdp-k1-p50-r0", "pomdp-k3-p0-r0", "pomdp-k3-p50-r0")
#: (sample method, how many of the paper's 16 columns it stands for)
COST_CLASSES = (
    ("hopfield:reset-max:linear", 11),  # every mapped variant, and reset-max/lstm histories unmapped
    ("hopfield:max:none", 3),  # none, max, sum unmapped: nothing to train
    ("lstm-rudder:none@1e-3", 1),
    ("lstm-rudder:none@1e-4", 1),
    ("lstm-rudder:reset-max@1e-3", 1),
    ("lstm-rudder:reset-max@1e-4", 1),
)


def _prepared(env, method, folds, updates):
    runs = [prepare(env, method, n, f, train_overrides={"updates": updates}) for n in TRAIN_SIZES for f in range(folds)]
    return [list(c) for c in zip(*runs)]


def time_class(version: str, method: str, sample_updates: int, test_slice: int) -> dict[str, float]:
    env = make_config(version)
    _, train_cfg = resolve_configs(method)
    test = heldout_set(env, TEST_EPISODES)
    obs, actions = test.obs[:test_slice], test.actions[:test_slice]
    relevant = step_labels(env, test.pos, test.keys, test.opened)[:test_slice] != IRRELEVANT
    out = {}
    # hrudder: the sweep's batch of 7 sizes x 10 folds, a few updates.
    models, train, gens, _ = _prepared(env, method, N_FOLDS, sample_updates)
    updates = train_cfg.updates if models[0].model.trainable else 0
    started = time.perf_counter()
    fit_ensemble(models, train, gens)
    out["ours_update"] = (time.perf_counter() - started) / sample_updates if updates else 0.0
    started = time.perf_counter()
    for model in models[::N_FOLDS]:  # one fold: each size once
        model.predict(obs, actions, relevant)
    out["ours_score"] = (time.perf_counter() - started) * N_FOLDS * TEST_EPISODES / test_slice
    # naive: one model at a time (each size once, fold 0), then x 10 folds.
    models, train, gens, _ = _prepared(env, method, 1, sample_updates)
    train_s = score_s = 0.0
    for model, episodes, gen in zip(models, train, gens):
        started = time.perf_counter()
        naive.fit(model, episodes, gen)
        train_s += time.perf_counter() - started
        started = time.perf_counter()
        naive.predict(model, obs, actions)
        score_s += time.perf_counter() - started
    out["naive_update"] = train_s * N_FOLDS / sample_updates if updates else 0.0
    out["naive_score"] = score_s * N_FOLDS * TEST_EPISODES / test_slice
    out["updates"] = updates
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sample-updates", type=int, default=3)
    parser.add_argument("--test-slice", type=int, default=50, help="test episodes scored in the sample")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # first use imports torch._dynamo
    ours_total = naive_total = 0.0
    print(f"{'version':18} {'method':28} {'hrudder s':>10} {'naive s':>10} {'ratio':>6}")
    for version in HORIZON_CLASSES:
        for method, columns in COST_CLASSES:
            t = time_class(version, method, args.sample_updates, args.test_slice)
            ours = t["updates"] * t["ours_update"] + t["ours_score"]
            base = t["updates"] * t["naive_update"] + t["naive_score"]
            print(f"{version:18} {method:28} {ours:10.0f} {base:10.0f} {base / ours:6.1f}", flush=True)
            # four versions per horizon class (observability x random features), `columns` columns per class
            ours_total += 4 * columns * ours
            naive_total += 4 * columns * base
    print(f"whole sweep (16 versions x 16 columns x 70 runs), {args.threads} thread(s), one process:")
    print(f"  naive   {naive_total / 3600:8.1f} h")
    print(f"  hrudder {ours_total / 3600:8.1f} h   ({ours_total / 3600 / 2:.1f} h on 2 cores with --jobs 2)")
    print(f"  speed-up over naive: {naive_total / ours_total:.1f}x")


if __name__ == "__main__":
    main()
