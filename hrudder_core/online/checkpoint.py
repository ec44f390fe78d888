"""Checkpoints and state files: a model and (optionally) a memory of
episodes as plain tensors in one ``safetensors`` file, metadata as JSON.

Loading such a file cannot run code (no pickle anywhere).  Writing is atomic:
the file is written beside its target, flushed to disk and renamed over it,
so a crash leaves either the old file or the new one, never half of one.

Layout (``N`` stored patterns, ``E`` episodes, ``K`` features per pattern):

| tensor | shape, dtype | meaning |
|---|---|---|
| ``model.<name>`` | as in ``state_dict()`` | the model's parameters and buffers |
| ``memory.u`` | (N, K) float32 | the episodes' state-action patterns, concatenated |
| ``memory.lengths`` | (E,) int64 | steps per episode |
| ``memory.returns`` | (E,) float64 | returns |
| ``memory.seqs``, ``memory.episode_ids`` | (E,) int64 | the memory's running numbers and the arrival ids |
| ``finished_ids`` | (F,) int64 | recently finished episode ids (to tell a replayed return from an unknown one) |

Metadata key ``hrudder`` holds a JSON object: ``format``, ``method``,
``pattern_dim``, ``model`` and ``train`` configurations, ``model_version``,
``episodes_seen`` and the saving program's ``online`` configuration.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from hrudder_core.files import atomic_write
from hrudder_core.online.episodes import MAX_EXACT_INTEGER
from hrudder_core.online.store import StoredEpisode

FORMAT = "hrudder-online-1"


@dataclass
class Checkpoint:
    """What a checkpoint or state file holds."""

    method: str
    pattern_dim: int
    model_config: dict[str, Any]
    train_config: dict[str, Any]
    model_state: dict[str, torch.Tensor]
    episodes: list[StoredEpisode] = field(default_factory=list)
    finished_ids: list[int] = field(default_factory=list)
    model_version: int = 0
    episodes_seen: int = 0
    online: dict[str, Any] = field(default_factory=dict)


def save(path: str | os.PathLike, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` to ``path`` atomically (write, fsync, rename)."""
    path = Path(path)
    eps = ckpt.episodes
    k = ckpt.pattern_dim
    tensors = {f"model.{name}": t.detach().contiguous().clone() for name, t in ckpt.model_state.items()}
    tensors["memory.u"] = torch.from_numpy(
        np.concatenate([e.u for e in eps]) if eps else np.zeros((0, k), np.float32)
    ).contiguous()
    tensors["memory.lengths"] = torch.tensor([len(e) for e in eps], dtype=torch.int64)
    tensors["memory.returns"] = torch.tensor([e.ret for e in eps], dtype=torch.float64)
    tensors["memory.seqs"] = torch.tensor([e.seq for e in eps], dtype=torch.int64)
    tensors["memory.episode_ids"] = torch.tensor([e.episode_id for e in eps], dtype=torch.int64)
    tensors["finished_ids"] = torch.tensor(ckpt.finished_ids, dtype=torch.int64)
    meta = {
        "format": FORMAT,
        "method": ckpt.method,
        "pattern_dim": k,
        "model": ckpt.model_config,
        "train": ckpt.train_config,
        "model_version": ckpt.model_version,
        "episodes_seen": ckpt.episodes_seen,
        "online": ckpt.online,
    }
    atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata={"hrudder": json.dumps(meta, sort_keys=True)}))


#: The tensors beside ``model.<name>`` that every file holds: name -> (dtype, rank).
MEMORY_TENSORS = {
    "memory.u": (torch.float32, 2),
    "memory.lengths": (torch.int64, 1),
    "memory.returns": (torch.float64, 1),
    "memory.seqs": (torch.int64, 1),
    "memory.episode_ids": (torch.int64, 1),
    "finished_ids": (torch.int64, 1),
}
#: Metadata keys: those every file has -> their JSON type, and those it may have.
REQUIRED_META = {"format": str, "method": str, "pattern_dim": int, "model": dict, "train": dict}
OPTIONAL_META = {"model_version": int, "episodes_seen": int, "online": dict}


def load(path: str | os.PathLike) -> Checkpoint:
    """Read a file written by :func:`save`; raises ``ValueError`` naming the file and what is wrong
    (not a regular file, unreadable, metadata, tensor names, shapes, dtypes, non-finite values).

    Only the checks a file can fail on its own are here; whether its model fits its
    configuration is for :func:`hrudder_core.models.load_redistributor` to say.
    """
    path = Path(path)
    try:
        regular = stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError:
        raise
    except OSError as err:
        raise ValueError(f"{path}: cannot be read ({err.strerror})") from None
    if not regular:  # opening a FIFO would block start-up until a writer came
        raise ValueError(f"{path}: not a regular file")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw_meta = (f.metadata() or {}).get("hrudder")
        tensors = load_file(str(path))
    except Exception as err:  # safetensors raises its own error types for a damaged file
        raise ValueError(f"{path}: not a readable safetensors file ({err})") from None
    try:
        meta = _metadata(raw_meta)
        _check_tensors(tensors, meta["pattern_dim"])
        return _checkpoint(meta, tensors)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _metadata(raw: str | None) -> dict[str, Any]:
    """The ``hrudder`` metadata object, its keys and their types checked."""
    if raw is None:
        raise ValueError("no 'hrudder' metadata; not an hrudder checkpoint")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as err:
        raise ValueError(f"metadata is not JSON ({err})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"metadata is a JSON {type(meta).__name__}, not an object")
    if meta.get("format") != FORMAT:
        raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
    kinds = {**REQUIRED_META, **OPTIONAL_META}
    missing = sorted(set(REQUIRED_META) - set(meta))
    unknown = sorted(set(meta) - set(kinds))
    if missing or unknown:
        raise ValueError(f"metadata keys missing {missing}, unknown {unknown}")
    for key, value in meta.items():
        if not isinstance(value, kinds[key]) or isinstance(value, bool):
            raise ValueError(f"metadata {key}={value!r} is not a JSON {kinds[key].__name__}")
    for key in ("pattern_dim", "model_version", "episodes_seen"):
        if meta.get(key, 0) < (1 if key == "pattern_dim" else 0):
            raise ValueError(f"metadata {key}={meta[key]!r} is out of range")
    return meta


def _check_tensors(tensors: dict[str, torch.Tensor], pattern_dim: int) -> None:
    """Names, dtypes, shapes and finiteness of the file's tensors."""
    unknown = sorted(k for k in tensors if k not in MEMORY_TENSORS and not k.startswith("model."))
    missing = sorted(set(MEMORY_TENSORS) - set(tensors))
    if missing or unknown:
        raise ValueError(f"tensors missing {missing}, unknown {unknown}")
    for name, (dtype, rank) in MEMORY_TENSORS.items():
        t = tensors[name]
        if t.dtype != dtype or t.ndim != rank:
            raise ValueError(f"{name} is {t.dtype} of shape {tuple(t.shape)}, expected {dtype} of rank {rank}")
    u, lengths = tensors["memory.u"], tensors["memory.lengths"]
    if u.shape[1] != pattern_dim:
        raise ValueError(f"memory.u has {u.shape[1]} features, metadata pattern_dim={pattern_dim}")
    n = lengths.shape[0]
    for name in ("memory.returns", "memory.seqs", "memory.episode_ids"):
        if tensors[name].shape[0] != n:
            raise ValueError(f"{name} has {tensors[name].shape[0]} entries for {n} episodes")
    if n and int(lengths.min()) < 1:
        raise ValueError(f"memory.lengths holds {int(lengths.min())}; an episode has at least 1 step")
    if int(lengths.sum()) != u.shape[0]:
        raise ValueError(f"episode lengths sum to {int(lengths.sum())} but memory.u has {u.shape[0]} rows")
    for name in ("memory.seqs", "memory.episode_ids", "finished_ids"):
        t = tensors[name]
        if t.numel() and not 0 <= int(t.min()) <= int(t.max()) <= MAX_EXACT_INTEGER:
            raise ValueError(f"{name} holds values outside [0, 2^53]")
    if tensors["memory.seqs"].unique().numel() != n:
        raise ValueError("memory.seqs holds a running number twice")
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} holds non-finite values")


def _checkpoint(meta: dict[str, Any], tensors: dict[str, torch.Tensor]) -> Checkpoint:
    lengths = tensors["memory.lengths"].tolist()
    u = tensors["memory.u"].numpy()
    bounds = np.cumsum([0, *lengths])
    episodes = [
        StoredEpisode(int(seq), int(eid), u[a:b].copy(), float(ret))
        for seq, eid, ret, a, b in zip(
            tensors["memory.seqs"].tolist(),
            tensors["memory.episode_ids"].tolist(),
            tensors["memory.returns"].tolist(),
            bounds[:-1],
            bounds[1:],
        )
    ]
    return Checkpoint(
        method=meta["method"],
        pattern_dim=meta["pattern_dim"],
        model_config=meta["model"],
        train_config=meta["train"],
        model_state={k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")},
        episodes=episodes,
        finished_ids=tensors["finished_ids"].tolist(),
        model_version=meta.get("model_version", 0),
        episodes_seen=meta.get("episodes_seen", 0),
        online=meta.get("online", {}),
    )
