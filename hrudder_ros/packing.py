"""The packings of :mod:`hrudder_core.topics` as ``std_msgs`` messages: the
table's numpy pack and unpack, wrapped in ``Float64MultiArray``."""

from __future__ import annotations

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from hrudder_core import topics


def _array(packed: topics.Packed) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.data = packed.data
    for label, size, stride in packed.dims:
        msg.layout.dim.append(MultiArrayDimension(label=label, size=size, stride=stride))
    return msg


def _data(msg: Float64MultiArray) -> np.ndarray:
    return np.asarray(msg.data, dtype=np.float64)


def state_action(episode_id: int, step: int, features) -> Float64MultiArray:
    return _array(topics.pack_state_action(episode_id, step, features))


def unpack_state_action(msg: Float64MultiArray) -> tuple[float, float, np.ndarray]:
    return topics.unpack_state_action(_data(msg))


def episode_return(episode_id: int, ret: float, length: int) -> Float64MultiArray:
    return _array(topics.pack_episode_return(episode_id, ret, length))


def unpack_episode_return(msg: Float64MultiArray) -> tuple[float, float, float]:
    return topics.unpack_episode_return(_data(msg))


def indexed(episode_id: int, step: int, reward: float, g_hat: float, g_hat_alt: float) -> Float64MultiArray:
    return _array(topics.pack_indexed(episode_id, step, reward, g_hat, g_hat_alt))


def unpack_indexed(msg: Float64MultiArray) -> np.ndarray:
    return topics.unpack_indexed(_data(msg))


def state_action_batch(episode_ids, steps, features) -> Float64MultiArray:
    return _array(topics.pack_state_action_batch(episode_ids, steps, features))


def unpack_state_action_batch(msg: Float64MultiArray):
    """The ``(R, 2 + K)`` rows; the row width is the layout's ``columns`` size (required)."""
    dims = msg.layout.dim
    if len(dims) != 2:
        raise topics.InvalidInput("wrong_length", f"a batch needs the layout rows x columns, got {len(dims)} dims")
    return topics.unpack_state_action_batch(_data(msg), dims[1].size)


def reward_batch(rows) -> Float64MultiArray:
    return _array(topics.pack_reward_batch(rows))


def unpack_reward_batch(msg: Float64MultiArray):
    return topics.unpack_reward_batch(_data(msg))


def true_state(episode_id: int, step: int, pos: int, keys: int, opened: bool) -> Float64MultiArray:
    return _array(topics.pack_true_state(episode_id, step, pos, keys, opened))
