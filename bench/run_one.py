"""Time one protocol run, train + score, against the one-model-at-a-time baseline.

(a) ``python bench/run_one.py --method hopfield:reset-max:linear --size 512``
(b) ``python bench/run_one.py --method lstm-rudder:none@1e-4 --size 512``

Both sides train the same model from the same seed on the same data and score
it on the same 1,000 test episodes; the baseline (``bench/naive.py``) uses
plain autograd and predicts every step of both actions against every stored
pattern, hrudder runs :func:`hrudder_core.evaluation.protocol.run_many` as the sweep
does.  Prints both wall times, the ratio and both scores.
"""

from __future__ import annotations

import argparse
import time

import naive
import torch

from hrudder_core.envs.keychest import make_config
from hrudder_core.evaluation.protocol import TEST_EPISODES, heldout_set, prepare, run_many
from hrudder_core.scoring import ceiling, rr_score, step_labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pomdp-k1-p0-r0")
    parser.add_argument("--method", default="hopfield:reset-max:linear")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--updates", type=int, help="override the training budget (both sides)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # Adam's first use imports torch._dynamo: not a run's cost
    env = make_config(args.env)
    overrides = None if args.updates is None else {"updates": args.updates}
    test = heldout_set(env, TEST_EPISODES)
    labels = step_labels(env, test.pos, test.keys, test.opened)

    started = time.perf_counter()
    model, train, generator, _ = prepare(env, args.method, args.size, args.fold, train_overrides=overrides)
    naive.fit(model, train, generator)
    trained = time.perf_counter()
    g, g_alt = naive.predict(model, test.obs, test.actions)
    naive_score = 100 * rr_score(g, g_alt, test.actions, labels).mean()
    naive_times = (trained - started, time.perf_counter() - trained)

    started = time.perf_counter()
    (result,) = run_many(env, args.method, [(args.size, args.fold)], train_overrides=overrides)
    ours = time.perf_counter() - started

    base = sum(naive_times)
    print(f"{args.method} on {args.env}, n={args.size}, fold {args.fold}, {TEST_EPISODES} test episodes, "
          f"{args.threads} thread(s); ceiling {100 * ceiling(labels).mean():.2f}")  # fmt: skip
    print(f"naive    {base:7.1f} s  (train {naive_times[0]:.1f} s, score {naive_times[1]:.1f} s)  rr_score {naive_score:.2f}")
    print(f"hrudder  {ours:7.1f} s  rr_score {result.score:.2f}")
    print(f"speed-up over naive: {base / ours:.2f}x")


if __name__ == "__main__":
    main()
