"""Pareto-front quality indicators for vector returns J in R^M (all objectives maximised). Pure functions.

- `nondominated_mask`: which points no other point Pareto-dominates (>= in every objective, > in one).
- `hypervolume`: the Lebesgue measure of the region dominated by the points and dominating the reference
  point, computed by moocore (the C implementation of Fonseca, Paquete, Lopez-Ibanez; exact for any M).
- `igd`: inverted generational distance, mean over a reference front of the Euclidean distance to the
  nearest approximation point (lower is better).
- `simplex_lattice` / `expected_utility`: the mean over equally spaced weights w (all w = k / H on the
  simplex) of the best linear utility max_p w . J_p, as reported by MORL libraries (morl-baselines).
- `stay_forever_value`: the default reference point (see its docstring for why).
"""

from __future__ import annotations

import itertools

import numpy as np


class ReferencePointError(ValueError):
    """The reference point is not dominated by any point, so the hypervolume says nothing."""


def as_points(points, m: int | None = None) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.size and m is not None and p.size == m:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] < 1:
        raise ValueError(f"points must be a (n, M) array, got shape {p.shape}")
    if m is not None and p.shape[1] != m:
        raise ValueError(f"points must have M = {m} columns, got {p.shape[1]}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points must be finite")
    return p


def dominates(a, b) -> bool:
    """a Pareto-dominates b (maximisation): a >= b everywhere and a > b somewhere."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return bool(np.all(a >= b) and np.any(a > b))


def nondominated_mask(points) -> np.ndarray:
    """(n,) bool: True where no other point dominates the point. Equal points do not dominate each other, so
    duplicates are all kept."""
    p = as_points(points)
    ge = np.all(p[:, None, :] >= p[None, :, :], axis=2)  # ge[j, i]: p_j >= p_i everywhere
    gt = np.any(p[:, None, :] > p[None, :, :], axis=2)
    return ~np.any(ge & gt, axis=0)


def hypervolume(points, reference_point) -> float:
    """Hypervolume (maximisation) of `points` w.r.t. `reference_point`; points that do not strictly dominate
    the reference point in every objective contribute nothing. Raises ReferencePointError if none does."""
    import moocore

    ref = np.asarray(reference_point, dtype=np.float64).reshape(-1)
    p = as_points(points, ref.size)
    if not np.all(np.isfinite(ref)):
        raise ValueError("reference point must be finite")
    inside = np.all(p > ref, axis=1)
    if not inside.any():
        raise ReferencePointError(
            f"reference point {np.round(ref, 6).tolist()} is not below any point in every objective "
            f"(best per objective: {np.round(p.max(axis=0), 6).tolist()}): the hypervolume would be 0")
    return float(moocore.hypervolume(p[inside], ref=ref, maximise=True))


def igd(approximation, reference_front) -> float:
    """Mean over reference_front of min_a ||r - a||_2 (lower is better; 0 iff every reference point is found)."""
    r = as_points(reference_front)
    a = as_points(approximation, r.shape[1])
    d = np.sqrt(((r[:, None, :] - a[None, :, :]) ** 2).sum(axis=2))
    return float(d.min(axis=1).mean())


def simplex_lattice(m: int, divisions: int) -> np.ndarray:
    """All weight vectors w >= 0 with sum 1 whose entries are multiples of 1/divisions: C(divisions+m-1, m-1)
    rows, in lexicographic order of the counts."""
    if m < 1 or divisions < 1:
        raise ValueError(f"need m >= 1 and divisions >= 1, got m = {m}, divisions = {divisions}")
    rows = [c for c in itertools.product(range(divisions + 1), repeat=m) if sum(c) == divisions]
    return np.array(rows, dtype=np.float64) / divisions


def expected_utility(points, weights) -> float:
    """mean_w max_p w . J_p over the rows w of `weights` (linear utility; higher is better)."""
    p = as_points(points)
    w = as_points(weights, p.shape[1])
    return float((w @ p.T).max(axis=1).mean())


def stay_forever_value(env, stay: int | None) -> np.ndarray:
    """J^m of the policy that never moves: (1/N) sum_i r_i^m(s_0, stay) / (1 - gamma^m), from the env; `stay` is
    the env's stay action (agent_node.runtime.envs.stay_action; None: the env has none, a ValueError).

    Why it is the reference point: it is what a team gets by doing nothing, the "zero" of the task (a run
    whose policy collapses to standing still, a known stationary point of the algorithm, then scores 0), and it
    needs no knowledge of the front. Staying keeps s_0 for ever (checked on env.next_state_probs), so the value
    is exact: the reward of staying at s_0 summed as a geometric series. It is not a lower bound on every
    policy: moving onto occupied nodes pays the collision penalty, so a policy can be worse than standing still;
    such points lie outside the reference box and add no hypervolume.
    """
    if stay is None:
        raise ValueError("the environment has no stay action: no stay-forever value")
    s0 = np.asarray(env.initial_states(), dtype=np.int64)[None, :]
    actions = np.full_like(s0, stay)
    probs = np.asarray(env.next_state_probs(s0, actions))[0]  # (N, |S|)
    if not np.allclose(probs[np.arange(s0.shape[1]), s0[0]], 1.0):
        raise ValueError(f"action {stay} does not keep every agent at s_0: no stay-forever value")
    r = np.asarray(env.rewards(s0, actions), dtype=np.float64)[0].mean(axis=0)  # (M,)
    gamma = np.asarray(env.gamma, dtype=np.float64).reshape(-1)
    return r / (1.0 - gamma)
