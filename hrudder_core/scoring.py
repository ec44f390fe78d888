"""The optimal Q-function q*, step labels and ``rr_score`` (evaluation spec §3-4).

q* is the optimal action-value of the stationary, infinite-horizon MDP over
``x = (pos, keys, opened)`` with reward 1 on the step at which the chest
opens and discount ``gamma``; opened states are absorbing with value 0.
"""

from __future__ import annotations

import numpy as np

from hrudder_core.envs.keychest import LEFT, N_ACTIONS, RIGHT, KeyChestConfig, transition

#: Label of a step whose two actions have equal q* (the chest is open).
IRRELEVANT = -1
#: ``|q*(x, left) - q*(x, right)|`` at or below this makes a step irrelevant.
Q_TIE = 1e-9
#: ``|d_t|`` at or below this scores 0 (spec §4).
SCORE_TIE = 1e-6


def q_star(cfg: KeyChestConfig, tol: float = 1e-13, max_iter: int = 100_000) -> np.ndarray:
    """q* by value iteration to convergence (``max |q_{i+1} − q_i| < tol``)::

        q*(x, a) = Σ_{x'} p(x' | x, a) · (1 if x' opens the chest else γ · max_{a'} q*(x', a'))

    with ``p`` the key-loss outcome (``p_loss`` or ``1 − p_loss``) and
    ``q*(x, ·) = 0`` on opened states.

    Shape:
        Output: ``(n_positions, n_keys + 1, 2, 2)`` float64, indexed
        ``[pos, keys, opened, action]``.

    Example:
        >>> q = q_star(KeyChestConfig())
        >>> q.shape
        (9, 2, 2, 2)
        >>> bool(q[4, 0, 0, LEFT] > q[4, 0, 0, RIGHT])  # no key yet: go and fetch it
        True
    """
    pos, keys = np.meshgrid(np.arange(cfg.n_positions), np.arange(cfg.n_keys + 1), indexing="ij")
    pos = pos.astype(np.int16)[..., None].repeat(N_ACTIONS, -1)
    keys = keys.astype(np.int16)[..., None].repeat(N_ACTIONS, -1)
    acts = np.broadcast_to(np.arange(N_ACTIONS), pos.shape)
    closed = np.zeros(pos.shape, dtype=bool)
    # The only randomness is the key loss: enumerate both outcomes with their
    # probabilities (a draw of 0 always loses when p_loss > 0, 1 never does).
    outcomes = [(cfg.p_loss, transition(cfg, pos, keys, closed, acts, np.zeros(pos.shape)))]
    outcomes.append((1.0 - cfg.p_loss, transition(cfg, pos, keys, closed, acts, np.ones(pos.shape))))
    q = np.zeros((cfg.n_positions, cfg.n_keys + 1, N_ACTIONS))
    for _ in range(max_iter):
        v = q.max(axis=-1)
        new_q = np.zeros_like(q)
        for prob, (p2, k2, o2) in outcomes:
            if prob == 0.0:
                continue
            # Opening yields reward 1 and an absorbing state of value 0.
            new_q += prob * np.where(o2, 1.0, cfg.gamma * v[p2, k2])
        if np.max(np.abs(new_q - q)) < tol:
            q = new_q
            break
        q = new_q
    else:
        raise RuntimeError(f"value iteration did not converge in {max_iter} iterations")
    full = np.zeros((cfg.n_positions, cfg.n_keys + 1, 2, N_ACTIONS))
    full[:, :, 0] = q
    return full


def step_labels(cfg: KeyChestConfig, pos: np.ndarray, keys: np.ndarray, opened: np.ndarray) -> np.ndarray:
    """The correct action of every step, from the true hidden state ``x_t = (pos, keys, opened)``::

        label_t = argmax_a q*(x_t, a),   IRRELEVANT where |q*(x_t, left) − q*(x_t, right)| <= 1e-9

    Shape:
        Inputs: ``pos``, ``keys``, ``opened``: any equal shape ``(*batch)``
        (``(E, T)`` for episodes).
        Output: ``(*batch)`` int8 in {0 (left), 1 (right), :data:`IRRELEVANT`}.

    Example:
        >>> cfg = KeyChestConfig()
        >>> step_labels(cfg, np.array([4, 4, 4]), np.array([0, 1, 1]), np.array([False, False, True]))
        array([ 0,  1, -1], dtype=int8)
    """
    q = q_star(cfg)[pos, keys, opened.astype(np.intp)]
    gap = q[..., RIGHT] - q[..., LEFT]
    labels = np.where(gap > 0, RIGHT, LEFT).astype(np.int8)
    labels[np.abs(gap) <= Q_TIE] = IRRELEVANT
    return labels


def step_scores(g_hat: np.ndarray, g_hat_alt: np.ndarray, actions: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The step scores of spec §4::

        d_t = ĝ_t(correct) − ĝ_t(incorrect),   scr_t = +1 if d_t > 1e-6, −1 if d_t < −1e-6, else 0

    where ``ĝ_t(a_t) = g_hat`` and ``ĝ_t(ā_t) = g_hat_alt``; ``scr_t = 0`` on
    irrelevant steps and where a prediction is NaN.  Differences are taken in
    float64 of the given values, so a score recomputed from an export matches
    exactly.

    Shape:
        Inputs: ``g_hat``, ``g_hat_alt``, ``actions``, ``labels``: ``(E, T)``.
        Output: ``(E, T)`` int8 in {−1, 0, +1}.
    """
    g = np.asarray(g_hat, dtype=np.float64)
    g_alt = np.asarray(g_hat_alt, dtype=np.float64)
    taken_is_correct = np.asarray(actions) == labels
    d = np.where(taken_is_correct, g - g_alt, g_alt - g)
    scr = np.where(d > SCORE_TIE, 1, np.where(d < -SCORE_TIE, -1, 0)).astype(np.int8)
    scr[labels == IRRELEVANT] = 0
    # A NaN prediction is no evidence either way: both comparisons are False.
    return scr


def rr_score(g_hat: np.ndarray, g_hat_alt: np.ndarray, actions: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """The per-episode score of a return decomposition (spec §4)::

        rr_score = 0.5 + (1 / 2T) · Σ_t scr_t        (in [0, 1]; 0.5 is chance)

    with ``scr_t`` of :func:`step_scores`: +1 where the prediction prefers the
    correct action at step ``t``, −1 where it prefers the other.

    Shape:
        Inputs: ``g_hat`` ``ĝ_t(a_t)``, ``g_hat_alt`` ``ĝ_t(ā_t)``, ``actions``
        ``a_t`` and ``labels`` (:func:`step_labels`): ``(E, T)``.
        Output: ``(E,)`` float64.

    Example:
        >>> labels = np.array([[RIGHT, LEFT, IRRELEVANT, RIGHT]])
        >>> actions = np.array([[RIGHT, RIGHT, LEFT, LEFT]])
        >>> g_hat = np.array([[0.9, 0.2, 0.5, 0.1]])
        >>> g_hat_alt = np.array([[0.1, 0.8, 0.5, 0.0]])  # the last step prefers the wrong action
        >>> step_scores(g_hat, g_hat_alt, actions, labels)
        array([[ 1,  1,  0, -1]], dtype=int8)
        >>> rr_score(g_hat, g_hat_alt, actions, labels)
        array([0.625])
        >>> ceiling(labels)  # a perfect predictor: +1 on each of the 3 relevant steps
        array([0.875])
    """
    scr = step_scores(g_hat, g_hat_alt, actions, labels)
    return 0.5 + scr.sum(axis=1) / (2.0 * scr.shape[1])


def ceiling(labels: np.ndarray) -> np.ndarray:
    """Per-episode score of a perfect predictor::

        ceiling = 0.5 + 0.5 · (relevant steps / T)

    Shape:
        Input: ``labels`` ``(E, T)``.  Output: ``(E,)`` float64.
    """
    return 0.5 + 0.5 * (labels != IRRELEVANT).mean(axis=1)
