"""The LQR sweep of the Riccati dual method compiled with numba (docs/method.md §11; reference: riccati.py).

One call does what :func:`hccbench.hcc.riccati.lqr_sweep` (the plain numpy reference) does, with every stage's
arithmetic in one compiled loop instead of a dozen small numpy calls per stage (at the sizes of this project,
``n_ξ`` = 4-72 and ``p`` = 1-18, those calls' Python overhead was half the time of a dual evaluation, issue 13)::

    M_τ = B_τᵀ P_{τ+1} A_τ + N_τᵀ,   K_τ = −(R_τ + B_τᵀ P_{τ+1} B_τ)^{-1} M_τ,   P_τ = Q_τ + A_τᵀ P_{τ+1} A_τ + M_τᵀ K_τ
    V = tr(P_0 Σ_0) + Σ_τ tr(P_{τ+1} D_τ),   Σ_{τ+1} = (A_τ + B_τ K_τ) Σ_τ (·)ᵀ + D_τ.

Stages with fewer inputs than the widest are padded with zero columns of ``B`` and unit diagonal entries of
``R`` (the padded rows of ``K`` are then exactly zero: ``R + BᵀPB`` is block diagonal in them and ``M`` has zero
rows). The solve of ``(R + BᵀPB) K = −M`` is by Cholesky; a matrix that is not positive definite makes the
kernel report failure and the caller use the numpy reference (whose least-squares fallback handles it).

Selection: ``HCCBENCH_SWEEP=numpy`` forces the reference everywhere (and :func:`available` is False without
numba). The kernels are compiled on first use and cached on disk (``cache=True``); :func:`warm_up` compiles
them explicitly and returns the seconds it took, so that compile time is reported separately from solve times.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

try:  # numba is a dependency; the numpy reference keeps everything working without it
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only on a machine without numba
    numba = None
    _HAVE_NUMBA = False

ENV = "HCCBENCH_SWEEP"
BACKENDS = ("numba", "numpy")


def available() -> bool:
    """True when the compiled sweep is used (numba importable and ``HCCBENCH_SWEEP`` not ``numpy``)."""
    return _HAVE_NUMBA and os.environ.get(ENV, "numba") != "numpy"


def _kernel(A, B, Q, R, Nx, Sigma0, D, Dconst):  # pragma: no cover - compiled (its Python body is not run)
    N, na, p = B.shape
    Ps = np.empty((N + 1, na, na))
    K = np.zeros((N, p, na))
    Acl = np.empty((N, na, na))
    P = Q[N].copy()
    Ps[N] = P
    H = np.empty((p, p))
    L = np.empty((p, p))
    ok = True
    for t in range(N - 1, -1, -1):
        At = A[t]
        Bt = B[t]
        PA = P @ At
        PB = P @ Bt
        M = Bt.T @ PA + Nx[t].T  # (p, na)
        H[:, :] = R[t] + Bt.T @ PB
        # Cholesky H = L Lᵀ (lower)
        for j in range(p):
            s = H[j, j]
            for k in range(j):
                s -= L[j, k] * L[j, k]
            if not s > 0.0:
                ok = False
                break
            L[j, j] = np.sqrt(s)
            for i in range(j + 1, p):
                s2 = H[i, j]
                for k in range(j):
                    s2 -= L[i, k] * L[j, k]
                L[i, j] = s2 / L[j, j]
            for i in range(j):
                L[i, j] = 0.0
        if not ok:
            break
        # K = −L⁻ᵀ L⁻¹ M (forward then backward substitution, column by column of M)
        Kt = np.empty((p, na))
        for c in range(na):
            for i in range(p):
                s = M[i, c]
                for k in range(i):
                    s -= L[i, k] * Kt[k, c]
                Kt[i, c] = s / L[i, i]
            for i in range(p - 1, -1, -1):
                s = Kt[i, c]
                for k in range(i + 1, p):
                    s -= L[k, i] * Kt[k, c]
                Kt[i, c] = s / L[i, i]
        Kt = -Kt
        K[t] = Kt
        Pn = Q[t] + At.T @ PA + M.T @ Kt
        P = 0.5 * (Pn + Pn.T)
        Ps[t] = P
        Acl[t] = At + Bt @ Kt
    value = 0.0
    S = np.empty((N + 1, na, na))
    if not ok:
        return value, K, S, ok
    value = np.sum(Ps[0] * Sigma0)
    if Dconst:
        acc = np.zeros((na, na))
        for t in range(1, N + 1):
            acc += Ps[t]
        value += np.sum(acc * D[0])
    else:
        for t in range(1, N + 1):
            value += np.sum(Ps[t] * D[t - 1])
    S[0] = Sigma0
    St = Sigma0.copy()
    for t in range(N):
        Dt = D[0] if Dconst else D[t]
        St = Acl[t] @ St @ Acl[t].T + Dt
        S[t + 1] = St
    for t in range(N + 1):
        S[t] = 0.5 * (S[t] + S[t].T)
    return value, K, S, ok


_compiled = numba.njit(cache=True, nogil=True)(_kernel) if _HAVE_NUMBA else None


def pack(
    B: Sequence[np.ndarray],
    R: Sequence[np.ndarray],
    Nx: Sequence[np.ndarray | None] | None,
    na: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Stage matrices padded to the widest input: ``B`` (N, na, p), ``R`` (N, p, p), ``N`` (N, na, p), widths."""
    N = len(B)
    widths = [int(b.shape[1]) for b in B]
    p = max(widths) if widths else 0
    Bs = np.zeros((N, na, p))
    Rs = np.zeros((N, p, p))
    Ns = np.zeros((N, na, p))
    for t, w in enumerate(widths):
        Bs[t, :, :w] = B[t]
        Rs[t, :w, :w] = R[t]
        Rs[t, range(w, p), range(w, p)] = 1.0
        if Nx is not None and Nx[t] is not None:
            Ns[t, :, :w] = Nx[t]
    return Bs, Rs, Ns, widths


def lqr_sweep_packed(
    A: np.ndarray,
    Bs: np.ndarray,
    Q: np.ndarray,
    Rs: np.ndarray,
    Ns: np.ndarray,
    Sigma0: np.ndarray,
    D: np.ndarray,
    widths: list[int],
) -> tuple[float, list[np.ndarray], np.ndarray] | None:
    """The compiled sweep on packed stage data (:func:`pack`); None when ``R + BᵀPB`` is not positive definite.

    Returns:
        ``(value, K, Σ)`` as :func:`hccbench.hcc.riccati.lqr_sweep` (``K`` a list of N gains (p_τ, na)).
    """
    assert _compiled is not None
    Dc = D.ndim == 2
    D3 = D[None] if Dc else D
    value, K, S, ok = _compiled(A, Bs, Q, Rs, Ns, Sigma0, np.ascontiguousarray(D3), Dc)
    if not ok:
        return None
    return float(value), [K[t, :w] for t, w in enumerate(widths)], S


def warm_up() -> float:
    """Compile (or load from the on-disk cache) the kernel; seconds it took (0 without numba)."""
    if not available():
        return 0.0
    t = time.perf_counter()
    na, p = 2, 1
    A = np.eye(na)[None].repeat(2, 0)
    Bs, Rs, Ns, w = pack([np.ones((na, p))] * 2, [np.eye(p)] * 2, None, na)
    lqr_sweep_packed(A, Bs, np.eye(na)[None].repeat(3, 0), Rs, Ns, np.eye(na), np.eye(na), w)
    lqr_sweep_packed(A, Bs, np.eye(na)[None].repeat(3, 0), Rs, Ns, np.eye(na), np.eye(na)[None].repeat(2, 0), w)
    L, H, st = np.ones((1, 1, 1)), np.ones((1, 1, na)), np.zeros(1, dtype=np.int64)
    group_pre(np.zeros((3, na, na)), L, H, st, 1.0)
    group_post(np.zeros((3, na, na)), L, H, st, 1.0, 1.0, 1.0)
    return time.perf_counter() - t


def _group_pre(Qt, L, H, stages, ls):  # pragma: no cover - compiled
    """``Q̃_{τ_j} += H_jᵀ Λ_j H_j`` with ``Λ_j = ls · L_j L_jᵀ`` for a group of PSD bounds; returns ``Σ_j tr Λ_j``."""
    g, d, _ = L.shape
    tr = 0.0
    for j in range(g):
        Lj = L[j]
        lam = ls * (Lj @ Lj.T)
        for i in range(d):
            tr += lam[i, i]
        Hj = H[j]
        Qt[stages[j]] += Hj.T @ (lam @ Hj)
    return tr


def _group_post(S, L, H, stages, ls, gscale, rhs):  # pragma: no cover - compiled
    """A PSD group's values ``C_j = H_j Σ_{τ_j} H_jᵀ``, gradients ``gscale (C_j − rhs I) L_j``, ``Σ_j ⟨Λ_j, C_j⟩``.

    ``Λ_j = ls · L_j L_jᵀ``; ``C_j`` symmetrised as in the numpy path.
    """
    g, d, _ = L.shape
    C = np.empty((g, d, d))
    G = np.empty((g, d, d))
    lagr = 0.0
    for j in range(g):
        Hj = H[j]
        Cj = Hj @ (S[stages[j]] @ Hj.T)
        Cj = 0.5 * (Cj + Cj.T)
        C[j] = Cj
        Lj = L[j]
        LL = Lj @ Lj.T
        lagr += ls * np.sum(LL * Cj)
        Gm = Cj.copy()
        for i in range(d):
            Gm[i, i] -= rhs
        G[j] = gscale * (Gm @ Lj)
    return C, G, lagr


_pre = numba.njit(cache=True, nogil=True)(_group_pre) if _HAVE_NUMBA else None
_post = numba.njit(cache=True, nogil=True)(_group_post) if _HAVE_NUMBA else None


def group_pre(Qt: np.ndarray, L: np.ndarray, H: np.ndarray, stages: np.ndarray, ls: float) -> float:
    """Add a PSD group's multiplier terms to the state weights in place (compiled); ``Σ tr Λ`` of the group."""
    assert _pre is not None
    return float(_pre(Qt, L, H, stages, ls))


def group_post(
    S: np.ndarray, L: np.ndarray, H: np.ndarray, stages: np.ndarray, ls: float, gscale: float, rhs: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """A PSD group's constraint values, factor gradient and Lagrangian term (compiled, :func:`_group_post`)."""
    assert _post is not None
    C, G, lagr = _post(S, L, H, stages, ls, gscale, rhs)
    return C, G, float(lagr)
