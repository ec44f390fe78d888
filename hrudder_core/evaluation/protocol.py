"""One scored evaluation run of the paper's protocol (evaluation spec §5-6).

A run is ``(environment, method, train size n, fold)``: a balanced training
set and a model initialisation, both drawn from seeds derived from
``(environment, n, fold)``, and a balanced test set drawn from a separate
stream derived from the environment alone.  Hyper-parameter search uses the
``validation`` stream instead, which shares no seed with ``test``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from hrudder_core.datasets import Episodes, sample_balanced
from hrudder_core.envs.keychest import KeyChestConfig
from hrudder_core.models import Method, Redistributor, fit_ensemble, make_redistributor
from hrudder_core.scoring import IRRELEVANT, ceiling, rr_score, step_labels
from hrudder_core.seeding import derive_seed

TRAIN_SIZES = (8, 16, 32, 64, 128, 256, 512)
N_FOLDS = 10
TEST_EPISODES = 1000
STREAMS = ("test", "validation")


def check_train_size(n: int) -> int:
    """``n`` as an int if it is an even integer ``>= 2`` (a balanced set), else ``ValueError``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2 or n % 2:
        raise ValueError(f"train size must be an even integer >= 2 (a balanced set), got {n!r}")
    return int(n)


def _check_stream(stream: str) -> None:
    if stream not in STREAMS:
        raise ValueError(f"unknown stream {stream!r}; known: {STREAMS}")


def run_seed(env: KeyChestConfig, n: int, fold: int, stream: str = "test") -> int:
    """The seed of training set and initialisation of one run::

        seed = derive_seed("run", env, n, fold[, stream])

    The ``test`` stream keeps the plain ``(environment, n, fold)`` key.

    Example:
        >>> from hrudder_core.envs.keychest import make_config
        >>> env = make_config("pomdp-k1-p0-r0")
        >>> run_seed(env, 8, 0) == run_seed(env, 8, 0) != run_seed(env, 8, 0, "validation")
        True
    """
    _check_stream(stream)
    key = (env.to_dict(), n, fold) if stream == "test" else (env.to_dict(), n, fold, stream)
    return derive_seed("run", *key)


def heldout_seed(env: KeyChestConfig, stream: str = "test") -> int:
    """The seed of the held-out set (the test set, or the validation set): ``derive_seed(stream, env)``."""
    _check_stream(stream)
    return derive_seed(stream, env.to_dict())


@lru_cache(maxsize=8)
def _heldout(env_json: str, stream: str, n_episodes: int) -> Episodes:
    env = KeyChestConfig.from_dict(json.loads(env_json))
    return sample_balanced(env, n_episodes, np.random.default_rng(heldout_seed(env, stream)))


def heldout_set(env: KeyChestConfig, n_episodes: int = TEST_EPISODES, stream: str = "test") -> Episodes:
    """The balanced held-out set of ``n_episodes`` episodes (cached per process),
    drawn from :func:`heldout_seed` alone: every method and run of one
    environment is scored on the same episodes.

    Shape:
        Output: :class:`Episodes` with ``obs`` ``(n_episodes, T, n_features)``.
    """
    check_train_size(n_episodes)
    return _heldout(env.to_json(), stream, n_episodes)


@dataclass
class RunResult:
    """Everything a run produced; :meth:`export` writes the spec §6 file.

    Shape:
        ``g_hat``, ``g_hat_alt``: ``(E, T)`` predictions ``ĝ_t(a_t)``, ``ĝ_t(ā_t)``
        on the ``E`` episodes of ``test``; ``scores``, ``ceilings``: ``(E,)``.
    """

    test: Episodes
    g_hat: np.ndarray
    g_hat_alt: np.ndarray
    scores: np.ndarray  # (E,) per-episode rr_score in [0, 1]
    ceilings: np.ndarray  # (E,) perfect-predictor scores
    config: dict[str, Any]
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @classmethod
    def scored(cls, test: Episodes, g_hat, g_hat_alt, labels: np.ndarray, config: dict, **extra) -> "RunResult":
        """The result of predictions ``g_hat``, ``g_hat_alt`` scored against
        ``labels`` (the q* step labels of ``test``'s true states) with
        :func:`hrudder_core.scoring.rr_score` and :func:`hrudder_core.scoring.ceiling`.

        Shape:
            Inputs: ``g_hat``, ``g_hat_alt``, ``labels``: ``(E, T)``, ``E = len(test)``.
        """
        return cls(test=test, g_hat=g_hat, g_hat_alt=g_hat_alt, scores=rr_score(g_hat, g_hat_alt, test.actions, labels),
                   ceilings=ceiling(labels), config=config, **extra)

    @property
    def score(self) -> float:
        """Mean rr_score in percent."""
        return float(self.scores.mean() * 100.0)

    @property
    def ceiling(self) -> float:
        """Mean perfect-predictor score in percent."""
        return float(self.ceilings.mean() * 100.0)

    def export(self, path) -> None:
        """The spec §6 ``.npz``: the test episodes, ``g_hat``, ``g_hat_alt``, ``rr_score`` and the run's config."""
        t = self.test
        np.savez_compressed(
            path,
            obs=t.obs.astype(np.float32),
            actions=t.actions.astype(np.int8),
            pos=t.pos.astype(np.int16),
            keys=t.keys.astype(np.int16),
            opened=t.opened.astype(bool),
            returns=t.returns.astype(np.float32),
            g_hat=self.g_hat.astype(np.float32),
            g_hat_alt=self.g_hat_alt.astype(np.float32),
            rr_score=self.scores.astype(np.float32),
            config=np.array(json.dumps(self.config, sort_keys=True)),
        )


def prepare(
    env: KeyChestConfig,
    method: Method | str,
    n: int,
    fold: int,
    stream: str = "test",
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> tuple[Redistributor, Episodes, torch.Generator, int]:
    """The untrained model, training set, generator (initialisation, then
    minibatch draws) and seed of run ``(n, fold)``: the seed of
    :func:`run_seed` spawns two streams, the balanced training set's and the
    model's.

    Shape:
        Output: the training set has ``obs`` ``(n, T, n_features)``.
    """
    n = check_train_size(n)
    if isinstance(fold, bool) or not isinstance(fold, (int, np.integer)) or fold < 0:
        raise ValueError(f"fold must be an integer >= 0, got {fold!r}")
    seed = run_seed(env, n, int(fold), stream)
    data_seq, init_seq = np.random.SeedSequence(seed).spawn(2)
    train = sample_balanced(env, n, np.random.default_rng(data_seq))
    generator = torch.Generator().manual_seed(int(init_seq.generate_state(1, np.uint64)[0] >> 1))
    model = make_redistributor(method, env.n_features, generator, model_overrides, train_overrides)
    return model, train, generator, seed


def prepare_many(
    env: KeyChestConfig,
    method: Method | str,
    runs: list[tuple[int, int]],
    stream: str = "test",
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
) -> tuple[list[Redistributor], list[Episodes], list[torch.Generator], list[int]]:
    """:func:`prepare` for each run ``(n, fold)``, as four parallel lists
    (models, training sets, generators, seeds) ready for ``fit_ensemble``."""
    prepared = [prepare(env, method, n, fold, stream, model_overrides, train_overrides) for n, fold in runs]
    models, train_sets, generators, seeds = (list(column) for column in zip(*prepared))
    return models, train_sets, generators, seeds


def run(
    env: KeyChestConfig,
    method: Method | str,
    n: int,
    fold: int,
    test_episodes: int = TEST_EPISODES,
    stream: str = "test",
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    version: str | None = None,
) -> RunResult:
    """Train (or store) one model and score it on the held-out set; every
    step is predicted, so the result can be exported.

    Shape:
        Output: a :class:`RunResult` with ``g_hat``, ``g_hat_alt`` ``(test_episodes, T)``.

    Example:
        >>> from hrudder_core.envs.keychest import make_config
        >>> result = run(make_config("pomdp-k1-p0-r0"), "hopfield:max:none", 8, 0, test_episodes=20)
        >>> result.g_hat.shape, 0 <= result.score <= result.ceiling <= 100
        ((20, 32), True)
    """
    return run_many(
        env, method, [(n, fold)], test_episodes, stream, model_overrides, train_overrides, version, relevant_only=False
    )[0]


def run_many(
    env: KeyChestConfig,
    method: Method | str,
    runs: list[tuple[int, int]],
    test_episodes: int = TEST_EPISODES,
    stream: str = "test",
    model_overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    version: str | None = None,
    relevant_only: bool = True,
) -> list[RunResult]:
    """The runs ``(n, fold)`` of one method on one environment, trained as one
    batched model (:func:`hrudder_core.models.fit_ensemble`) and scored one
    by one.  Each run's data and initialisation come from its own seed.

    With ``relevant_only`` the models look up only the steps that count in
    rr_score (the others stay NaN in ``g_hat``): the sweep's setting.  A
    run's ``seconds`` is its share of the batch's wall time.

    Shape:
        Output: one :class:`RunResult` per run, ``g_hat``, ``g_hat_alt`` ``(test_episodes, T)``.
    """
    started = time.perf_counter()
    method = Method.parse(method) if isinstance(method, str) else method
    if not runs:
        raise ValueError("run_many needs at least one (n, fold)")
    models, train_sets, generators, seeds = prepare_many(env, method, runs, stream, model_overrides, train_overrides)
    fit_ensemble(models, train_sets, generators)
    test = heldout_set(env, test_episodes, stream)
    labels = step_labels(env, test.pos, test.keys, test.opened)
    relevant = labels != IRRELEVANT if relevant_only else None
    seconds = (time.perf_counter() - started) / len(runs)  # training is shared
    results = []
    for model, (n, fold), seed in zip(models, runs, seeds):
        scored = time.perf_counter()
        g, g_alt = model.predict(test.obs, test.actions, relevant)
        config = {
            "env": env.to_dict(),
            "version": version,
            "method": str(method),
            "hyperparameters": model.hyperparameters(),
            "train_size": int(n),
            "fold": int(fold),
            "seed": seed,
            "stream": stream,
            "heldout_seed": heldout_seed(env, stream),
            "test_episodes": test_episodes,
        }
        results.append(
            RunResult.scored(
                test, g, g_alt, labels, config, losses=model.losses, seconds=seconds + time.perf_counter() - scored
            )
        )
    return results
