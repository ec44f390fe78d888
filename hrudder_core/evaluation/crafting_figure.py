"""The paper's Fig. 3 on the crafting chain: one held-out successful
demonstration's redistributed reward per step, the first acquisitions of the
chain's items marked (the auxiliary rewards the model never saw), and the
inventory below (``python -m hrudder_core.plot crafting``).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from hrudder_core.envs.crafting import CHAIN, INDEX, ITEMS
from hrudder_core.envs.crafting_demos import Demonstrations
from hrudder_core.evaluation.crafting import (
    Arm,
    Protocol,
    consuming,
    fit,
    heldout_set,
    measure,
    redistribute,
    training_set,
)


def crafting_figure(demos: Demonstrations, episode: int, g: np.ndarray, r: np.ndarray, title: str) -> Figure:
    """Top: ``r_t`` (green > 0, red < 0) and ``ĝ_t`` of ``demos[episode]``, red lines at the steps that first
    acquire an item of the chain (named), dots at ingredient-consuming steps; bottom: the item counts per step
    (shade ``log(1 + count)``, the count written where it changes).

    Shape:
        g, r: ``(E, T)``, NaN past each episode's length.
    """
    length = int(demos.lengths[episode])
    steps = np.arange(length)
    rewards, prediction = r[episode, :length], g[episode, :length]
    inventory = demos.inventory[episode, :length].astype(float)
    held = [i for i in range(len(ITEMS)) if inventory[:, i].any()]
    fig = Figure(figsize=(12, 7.5))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.3, 1]})
    top.bar(steps, rewards, color=np.where(rewards >= 0, "tab:green", "tab:red"), width=0.9, label="$r_t$")
    twin = top.twinx()
    twin.plot(steps, prediction, color="tab:blue", lw=1.2, label=r"$\hat g_t$")
    twin.set_ylim(-0.05, 1.05)
    twin.set_ylabel(r"$\hat g_t$", color="tab:blue")
    used = np.flatnonzero(consuming(demos[[episode]])[0, :length])
    top.plot(used, rewards[used], "o", ms=3, color="black", label="ingredients used up")
    ymax = np.nanmax(np.abs(rewards)) or 1.0
    for t in np.flatnonzero(demos.chain_events[episode, :length]):
        names = [i for i in CHAIN if demos.acquired[episode, t, INDEX[i]]]
        for ax in (top, bottom):
            ax.axvline(t, color="red", lw=0.8, alpha=0.6)
        top.text(t, 1.02 * ymax, ", ".join(n.replace("_", " ") for n in names), rotation=60, fontsize=7,
                 ha="left", va="bottom", color="darkred")  # fmt: skip
    top.set_ylim(-1.1 * ymax, 1.6 * ymax)
    top.set_ylabel("redistributed reward $r_t$")
    top.legend(loc="upper left", fontsize=8)
    bottom.imshow(np.log1p(inventory[:, held].T), aspect="auto", cmap="Greens", interpolation="nearest",
                          extent=(-0.5, length - 0.5, len(held) - 0.5, -0.5))  # fmt: skip
    for row, i in enumerate(held):
        changes = np.flatnonzero(np.diff(inventory[:, i], prepend=0))
        for t in changes:
            bottom.text(t, row, f"{int(inventory[t, i])}", fontsize=6, va="center", ha="left")
    bottom.set_yticks(range(len(held)), [ITEMS[i].replace("_", " ") for i in held], fontsize=8)
    bottom.set_xlabel("step $t$ (inventory before the step's action)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def figure_of_seed(protocol: Protocol, arm: Arm, seed: int, success: int) -> Figure:
    """Train ``arm`` on the training set of ``seed`` and draw its held-out success number ``success``.

    Example:
        >>> from hrudder_core.envs.crafting import CraftingConfig
        >>> p = Protocol(env=CraftingConfig(), heldout=4)
        >>> fig = figure_of_seed(p, Arm("hopfield:max:none", 4), seed=0, success=1)
        >>> len(fig.axes)  # reward (and its twin for the prediction), inventory
        3
    """
    won = np.flatnonzero(heldout_set(protocol, seed).returns > 0.5)
    if not 0 <= success < won.size:
        raise ValueError(f"success={success!r}: the held-out set of seed {seed} has {won.size} successes")
    train = training_set(protocol, arm.train_size, seed)
    model = fit(arm, protocol.env, [train], [seed])[0]
    held = heldout_set(protocol, seed)
    g, r = redistribute(model, held, protocol.env.n_actions, float(train.returns.mean()))
    episode = int(won[success])
    share = measure(g[[episode]], r[[episode]], held[[episode]], protocol.window)["reward_share"]
    title = (f"{arm.label} (seed {seed}), held-out success {success}: {100 * share:.0f} % of the positive reward "
             f"within ±{protocol.window} step of a first acquisition")  # fmt: skip
    return crafting_figure(held, episode, g, r, title)
