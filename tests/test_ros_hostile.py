"""The hostile client against real node processes: every bad input is
dropped and counted in /diagnostics, the node stays alive, the memory
untouched, and a valid episode afterwards still gets one reward per step
whose sum with the residual is the return; the state survives SIGINT, a
restart removes what a killed save left, and SIGKILL at random times inside
a save never leaves an unreadable state file."""

import math
import multiprocessing
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import spin_until

pytest.importorskip("rclpy")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from test_ros_node import ENV, K, Probe  # noqa: E402

from hrudder_core.datasets import sample_random_episodes, state_action_pairs  # noqa: E402
from hrudder_core.files import prepare_target, stray_temporaries  # noqa: E402
from hrudder_core.online import checkpoint  # noqa: E402
from hrudder_ros import packing  # noqa: E402
from hrudder_ros.processes import ros_env, start, stop  # noqa: E402

T = ENV.horizon
#: feature_dim is left at 0: the node infers K, and must not from a hostile first message.
PARAMS = {"action_slice": [K - 2, K], "n_actions": 2, "retrain_every": 0, "diagnostics_period_s": 0.2,
          "max_open_episodes": 3, "episode_timeout_s": 2.0, "save_every": 1}


@pytest.fixture(scope="module")
def episodes():
    eps = sample_random_episodes(ENV, 3, np.random.default_rng(11))
    u, _ = state_action_pairs(eps.obs, eps.actions)
    return u, np.array([1.0, 0.0, 1.0])


def raw(*numbers) -> Float64MultiArray:
    return Float64MultiArray(data=[float(x) for x in numbers])


def hostile(u) -> list[tuple[str, Float64MultiArray]]:
    """(topic, message) pairs a hostile client sends, all before any valid step."""
    f = u[0, 0]
    return [
        ("sa", raw(1e300, 0, *f)),  # once broke every later save and SIGINT
        ("sa", raw(2.0**53 + 2, 0, *f)),
        ("sa", raw(5, 2.0**60, *f)),
        ("sa", raw(7, 0, *np.zeros(100_000))),  # would fix K = 100,000 (or allocate terabytes)
        ("sa", raw(8, 0, 1.0)),  # would fix K = 1
        ("sa", raw(9, 0, *np.full(K, 1e300))),  # inf as float32
        ("ret", raw(1e300, 1.0, T)),
        ("sa", packing.state_action(100, 0, f)),  # three episodes that never end ...
        ("sa", packing.state_action(101, 0, f)),
        ("sa", packing.state_action(102, 0, f)),
        ("sa", packing.state_action(103, 0, f)),  # ... and one too many
    ]


EXPECTED = {"dropped.bad_episode_id": 3, "dropped.bad_step": 1, "dropped.wrong_length": 2,
            "dropped.non_finite": 1, "dropped.too_many_open": 1, "dropped.timeout": 3}


def diagnostics(probe) -> dict[str, str]:
    return {kv.key: kv.value for kv in probe.diagnostics[-1].status[0].values} if probe.diagnostics else {}


def client(context):
    probe = Probe(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    spin_until(executor, probe.matched, what="the node process and the client to match")
    return probe, executor


def valid_episode(probe, executor, e, u, ret):
    """Send episode ``e``; assert one reward per step, rewards + residual = the return."""
    n_rewards = len(probe.rewards)
    for t in range(T):
        probe.sa.publish(packing.state_action(e, t, u[e % len(u), t]))
    probe.ret.publish(packing.episode_return(e, ret, T))
    spin_until(executor, lambda: any(m[0] == e and m[1] == T for m in probe.ends()), what=f"the end of episode {e}")
    steps = [m for m in probe.indexed if m[0] == e and m[1] < T]
    assert [m[1] for m in steps] == list(range(T)) and len(probe.rewards) == n_rewards + T
    end = next(m for m in probe.ends() if m[0] == e)
    assert math.isclose(math.fsum(m[2] for m in steps) + end[2], ret, abs_tol=1e-9)


def node_process(env, params, log):
    out = open(log, "a")
    try:
        return start("hrudder_ros.node", params, env, stdout=out, stderr=subprocess.STDOUT)
    finally:
        out.close()  # the child holds its own copy


def test_the_hostile_client_is_dropped_counted_and_the_node_goes_on(ros_context, ros_domain, episodes, tmp_path):
    u, returns = episodes
    env = ros_env(ros_domain, tmp_path / "log")
    state = tmp_path / "state.safetensors"
    log = tmp_path / "node.log"
    node = node_process(env, {**PARAMS, "state_file": str(state)}, log)
    probe, executor = None, None
    try:
        probe, executor = client(ros_context)
        for topic, msg in hostile(u):
            (probe.sa if topic == "sa" else probe.ret).publish(msg)
        spin_until(executor, lambda: all(diagnostics(probe).get(k) == str(v) for k, v in EXPECTED.items()),
                   what=f"the drop counters {EXPECTED} in /diagnostics (have {diagnostics(probe)})")
        values = diagnostics(probe)
        assert (values["episodes_stored"], values["patterns_stored"], values["episodes_open"]) == ("0", "0", "0")
        assert node.poll() is None
        for e in range(3):
            valid_episode(probe, executor, e, u, returns[e])
        assert stop(node) == 0  # SIGINT: saved, no traceback
        assert [e.episode_id for e in checkpoint.load(state).episodes] == [0, 1, 2]

        stray = state.parent / f".{state.name}.killed.tmp"  # what a save killed by SIGKILL leaves
        stray.write_bytes(b"half a file")
        spin_until(executor, lambda: probe.sa.get_subscription_count() == 0, what="the node to leave the graph")
        node = node_process(env, {**PARAMS, "state_file": str(state)}, log)
        spin_until(executor, lambda: "removed 1 temporary file" in log.read_text(), what="the restart")
        spin_until(executor, probe.matched, what="the restarted node to match")  # steps are volatile
        assert not stray.exists()
        valid_episode(probe, executor, 3, u, 0.0)
        assert stop(node) == 0
    finally:
        stop(node)
        if probe is not None:
            probe.destroy_node()
    assert [e.episode_id for e in checkpoint.load(state).episodes] == [0, 1, 2, 3]
    assert "Traceback" not in log.read_text()


def _save_forever(path, ckpt):
    while True:
        checkpoint.save(path, ckpt)


def test_sigkill_at_random_times_inside_a_save_never_leaves_an_unreadable_state_file(episodes, tmp_path):
    """A process saving a ~10 MB state file over and over, killed 10 times at random moments
    (most of its time is spent inside ``save``): the file always loads, whole."""
    from hrudder_core.online import OnlineConfig, OnlineRedistributor

    u, returns = episodes
    r = OnlineRedistributor(OnlineConfig(action_slice=(K - 2, K), n_actions=2, background=False, capacity=200_000))
    for e in range(3):
        for t in range(T):
            r.step(e, t, u[e, t])
        r.end_episode(e, returns[e], T)
    ckpt = r.checkpoint()
    big = [replace_u(ep, np.tile(ep.u, (2000, 1))) for ep in ckpt.episodes]
    ckpt.episodes = big
    path = tmp_path / "state.safetensors"
    rng = np.random.default_rng(0)
    fork = multiprocessing.get_context("fork")
    kills = 0
    for _ in range(10):
        writer = fork.Process(target=_save_forever, args=(path, ckpt), daemon=True)
        writer.start()
        time.sleep(rng.uniform(0.05, 0.6))
        os.kill(writer.pid, signal.SIGKILL)
        writer.join()
        kills += writer.exitcode == -signal.SIGKILL
        if path.exists():
            loaded = checkpoint.load(path)
            assert [len(e) for e in loaded.episodes] == [len(e) for e in big]
        prepare_target(path)
        assert list(stray_temporaries(path)) == []
    assert kills == 10 and path.exists()


def replace_u(episode, u):
    from dataclasses import replace

    return replace(episode, u=np.ascontiguousarray(u, np.float32))


def test_an_episode_that_ends_during_a_save_is_in_the_next_one(ros_context, episodes, tmp_path):
    from test_ros_node import make, send_episode

    u, returns = episodes
    state = tmp_path / "state.safetensors"
    node, probe, executor = make(ros_context, state_file=str(state), save_every=1, episode_timeout_s=1.0)
    try:
        with node._save_lock:  # a slow disk: the save of episode 0 waits here ...
            send_episode(probe, executor, 0, u, returns[0])
            send_episode(probe, executor, 1, u, returns[1])  # ... while episode 1 ends
        spin_until(executor, lambda: state.exists() and len(checkpoint.load(state).episodes) == 2,
                   what="a save holding both episodes (no episode ended after episode 1)")
    finally:
        node.destroy_node()
        probe.destroy_node()
