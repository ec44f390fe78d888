"""Eq. 1 read-out throughput: hrudder's chunked kernel against the naive
``softmax(β Q Kᵀ + b) G`` (one M × N logits matrix), measured in the same run.

    .venv/bin/python bench/retrieve.py [--queries M] [--stored N] [--dim d]

Prints logits per second of each and their ratio (machines are noisy: compare
ratios, not absolute figures).
"""

import argparse
import time

import torch

from hrudder_core.models.memory import retrieve


def naive(state, stored, values, beta, bias):
    return torch.softmax(beta * state @ stored.T + bias, dim=-1) @ values


def best_of(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--queries", type=int, default=8192)
    parser.add_argument("--stored", type=int, default=20_000)
    parser.add_argument("--dim", type=int, default=22)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    g = torch.Generator().manual_seed(0)
    state = torch.randn(args.queries, args.dim, generator=g)
    stored = torch.randn(args.stored, args.dim, generator=g)
    values = torch.rand(args.stored, generator=g)
    bias = torch.randn(args.stored, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(retrieve(state, stored, values, 0.3, bias), naive(state, stored, values, 0.3, bias))
        t_ours = best_of(lambda: retrieve(state, stored, values, 0.3, bias), args.repeats)
        t_naive = best_of(lambda: naive(state, stored, values, 0.3, bias), args.repeats)
    logits = args.queries * args.stored
    print(f"M={args.queries} N={args.stored} d={args.dim} threads={torch.get_num_threads()}")
    print(
        f"naive   {t_naive:8.3f} s  {logits / t_naive / 1e9:6.2f} Glogits/s  (peak logits memory {logits * 4 / 2**20:.0f} MiB)"
    )
    print(f"hrudder {t_ours:8.3f} s  {logits / t_ours / 1e9:6.2f} Glogits/s")
    print(f"speed-up over naive: {t_naive / t_ours:.2f}x")


if __name__ == "__main__":
    main()
