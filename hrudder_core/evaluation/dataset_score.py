"""Score a trained checkpoint on a recorded data set (``python -m
hrudder_core.evaluate score``): the model of ``python -m hrudder_core.train``
(its stored training episodes are the Hopfield memory) predicts ``ĝ_t(a_t)``
and ``ĝ_t(ā_t)`` for every step of the data set's episodes, and rr_score
(evaluation spec §4) compares them with the q* labels of the episodes' true
states.  q* needs the environment: the data set's own ``config["env"]``
(written by ``python -m hrudder_core.bag to-dataset`` from the simulator's
``keychest/config``), or one given explicitly.
"""

from __future__ import annotations

import numpy as np
import torch

from hrudder_core.bags.convert import load_dataset_config
from hrudder_core.datasets import Episodes
from hrudder_core.envs.keychest import KeyChestConfig
from hrudder_core.evaluation.protocol import RunResult
from hrudder_core.models import Redistributor, load_redistributor
from hrudder_core.online import checkpoint
from hrudder_core.scoring import step_labels


def redistributor_from_checkpoint(ckpt: checkpoint.Checkpoint) -> Redistributor:
    """The checkpoint's model, ready to ``predict``: a model with memory (Hopfield)
    remembers the stored episodes (``(E, T, K)`` patterns and their returns)."""
    redistributor = load_redistributor(
        ckpt.method, ckpt.pattern_dim, ckpt.model_config, ckpt.train_config, ckpt.model_state
    )
    if not redistributor.uses_memory:
        return redistributor
    if not ckpt.episodes:
        raise ValueError("the checkpoint stores no episodes for the Hopfield memory: train it with --with-memory")
    lengths = {len(e.u) for e in ckpt.episodes}
    if len(lengths) != 1:
        raise ValueError(f"the checkpoint's stored episodes have several lengths {sorted(lengths)}")
    u = torch.from_numpy(np.stack([e.u for e in ckpt.episodes]).astype(np.float32))
    returns = torch.tensor([e.ret for e in ckpt.episodes], dtype=torch.float32)
    redistributor.remember(u, returns)  # what fit() keeps: the memory of the training episodes
    return redistributor


def dataset_env(dataset_path, env: KeyChestConfig | None) -> KeyChestConfig:
    """``env`` if given, else the data set's recorded environment."""
    if env is not None:
        return env
    recorded = load_dataset_config(dataset_path).get("env")
    if not recorded:
        raise ValueError(f"{dataset_path} records no environment (no keychest/config in its bag): pass --env")
    return KeyChestConfig.from_dict(recorded)


def score_dataset(model_path, dataset_path, env: KeyChestConfig | None = None, version: str | None = None) -> RunResult:
    """The scored predictions of the checkpoint ``model_path`` on the data set ``dataset_path``."""
    ckpt = checkpoint.load(model_path)
    episodes = Episodes.load(dataset_path)
    if episodes.n_features + 2 != ckpt.pattern_dim:
        raise ValueError(
            f"{dataset_path} has {episodes.n_features} observation features (+2 action features); "
            f"the model {model_path} expects {ckpt.pattern_dim} features"
        )
    cfg = dataset_env(dataset_path, env)
    if cfg.n_features != episodes.n_features or cfg.horizon != episodes.horizon:
        raise ValueError(
            f"environment {cfg.to_json()} has {cfg.n_features} features and horizon {cfg.horizon}; "
            f"the data set has {episodes.n_features} and {episodes.horizon}"
        )
    redistributor = redistributor_from_checkpoint(ckpt)
    g, g_alt = redistributor.predict(episodes.obs, episodes.actions)
    labels = step_labels(cfg, episodes.pos, episodes.keys, episodes.opened)
    config = {
        "env": cfg.to_dict(),
        "version": version or load_dataset_config(dataset_path).get("version"),
        "method": ckpt.method,
        "hyperparameters": {"model": ckpt.model_config, "train": ckpt.train_config},
        "train_size": len(ckpt.episodes),
        "fold": None,
        "seed": ckpt.online.get("seed"),
        "model": str(model_path),
        "dataset": str(dataset_path),
        "test_episodes": len(episodes),
    }
    return RunResult.scored(episodes, g, g_alt, labels, config)
