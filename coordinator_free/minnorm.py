"""Min-norm point of the convex hull of M vectors (problem (15)) and the Frank-Wolfe update of Algorithm 2.

Both functions work on the M x M Gram matrix G = A A^T of the stacked (flattened) gradients A (M, d):
||sum_m lambda_m a_m||^2 = lambda^T G lambda.

`min_norm_weights` is exact for small M (it enumerates the 2^M - 1 supports), `frank_wolfe_weights` is
the centralized equivalent of Algorithm 2 (the consensus of Lines 5-9 computes y = G lambda exactly),
whose sub-optimality is bounded by Proposition 1(iii): J(fw) - J* <= 4 L / (K + 1), L = 2 sigma_max(A)^2.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

_MAX_EXACT_M = 16  # 65535 supports; far beyond the intended M <= ~8
_FEAS_TOL = 1e-9  # a candidate weight >= -_FEAS_TOL counts as feasible (then clipped to the simplex)
_TIE_RTOL = 1e-12  # relative tolerance (w.r.t. max |G_mm|) for treating two objective values as tied


def _check_gram(gram: np.ndarray) -> np.ndarray:
    g = np.asarray(gram, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] != g.shape[1] or g.shape[0] == 0:
        raise ValueError(f"gram must be a non-empty square matrix, got shape {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("gram contains non-finite entries")
    return 0.5 * (g + g.T)


def _project_simplex_clip(lam: np.ndarray) -> np.ndarray:
    lam = np.clip(lam, 0.0, None)
    total = lam.sum()
    return lam / total


def min_norm_weights(gram: np.ndarray) -> tuple[np.ndarray, float]:
    """Exact argmin over the simplex of lambda^T G lambda for a PSD Gram matrix G (M x M, small M).

    For every support S (non-empty subset of objectives) the KKT system of the problem restricted to the
    affine hull of that face, G_SS lambda_S = nu 1, 1^T lambda_S = 1, is solved by least squares (robust
    to a singular G_SS); the candidates that lie in the simplex are evaluated and the one of least value
    is returned. Some support always holds an optimum (the KKT conditions are sufficient for PSD G), so
    the result is exact up to rounding. Ties (values within a relative 1e-12 of max |G_mm|) go to the
    smallest support, then to the lexicographically first one (supports enumerated by size, then in
    ``itertools.combinations`` order).

    Returns (lambda (M,), value = lambda^T G lambda).
    """
    g = _check_gram(gram)
    m = g.shape[0]
    if m > _MAX_EXACT_M:
        raise ValueError(f"min_norm_weights enumerates 2^M supports; M={m} > {_MAX_EXACT_M} is too large")
    scale = max(float(np.max(np.abs(np.diag(g)))), np.finfo(np.float64).tiny)
    tie_tol = _TIE_RTOL * scale
    best_lam: np.ndarray | None = None
    best_val = np.inf
    for size in range(1, m + 1):
        for support in combinations(range(m), size):
            idx = np.asarray(support)
            if size == 1:
                lam_s = np.ones(1)
            else:
                # Bordered KKT matrix [[G_SS, -1], [1^T, 0]] [lambda_S; nu] = [0; 1].
                kkt = np.zeros((size + 1, size + 1))
                kkt[:size, :size] = g[np.ix_(idx, idx)]
                kkt[:size, size] = -1.0
                kkt[size, :size] = 1.0
                rhs = np.zeros(size + 1)
                rhs[size] = 1.0
                sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
                lam_s = sol[:size]
                if not np.all(np.isfinite(lam_s)) or np.any(lam_s < -_FEAS_TOL) or lam_s.sum() <= 0.5:
                    continue
                lam_s = _project_simplex_clip(lam_s)
            lam = np.zeros(m)
            lam[idx] = lam_s
            val = float(lam @ g @ lam)
            if val < best_val - tie_tol:
                best_val, best_lam = val, lam
    assert best_lam is not None  # every singleton support is feasible
    return best_lam, best_val


def frank_wolfe_weights(gram: np.ndarray, n_steps: int) -> np.ndarray:
    """Frank-Wolfe iterates of Algorithm 2 on the Gram matrix: lambda(0) = 1/M,
    y = G lambda(k), u = frank_wolfe_vertex(y) (argmin; near-ties to the first index),
    lambda(k+1) = (1-a_k) lambda(k) + a_k e_u with a_k = 2/(k+2), for k = 0..n_steps-1. Returns lambda(n_steps).

    Note a_0 = 1, so lambda(1) is already a vertex of the simplex.
    """
    g = _check_gram(gram)
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    m = g.shape[0]
    lam = np.full(m, 1.0 / m)
    for k in range(n_steps):
        lam = frank_wolfe_update(lam, g @ lam, k)
    return lam


# Entries of y within FW_TIE_RTOL * max|y| of the minimum count as tied. Exact ties are common (at lambda = e_u,
# G_uu and G_mu can coincide), and every agent holds its own consensus estimate of y: with a plain argmin,
# rounding-level differences between the estimates split the agents between vertices, and through (17) with
# eta_lambda,t = 1/(t+1)^2 an early split never decays (measured: docs/BENCHMARKS.md, "Faults in-process").
FW_TIE_RTOL = 1e-6


def frank_wolfe_vertex(y: np.ndarray) -> int:
    """u = argmin_m y^m; near-ties (within FW_TIE_RTOL * max|y|) go to the smallest index."""
    y = np.asarray(y, dtype=np.float64)
    if not np.isfinite(y).all():
        return int(np.argmin(y))
    return int(np.flatnonzero(y <= y.min() + FW_TIE_RTOL * float(np.abs(y).max()))[0])


def frank_wolfe_update(lam: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    """Algorithm 2 lines 12-13: u = argmin_m y^m, lambda <- (1 - a_k) lambda + a_k e_u, a_k = 2/(k+2).

    y is (proportional to) the gradient G lambda of J^g; ties and near-ties go to the smallest index
    (frank_wolfe_vertex), so agents whose estimates of y differ by less than the tie tolerance agree.
    """
    alpha = 2.0 / (k + 2.0)
    out = (1.0 - alpha) * lam
    out[frank_wolfe_vertex(y)] += alpha
    return out
