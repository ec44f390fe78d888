"""The online step path's process memory over a long run: does the heap grow
beyond what the memory holds?

    .venv/bin/python bench/step_memory.py [--episodes 3200] [--capacity 0] [--every 400]

Feeds an :class:`~hrudder_core.online.OnlineRedistributor` (the node's core,
default method, no retraining) episodes of 32 steps with random continuous
features, so that no pattern merges and the store grows by 32 rows an
episode, up to ``--capacity`` (0: room for every episode; smaller: the run
goes on at the bound, evicting).  Every ``--every`` episodes it prints the
stored patterns N, the process RSS, and glibc's own account (``mallinfo2``):
the heap in use, the heap free but held (freed blocks that later, longer-lived
allocations keep from being returned or reused: fragmentation) and what is
mapped with ``mmap``.  A "free" column that keeps growing at a fixed N would
be a leak of the step path; growth while N grows is its per-step
``(2, N)`` logits, freed between the store's small long-lived allocations.
"""

import argparse
import ctypes
import time

import numpy as np
import torch

from hrudder_core.online import OnlineConfig, OnlineRedistributor

K = 11  # features of a step: 9 observation features + one_hot(a) over 2 actions
STEPS = 32
MIB = 2**20


class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]  # fmt: skip


def heap() -> tuple[float, float, float] | None:
    """glibc's heap in use, free but held, and mmapped, in MiB (None where the C library has no mallinfo2)."""
    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = MallInfo2
    m = mallinfo2()
    return m.uordblks / MIB, m.fordblks / MIB, m.hblkhd / MIB


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=3200, help="episodes of 32 steps")
    parser.add_argument("--capacity", type=int, default=0, help="the memory bound in patterns; 0: room for all")
    parser.add_argument("--every", type=int, default=400, help="print a row every this many episodes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the node
    capacity = args.capacity or STEPS * args.episodes + 64
    r = OnlineRedistributor(OnlineConfig(feature_dim=K, action_slice=(K - 2, K), n_actions=2, capacity=capacity))
    rng = np.random.default_rng(args.seed)
    print(f"{'episodes':>8} {'N':>8} {'RSS MiB':>8} {'heap in use':>12} {'heap free':>10} {'mmapped':>8} {'s':>6}")
    start = time.perf_counter()
    for e in range(args.episodes):
        for t in range(STEPS):
            u = rng.random(K, dtype=np.float32)
            u[K - 2 :] = np.eye(2, dtype=np.float32)[rng.integers(2)]
            r.step(e, t, u)
        r.end_episode(e, float(rng.integers(2)))
        r.pop_completed()
        if (e + 1) % args.every == 0:
            h = heap()
            cells = " ".join(f"{x:>{w}.1f}" for x, w in zip(h, (12, 10, 8))) if h else f"{'(no mallinfo2)':>32}"
            print(f"{e + 1:>8} {len(r.store):>8} {rss_mib():>8.1f} {cells} {time.perf_counter() - start:>6.0f}",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
