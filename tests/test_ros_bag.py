"""Recording and replay with the real middleware: a live run (simulator,
node from a frozen checkpoint, recorder: three processes) recorded to MCAP
is read back identically by rosbags and mcap-ros2-support, converts to a
data set, redistributes offline to exactly the node's rewards, and replays
into a fresh node that answers the same; a recorder killed with SIGKILL
leaves a file readable up to its last chunk."""

import signal
import subprocess
import time

import numpy as np
import pytest
from test_bag import check_interop

pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Float32, Float64MultiArray, String  # noqa: E402

from hrudder_core import bag, topics  # noqa: E402
from hrudder_core.bags import cdr, convert  # noqa: E402
from hrudder_core.bags import mcap as mcap_io  # noqa: E402
from hrudder_core.bags.qos import parse_qos_yaml  # noqa: E402
from hrudder_core.envs import make_config  # noqa: E402
from hrudder_core.train import main as train_main  # noqa: E402
from hrudder_ros import packing  # noqa: E402
from hrudder_ros.processes import ros_env, start, stop, wait_for_lines  # noqa: E402

EPISODES = 12
T = 32
K = make_config("pomdp-k1-p0-r0").pattern_dim  # the simulator's default version: u_t = o_t ++ one_hot(a_t)
NODE = {"action_slice": [K - 2, K], "n_actions": 2, "method": "hopfield:max:none", "retrain_every": 0}
#: The fully qualified names of the table (the nodes run at the root).
SA, RET, TRUE, CONFIG, REWARD, INDEXED = (t.under("/") for t in (
    topics.STATE_ACTION, topics.EPISODE_RETURN, topics.TRUE_STATE, topics.CONFIG, topics.REWARD, topics.INDEXED))
REWARDS = [REWARD, INDEXED]


@pytest.fixture(scope="module")
def env(ros_domain, tmp_path_factory):
    return ros_env(ros_domain, tmp_path_factory.mktemp("log"))


def ended(procs):
    for proc in procs:
        stop(proc, timeout=20)


def start_recorder(env, log, topics=None, **params):
    """A recorder, its output in ``log``, once it hears the node's outputs (a
    message published before the match would be lost)."""
    out = open(log, "w")
    proc = start("hrudder_ros.record", {**params, **({"topics": topics} if topics else {})}, env,
                 stdout=out, stderr=subprocess.STDOUT)
    out.close()
    return proc


def record_live(env, folder, model):
    """A recorded lockstep run of the simulator against a node frozen on ``model``."""
    out = folder / "live.mcap"
    procs = [start("hrudder_ros.node", {**NODE, "checkpoint": str(model)}, env)]
    try:
        procs.append(start_recorder(env, folder / "record.log", output=str(out), chunk_size=8192))
        wait_for_lines(folder / "record.log", [f"matched {t}:" for t in REWARDS], procs[-1])
        sim = start("hrudder_ros.keychest_sim", {"episodes": EPISODES, "seed": 3, "recorders": 1}, env)
        procs.append(sim)
        assert sim.wait(timeout=300) == 0
        assert stop(procs[1]) == 0  # SIGINT: the recorder finishes the file
    finally:
        ended(procs)
    return out


@pytest.fixture(scope="module")
def live(env, tmp_path_factory):
    folder = tmp_path_factory.mktemp("live")
    model = folder / "model.safetensors"
    assert train_main(["--method", "hopfield:max:none", "--train-size", "16", "--with-memory", "--out", str(model)]) == 0
    return record_live(env, folder, model), model


def values(path, topic):
    decode = cdr.decode_float32 if topic == REWARDS[0] else (lambda b: list(cdr.decode_float64_multiarray(b)[1]))
    return [decode(m.data) for m in mcap_io.read_messages(path, [topic])]


def without_padding_equal(ours: bytes, msg) -> bool:
    """Same length and same message when rclpy reads our bytes (Fast-CDR leaves padding uninitialised)."""
    theirs = serialize_message(msg)
    return len(ours) == len(theirs) and deserialize_message(ours, type(msg)) == msg


def test_our_cdr_is_what_rclpy_serialises():
    sa = packing.state_action(7, 3, np.arange(11.0))
    assert without_padding_equal(cdr.encode_float64_multiarray(sa.data, (("meta", 2, 2), ("features", 11, 11))), sa)
    assert without_padding_equal(cdr.encode_float64_multiarray([1, 2, 0.5, 0.1, 0.2], (("episode_id,step,r_t,g_hat,g_hat_alt", 5, 5),)),
                                 packing.indexed(1, 2, 0.5, 0.1, 0.2))
    assert without_padding_equal(cdr.encode_float64_multiarray([]), Float64MultiArray())
    assert cdr.encode_float32(0.375) == serialize_message(Float32(data=0.375))
    assert cdr.encode_string("ab") == serialize_message(String(data="ab"))
    dims, data = cdr.decode_float64_multiarray(serialize_message(sa))
    assert dims == [("meta", 2, 2), ("features", 11, 11)] and list(data) == list(sa.data)


def test_a_recorded_live_run_is_complete_interoperable_and_a_data_set(live):
    path, _ = live
    contents = check_interop(path)
    counts = contents.counts
    assert counts[SA] == counts[TRUE] == counts[REWARD] == EPISODES * T
    assert counts[INDEXED] == EPISODES * (T + 1) and counts[CONFIG] == 1
    # as the graph reports what the publishers offer (rmw does not report their history: "unknown", as in rosbag2)
    (returns,), (steps,) = (parse_qos_yaml(contents.qos[t]) for t in (RET, SA))
    assert (returns.reliability, returns.durability, steps.durability) == ("reliable", "transient_local", "volatile")
    episodes, ids, config, report = convert.to_dataset(path)
    assert len(episodes) == EPISODES and not report.excluded and config["version"] == "pomdp-k1-p0-r0"


def test_offline_redistribution_equals_what_the_live_node_published(live, tmp_path):
    path, model = live
    out = tmp_path / "offline.mcap"
    assert bag.main(["redistribute", str(path), "--model", str(model), "--out", str(out),
                     "--action-slice", f"{K - 2},{K}", "--n-actions", "2"]) == 0
    for topic in REWARDS:
        online, offline = values(path, topic), values(out, topic)
        assert len(offline) == len(online) > 0
        np.testing.assert_array_equal(offline, online, err_msg=topic)
    check_interop(out)


def test_replay_in_lockstep_into_a_fresh_node_gives_the_same_rewards(live, env, tmp_path):
    path, model = live
    again = tmp_path / "again.mcap"
    procs = [start("hrudder_ros.node", {**NODE, "checkpoint": str(model)}, env)]
    try:
        procs.append(start_recorder(env, tmp_path / "record.log", REWARDS, output=str(again)))
        wait_for_lines(tmp_path / "record.log", [f"matched {t}:" for t in REWARDS], procs[-1])
        log = tmp_path / "replay.log"
        with open(log, "w") as out:
            procs.append(start("hrudder_ros.replay", {"file": str(path), "mode": "lockstep"}, env,
                               stdout=out, stderr=subprocess.STDOUT))
            assert procs[-1].wait(timeout=300) == 0, log.read_text()
        assert "(0 answers missed)" in log.read_text()
        assert stop(procs[1]) == 0
    finally:
        ended(procs)
    for topic in REWARDS:
        np.testing.assert_array_equal(values(again, topic), values(path, topic), err_msg=topic)


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(ros_context, env, tmp_path):
    from rclpy.node import Node

    from hrudder_ros import qos

    cut = tmp_path / "killed.mcap"
    recorder = start("hrudder_ros.record", {"output": str(cut), "chunk_size": 2048, "flush_period_s": 0.0}, env)
    node = Node("robot", context=ros_context)
    pub = node.create_publisher(Float64MultiArray, topics.STATE_ACTION.name, qos.of(topics.STATE_ACTION))
    sent = 0
    try:
        deadline = time.monotonic() + 120
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < deadline and recorder.poll() is None, "the recorder did not subscribe"
            time.sleep(0.05)
        while not (cut.exists() and cut.stat().st_size > 8 * 2048):  # several complete chunks
            assert time.monotonic() < deadline and recorder.poll() is None, "the recorder wrote no chunks"
            for _ in range(50):
                pub.publish(packing.state_action(sent // T, sent % T, np.full(11, sent, float)))
                sent += 1
            time.sleep(0.01)
        recorder.send_signal(signal.SIGKILL)  # mid-stream: the chunk in progress is lost
        recorder.wait(timeout=30)
    finally:
        node.destroy_node()
        ended([recorder])
    with pytest.raises(ValueError, match="recover"):
        list(mcap_io.read_messages(cut))
    contents = mcap_io.BagContents()
    steps = [cdr.decode_float64_multiarray(m.data)[1][:3].tolist()
             for m in mcap_io.read_messages(cut, [SA], recover=True, contents=contents)]
    # Everything up to the last complete chunk, nothing skipped, nothing garbled.
    assert 20 < len(steps) < sent and steps == [[i // T, i % T, i] for i in range(len(steps))]
    assert bag.main(["info", str(cut), "--recover"]) == 0
