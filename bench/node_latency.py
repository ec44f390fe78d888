"""Latency of the online redistributor, each figure beside a baseline measured
in the same run (machines are noisy: compare ratios).

    .venv/bin/python bench/node_latency.py [--sizes 1e3,1e4,1e5,1e6] [--duration 10] [--rate 1000]

1. **Step compute** of :meth:`OnlineRedistributor.step` (history step, eq. 1
   for ``ĝ_t(a_t)`` and ``ĝ_t(ā_t)`` in one pass, bookkeeping) against a memory
   of N distinct stored patterns, next to the *memory-bandwidth floor*: the
   bytes one step must read (``N × (d + 2) × 4``: keys, values, logit biases,
   float32) divided by the copy bandwidth (bytes of a 256 MiB
   ``Tensor.copy_`` per second) measured in the same run.
2. **End-to-end** publish → reward latency across two processes (this one
   and the node), at ``--rate`` steps per second for ``--duration`` s, next
   to a plain ``Float32`` ping-pong through an echo process at the same
   rate; and the dropped steps (sent minus rewards received).  Use
   ``--duration 60`` for the sustained-stream figure.  With
   ``--parameter-services both`` the node runs twice, with its parameter
   services (the default) and with ``parameter_services:=false``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hrudder_core import topics
from hrudder_core.online import OnlineConfig, OnlineRedistributor

K = 11  # pomdp-k1-p0-r0: 9 positions + 2 action features


def copy_bandwidth(n_bytes: int = 256 * 2**20, repeats: int = 5) -> float:
    src = torch.ones(n_bytes // 4)
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        dst.copy_(src)
        best = min(best, time.perf_counter() - start)
    return n_bytes / best


def warm_redistributor(n: int, seed: int = 0) -> OnlineRedistributor:
    """A redistributor whose merged store holds ``n`` random distinct patterns
    (filled directly: building 10^6 patterns through episodes would time the set-up)."""
    r = OnlineRedistributor(OnlineConfig(feature_dim=K, action_slice=(K - 2, K), n_actions=2, capacity=2 * n + 64))
    u = np.zeros((1, K), np.float32)
    r.memory.add(0, u, 0.0)
    r.memory.add(1, u, 1.0)  # both return levels: warm
    g = torch.Generator().manual_seed(seed)
    store = r.store
    store.reserve(n)
    d = r.model.pattern_dim
    store.keys = torch.randn(store.counts.shape[0], d, generator=g)
    store.values[:n] = torch.rand(n, generator=g)
    store.log_counts[:n] = 0.0
    store.rows = [i.to_bytes(8, "little") for i in range(n)]
    return r


def bench_compute(sizes: list[int], bandwidth: float) -> None:
    print(f"copy bandwidth {bandwidth / 1e9:.2f} GB/s (256 MiB Tensor.copy_, best of 5), torch threads {torch.get_num_threads()}")
    print(f"{'N':>9} {'step p50 ms':>12} {'p99 ms':>8} {'floor ms':>9} {'p50/floor':>10}")
    rng = np.random.default_rng(0)
    for n in sizes:
        r = warm_redistributor(n)
        d = r.model.pattern_dim
        steps = max(20, min(500, int(2e7 / n)))
        times = []
        for i in range(steps + 5):
            e, t = divmod(i, 32)
            u = np.zeros(K, np.float32)
            u[rng.integers(9)] = 1.0
            u[9 + rng.integers(2)] = 1.0
            start = time.perf_counter()
            r.step(e, t, u)
            times.append(time.perf_counter() - start)
        times = np.asarray(times[5:]) * 1e3
        floor = n * (d + 2) * 4 / bandwidth * 1e3
        p50 = float(np.median(times))
        print(f"{n:>9} {p50:>12.3f} {np.percentile(times, 99):>8.3f} {floor:>9.3f} {p50 / floor:>10.2f}")


# ---------------------------------------------------------------------------- end to end


def echo_main() -> int:
    """The ping-pong partner: republish every Float32 on ``ping`` to ``pong``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from std_msgs.msg import Float32

    from hrudder_ros import qos
    from hrudder_ros.spin import take_queued

    rclpy.init()
    node = rclpy.create_node("echo")
    pub = node.create_publisher(Float32, "pong", qos.STREAM)

    def echo(msg):  # drains what queued meanwhile, as the redistributor node does
        while msg is not None:
            pub.publish(msg)
            msg = take_queued(sub)

    sub = node.create_subscription(Float32, "ping", echo, qos.STREAM)
    try:
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def stream(node, executor, pub, make_msg, received: list, rate: float, duration: float, sub,
           started=lambda: None) -> tuple[np.ndarray, int]:
    """Publish ``rate`` messages per second for ``duration`` s; latencies (s) in order, and the
    messages that never came back (including those not sent once the writer refused).
    ``started()`` is called once both sides have matched, before the first message."""
    from rclpy._rclpy_pybind11 import RCLError

    deadline = time.monotonic() + 120
    while pub.get_subscription_count() == 0 or sub.get_publisher_count() == 0:
        assert time.monotonic() < deadline, "no match"
        executor.spin_once(timeout_sec=0.05)
    for _ in range(20):  # let discovery settle both ways
        executor.spin_once(timeout_sec=0.05)
    received.clear()
    started()
    warm = int(rate)  # one second of warm-up traffic, not measured (first-call costs in torch and DDS)
    n = int(rate * duration) + warm
    sent = np.zeros(n)
    period = 1.0 / rate
    start = time.perf_counter()
    for i in range(n):
        due = start + i * period
        while (now := time.perf_counter()) < due:
            executor.spin_once(timeout_sec=max(0.0, due - now))
        sent[i] = time.perf_counter()
        try:
            pub.publish(make_msg(i))
        except RCLError:  # the reliable keep-all writer's history is full: the reader is too slow
            print(f"publish refused at message {i}: the subscriber fell behind; stopping the stream", flush=True)
            n = i
            break
        executor.spin_once(timeout_sec=0.0)
    drain = time.monotonic() + 10
    while len(received) < n and time.monotonic() < drain:
        executor.spin_once(timeout_sec=0.05)
    got = np.asarray(received[:n])
    return (got - sent[: got.size])[warm:], int(rate * duration) + warm - got.size


def bench_end_to_end(rate: float, duration: float, capacity: int, services: tuple[bool, ...] = (True,)) -> None:
    import rclpy
    from domain_coordinator import domain_id
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float32

    from hrudder_ros import qos
    from hrudder_ros.processes import ros_env, stop
    from hrudder_ros.spin import take_queued

    with domain_id() as domain, tempfile.TemporaryDirectory() as logs:
        env = ros_env(domain, logs)
        os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_LOG_DIR=logs)
        context = rclpy.Context()
        rclpy.init(context=context)
        node = rclpy.create_node("bench", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        received: list[float] = []
        subs = []

        def on_msg(_):
            # The receiver drains its queue too: one executor wait per message
            # would make this process, not the one measured, the bottleneck.
            received.append(time.perf_counter())
            while take_queued(subs[-1]) is not None:
                received.append(time.perf_counter())

        results, cpu = {}, {}
        echo = subprocess_echo(env)
        try:
            ping = node.create_publisher(Float32, "ping", qos.STREAM)
            pong = node.create_subscription(Float32, "pong", on_msg, qos.STREAM)
            subs.append(pong)
            results["ping-pong"] = stream(node, executor, ping, lambda i: Float32(data=float(i)), received, rate, duration, pong)
        finally:
            stop(echo)
        for on in services:
            name = "node" if on else "node -ps"  # -ps: parameter_services:=false
            lat, dropped, cpu[name] = _node_stream(node, executor, received, subs, on_msg, env, rate, duration,
                                                   capacity, on)
            results[name] = (lat, dropped)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    print(f"\nend to end at {rate:.0f} Hz for {duration:.0f} s (node capacity {capacity} patterns, fifo):")
    print(f"{'':>10} {'p50 ms':>8} {'p99 ms':>8} {'dropped':>8} {'node CPU ms/step':>17}")
    for name, (lat, dropped) in results.items():
        lat = lat * 1e3
        per_step = f"{cpu[name]:>17.3f}" if name in cpu else ""
        print(f"{name:>10} {np.median(lat):>8.3f} {np.percentile(lat, 99):>8.3f} {dropped:>8d} {per_step}")
    node_row = "node" if "node" in results else "node -ps"
    extra = np.percentile(results[node_row][0], 99) - np.percentile(results["ping-pong"][0], 99)
    print(f"{node_row} p99 - ping-pong p99 = {extra * 1e3:.3f} ms (target: <= step compute + 0.5 ms)")
    if len(cpu) == 2:
        cost = [np.percentile(results["node"][0], q) - np.percentile(results["node -ps"][0], q) for q in (50, 99)]
        print(f"parameter services cost: p50 {cost[0] * 1e3:+.3f} ms, p99 {cost[1] * 1e3:+.3f} ms, "
              f"node CPU {cpu['node'] - cpu['node -ps']:+.3f} ms/step")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of the live process ``pid`` (Linux ``/proc``): unlike latency, what a
    node spends per message barely depends on what else the machine runs."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _node_stream(node, executor, received, subs, on_msg, env, rate: float, duration: float, capacity: int,
                 parameter_services: bool = True):
    """The node under a stream of 32-step episodes: ``(latencies, dropped, node CPU ms per answered step)``
    from a step to its reward."""
    from std_msgs.msg import Float32, Float64MultiArray

    from hrudder_ros import packing, qos
    from hrudder_ros.processes import start, stop

    redistributor = start(
        "hrudder_ros.node",
        {"feature_dim": K, "action_slice": [K - 2, K], "n_actions": 2, "retrain_every": 0, "capacity": capacity,
         "eviction": "fifo", "parameter_services": parameter_services},
        env,
    )
    sa = node.create_publisher(Float64MultiArray, topics.STATE_ACTION.name, qos.of(topics.STATE_ACTION))
    rewards = node.create_subscription(Float32, topics.REWARD.name, on_msg, qos.of(topics.REWARD))
    ret = node.create_publisher(Float64MultiArray, topics.EPISODE_RETURN.name, qos.of(topics.EPISODE_RETURN))
    subs.append(rewards)
    try:
        rng = np.random.default_rng(1)
        feats = np.zeros((1000, K))
        feats[np.arange(1000), rng.integers(9, size=1000)] = 1.0
        feats[np.arange(1000), 9 + rng.integers(2, size=1000)] = 1.0

        def step_msg(i: int):
            e, t = divmod(i, 32)
            if t == 0 and e > 0:  # close the previous episode: the memory grows as in a real run
                ret.publish(packing.episode_return(e - 1, float(e % 2), 32))
            return packing.state_action(e, t, feats[i % 1000])

        cpu = []
        lat, dropped = stream(node, executor, sa, step_msg, received, rate, duration, rewards,
                              started=lambda: cpu.append(cpu_seconds(redistributor.pid)))
        cpu.append(cpu_seconds(redistributor.pid))
        return lat, dropped, (cpu[1] - cpu[0]) * 1e3 / max(1, len(received))
    finally:
        stop(redistributor)
        # a second run of this stream (--parameter-services both) starts from fresh endpoints
        subs.remove(rewards)
        node.destroy_subscription(rewards)
        node.destroy_publisher(sa)
        node.destroy_publisher(ret)


def subprocess_echo(env):
    import subprocess

    return subprocess.Popen([sys.executable, __file__, "--echo"], env=env)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1e3,1e4,1e5,1e6", help="stored patterns N, comma-separated")
    parser.add_argument("--rate", type=float, default=1000.0, help="steps per second of the end-to-end stream")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of the end-to-end stream (60 = sustained)")
    parser.add_argument("--capacity", type=int, default=4096, help="the node's memory bound during the stream")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the node uses 1)")
    parser.add_argument("--skip-e2e", action="store_true")
    parser.add_argument("--parameter-services", choices=("on", "off", "both"), default="on",
                        help="the node with its parameter services, without (parameter_services:=false), or both")
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        return echo_main()
    torch.set_num_threads(args.threads)
    bench_compute([int(float(s)) for s in args.sizes.split(",")], copy_bandwidth())
    if not args.skip_e2e:
        services = {"on": (True,), "off": (False,), "both": (True, False)}[args.parameter_services]
        bench_end_to_end(args.rate, args.duration, args.capacity, services)
    return 0


if __name__ == "__main__":
    sys.exit(main())
