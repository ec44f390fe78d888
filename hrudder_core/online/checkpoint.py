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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from hrudder_core.files import atomic_write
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


def load(path: str | os.PathLike) -> Checkpoint:
    """Read a file written by :func:`save`; raises ``ValueError`` naming what is wrong."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw_meta = (f.metadata() or {}).get("hrudder")
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise
    except Exception as err:  # safetensors raises its own error types for a damaged file
        raise ValueError(f"{path}: not a readable safetensors file ({err})") from None
    if raw_meta is None:
        raise ValueError(f"{path}: no 'hrudder' metadata; not an hrudder checkpoint")
    meta = json.loads(raw_meta)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    lengths = tensors["memory.lengths"].tolist()
    u = tensors["memory.u"].numpy()
    if sum(lengths) != u.shape[0]:
        raise ValueError(f"{path}: episode lengths sum to {sum(lengths)} but memory.u has {u.shape[0]} rows")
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
        pattern_dim=int(meta["pattern_dim"]),
        model_config=meta["model"],
        train_config=meta["train"],
        model_state={k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")},
        episodes=episodes,
        finished_ids=tensors["finished_ids"].tolist(),
        model_version=int(meta.get("model_version", 0)),
        episodes_seen=int(meta.get("episodes_seen", 0)),
        online=meta.get("online", {}),
    )
