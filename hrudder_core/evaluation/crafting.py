"""The paper's ObtainDiamond experiment (its Fig. 3) made quantitative, on the
crafting chain (:mod:`hrudder_core.envs.crafting`).

The paper trains Hopfield-RUDDER with reset-max history and an MLP mapping
(``hopfield:reset-max:mlp``, ``m_state = m_stored``) on the inventories and
actions of 10 successful and 10 failed demonstrations, return 1 for a diamond,
and shows that the redistributed reward lands where items are first acquired
(the auxiliary rewards it never saw), negative where ingredients are used up.
Per seed of the demonstration set this module

* draws a balanced training set from the stream ``derive_seed("crafting-train", env, demonstrator, seed)``
  (a larger set from the same stream holds the smaller one: the balanced
  sampler keeps the first successes and failures in the order drawn) and a
  balanced held-out set from ``derive_seed("crafting-heldout", ...)``;
* fits each method (all seeds of a method train as one batched ensemble);
  a Hopfield model's memory is the node's merged store of the training
  episodes' own steps (:func:`hrudder_core.online.retrain.new_store`; training
  itself sees the records padded with the absorbing state to ``max_steps``);
* redistributes ``r_t = ĝ_t − ĝ_{t−1}`` over the held-out episodes' steps,
  ``ĝ_{−1}`` = the training set's mean return, as the node does;
* measures, over the held-out successes (pooled steps), with ``W`` the steps
  within ``±window`` of a step that first acquires an item of the chain
(MineRL's auxiliary rewards):

      reward share   = Σ_{t∈W} max(r_t, 0) / Σ_t max(r_t, 0)      step share = |W| / Σ_e L_e
      consume mean   = mean r_t over steps whose o_t holds fewer of some item than o_{t−1}

  and, as a check that the return is predicted at all, the mean final
  prediction ``ĝ_{L−1}`` of held-out successes and failures.

``python -m hrudder_core.evaluate crafting`` runs it and writes
``results/crafting.md`` and ``.csv``.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hrudder_core.envs.crafting import CraftingConfig
from hrudder_core.envs.crafting_demos import Demonstrations, DemonstratorConfig, sample_balanced_demonstrations
from hrudder_core.files import atomic_write
from hrudder_core.models import Redistributor, build_redistributor, family_of, parse_method
from hrudder_core.models.training import train_ensemble
from hrudder_core.online import checkpoint
from hrudder_core.online.retrain import new_store
from hrudder_core.online.store import StoredEpisode
from hrudder_core.seeding import derive_seed


@dataclass(frozen=True)
class Arm:
    """One column of the table: a method, its training-set size and hyper-parameter overrides."""

    method: str
    train_size: int
    model: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.method} n={self.train_size}"


#: The paper's model on 10 + 10 demonstrations, LSTM-RUDDER on the same 20 and on 10x more (a superset).
#: ``hopfield:reset-max:mlp`` keeps the registry's defaults (beta 0.3, 200 updates) with the gate bias 10 that
#: reset-max:linear uses (an untrained gate keeps the running max); LSTM-RUDDER starts its input gate at
#: b_i ~ N(-5, 1) instead of N(-1, 1), since its accumulating cell otherwise starts at |ĝ| ~ 50 over 250 steps
#: and does not recover in 3000 updates.  Chosen on the validation seeds (``--first-seed 1000``), see the README.
#: LSTM-RUDDER trains 1000 updates, a third of the registry's 3000: what 2 shared cores allowed for 10 seeds
#: of 250-step episodes (its loss is still falling there; the README says so beside the table).
ARMS = (
    Arm("hopfield:reset-max:mlp", 20, {"gate_bias": 10.0}),
    Arm("lstm-rudder:none@1e-3", 20, {"input_gate_bias": -5.0}, {"updates": 1000}),
    Arm("lstm-rudder:none@1e-3", 200, {"input_gate_bias": -5.0}, {"updates": 1000}),
)


@dataclass(frozen=True)
class Protocol:
    """What one measurement run fixes besides the arms.

    Attributes:
        env, demonstrator: the task and the demonstrations.
        heldout: balanced held-out demonstrations per seed (half of them successes).
        window: steps either side of a first acquisition that count as near it.
    """

    env: CraftingConfig = CraftingConfig()
    demonstrator: DemonstratorConfig = DemonstratorConfig()
    heldout: int = 100
    window: int = 1

    def __post_init__(self) -> None:
        if self.heldout < 2 or self.heldout % 2:
            raise ValueError(f"heldout={self.heldout!r} must be an even number >= 2")
        if self.window < 0:
            raise ValueError(f"window={self.window!r} must be >= 0")

    def key(self) -> tuple:
        return self.env.to_dict(), self.demonstrator.to_dict()


def training_set(protocol: Protocol, n: int, seed: int) -> Demonstrations:
    """The balanced training set of ``n`` demonstrations of ``seed`` (a prefix stream: a larger ``n`` holds it)."""
    rng = np.random.default_rng(derive_seed("crafting-train", *protocol.key(), seed))
    return sample_balanced_demonstrations(protocol.env, protocol.demonstrator, n, rng)


def heldout_set(protocol: Protocol, seed: int) -> Demonstrations:
    """The balanced held-out demonstrations of ``seed``, from a stream no training set draws from."""
    rng = np.random.default_rng(derive_seed("crafting-heldout", *protocol.key(), seed))
    return sample_balanced_demonstrations(protocol.env, protocol.demonstrator, protocol.heldout, rng)


def _stored(demos: Demonstrations, n_actions: int) -> list[StoredEpisode]:
    u = demos.patterns(n_actions)
    return [StoredEpisode(i, i, u[i, : demos.lengths[i]], float(demos.returns[i])) for i in range(len(demos))]


def fit(arm: Arm, env: CraftingConfig, train_sets: list[Demonstrations], seeds: list[int]) -> list[Redistributor]:
    """One model of ``arm`` per training set, initialised and trained from its seed, as one batched ensemble;
    a Hopfield model's memory is the merged store of its training episodes' own steps."""
    method = parse_method(arm.method)
    models, data, generators = [], [], []
    for demos, seed in zip(train_sets, seeds):
        gen = torch.Generator().manual_seed(derive_seed("crafting-model", arm.label, seed))
        models.append(build_redistributor(method, env.pattern_dim, gen, arm.model, arm.train))
        data.append((torch.from_numpy(demos.patterns(env.n_actions)), torch.from_numpy(demos.returns)))
        generators.append(gen)
    losses = train_ensemble([r.model for r in models], data, models[0].train_config, generators,
                            family_of(method).objective)  # fmt: skip
    for red, loss, demos in zip(models, losses, train_sets):
        red.losses = loss
        red.model.eval()
        if red.uses_memory:
            red.memory = new_store(red, _stored(demos, env.n_actions)).memory()
    return models


def to_checkpoint(red: Redistributor, demos: Demonstrations, env: CraftingConfig) -> checkpoint.Checkpoint:
    """A model fitted by :func:`fit` with its training episodes' own steps as memory, for the node
    (``checkpoint:=``; its ``action_slice`` is ``[n_features, pattern_dim]``, ``n_actions`` the env's)."""
    return checkpoint.Checkpoint(
        method=str(red.method), pattern_dim=env.pattern_dim, model_config=red.model.cfg.to_dict(),
        train_config=red.train_config.to_dict(), model_state=red.model.state_dict(),
        episodes=_stored(demos, env.n_actions), model_version=1, online={"crafting": env.to_dict()},
    )  # fmt: skip


def redistribute(red: Redistributor, demos: Demonstrations, n_actions: int, prior: float) -> tuple[np.ndarray, np.ndarray]:
    """``ĝ_t`` and ``r_t = ĝ_t − ĝ_{t−1}`` (``ĝ_{−1} = prior``) of every step; NaN on the padding.

    Shape:
        out: ``(E, T)`` float64 each.
    """
    u = torch.from_numpy(demos.patterns(n_actions))
    valid = torch.from_numpy(demos.valid)
    with torch.no_grad():
        g, _ = red.predict_patterns(u, u, valid)
    g = np.where(demos.valid, g.numpy().astype(np.float64), np.nan)
    previous = np.concatenate([np.full((len(demos), 1), prior), g[:, :-1]], axis=1)
    return g, g - previous


def near_events(demos: Demonstrations, window: int) -> np.ndarray:
    """``(E, T)`` bool: the episode's steps within ``±window`` of a step that first acquires an item of the chain."""
    event = demos.chain_events
    t = event.shape[1]
    near = np.zeros_like(event)
    for shift in range(-window, window + 1):
        lo, hi = max(0, shift), min(t, t + shift)
        near[:, lo:hi] |= event[:, lo - shift : hi - shift]
    return near & demos.valid


def consuming(demos: Demonstrations) -> np.ndarray:
    """``(E, T)`` bool: steps whose inventory ``o_t`` holds fewer of some item than ``o_{t−1}``."""
    inv = demos.inventory
    fewer = np.zeros(demos.actions.shape, bool)
    fewer[:, 1:] = (inv[:, 1:] < inv[:, :-1]).any(axis=-1)
    return fewer & demos.valid


def measure(g: np.ndarray, r: np.ndarray, demos: Demonstrations, window: int) -> dict[str, float]:
    """The measurements of the module docstring for one model on one held-out set."""
    won = demos.returns > 0.5
    near = near_events(demos, window)[won]
    rs, valid = r[won], demos.valid[won]
    positive = np.where(valid, np.maximum(rs, 0.0), 0.0)
    used = consuming(demos[np.flatnonzero(won)])
    last = g[np.arange(len(demos)), demos.lengths - 1]
    return {
        "reward_share": float(positive[near].sum() / positive.sum()) if positive.sum() > 0 else float("nan"),
        "step_share": float(near.sum() / valid.sum()),
        "consume_mean": float(rs[used].mean()),
        "step_mean": float(rs[valid].mean()),
        "near_mean": float(rs[near].mean()),
        "g_last_success": float(last[won].mean()),
        "g_last_failure": float(last[~won].mean()) if (~won).any() else float("nan"),
    }


def measure_seeds(protocol: Protocol, arms: tuple[Arm, ...], seeds: list[int], log=print) -> list[dict[str, Any]]:
    """One row per (arm, seed): the arm, the seed, its training time and :func:`measure` on the seed's held-out set."""
    held = {seed: heldout_set(protocol, seed) for seed in seeds}
    rows = []
    for arm in arms:
        started = time.perf_counter()
        train = [training_set(protocol, arm.train_size, seed) for seed in seeds]
        models = fit(arm, protocol.env, train, seeds)
        seconds = (time.perf_counter() - started) / len(seeds)
        for seed, model, demos in zip(seeds, models, train):
            prior = float(demos.returns.mean())
            g, r = redistribute(model, held[seed], protocol.env.n_actions, prior)
            rows.append({"arm": arm.label, "seed": seed, "seconds": seconds,
                         **measure(g, r, held[seed], protocol.window)})  # fmt: skip
        log(f"[crafting] {arm.label}: {len(seeds)} seeds in {seconds * len(seeds):.0f} s")
    return rows


#: The measured columns, in table order, with their headings.
COLUMNS = {
    "reward_share": "positive reward near events",
    "step_share": "steps near events",
    "consume_mean": "mean r at consuming steps",
    "near_mean": "mean r near events",
    "step_mean": "mean r per step",
    "g_last_success": "final ĝ, successes",
    "g_last_failure": "final ĝ, failures",
}


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and standard deviation over seeds of every column, one row per arm (in first-seen order)."""
    out = []
    for arm in dict.fromkeys(r["arm"] for r in rows):
        mine = [r for r in rows if r["arm"] == arm]
        row: dict[str, Any] = {"arm": arm, "seeds": len(mine)}
        for name in COLUMNS:
            values = np.array([r[name] for r in mine], dtype=float)
            values = values[np.isfinite(values)]  # an untrained smoke run may have no positive reward
            row[name], row[f"{name}_std"] = (float(values.mean()), float(values.std())) if values.size else (np.nan,) * 2
        out.append(row)
    return out


def render_markdown(summary: list[dict[str, Any]], protocol: Protocol, command: str, load: str) -> str:
    """The table of ``results/crafting.md``: mean ± std over seeds per arm, with the protocol it ran."""
    head = "| method | seeds | " + " | ".join(COLUMNS.values()) + " |"
    lines = [
        "# The paper's Fig. 3 made quantitative: the crafting chain of ObtainDiamond",
        "",
        f"Command: `{command}`; load average {load}.",
        "",
        f"Environment `{protocol.env.to_json()}`; demonstrator `{protocol.demonstrator.to_dict()}`; "
        f"{protocol.heldout} held-out demonstrations per seed (half successes); events = first acquisitions of the "
        f"chain's items; near = within ±{protocol.window} step(s). Mean ± std over seeds of the demonstration set.",
        "",
        head,
        "|" + "---|" * (len(COLUMNS) + 2),
    ]
    for row in summary:
        cells = [f"{row[n]:.3f} ± {row[f'{n}_std']:.3f}" for n in COLUMNS]
        lines.append(f"| {row['arm']} | {row['seeds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(rows: list[dict[str, Any]], protocol: Protocol, out_dir: str | Path, command: str, load: str) -> Path:
    """``crafting.csv`` (one row per arm and seed) and ``crafting.md`` (the summary) in ``out_dir``; the .md path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def write_csv(tmp: str) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(out / "crafting.csv", write_csv)
    text = render_markdown(summarise(rows), protocol, command, load)
    atomic_write(out / "crafting.md", lambda tmp: Path(tmp).write_text(text))
    return out / "crafting.md"
