"""Bag speed (issue 5 targets: write >= 50k msg/s, read+decode >= 50k msg/s for
small messages; a 1,000-episode bag to a data set in seconds).

    .venv/bin/python bench/bag_io.py [--messages 200000] [--episodes 1000]

Small messages are ``state_action`` packings (``Float64MultiArray`` of 13
numbers, 164 CDR bytes), zstd chunks of 1 MiB.  Each of our figures is
measured in the same run against the plain ``mcap`` library doing the least
it can: writing the same bytes without our conventions (``Writer.add_message``),
reading without decoding (``iter_messages`` in file order); and, for
reference, ``mcap-ros2-support``'s generic decoder.  Ratios > 1 mean ours is
slower than the floor.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory
from retrieve import best_of  # bench/ is on sys.path when run as bench/bag_io.py

from hrudder_core import topics
from hrudder_core.bags import cdr, convert, msgdefs
from hrudder_core.bags import mcap as mcap_io
from hrudder_core.datasets import sample_random_episodes
from hrudder_core.envs import make_config

ARRAY = msgdefs.load(topics.STATE_ACTION.type_name)
SA = topics.STATE_ACTION.under("/")


def payloads(n: int) -> list[bytes]:
    return [cdr.encode_float64_multiarray(*topics.pack_state_action(i // 32, i % 32, np.ones(11))) for i in range(n)]


def message_rates(n: int, repeats: int, tmp: Path) -> None:
    """Write and read+decode ``n`` small messages, ours against the plain ``mcap`` floor."""
    data = payloads(n)
    ours_path, raw_path = tmp / "ours.mcap", tmp / "raw.mcap"

    def write_raw():
        with open(raw_path, "wb") as f:
            w = Writer(f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
            w.start()
            channel = w.register_channel(SA, "cdr", w.register_schema(ARRAY.name, "ros2msg", b""))
            for i, d in enumerate(data):
                w.add_message(channel, i, d, i)
            w.finish()

    def write_ours():
        with mcap_io.BagWriter(ours_path) as w:
            w.add_topic(SA, ARRAY)
            for i, d in enumerate(data):
                w.write(SA, d, i, i)

    def read_raw():
        with open(raw_path, "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages(log_time_order=False)) == n

    def read_ours():
        count = 0
        for m in mcap_io.read_messages(ours_path):
            cdr.decode_float64_multiarray(m.data)
            count += 1
        assert count == n

    def read_mcap_ros2():
        with open(ours_path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            assert sum(1 for _ in reader.iter_decoded_messages(log_time_order=False)) == n

    t = {name: best_of(fn, repeats) for name, fn in [
        ("write raw mcap", write_raw), ("write ours", write_ours),
        ("read raw mcap (no decoding)", read_raw), ("read+decode ours", read_ours),
        ("read+decode mcap-ros2-support", read_mcap_ros2)]}
    print(f"{n} state_action messages (164 bytes), zstd chunks of 1 MiB, best of {repeats}:")
    for name, seconds in t.items():
        print(f"  {name:32s} {n / seconds:10,.0f} msg/s")
    print(f"  ratio write ours / raw          {t['write ours'] / t['write raw mcap']:.2f}")
    print(f"  ratio read+decode ours / raw    {t['read+decode ours'] / t['read raw mcap (no decoding)']:.2f}")


def dataset_time(n_episodes: int, repeats: int, tmp: Path) -> None:
    """An ``n_episodes``-episode bag to a data set."""
    env = make_config("pomdp-k1-p0-r0")
    episodes = sample_random_episodes(env, n_episodes, np.random.default_rng(0))
    run = tmp / "run.mcap"
    convert.write_episodes(run, episodes, {"version": "pomdp-k1-p0-r0", "env": env.to_dict()})
    size = run.stat().st_size
    seconds = best_of(lambda: convert.to_dataset(run), repeats)
    print(f"{n_episodes}-episode bag ({2 * n_episodes * env.horizon + n_episodes + 1} messages, "
          f"{size / 2**20:.1f} MiB) -> data set: {seconds:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--messages", type=int, default=200_000)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        message_rates(args.messages, args.repeats, Path(tmp))
        dataset_time(args.episodes, args.repeats, Path(tmp))


if __name__ == "__main__":
    main()
