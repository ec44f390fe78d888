"""Do bfloat16 logits keep every score within 0.05 points, and are they faster?

Trains a sample of protocol runs, then scores each on its 1,000 test
episodes twice, with the logits' matrix product in float32 and in bfloat16
(the CPU's AMX/AVX-512 BF16 units; the exp and the sums stay float32), and
prints both times, their ratio and the score difference per run.

    python bench/bf16.py
"""

from __future__ import annotations

import argparse
import time

import torch

from hrudder_core.datasets import state_action_pairs
from hrudder_core.envs.keychest import make_config
from hrudder_core.evaluation.protocol import heldout_set, prepare_many
from hrudder_core.models import fit_ensemble
from hrudder_core.scoring import IRRELEVANT, rr_score, step_labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--versions", default="pomdp-k1-p0-r0,pomdp-k1-p50-rn")
    parser.add_argument("--methods", default="hopfield:reset-max:linear,hopfield:max:none")
    parser.add_argument("--sizes", default="8,128,512")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    worst, times = 0.0, {torch.float32: 0.0, torch.bfloat16: 0.0}
    for version in args.versions.split(","):
        env = make_config(version)
        test = heldout_set(env)
        labels = step_labels(env, test.pos, test.keys, test.opened)
        relevant = torch.from_numpy(labels != IRRELEVANT)
        u, u_alt = (torch.from_numpy(x.astype("float32")) for x in state_action_pairs(test.obs, test.actions))
        for method in args.methods.split(","):
            models, train, gens, _ = prepare_many(env, method, [(int(n), 0) for n in args.sizes.split(",")])
            fit_ensemble(models, train, gens)
            for n, red in zip(args.sizes.split(","), models):
                scores = {}
                for dtype in times:
                    started = time.perf_counter()
                    g, g_alt = red.model.predict(red.memory, u, u_alt, relevant, logits_dtype=dtype)
                    times[dtype] += time.perf_counter() - started
                    scores[dtype] = 100 * rr_score(g.numpy(), g_alt.numpy(), test.actions, labels).mean()
                delta = scores[torch.bfloat16] - scores[torch.float32]
                worst = max(worst, abs(delta))
                print(f"{version:16} {method:26} n={n:>3}: float32 {scores[torch.float32]:.3f}  "
                      f"bfloat16 {scores[torch.bfloat16]:.3f}  diff {delta:+.3f}", flush=True)  # fmt: skip
    print(f"largest |score difference| {worst:.3f} points (tolerance 0.05)")
    print(f"scoring time: float32 {times[torch.float32]:.1f} s, bfloat16 {times[torch.bfloat16]:.1f} s, "
          f"speed-up {times[torch.float32] / times[torch.bfloat16]:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
