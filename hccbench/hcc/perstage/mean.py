"""The mean part of a per-stage level and the row bounds written at its means (docs/method.md §11, issue 7).

Mean part (decoupled from the covariance part, closed form): ``m_{τ+1} = Ā_τ m_τ + c_τ + B̄_τ ū_τ`` with the
terminal mean equalities ``S G_{k,N} m_N = μ^d_{k,N} − g_k(q^d_N)`` of the own and the preserved levels and the
quadratic cost ``Σ m_τᵀ Q_τ m_τ + Σ ū_τᵀ R_τ ū_τ`` is an equality-constrained least-squares problem, solved by
its KKT system (:func:`solve_mean`); with the paper's targets (``μ^d = g(q^d_N)``, ``μ_δ0 = 0``) it is ``ū = 0``.
The feedforward of the executed policy is ``v_{i,τ} = ū_{i,τ} − K̃_{i,τ} m_τ``.

Row bounds (torque limits (T-1), state rows (R-1)) are convex in the covariance part only with their means fixed:
:func:`fixed_means` solves the mean part first and says when a mean leaves no room; :func:`row_check` measures a
closed loop against them. Both per-stage level solvers (SDP and dual) use these two.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hccbench.hcc import rows as rows_mod
from hccbench.hcc.bounds import row_share
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.assembly import cost_mats, outputs
from hccbench.hcc.perstage.system import TaskSystem
from hccbench.hcc.torque import TorqueLimits, reference_violation


def solve_mean(problem: Problem, i: int, sys: TaskSystem) -> tuple[list[np.ndarray], np.ndarray, float, str]:
    """Own mean inputs ``ū_τ`` of level ``i`` (closed-form equality-constrained least squares).

    ``m_{τ+1} = Ā m_τ + c_τ + B̄ ū_τ``; minimise ``Σ m_τᵀ Q_τ m_τ + Σ ū_τᵀ R_τ ū_τ`` subject to the
    terminal mean equalities of the own and (when preserving) higher tasks, via the KKT system.

    Returns:
        ``(ū per stage, m (N+1, na), mean cost, status)``; status ``"ok"`` or ``"infeasible"``.
    """
    N, na = problem.N, sys.na
    Q, R = cost_mats(problem, sys, i)
    ps = [Bt.shape[1] for Bt in sys.B]
    mf = np.zeros((N + 1, na))  # free response: m = mf + Γ ū
    mf[0] = sys.mu0
    for t in range(N):
        mf[t + 1] = sys.A[t] @ mf[t] + sys.c[t]
    offs = np.concatenate([[0], np.cumsum(ps)]).astype(int)
    keep = problem.constrained(i)
    SGs = [outputs(problem, sys, k)[N, : problem.levels[k].n_pos] for k in keep]
    e = np.concatenate([problem.levels[k].mean_offset - SG @ mf[N] for k, SG in zip(keep, SGs, strict=True)])
    if np.all(np.abs(e) <= 1e-12) and np.all(np.abs(mf) <= 1e-14):
        return [np.zeros(p) for p in ps], mf, 0.0, "ok"
    P = int(offs[-1])
    Gam = np.zeros((N + 1, na, P))
    for t in range(N):
        Gam[t + 1] = sys.A[t] @ Gam[t]
        Gam[t + 1][:, offs[t] : offs[t + 1]] += sys.B[t]
    H = sum(Gam[t].T @ Q[t] @ Gam[t] for t in range(N + 1))
    g = sum(Gam[t].T @ Q[t] @ mf[t] for t in range(N + 1))
    for t in range(N):
        H[offs[t] : offs[t + 1], offs[t] : offs[t + 1]] += R[t]
    E = np.vstack([SG @ Gam[N] for SG in SGs])
    ne = E.shape[0]
    # the cost block is scaled to unit size: u is invariant, but with cost weights ~1e3 and dependent equality rows
    # (consistent targets of a re-solve) the unscaled KKT (condition ~1e27) returned a u off E u = e by 1e-7
    hs = float(np.abs(H).max()) or 1.0
    KKT = np.block([[2 * H / hs, E.T], [E, np.zeros((ne, ne))]])
    sol = np.linalg.lstsq(KKT, np.concatenate([-2 * g / hs, e]), rcond=None)[0]
    u = sol[:P]
    status = "ok" if np.linalg.norm(E @ u - e) <= 1e-8 * (1.0 + np.linalg.norm(e)) else "infeasible"
    m = mf + np.einsum("tap,p->ta", Gam, u)
    ub = [u[offs[t] : offs[t + 1]] for t in range(N)]
    cost = float(sum(m[t] @ Q[t] @ m[t] for t in range(N + 1)) + sum(ub[t] @ R[t] @ ub[t] for t in range(N)))
    return ub, m, cost, status


def torque_mean_deviation(
    problem: Problem, i: int, sys: TaskSystem, ubar: list[np.ndarray], m: np.ndarray
) -> np.ndarray:
    """Mean total torque deviation ``H^f_τ m_τ + v^f_τ + Z_τ ū_τ`` (N, n) of levels ``1..i`` (ξ mean ``m``)."""
    Z = problem.levels[i].Z
    return np.stack([sys.Hf[t] @ m[t] + sys.vf[t] + Z[t] @ ubar[t] for t in range(problem.N)])


def torque_std(H: np.ndarray, Sigma: np.ndarray) -> np.ndarray:
    """Standard deviation (N, n) of the torque deviation ``H_τ ξ_τ`` for ``Cov ξ_τ = Σ_τ``."""
    N = H.shape[0]
    var = np.einsum("tja,tab,tjb->tj", H, Sigma[:N], H)
    return np.sqrt(np.maximum(var, 0.0))


def torque_violation(lim: TorqueLimits, kappa: float, mean_dev: np.ndarray, std: np.ndarray) -> float:
    """Largest relative excess of ``z σ`` over ``κ (u_max − |μ|)`` on the bounded joints (≤ 0 when met)."""
    mu = np.abs(lim.u_ref + mean_dev)
    J = lim.joints
    room = kappa * (lim.u_max[J][None, :] - mu[:, J])
    return float(np.max(lim.z * std[:, J] / room - 1.0, initial=-np.inf))


@dataclass(frozen=True)
class FixedMeans:
    """The means level ``i``'s row bounds are written at (solved first by the mean part, they fix the room).

    Attributes:
        torque: (N, n) mean total torque deviation of levels ``1..i`` (None without torque limits).
        state: (N+1, nx) mean state deviation (None without state rows).
        kappa: The level's share of the stochastic room (:func:`hccbench.hcc.bounds.row_share`; 1 without rows).
        message: Why a row bound is infeasible at its fixed mean ("" when none is).
    """

    torque: np.ndarray | None = None
    state: np.ndarray | None = None
    kappa: float = 1.0
    message: str = ""


def fixed_means(problem: Problem, i: int, sys: TaskSystem) -> FixedMeans:
    """The fixed means of level ``i``'s row bounds (:class:`FixedMeans`), from one solve of the mean part."""
    lim, rows = problem.torque, problem.rows
    if lim is None and not rows:
        return FixedMeans()
    name = f"task '{problem.levels[i].name}'"
    ub0, m0, _, _ = solve_mean(problem, i, sys)
    t_mean = s_mean = None
    if lim is not None:
        t_mean = torque_mean_deviation(problem, i, sys, ub0, m0)
        fixed = t_mean if np.abs(t_mean).max(initial=0.0) > 1e-12 else None
        msg = reference_violation(lim, fixed, name)
        if msg:
            return FixedMeans(t_mean, None, 1.0, msg)
    if rows:
        s_mean = sys.dx_mean(m0)
        msg = rows_mod.reference_violation(rows, s_mean, name)
        if msg:
            return FixedMeans(t_mean, s_mean, 1.0, msg)
    return FixedMeans(t_mean, s_mean, row_share(problem, i))


def row_check(
    problem: Problem,
    sys: TaskSystem,
    means: FixedMeans,
    H: np.ndarray,
    Sigma: np.ndarray,
    torque_mean: np.ndarray | None = None,
    state_mean: np.ndarray | None = None,
    report: bool = True,
) -> tuple[float, dict[str, Any]]:
    """The row bounds (torque limits, state rows) of a closed loop with total torque gain ``H`` on ``ξ``.

    Args:
        problem: The problem (its ``torque`` and ``rows``).
        sys: The level's system (``ξ ↦ δx``).
        means: The fixed means and share :func:`fixed_means` returned.
        H: (N, n, na) total torque gain of the closed loop.
        Sigma: (N+1, na, na) its covariances of ``ξ``.
        torque_mean: (N, n) mean torque deviation to check at (default: the fixed one).
        state_mean: (N+1, nx) mean state deviation to check at (default: the fixed one).
        report: Also return the JSON-ready predictions (``{"torque": …, "rows": …}``).

    Returns:
        ``(largest relative violation, reports)``; the violation is −inf without row bounds, ≤ 0 when all hold.
    """
    viol, out = -np.inf, {}
    lim = problem.torque
    if lim is not None and means.torque is not None:
        mu = means.torque if torque_mean is None else torque_mean
        std = torque_std(H, Sigma)
        v = torque_violation(lim, means.kappa, mu, std)
        viol = max(viol, v)
        if report:
            out["torque"] = {**lim.report(mu, std), "kappa": means.kappa, "violation": v}
    if problem.rows and means.state is not None:
        mdx = means.state if state_mean is None else state_mean
        cdx = sys.dx_cov(Sigma)
        v = rows_mod.row_violation(problem.rows, means.kappa, mdx, cdx)
        viol = max(viol, v)
        if report:
            out["rows"] = {**rows_mod.report(problem.rows, means.kappa, mdx, cdx), "violation": v}
    return viol, out
