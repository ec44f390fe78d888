"""The fixed packings of shared/spec/ros.md into ``std_msgs`` types.

| topic | ``Float64MultiArray.data`` |
|---|---|
| ``state_action`` | ``[episode_id, step, f_1 … f_K]`` (layout dims ``meta`` = 2, ``features`` = K) |
| ``episode_return`` | ``[episode_id, return, length]`` |
| ``redistributed_reward/indexed`` | ``[episode_id, step, r_t, ĝ_t, ĝ_t(ā_t)]``; at the end ``step = length`` with the residual |
| ``keychest/true_state`` | ``[episode_id, step, pos, keys, opened]`` |

Float64 keeps ids and steps exact up to 2^53.  Unpacking checks only the
shape; the meaning of the numbers is checked by :mod:`hrudder_core.online`.
"""

from __future__ import annotations

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from hrudder_core.online import InvalidInput

RETURN_LEN = 3
INDEXED_LEN = 5


def _array(values, dims: tuple[tuple[str, int], ...] = ()) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.data = np.asarray(values, dtype=np.float64)
    for label, size in dims:
        msg.layout.dim.append(MultiArrayDimension(label=label, size=size, stride=size))
    return msg


def state_action(episode_id: int, step: int, features) -> Float64MultiArray:
    features = np.asarray(features, dtype=np.float64)
    return _array(np.concatenate([[episode_id, step], features]), (("meta", 2), ("features", features.size)))


def unpack_state_action(msg: Float64MultiArray) -> tuple[float, float, np.ndarray]:
    data = np.asarray(msg.data, dtype=np.float64)
    if data.size < 3:
        raise InvalidInput("wrong_length", f"state_action with {data.size} numbers; needs [episode_id, step, f_1 … f_K]")
    return data[0], data[1], data[2:]


def episode_return(episode_id: int, ret: float, length: int) -> Float64MultiArray:
    return _array([episode_id, ret, length])


def unpack_episode_return(msg: Float64MultiArray) -> tuple[float, float, float]:
    data = np.asarray(msg.data, dtype=np.float64)
    if data.size != RETURN_LEN:
        raise InvalidInput("wrong_length", f"episode_return with {data.size} numbers; needs [episode_id, return, length]")
    return data[0], data[1], data[2]


def indexed(episode_id: int, step: int, reward: float, g_hat: float, g_hat_alt: float) -> Float64MultiArray:
    return _array([episode_id, step, reward, g_hat, g_hat_alt])


def unpack_indexed(msg: Float64MultiArray) -> np.ndarray:
    data = np.asarray(msg.data, dtype=np.float64)
    if data.size != INDEXED_LEN:
        raise InvalidInput("wrong_length", f"indexed reward with {data.size} numbers, expected {INDEXED_LEN}")
    return data


def true_state(episode_id: int, step: int, pos: int, keys: int, opened: bool) -> Float64MultiArray:
    return _array([episode_id, step, pos, keys, float(opened)])
