"""Bags without ROS: the rosbag2 conventions of our writer as two independent
readers see them (rosbags, mcap-ros2-support), the hand-written CDR, files
cut short, ``to-dataset`` with its reports, and ``redistribute``."""

import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from hrudder_core import bag, topics
from hrudder_core.bags import cdr, convert, msgdefs, qos
from hrudder_core.bags import mcap as mcap_io
from hrudder_core.bags.redistribute import redistribute
from hrudder_core.datasets import Episodes, sample_random_episodes, state_action_pairs
from hrudder_core.envs import make_config
from hrudder_core.online import OnlineConfig, OnlineRedistributor

ENV = make_config("pomdp-k1-p0-r0")
ARRAY = msgdefs.load("std_msgs/msg/Float64MultiArray")
STRING = msgdefs.load("std_msgs/msg/String")
#: The fully qualified names of the table (the simulator and the node at the root).
SA, RET, REWARD, INDEXED, DIAG = (t.under("/") for t in (
    topics.STATE_ACTION, topics.EPISODE_RETURN, topics.REWARD, topics.INDEXED, topics.DIAGNOSTICS))
SAMPLE_BAGS = sorted((Path(__file__).parent.parent / "bags").glob("*.mcap"))


CONFIG = {"version": "pomdp-k1-p0-r0", "env": ENV.to_dict()}


def write_run(path, episodes, **kw):
    convert.write_episodes(path, episodes, CONFIG, **kw)


@pytest.fixture(scope="module")
def episodes():
    eps = sample_random_episodes(ENV, 12, np.random.default_rng(3))
    returns = eps.returns.copy()
    returns[:2] = [1.0, 0.0]  # both return levels early, so the online memory warms up
    return Episodes(eps.obs, eps.actions, eps.pos, eps.keys, eps.opened, returns)


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory, episodes):
    path = tmp_path_factory.mktemp("bag") / "run.mcap"
    write_run(path, episodes, chunk_size=4096)
    return path


def content(msg):
    """What a decoded message holds, comparable across readers: ``data`` for the
    std_msgs types, names, levels and key/values for diagnostics."""
    if hasattr(msg, "data"):
        return np.asarray(msg.data)
    return np.array([(s.name, int(s.level), s.message, kv.key, kv.value) for s in msg.status for kv in s.values])


def read_rosbags(path):
    """``[(topic, msgtype, log_time, data)]`` as rosbags decodes them, and its connections."""
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        out = []
        for con, ts, raw in reader.messages():
            msg = reader.deserialize(raw, con.msgtype)
            out.append((con.topic, con.msgtype, ts, content(msg)))
        return out, {c.topic: c for c in reader.connections}


def read_mcap_ros2(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (channel.topic, schema.name, message.log_time, content(decoded))
            for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True)
        ]


def ours(path):
    decode = {"std_msgs/msg/Float64MultiArray": lambda b: cdr.decode_float64_multiarray(b)[1],
              "std_msgs/msg/Float32": cdr.decode_float32, "std_msgs/msg/String": cdr.decode_string}
    return [(m.topic, m.type_name, m.log_time, np.asarray(decode[m.type_name](m.data)))
            for m in mcap_io.read_messages(path) if m.type_name in decode]


def assert_same_messages(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x[:3] == y[:3]
        np.testing.assert_array_equal(x[3], y[3])


def check_interop(path):
    """rosbags and mcap-ros2-support read exactly what we wrote; schemas, QoS and
    the rosbag2 metadata record parse."""
    mine = ours(path)
    from_rosbags, connections = read_rosbags(path)
    from_mcap_ros2 = read_mcap_ros2(path)
    assert_same_messages(sorted(from_rosbags, key=lambda m: m[2]), sorted(from_mcap_ros2, key=lambda m: m[2]))
    assert_same_messages([m for m in from_mcap_ros2 if m[0] != DIAG], mine)
    mine = from_mcap_ros2
    contents = mcap_io.scan(path)
    meta = YAML(typ="safe").load(contents.serialized_metadata)
    assert meta["version"] == 9 and meta["ros_distro"] == "jazzy" and meta["storage_identifier"] == "mcap"
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts == dict(contents.counts) and meta["message_count"] == len(mine)
    for topic, con in connections.items():
        assert con.ext.serialization_format == "cdr"
        assert con.ext.offered_qos_profiles, topic  # rosbags parsed the YAML
        assert contents.definitions[topic].type_hash.startswith("RIHS01_")
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(mine)
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    return contents


def test_cdr_round_trips_and_agrees_with_mcap_ros2():
    dims = (("meta", 2, 2), ("features", 3, 3))
    for values in ([], [1.5], [0.0, 2**53, -1e-300, np.inf]):
        assert cdr.decode_float64_multiarray(cdr.encode_float64_multiarray(values, dims)) == (list(dims), pytest.approx(values))
    # alternating layouts (the decoder skips parsing a layout it has just seen)
    for layout in [dims, (), dims, (("x", 1, 1),), ()]:
        got_dims, got = cdr.decode_float64_multiarray(cdr.encode_float64_multiarray([3.0, 4.0], layout))
        assert got_dims == list(layout) and got.tolist() == [3.0, 4.0]
    assert cdr.decode_float32(cdr.encode_float32(0.25)) == 0.25
    assert cdr.decode_string(cdr.encode_string("héllo")) == "héllo"
    with pytest.raises(cdr.CdrError, match="little-endian"):
        cdr.decode_float32(b"\x00\x00\x00\x00\x00\x00\x00\x00")
    with pytest.raises(cdr.CdrError, match="truncated|fit"):
        cdr.decode_float64_multiarray(cdr.encode_float64_multiarray([1.0, 2.0], dims)[:-3])


def test_diagnostic_array_round_trips_and_agrees_with_mcap_ros2():
    statuses = [cdr.DiagnosticStatus(1, "hrudder: memory", "ok", "hw", (("patterns_stored", "32"), ("k", ""))),
                cdr.DiagnosticStatus(2, "x")]  # fmt: skip
    data = cdr.encode_diagnostic_array(statuses, stamp_ns=1_700_000_000_123_456_789, frame_id="f")
    assert cdr.decode_diagnostic_array(data) == cdr.DiagnosticArray(1_700_000_000_123_456_789, "f", tuple(statuses))
    definition = msgdefs.load("diagnostic_msgs/msg/DiagnosticArray")
    schema = Schema(id=1, name=definition.name, encoding="ros2msg", data=definition.schema.encode())
    msg = DecoderFactory().decoder_for("cdr", schema)(data)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_700_000_000, 123_456_789, "f")
    assert [(s.level, s.name, s.message, s.hardware_id, tuple((kv.key, kv.value) for kv in s.values))
            for s in msg.status] == [tuple(s) for s in statuses]  # fmt: skip
    with pytest.raises(cdr.CdrError, match="truncated|fit"):
        cdr.decode_diagnostic_array(data[:-5])


def test_schema_has_its_dependencies_sorted_after_a_separator():
    parts = ARRAY.schema.split("\n" + "=" * 80 + "\n")
    assert [p.splitlines()[0] for p in parts[1:]] == ["MSG: std_msgs/MultiArrayDimension", "MSG: std_msgs/MultiArrayLayout"]
    assert ARRAY.type_hash.startswith("RIHS01_") and len(ARRAY.type_hash) == 7 + 64


def test_qos_yaml_round_trips_and_reads_rosbag2_integer_enums():
    assert qos.parse_qos_yaml(qos.qos_yaml([qos.RETURNS_QOS, qos.STREAM_QOS])) == [
        qos.RETURNS_QOS, qos.STREAM_QOS]
    old = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 1\n    nsec: 5\n"
    (q,) = qos.parse_qos_yaml(old)
    assert (q.history, q.reliability, q.durability, q.deadline_ns) == ("unknown", "reliable", "transient_local", 1_000_000_005)


def test_qos_yaml_reads_flow_style_and_writes_what_rosbag2_writes():
    flow = "[{history: keep_last, depth: 10, reliability: best_effort, durability: volatile, deadline: {sec: 2, nsec: 0}}]"
    (q,) = qos.parse_qos_yaml(flow)
    assert (q.history, q.depth, q.reliability, q.deadline_ns, q.lifespan_ns) == (
        "keep_last", 10, "best_effort", 2_000_000_000, qos.INFINITE_NS)
    assert qos.parse_qos_yaml("") == qos.parse_qos_yaml("[]") == []
    with pytest.raises(ValueError, match="offered_qos_profiles"):
        qos.parse_qos_yaml("- history: [keep_all")
    # yaml-cpp's block style as rosbag2 jazzy writes it: string enums, durations as sec/nsec, no final newline
    assert qos.qos_yaml([qos.RETURNS_QOS]).splitlines()[:6] == [
        "- history: keep_all", "  depth: 0", "  reliability: reliable", "  durability: transient_local",
        "  deadline:", "    sec: 9223372036"]
    assert qos.to_yaml({"a": [{"b": None, "c": ""}], "d": "yes"}) == 'a:\n  - b: ~\n    c: ""\nd: "yes"'


def test_written_bags_read_back_identically_by_rosbags_and_mcap_ros2(run_bag):
    contents = check_interop(run_bag)
    assert "transient_local" in contents.qos[RET]


def test_simulated_bags_are_interoperable(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from simulated_bag import write_simulated_run

    path = tmp_path / "sim.mcap"
    write_simulated_run(path, ENV, 6, retrain_every=3, namespace="robot1")
    contents = check_interop(path)
    assert contents.counts[DIAG] == 1 and contents.counts[topics.STATE_ACTION.under("robot1")] == 6 * ENV.horizon


@pytest.mark.parametrize("path", SAMPLE_BAGS, ids=lambda p: p.name)
def test_committed_sample_bags_are_interoperable_and_convert(path, tmp_path):
    check_interop(path)
    eps, ids, config, report = convert.to_dataset(path)
    assert len(eps) >= 20 and not report.excluded and config["env"]["horizon"] == eps.horizon


def test_a_file_cut_short_reads_up_to_its_last_complete_chunk(run_bag, tmp_path):
    full = list(mcap_io.read_messages(run_bag))
    data = run_bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="recover"):
        list(mcap_io.read_messages(cut))
    contents = mcap_io.BagContents()
    partial = list(mcap_io.read_messages(cut, recover=True, contents=contents))
    assert contents.truncated and 0 < len(partial) < len(full)
    assert partial == full[: len(partial)]  # written in log-time order: a prefix


def test_to_dataset_recovers_the_episodes_and_their_environment(run_bag, episodes, tmp_path):
    eps, ids, config, report = convert.to_dataset(run_bag)
    assert report.kept == len(episodes) and not report.excluded and list(ids) == list(range(len(episodes)))
    for name, value in episodes.arrays().items():
        np.testing.assert_array_equal(getattr(eps, name), value, err_msg=name)
    assert config["env"] == ENV.to_dict()
    out = tmp_path / "eps.npz"
    assert bag.main(["to-dataset", str(run_bag), "--out", str(out)]) == 0
    assert Episodes.load(out).arrays().keys() == episodes.arrays().keys()
    assert convert.load_dataset_config(out)["version"] == "pomdp-k1-p0-r0"


def test_to_dataset_reports_and_excludes_incomplete_episodes(tmp_path, episodes, capsys):
    path = tmp_path / "holes.mcap"
    write_run(path, episodes, skip={(2, 5)}, no_return={4})
    eps, ids, _, report = convert.to_dataset(path)
    assert report.excluded == {"steps missing or beyond the returned length": [2], "no episode_return": [4]}
    assert list(ids) == [e for e in range(len(episodes)) if e not in (2, 4)]
    assert bag.main(["to-dataset", str(path), "--out", str(tmp_path / "x.npz")]) == 0
    err = capsys.readouterr().err
    assert "excluded 1 episodes (no episode_return): 4" in err and "kept 10 episodes" in err


def test_redistribute_writes_what_the_online_redistributor_gives(run_bag, episodes, tmp_path):
    config = OnlineConfig(method="hopfield:max:none", action_slice=(ENV.n_features, ENV.pattern_dim), n_actions=2)
    out = tmp_path / "out.mcap"
    report = redistribute(run_bag, out, OnlineRedistributor(config))
    u, _ = state_action_pairs(episodes.obs, episodes.actions)
    online = OnlineRedistributor(config)
    expected_rewards, expected_indexed = [], []
    for e in range(len(episodes)):
        for t in range(episodes.horizon):
            r = online.step(e, t, u[e, t].astype(np.float64))
            expected_rewards.append(r.reward)
            expected_indexed.append([e, t, r.reward, r.g_hat, r.g_hat_alt])
        end = online.end_episode(e, episodes.returns[e], episodes.horizon)
        expected_indexed.append([e, end.length, end.residual, end.g_last, end.g_first])
    assert report.steps == len(expected_rewards) and report.episodes == len(episodes) and not report.dropped
    messages = list(mcap_io.read_messages(out, [REWARD, INDEXED]))
    rewards = [cdr.decode_float32(m.data) for m in messages if m.topic == REWARD]
    indexed = [cdr.decode_float64_multiarray(m.data)[1] for m in messages if m.topic == INDEXED]
    np.testing.assert_array_equal(rewards, np.float32(expected_rewards))
    np.testing.assert_array_equal(indexed, expected_indexed)
    assert any(r != 0 for r in rewards)  # warm: the memory held both returns
    check_interop(out)  # the copy plus the new topics, readable by both readers
    assert len(list(mcap_io.read_messages(out, [SA]))) == len(episodes) * episodes.horizon


def test_redistribute_options_are_the_online_parameters():
    from hrudder_core.online.config import online_parameters

    args = bag.build_parser().parse_args(["redistribute", "in.mcap", "--model", "m", "--out", "o.mcap"])
    values = bag.online_options(args)
    assert list(values) == [p.name for p in online_parameters()]
    for p in online_parameters():  # the table's defaults, but the method: '' = the checkpoint's
        assert values[p.name] == ("" if p.name == "method" else p.default), p.name
    args = bag.build_parser().parse_args(["redistribute", "in.mcap", "--model", "m", "--out", "o.mcap",
                                          "--action-slice", "9,11", "--n-actions", "2", "--eviction", "fifo"])
    assert bag.online_options(args)["action_slice"] == (9, 11) and args.eviction == "fifo"


def test_the_topic_table_packs_and_unpacks_every_packing():
    from hrudder_core.online.episodes import InvalidInput

    packed = topics.pack_state_action(3, 4, np.arange(11.0))
    assert packed.dims == (("meta", 2, 2), ("features", 11, 11)) and packed.data.dtype == np.float64
    eid, step, features = topics.unpack_state_action(packed.data)
    assert (eid, step) == (3, 4) and features.tolist() == list(range(11))
    assert topics.unpack_episode_return(topics.pack_episode_return(3, 1.0, 32).data) == (3, 1.0, 32)
    assert topics.unpack_indexed(topics.pack_indexed(3, 32, 0.5, 0.25, 0.125).data).tolist() == [3, 32, 0.5, 0.25, 0.125]
    assert topics.unpack_true_state(topics.pack_true_state(3, 4, 8, 1, True).data).tolist() == [3, 4, 8, 1, 1.0]
    for unpack, data in [(topics.unpack_state_action, [1, 2]), (topics.unpack_episode_return, [1, 2, 3, 4]),
                         (topics.unpack_indexed, [1] * 4), (topics.unpack_true_state, [1] * 6)]:
        with pytest.raises(InvalidInput) as err:
            unpack(data)
        assert err.value.reason == "wrong_length"
    assert [t.under("/") for t in topics.TABLE] == [
        "/state_action", "/episode_return", "/redistributed_reward", "/redistributed_reward/indexed",
        "/keychest/true_state", "/keychest/config", "/diagnostics"]  # the spec's defaults (shared/spec/ros.md)


def test_every_float64_multiarray_packing_labels_its_layout():
    packs = {
        topics.STATE_ACTION: topics.pack_state_action(3, 4, np.arange(11.0)),
        topics.EPISODE_RETURN: topics.pack_episode_return(3, 1.0, 32),
        topics.INDEXED: topics.pack_indexed(3, 32, 0.5, 0.25, 0.125),
        topics.TRUE_STATE: topics.pack_true_state(3, 4, 8, 1, True),
    }
    assert set(packs) == {t for t in topics.TABLE if t.type_name == topics.FLOAT64_MULTIARRAY}
    for topic, packed in packs.items():
        assert tuple(label for label, _, _ in packed.dims) == topic.layout, topic.name
        assert sum(size for _, size, _ in packed.dims) == packed.data.size, topic.name  # labels cover every number
    assert topics.INDEXED.layout == ("episode_id,step,r_t,g_hat,g_hat_alt",)
