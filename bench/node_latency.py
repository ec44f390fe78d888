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
3. **Batched throughput** (``--batch-rows R``): steps per second end to end
   (first publish to last reply) for ``R`` lock-stepped episodes of 32 steps,
   sent as one ``state_action/batch`` message of ``R`` rows per step, next to
   the same kind of stream on the per-step topic in the same run; both with
   a bounded number of messages in flight (no publish is ever refused) and
   the lost steps counted.
4. **Step latency while retraining** (``--retrain``): p50/p99 of
   :meth:`OnlineRedistributor.step` (in this process, one torch thread) with
   one training in a thread of this process (how the node retrained before
   issue 11), with the training alone in a spawned process, with the node's
   whole retrain (``node``: snapshot, training process, store, filing of the
   arrivals, hand-over, swap; the row the target is about), and with no
   retrain running (``none``, measured last, as many steps as the longest
   row); memory of ``--retrain-episodes`` 32-step episodes, the method's
   default number of Adam updates.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hrudder_core import topics
from hrudder_core.online import OnlineConfig, OnlineRedistributor
from hrudder_core.online.store import key_buffer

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
    store.keys = key_buffer(store.counts.shape[0], d)  # the store's own key layout
    store.keys.copy_(torch.randn(store.keys.shape, generator=g))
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
        gc.collect()  # as the nodes do: the baseline pays no more collector pauses than they
        gc.freeze()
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


@contextlib.contextmanager
def ros_session():
    """``(node, executor, env)``: this process's node on a private domain, and the environment
    for the processes it starts there."""
    import rclpy
    from domain_coordinator import domain_id
    from rclpy.executors import SingleThreadedExecutor

    from hrudder_ros.processes import ros_env

    with domain_id() as domain, tempfile.TemporaryDirectory() as logs:
        env = ros_env(domain, logs)
        os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"], ROS_LOG_DIR=logs)
        context = rclpy.Context()
        rclpy.init(context=context)
        node = rclpy.create_node("bench", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        gc.collect()  # as the nodes do (hrudder_ros.spin): no full collection of start-up objects mid-stream
        gc.freeze()
        try:
            yield node, executor, env
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=context)


def bench_end_to_end(rate: float, duration: float, capacity: int, services: tuple[bool, ...] = (True,)) -> None:
    from std_msgs.msg import Float32

    from hrudder_ros import qos
    from hrudder_ros.processes import stop
    from hrudder_ros.spin import take_queued

    with ros_session() as (node, executor, env):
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
    print(f"\nend to end at {rate:.0f} Hz for {duration:.0f} s (node capacity {capacity} patterns, fifo):")
    print(f"{'':>10} {'p50 ms':>8} {'p99 ms':>8} {'dropped':>8} {'node CPU ms/step':>17}")
    for name, (lat, dropped) in results.items():
        lat = lat * 1e3
        per_step = f"{cpu[name]:>17.3f}" if name in cpu else ""
        print(f"{name:>10} {np.median(lat):>8.3f} {np.percentile(lat, 99):>8.3f} {dropped:>8d} {per_step}")
    node_row = "node" if "node" in results else "node -ps"
    extra = np.percentile(results[node_row][0], 99) - np.percentile(results["ping-pong"][0], 99)
    print(f"{node_row} p99 - ping-pong p99 = {extra * 1e3:.3f} ms (target: <= step compute + 1 ms)")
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
    from diagnostic_msgs.msg import DiagnosticArray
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
        diagnostics: dict[str, str] = {}

        def on_diagnostics(msg):
            diagnostics.clear()
            diagnostics.update({kv.key: kv.value for kv in msg.status[0].values})

        diag = node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS.name, on_diagnostics,
                                        qos.of(topics.DIAGNOSTICS))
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
        settle = time.monotonic() + 3  # diagnostics after the stream (published once a second)
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
        node.destroy_subscription(diag)
        counted = {k: int(v) for k, v in diagnostics.items() if k.startswith("dropped.")}
        print(f"node diagnostics after the stream: {diagnostics.get('episodes', '?')} episodes finished, "
              f"{diagnostics.get('steps', '?')} steps, dropped {counted or 'none'}")
        return lat, dropped, (cpu[1] - cpu[0]) * 1e3 / max(1, len(received))
    finally:
        stop(redistributor)
        # a second run of this stream (--parameter-services both) starts from fresh endpoints
        subs.remove(rewards)
        node.destroy_subscription(rewards)
        node.destroy_publisher(sa)
        node.destroy_publisher(ret)


def bench_batch(rows: int, rounds: int, single_steps: int, capacity: int) -> None:
    """Per-step topic vs ``state_action/batch``, steps per second end to end, in one run."""
    with ros_session() as (node, executor, env):
        single, batched = _throughputs(node, executor, env, rows, rounds, single_steps, capacity)
    print(f"\nthroughput end to end, {rows} episodes in lock-step, 32 steps each (node capacity {capacity}, fifo):")
    print(f"{'':>10} {'steps':>8} {'s':>8} {'steps/s':>9} {'lost':>6}")
    for name, (n, seconds, lost) in (("per-step", single), ("batch", batched)):
        print(f"{name:>10} {n:>8d} {seconds:>8.2f} {n / seconds:>9.0f} {lost:>6d}")
    print(f"batch / per-step = {(batched[0] / batched[1]) / (single[0] / single[1]):.1f} x")


def _throughputs(node, executor, env, rows: int, rounds: int, single_steps: int, capacity: int):
    from std_msgs.msg import Float32, Float64MultiArray

    from hrudder_ros import packing, qos
    from hrudder_ros.processes import start, stop
    from hrudder_ros.spin import take_queued

    got = {"single": 0, "batch": 0, "lost": 0}
    subs = {}

    def on_reward(msg):
        while msg is not None:
            got["single"] += 1
            msg = take_queued(subs["single"])

    def on_batch(msg):
        while msg is not None:
            reply = packing.unpack_reward_batch(msg)
            got["batch"] += reply.shape[0]
            got["lost"] += int(np.isnan(reply[:, 2]).sum())
            msg = take_queued(subs["batch"])

    redistributor = start(
        "hrudder_ros.node",
        {"feature_dim": K, "action_slice": [K - 2, K], "n_actions": 2, "retrain_every": 0, "capacity": capacity,
         "eviction": "fifo", "max_open_episodes": max(10_000, 2 * rows)},
        env,
    )
    try:
        stream_qos = qos.of(topics.STATE_ACTION)
        sa = node.create_publisher(Float64MultiArray, topics.STATE_ACTION.name, stream_qos)
        batch = node.create_publisher(Float64MultiArray, topics.STATE_ACTION_BATCH.name, stream_qos)
        ret = node.create_publisher(Float64MultiArray, topics.EPISODE_RETURN.name, qos.of(topics.EPISODE_RETURN))
        subs["single"] = node.create_subscription(Float32, topics.REWARD.name, on_reward, qos.of(topics.REWARD))
        subs["batch"] = node.create_subscription(Float64MultiArray, topics.REWARD_BATCH.name, on_batch, stream_qos)
        deadline = time.monotonic() + 120
        while not all(p.get_subscription_count() for p in (sa, batch, ret)) or not all(
            s.get_publisher_count() for s in subs.values()
        ):
            assert time.monotonic() < deadline, "no match"
            executor.spin_once(timeout_sec=0.05)
        rng = np.random.default_rng(2)
        feats = np.zeros((rows, K))
        feats[np.arange(rows), rng.integers(K - 2, size=rows)] = 1.0
        feats[np.arange(rows), K - 2 + rng.integers(2, size=rows)] = 1.0

        def lockstep(first_id: int, n_rounds: int):
            """(ids, t) of each step of ``n_rounds`` rounds of ``rows`` episodes; returns sent early."""
            for r in range(n_rounds):
                ids = np.arange(first_id + r * rows, first_id + (r + 1) * rows)
                for e in ids:
                    ret.publish(packing.episode_return(int(e), float(e % 2), 32))
                for t in range(32):
                    yield ids, t

        def run(key: str, messages, per_message: int, window: int):
            sent, start_t = 0, time.perf_counter()
            for publish in messages:
                while sent - got[key] > window:  # bounded in flight: the writer never refuses
                    executor.spin_once(timeout_sec=0.01)
                publish()
                sent += per_message
            drain = time.monotonic() + 60
            while got[key] < sent and time.monotonic() < drain:
                executor.spin_once(timeout_sec=0.01)
            return got[key], time.perf_counter() - start_t, sent - got[key]

        single_rounds = max(1, single_steps // (32 * rows))
        single = run("single", (
            (lambda ids=ids, t=t, i=i: sa.publish(packing.state_action(int(ids[i]), t, feats[i])))
            for ids, t in lockstep(0, single_rounds) for i in range(rows)
        ), 1, 500)
        batched = run("batch", (
            (lambda ids=ids, t=t: batch.publish(packing.state_action_batch(ids, np.full(rows, t), feats)))
            for ids, t in lockstep(10**6, rounds)
        ), rows, 16 * rows)
        return single, (batched[0], batched[1], batched[2] + got["lost"])
    finally:
        stop(redistributor)


def bench_retrain(n_episodes: int, steps: int = 1500) -> None:
    """Step latency with no retrain, a retrain in a thread, a retrain in a spawned process."""
    import threading

    from hrudder_core.online import retrain

    r = OnlineRedistributor(OnlineConfig(feature_dim=K, action_slice=(K - 2, K), n_actions=2, background=True,
                                         capacity=n_episodes * 32, eviction="fifo"))  # the memory stays this size
    rng = np.random.default_rng(3)
    feats = np.zeros((4096, K), np.float32)
    feats[np.arange(4096), rng.integers(K - 2, size=4096)] = 1.0
    feats[np.arange(4096), K - 2 + rng.integers(2, size=4096)] = 1.0
    counter = iter(range(10**9))

    def one_step() -> float:
        i = next(counter)
        e, t = divmod(i, 32)
        start = time.perf_counter()
        r.step(e, t, feats[i % 4096])
        took = time.perf_counter() - start
        if t == 31:
            r.end_episode(e, float(e % 2), 32)
        return took

    for _ in range(n_episodes * 32):
        one_step()
    episodes = retrain.trainable_snapshot(r.memory)
    snapshot = retrain.MemorySnapshot.of(episodes)

    def timed(training: threading.Thread | None, at_least: int = steps) -> np.ndarray:
        times, began = [], time.perf_counter()
        if training is not None:
            training.start()
        while len(times) < at_least or (training is not None and training.is_alive()):
            times.append(one_step())
        if training is not None:
            training.join()
        seconds[len(seconds)] = time.perf_counter() - began
        return np.asarray(times) * 1e3

    def node_retrain() -> np.ndarray:
        """The node's own retrain, whole: snapshot, training process, store, hand-over and swap."""
        version = r.model_version + 1
        times, began = [], time.perf_counter()
        r.retrainer.start(r.memory, True, K, version, landed=lambda: None)
        while len(times) < steps or r.model_version < version:
            times.append(one_step())
        seconds[len(seconds)] = time.perf_counter() - began
        return np.asarray(times) * 1e3

    seconds: dict[int, float] = {}  # wall time of each row, in the order measured

    rows = {"thread": timed(threading.Thread(target=retrain.train_model, args=(r.config, snapshot.training_arrays(), K, 1)))}
    rows["process"] = timed(threading.Thread(target=retrain.train_in_process, args=(r.config, snapshot, K, 1)))
    rows["node"] = node_retrain()
    # The baseline as long as the longest retrain, so that both see as much of the machine's other load.
    rows = {"none": timed(None, max(t.size for t in rows.values())), **rows}
    wall = dict(zip(["thread", "process", "node", "none"], seconds.values()))
    print(f"\nstep latency while retraining ({len(episodes)} episodes of 32 steps, {len(r.memory)} in memory;"
          " s: the row's wall time, for a retrain until it landed):")
    print(f"{'retrain':>10} {'steps':>7} {'s':>6} {'p50 ms':>8} {'p99 ms':>8} {'p99 / none':>11}")
    base = np.percentile(rows["none"], 99)
    for name, t in rows.items():
        print(f"{name:>10} {t.size:>7d} {wall[name]:>6.1f} {np.median(t):>8.3f} {np.percentile(t, 99):>8.3f} "
              f"{np.percentile(t, 99) / base:>11.2f}")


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
    parser.add_argument("--retrain", action="store_true", help="also measure step latency while a retrain runs")
    parser.add_argument("--retrain-episodes", type=int, default=200, help="episodes in memory for --retrain")
    parser.add_argument("--batch-rows", type=int, default=0, help="also measure state_action/batch with R rows a message")
    parser.add_argument("--batch-rounds", type=int, default=10, help="rounds of R episodes x 32 steps on the batch topic")
    parser.add_argument("--single-steps", type=int, default=4096, help="steps on the per-step topic beside it")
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
    if args.retrain:
        bench_retrain(args.retrain_episodes)
    if args.batch_rows:
        bench_batch(args.batch_rows, args.batch_rounds, args.single_steps, args.capacity)
    return 0


if __name__ == "__main__":
    sys.exit(main())
