"""L-BFGS with a round-off-aware backtracking line search, for the Riccati dual (:mod:`hccbench.hcc.perstage.dual`).

Written out (instead of ``scipy.optimize``'s L-BFGS-B) for two measured reasons: its Fortran core's BLAS calls
slowed down 3-10x under a multi-threaded BLAS on a machine shared by several processes (the evaluations here cost
0.1-1 ms, so the optimiser's overhead matters), and its line search gave up on round-off-level noise.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.linalg import solve_triangular

from hccbench.hcc import sweep


def _two_loop(g: np.ndarray, Sb: np.ndarray, Yb: np.ndarray, k: int, order: np.ndarray, SY: np.ndarray) -> np.ndarray:
    """``H g`` of the L-BFGS two-loop recursion, written with the k x k matrix ``SY = S Yᵀ`` (rows = pairs).

    First loop ``a_i = ρ_i s_iᵀ(g − Σ_{j>i} a_j y_j)`` is the upper-triangular system
    ``(diag(SY) + triu(SY, 1)) a = S g``; with ``r_0 = γ (g − Yᵀ a)``, ``γ = s_kᵀy_k / y_kᵀy_k``, the second
    loop ``c_i = a_i − ρ_i y_iᵀ(r_0 + Σ_{j<i} c_j s_j)`` is the lower-triangular system
    ``(diag(SY) + tril(SYᵀ, −1)) c = diag(SY) a − Y r_0``, and ``H g = r_0 + Sᵀ c`` (six matrix-vector
    products instead of 4k vector operations).

    The pairs are stored in the rows ``0..k−1`` of the ring buffers ``Sb``, ``Yb``; ``order[i]`` is the row of the
    ``i``-th oldest pair and ``SY`` is in that (chronological) order. The large products run on the buffers in
    storage order (no copy of the ``k x n`` memory); only k-vectors are permuted.
    """
    S, Y = Sb[:k], Yb[:k]
    dg = np.diag(SY)
    a = solve_triangular(np.triu(SY), (S @ g)[order], lower=False, check_finite=False)
    y_last = Y[order[-1]]
    gamma = float(dg[-1]) / float(y_last @ y_last)
    a_st = np.empty(k)
    a_st[order] = a
    r0 = gamma * (g - Y.T @ a_st)
    c = solve_triangular(np.tril(SY.T), dg * a - (Y @ r0)[order], lower=True, check_finite=False)
    c_st = np.empty(k)
    c_st[order] = c
    return r0 + S.T @ c_st


def _two_loop_classic(g, Sb, Yb, k, order, SY):  # pragma: no cover - compiled
    """The textbook two-loop recursion on the ring buffers (rows ``order``), ``ρ_i = 1/SY_ii``, ``γ`` as above.

    Written as explicit loops: no temporary vector per pair (40k-long ones on the humanoid's posture level).
    """
    n = g.shape[0]
    q = g.copy()
    a = np.empty(k)
    for ii in range(k - 1, -1, -1):
        i = order[ii]
        s = 0.0
        for j in range(n):
            s += Sb[i, j] * q[j]
        a[ii] = s / SY[ii, ii]
        for j in range(n):
            q[j] -= a[ii] * Yb[i, j]
    last = order[k - 1]
    yy = 0.0
    for j in range(n):
        yy += Yb[last, j] * Yb[last, j]
    gamma = SY[k - 1, k - 1] / yy
    for j in range(n):
        q[j] *= gamma
    for ii in range(k):
        i = order[ii]
        s = 0.0
        for j in range(n):
            s += Yb[i, j] * q[j]
        c = a[ii] - s / SY[ii, ii]
        for j in range(n):
            q[j] += c * Sb[i, j]
    return q


try:  # compiled: the matrix form's scipy/numpy calls cost ~0.3 ms per step, a third of a DIPC evaluation
    import numba

    _two_loop_jit = numba.njit(cache=True, nogil=True)(_two_loop_classic)
except ImportError:  # pragma: no cover
    _two_loop_jit = None


def two_loop(g: np.ndarray, Sb: np.ndarray, Yb: np.ndarray, k: int, order: np.ndarray, SY: np.ndarray) -> np.ndarray:
    """``H g``: the compiled textbook recursion when numba is used, else the matrix form :func:`_two_loop`.

    The matrix form is the reference; both are exact forms of the same product (tested).
    """
    if _two_loop_jit is not None and sweep.available():
        return _two_loop_jit(g, Sb, Yb, k, order, SY)
    return _two_loop(g, Sb, Yb, k, order, SY)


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
    # the pairs live in preallocated (memory, n) ring buffers (row order[i] holds the i-th oldest pair): a new pair
    # overwrites the oldest row instead of re-stacking the whole memory (which copied memory x n floats per step;
    # 20 MB per step on the 40k multipliers of talos_upper_reach's posture level)
    Sb = np.empty((memory, n))
    Yb = np.empty((memory, n))
    SY = np.empty((0, 0))
    order = np.zeros(0, dtype=np.int64)
    k = 0
    it = 0
    while nev < max_evals:
        if k:
            d = -two_loop(g, Sb, Yb, k, order, SY)
        else:
            gn = float(np.linalg.norm(g))
            if gn == 0.0:
                return x, "zero gradient", it
            d = -g * min(1.0, 1.0 / gn)
        gd = float(g @ d)
        if not gd < 0.0:  # not a descent direction: restart from the scaled gradient
            k, SY, order = 0, SY[:0, :0], order[:0]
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
            if k >= memory:  # overwrite the oldest pair's row
                slot = int(order[0])
                order = np.append(order[1:], slot)
                SY = SY[1:, 1:]
            else:
                slot = k
                order = np.append(order, slot)
                k += 1
            Sb[slot], Yb[slot] = sv, yv
            new = np.empty((k, k))
            new[:-1, :-1] = SY
            new[:-1, -1] = (Sb[:k] @ yv)[order[:-1]]
            new[-1, :] = (Yb[:k] @ sv)[order]
            SY = new
        x, f, g = xn, fn, gn_
        it += 1
        callback(x)
    return x, "evaluation limit", it
