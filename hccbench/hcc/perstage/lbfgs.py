"""L-BFGS with a round-off-aware backtracking line search, for the Riccati dual (:mod:`hccbench.hcc.perstage.dual`).

Written out (instead of ``scipy.optimize``'s L-BFGS-B) for two measured reasons: its Fortran core's BLAS calls
slowed down 3-10x under a multi-threaded BLAS on a machine shared by several processes (the evaluations here cost
0.1-1 ms, so the optimiser's overhead matters), and its line search gave up on round-off-level noise.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.linalg import solve_triangular


def _two_loop(g: np.ndarray, S: np.ndarray, Y: np.ndarray, SY: np.ndarray) -> np.ndarray:
    """``H g`` of the L-BFGS two-loop recursion, written with the k x k matrix ``SY = S Yᵀ`` (rows = pairs).

    First loop ``a_i = ρ_i s_iᵀ(g − Σ_{j>i} a_j y_j)`` is the upper-triangular system
    ``(diag(SY) + triu(SY, 1)) a = S g``; with ``r_0 = γ (g − Yᵀ a)``, ``γ = s_kᵀy_k / y_kᵀy_k``, the second
    loop ``c_i = a_i − ρ_i y_iᵀ(r_0 + Σ_{j<i} c_j s_j)`` is the lower-triangular system
    ``(diag(SY) + tril(SYᵀ, −1)) c = diag(SY) a − Y r_0``, and ``H g = r_0 + Sᵀ c`` (six matrix-vector
    products instead of 4k vector operations).
    """
    dg = np.diag(SY)
    a = solve_triangular(np.triu(SY), S @ g, lower=False, check_finite=False)
    gamma = float(dg[-1]) / float(Y[-1] @ Y[-1])
    r0 = gamma * (g - Y.T @ a)
    c = solve_triangular(np.tril(SY.T), dg * a - Y @ r0, lower=True, check_finite=False)
    return r0 + S.T @ c


def lbfgs(
    fun: Any,
    x0: np.ndarray,
    callback: Any,
    max_evals: int,
    memory: int = 30,
    c1: float = 1e-4,
) -> tuple[np.ndarray, str, int]:
    """Minimise a smooth ``fun(x) -> (f, ∇f)`` by L-BFGS with a backtracking (Armijo) line search.

    Where ``f`` is within round-off of the current value, a step is accepted when it does not overshoot the
    minimum along the direction, judged by the slope (the gradient stays accurate where ``f`` cancels).
    Two-loop recursion (:func:`_two_loop`) with ``H_0 = (sᵀy / yᵀy) I``; a pair is stored only when ``sᵀy > 0``
    (curvature); a non-descent direction resets the memory. ``callback(x)`` is called after
    every accepted step and may raise to stop.

    Returns:
        ``(x, message, iterations)``.
    """
    x = np.array(x0, dtype=float)
    f, g = fun(x)
    nev = 1
    n = x.shape[0]
    S = np.empty((0, n))
    Y = np.empty((0, n))
    SY = np.empty((0, 0))
    it = 0
    while nev < max_evals:
        if S.shape[0]:
            d = -_two_loop(g, S, Y, SY)
        else:
            gn = float(np.linalg.norm(g))
            if gn == 0.0:
                return x, "zero gradient", it
            d = -g * min(1.0, 1.0 / gn)
        gd = float(g @ d)
        if not gd < 0.0:  # not a descent direction: restart from the scaled gradient
            S, Y, SY = S[:0], Y[:0], SY[:0, :0]
            d = -g * min(1.0, 1.0 / max(float(np.linalg.norm(g)), 1e-300))
            gd = float(g @ d)
        step = 1.0
        noise = 1e-12 * max(1.0, abs(f))  # f = V − Σ tr Λ cancels: differences below this are round-off
        while True:
            xn = x + step * d
            fn, gn_ = fun(xn)
            nev += 1
            if np.isfinite(fn):
                dn = float(gn_ @ d)
                if fn <= f + c1 * step * gd:  # Armijo
                    break
                if fn <= f + noise and dn <= 0.9 * abs(gd):  # within round-off: the slope decides (no overshoot)
                    break
            if nev >= max_evals or step < 1e-10:
                return x, "line search failed", it
            if not np.isfinite(fn):
                step *= 0.25
            elif fn <= f + noise:  # secant on the slope
                step *= max(0.1, min(0.5, -gd / (dn - gd)))
            else:  # quadratic interpolation of f
                step *= max(0.1, min(0.5, -0.5 * gd * step / (fn - f - gd * step)))
        sv, yv = xn - x, gn_ - g
        sy = float(sv @ yv)
        if sy > 1e-12 * float(np.linalg.norm(sv) * np.linalg.norm(yv)):
            k = S.shape[0]
            keep = slice(1, None) if k >= memory else slice(None)
            S, Y = np.vstack([S[keep], sv]), np.vstack([Y[keep], yv])
            new = np.zeros((S.shape[0], S.shape[0]))
            new[:-1, :-1] = SY[keep, keep]
            new[:-1, -1] = S[:-1] @ yv
            new[-1, :] = Y @ sv
            SY = new
        x, f, g = xn, fn, gn_
        it += 1
        callback(x)
    return x, "evaluation limit", it
