"""Damaged state files and checkpoints, hostile parameters and the bounds on
what an input may make the node allocate: each refused at start with exit code
2 and one line naming the file and what is wrong, through the node's own
``main`` (in-process: the same code path as ``python -m hrudder_ros.node``)."""

import json
import os
import re
import signal

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from hrudder_core.envs import make_config
from hrudder_core.files import claim_target
from hrudder_core.online import InvalidInput, OnlineConfig, OnlineRedistributor, checkpoint

pytest.importorskip("rclpy")

from hrudder_ros import node as node_module  # noqa: E402

ENV = make_config("pomdp-k1-p0-r0")
K = ENV.pattern_dim
METHOD = "hopfield:reset-max:linear"


def config(**kw):
    return OnlineConfig(**{"action_slice": (K - 2, K), "n_actions": 2, "background": False, **kw})


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
    """A valid state file: three finished episodes of both return levels."""
    r = OnlineRedistributor(config())
    u = np.zeros((4, K), np.float32)
    u[np.arange(4), np.arange(4) % (K - 2)] = 1.0
    u[:, K - 1] = 1.0
    for e, ret in enumerate((1.0, 0.0, 1.0)):
        for t in range(4):
            r.step(e, t, u[t])
        r.end_episode(e, ret, 4)
    path = tmp_path_factory.mktemp("state") / "good.safetensors"
    r.save(path)
    return path


def rewrite(good, path, tensors=lambda t: t, meta=lambda m: m):
    """A copy of ``good`` with its tensors and/or its metadata (the JSON text) changed."""
    with safe_open(str(good), framework="pt") as f:
        text = f.metadata()["hrudder"]
    new_meta = meta(json.loads(text))
    save_file(tensors(load_file(str(good))), str(path), metadata={"hrudder": new_meta if isinstance(new_meta, str)
                                                                   else json.dumps(new_meta)})
    return path


def with_tensor(name, value):
    return lambda t: {**t, name: value(t[name]) if callable(value) else value}


def nan_first(t):
    t = t.clone()
    t.view(-1)[0] = float("nan")
    return t


DAMAGE = {
    "metadata-a-list": (dict(meta=lambda m: json.dumps([m])), "JSON list"),
    "metadata-not-json": (dict(meta=lambda m: "{not json"), "not JSON"),
    "only-the-format-key": (dict(meta=lambda m: {"format": m["format"]}), "missing"),
    "unknown-metadata-key": (dict(meta=lambda m: {**m, "extra": 1}), "unknown \\['extra'\\]"),
    "pattern-dim-7": (dict(meta=lambda m: {**m, "pattern_dim": K + 2}), f"pattern_dim={K + 2}"),
    "pattern-dim-a-string": (dict(meta=lambda m: {**m, "pattern_dim": "11"}), "not a JSON int"),
    "wrong-family": (dict(meta=lambda m: {**m, "method": "lstm-rudder:none"}), "differs from the configured method"),
    "unknown-family": (dict(meta=lambda m: {**m, "method": "lstm-rudder"}), "unknown method"),
    "unknown-model-config-field": (dict(meta=lambda m: {**m, "model": {**m["model"], "width": 3}}), "does not fit"),
    "unknown-model-key": (dict(tensors=lambda t: {**t, "model.extra": torch.zeros(2)}), "does not fit"),
    "unknown-tensor": (dict(tensors=lambda t: {**t, "cache": torch.zeros(2)}), "unknown \\['cache'\\]"),
    "missing-tensor": (dict(tensors=lambda t: {k: v for k, v in t.items() if k != "memory.returns"}), "missing"),
    "model-weight-shape": (dict(tensors=lambda t: {**t, **{k: torch.zeros(3, 3) for k in t if k.startswith("model.")
                                                          and t[k].ndim == 2}}), "does not fit"),
    "lengths-minus-one": (dict(tensors=with_tensor("memory.lengths", lambda x: torch.tensor([-1, 5, 8]))), "-1"),
    "lengths-float": (dict(tensors=with_tensor("memory.lengths", lambda x: x.double())), "memory.lengths is"),
    "u-float64": (dict(tensors=with_tensor("memory.u", lambda x: x.double())), "memory.u is torch.float64"),
    "u-wrong-rank": (dict(tensors=with_tensor("memory.u", lambda x: x.reshape(-1))), "rank 2"),
    "nan-patterns": (dict(tensors=with_tensor("memory.u", nan_first)), "memory.u holds non-finite"),
    "nan-weights": (dict(tensors=lambda t: {**t, **{k: nan_first(v) for k, v in t.items() if k.startswith("model.")
                                                   and v.is_floating_point()}}), "model.* holds non-finite"),
    "inf-returns": (dict(tensors=with_tensor("memory.returns", lambda x: torch.full_like(x, float("inf")))),
                    "memory.returns holds non-finite"),
    "negative-ids": (dict(tensors=with_tensor("memory.episode_ids", lambda x: -x - 1)), "outside"),
    "seqs-twice": (dict(tensors=with_tensor("memory.seqs", lambda x: torch.zeros_like(x))), "twice"),
}


def interrupt(signum, frame):
    raise KeyboardInterrupt


def node_main(capsys, **params):
    """The node's ``main`` with ``params`` on its command line; its exit code and its stderr lines.
    A node that starts after all is interrupted after 30 s (and exits 0)."""
    argv = ["hrudder", "--ros-args"] + [a for k, v in params.items() for a in ("-p", f"{k}:={v}")]
    old = signal.signal(signal.SIGALRM, interrupt)
    signal.alarm(30)
    try:
        code = node_module.main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, lines


BASE = {"action_slice": f"[{K - 2},{K}]", "n_actions": 2, "retrain_every": 0}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_a_damaged_state_file_is_refused_at_start_with_one_line(case, good_file, tmp_path, capsys, ros_domain):
    change, message = DAMAGE[case]
    path = rewrite(good_file, tmp_path / "state.safetensors", **change)
    code, lines = node_main(capsys, **BASE, state_file=str(path))
    assert code == 2 and len(lines) == 1, lines
    assert str(path) in lines[0], lines[0]
    assert re.search(message.replace("model.*", "model\\.[a-z_.0-9]+"), lines[0]), lines[0]


def test_the_valid_file_of_those_cases_loads(good_file):
    r = OnlineRedistributor(config(), checkpoint.load(good_file))
    assert len(r.memory) == 3 and r.cold_reason == ""


def test_a_fifo_checkpoint_is_refused_without_blocking(tmp_path, capsys, ros_domain):
    fifo = tmp_path / "model.safetensors"
    os.mkfifo(fifo)
    code, lines = node_main(capsys, **BASE, checkpoint=str(fifo))  # a blocked open() is interrupted after 30 s
    assert code == 2 and len(lines) == 1 and f"{fifo}: not a regular file" in lines[0], lines


def test_a_state_file_in_a_folder_that_cannot_be_written_is_refused_at_start(tmp_path, capsys, ros_domain):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")  # works as root too, unlike a chmod
    code, lines = node_main(capsys, **BASE, state_file=str(blocker / "state.safetensors"))
    assert code == 2 and len(lines) == 1 and "cannot be written" in lines[0], lines


def test_a_state_file_in_use_by_another_node_is_refused_and_its_temporaries_kept(tmp_path, capsys, ros_domain):
    """Two nodes on one state file would overwrite each other's state, and the second would
    remove the first one's temporary mid-save: the second is refused instead."""
    path = tmp_path / "state.safetensors"
    in_flight = tmp_path / f".{path.name}.live.tmp"
    in_flight.write_bytes(b"the other node's save, half written")
    with claim_target(path):  # what the first node holds while it runs
        code, lines = node_main(capsys, **BASE, state_file=str(path))
    assert code == 2 and lines == [f"hrudder: state_file={str(path)!r} is in use by another process"], lines
    assert in_flight.exists()


def test_an_unknown_parameter_is_refused_with_the_known_names(capsys, ros_domain):
    code, lines = node_main(capsys, **BASE, capacty=5)
    assert code == 2 and len(lines) == 1, lines
    assert "unknown parameter(s) capacty" in lines[0] and "capacity" in lines[0] and "max_open_episodes" in lines[0]


def test_a_missing_params_file_is_one_line(tmp_path, capsys):
    missing = tmp_path / "nowhere.yaml"
    code = node_module.main(["hrudder", "--ros-args", "--params-file", str(missing)])
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and lines == [f"hrudder: --params-file {str(missing)!r} cannot be read"]


def test_feature_dim_is_inferred_only_within_max_feature_dim():
    r = OnlineRedistributor(OnlineConfig(background=False, max_feature_dim=64))
    with pytest.raises(InvalidInput, match="max_feature_dim=64") as err:
        r.step(0, 0, np.zeros(1_000_000))  # once tried to allocate terabytes
    assert err.value.reason == "wrong_length" and r.redistributor is None
    r.step(0, 0, np.ones(11))
    with pytest.raises(InvalidInput) as err:
        r.step(1, 0, np.ones(12))  # K is fixed now
    assert err.value.reason == "wrong_length" and r.pattern_dim == 11


def test_open_episodes_are_bounded():
    r = OnlineRedistributor(OnlineConfig(background=False, feature_dim=3, max_open_episodes=2))
    r.step(0, 0, np.ones(3))
    r.step(1, 0, np.ones(3))
    with pytest.raises(InvalidInput) as err:
        r.step(2, 0, np.ones(3))
    assert err.value.reason == "too_many_open" and set(r.open) == {0, 1}
    r.step(0, 1, np.ones(3))  # the open ones go on
    r.end_episode(0, 1.0, 2)
    r.step(2, 0, np.ones(3))  # room again
