"""Reading a per-stage SDP solution back: gain recovery, the exact closed loop and the constraint checks (§11).

Soundness of the relaxation (S-14): if ``K̃_τ = Ũ_τ Σ_τ^{-1}`` then ``Ỹ_τ ⪰ K̃ Σ K̃ᵀ`` and, by induction with (S-15),
the exact closed-loop covariance satisfies ``Σ^true_τ ⪯ Σ_τ``: every upper bound written on the SDP's ``Σ_τ`` holds
for the recovered gains. The gains are nevertheless propagated exactly (:func:`evaluate_policy`) and every bound is
re-checked on the result (:func:`check_constraints`): that exact check decides acceptance, in both per-stage
methods (the SDP of :mod:`hccbench.hcc.perstage.sdp` and the Riccati dual of :mod:`hccbench.hcc.perstage.dual`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hccbench.conic import smat
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.assembly import TaskSDP, cost_mats
from hccbench.hcc.perstage.system import ClosedLoop, TaskSystem, close_loop
from hccbench.hcc.riccati import stage


def recover_gain(U: np.ndarray, Sigma: np.ndarray, rtol: float = 1e-9) -> tuple[np.ndarray, int, float]:
    """``K̃ = Ũ Σ^+`` with an eigenvalue-truncated inverse.

    ``Σ = V diag(λ) Vᵀ``; eigenvalues below ``rtol·λ_max`` are treated as zero, so the gain is the
    minimum-norm one consistent with ``Ũ`` on the well-determined subspace and zero along directions that
    carry (numerically) no variance. By the stage relaxation ``‖Ũ v_j‖² ≤ λ_j ‖Ỹ‖`` for an eigenvector
    ``v_j``, so dropping a direction changes the injected covariance by ``O(√(λ_j ‖Ỹ‖))``.

    Measured on the DIPC (N = 30, scaled solves, cond Σ_τ ≤ 1.2e6): ``rtol`` ≤ 1e-5 leaves task 1's closed
    loop unchanged, but from 1e-6 on it changes task 2's optimum (520.85 → 521.3 → 522.7, chance off)
    because task 2 is solved against the recovered gains, and 1e-4 breaks task 1's own bounds by 27-32 %.
    Hence the default 1e-9 (only numerically exact null directions are dropped). The optimal task-1 gains
    are not unique off the excited subspace, and the lower tasks depend on which are fixed.

    Returns:
        ``(K̃, number of truncated directions, condition number of Σ)``.
    """
    S = 0.5 * (Sigma + Sigma.T)
    lam, V = np.linalg.eigh(S)
    lmax = float(max(lam.max(initial=0.0), 0.0))
    keep = lam > rtol * lmax if lmax > 0 else np.zeros_like(lam, dtype=bool)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    K = (U @ V) * inv @ V.T
    pos = lam[lam > 0]
    cond = float(lmax / pos.min()) if pos.size else float("inf")
    return K, int((~keep).sum()), cond


@dataclass
class CovSolution:
    """Covariance-part solution of one task SDP, read back and recovered.

    Attributes:
        Sigma: (N+1, na, na) SDP covariances (``Σ_0`` fixed).
        U: N arrays ``Ũ_τ`` (p x na) (``V_0 S̄_0ᵀ`` at τ = 0).
        Y: N arrays ``Ỹ_τ``.
        K: N recovered gains ``K̃_τ`` (p x na).
        relax_gap: (N,) ``‖Ỹ − K̃ Σ K̃ᵀ‖_F / ‖Ỹ‖_F`` (0 where ``Ỹ = 0``).
        rec_slack: (N,) ``‖Σ_{τ+1} − RHS‖_F / ‖Σ_{τ+1}‖_F`` of (S-15).
        rec_min_eig: (N,) smallest eigenvalue of the (S-15) slack (≥ 0 up to solver tolerance).
        truncated: (N,) directions dropped in the gain recovery.
        cond: (N,) condition numbers of ``Σ_τ`` (of ``Σ_q0`` at τ = 0).
    """

    Sigma: np.ndarray
    U: list[np.ndarray]
    Y: list[np.ndarray]
    K: list[np.ndarray]
    relax_gap: np.ndarray
    rec_slack: np.ndarray
    rec_min_eig: np.ndarray
    truncated: np.ndarray
    cond: np.ndarray


def read_solution(sdp: TaskSDP, x: np.ndarray, rtol: float) -> CovSolution:
    """Unpack ``x``, recover ``K̃_τ = Ũ_τ Σ_τ^+`` and evaluate the relaxation gap and recursion slack."""
    sys = sdp.sys
    N = len(sys.B)
    na, S0 = sys.na, sys.S0
    r0 = S0.shape[1]

    def get(name: str) -> np.ndarray | None:
        v = sdp.vars.get(name)
        if v is None:
            return None
        seg = x[v.offset : v.offset + v.size]
        return smat(seg, v.shape[0]) if v.kind == "sym" else seg.reshape(v.shape, order="F")

    Ts, Ss = sdp.T, sdp.S
    nf = na - sys.nfix
    Sig = np.zeros((N + 1, na, na))
    Sig[0] = sys.Sigma0
    for t in range(1, N + 1):
        Sig[t, :nf, :nf] = get(f"S{t}")
        if sys.nfix:
            assert sys.P is not None
            Sig[t, :nf, nf:] = get(f"C{t}")
            Sig[t, nf:, :nf] = Sig[t, :nf, nf:].T
            Sig[t, nf:, nf:] = sys.P[t] / np.outer(Ts[t][nf:], Ts[t][nf:])
        Sig[t] *= np.outer(Ts[t], Ts[t])
    D = sys.D
    Us, Ys, Ks = [], [], []
    gaps, slack, mine, trunc, cond = (np.zeros(N) for _ in range(5))
    for t in range(N):
        p = sys.B[t].shape[1]
        if t == 0:
            V0, Y0 = get("V0"), get("Y0")
            Y = np.zeros((p, p)) if Y0 is None else Y0 * np.outer(Ss[0], Ss[0])
            V = np.zeros((p, r0)) if V0 is None else V0 * Ss[0][:, None]
            U = V @ S0.T
            K = V @ np.linalg.pinv(S0)  # minimum-norm gain: zero on directions without initial spread
            trunc[t] = na - r0
            sv = np.linalg.svd(S0, compute_uv=False)
            cond[t] = float((sv[0] / sv[-1]) ** 2) if r0 else float("inf")
        else:
            Ut, Yt = get(f"U{t}"), get(f"Y{t}")
            U = np.zeros((p, na)) if Ut is None else Ut * np.outer(Ss[t], Ts[t])
            Y = np.zeros((p, p)) if Yt is None else Yt * np.outer(Ss[t], Ss[t])
            K, trunc[t], cond[t] = recover_gain(U, Sig[t], rtol)
        KSK = K @ Sig[t] @ K.T
        ny = np.linalg.norm(Y)
        gaps[t] = np.linalg.norm(Y - KSK) / ny if ny > 0 else 0.0
        Ab, Bb = sys.A[t], sys.B[t]
        rhs = Ab @ Sig[t] @ Ab.T + Ab @ U.T @ Bb.T + Bb @ U @ Ab.T + Bb @ Y @ Bb.T + stage(D, t)
        res = Sig[t + 1] - rhs
        slack[t] = np.linalg.norm(res) / max(float(np.linalg.norm(Sig[t + 1])), 1e-300)
        mine[t] = float(np.linalg.eigvalsh(0.5 * (res + res.T))[0])
        Us.append(U)
        Ys.append(Y)
        Ks.append(K)
    return CovSolution(Sig, Us, Ys, Ks, gaps, slack, mine, trunc, cond)


def significant_gap(sol: CovSolution, rel: float = 1e-3) -> float:
    """Largest stage gap ``‖Ỹ − K̃ΣK̃ᵀ‖/‖Ỹ‖`` over stages with ``‖Ỹ_τ‖ ≥ rel·max_τ ‖Ỹ_τ‖``.

    Where ``Ỹ_τ`` is (numerically) zero the relative gap is a ratio of round-off and says nothing.
    """
    norms = np.array([np.linalg.norm(Y) for Y in sol.Y])
    if norms.size == 0 or norms.max() <= 0:
        return 0.0
    keep = norms >= rel * norms.max()
    return float(sol.relax_gap[keep].max())


def cost_gap(sol: CovSolution, sdp: TaskSDP, problem: Problem, i: int) -> float:
    """Share of the SDP's input cost that the relaxation adds: ``Σ tr R(Ỹ − K̃ΣK̃ᵀ) / Σ tr R Ỹ``."""
    _, R = cost_mats(problem, sdp.sys, i)
    N = problem.N
    num = sum(float(np.trace(R[t] @ (sol.Y[t] - sol.K[t] @ sol.Sigma[t] @ sol.K[t].T))) for t in range(N))
    den = sum(float(np.trace(R[t] @ sol.Y[t])) for t in range(N))
    return num / den if den > 0 else 0.0


def violation(chk: dict[str, Any]) -> float:
    """Largest relative constraint violation in a :func:`check_constraints` result (≤ 0 when all are met)."""
    v = -np.inf
    for d in chk.values():
        v = max(v, d["terminal_ratio"] - 1.0, d.get("chance_ratio", 0.0) - 1.0)
    return float(v)


def evaluate_policy(
    problem: Problem, i: int, sys: TaskSystem, K: list[np.ndarray], v: list[np.ndarray]
) -> tuple[ClosedLoop, np.ndarray, np.ndarray, float, float]:
    """Exact linear-model evaluation of level ``i``'s policy ``ũ = v + K ξ`` on its system.

    Returns:
        ``(closed loop, mean (N+1, na), Σ (N+1, na, na), covariance cost, mean cost)``, costs being task i's
        ``Σ tr(Q Σ) + Σ tr(R K Σ Kᵀ)`` and ``Σ mᵀ Q m + Σ ūᵀ R ū`` with the own mean input ``ū = v + K m``.
    """
    N = problem.N
    loop = close_loop(problem, i, sys, K, v)
    m, Sig = loop.moments()
    Q, R = cost_mats(problem, sys, i)
    cov_cost = float(sum(np.trace(Q[t] @ Sig[t]) for t in range(N + 1)))
    cov_cost += float(sum(np.trace(R[t] @ K[t] @ Sig[t] @ K[t].T) for t in range(N)))
    ub = [v[t] + K[t] @ m[t] for t in range(N)]
    mean_cost = float(sum(m[t] @ Q[t] @ m[t] for t in range(N + 1)) + sum(ub[t] @ R[t] @ ub[t] for t in range(N)))
    return loop, m, Sig, cov_cost, mean_cost


def stage_value(rows: np.ndarray, G: np.ndarray, S: np.ndarray, form: str) -> float:
    """``λ_max(Φ G S Gᵀ Φᵀ)`` (or its trace) for one stage."""
    PG = rows @ G
    Sc = PG @ S @ PG.T
    return float(np.trace(Sc)) if form == "trace" else float(np.linalg.eigvalsh(Sc)[-1])


def stage_values(rows: np.ndarray, G: np.ndarray, S: np.ndarray, form: str) -> np.ndarray:
    """:func:`stage_value` of several stages at once (``G`` (s, d, 2n), ``S`` (s, 2n, 2n)): one batched call."""
    PG = rows @ G
    Sc = PG @ S @ np.swapaxes(PG, 1, 2)
    return np.einsum("sii->s", Sc) if form == "trace" else np.linalg.eigvalsh(Sc)[:, -1]


def check_constraints(problem: Problem, ks: list[int], Sigma: np.ndarray, accept_tol: float) -> dict[str, Any]:
    """Terminal and chance constraint margins of levels ``ks`` for a covariance sequence ``Sigma`` of ``δx``.

    Checked against the real bounds ``Σ^d`` and ``c`` (no margin). Returns, per level name: ``terminal_eig`` =
    ``eig(Σ^d − S G Σ_N Gᵀ Sᵀ)`` (ascending), ``terminal_ratio`` = ``λ_max(Σ^{d,-1/2} S G Σ_N Gᵀ Sᵀ Σ^{d,-1/2})``
    (≤ 1 when met), ``chance_ratio`` = ``max_τ λ_max(Φ G Σ_τ Gᵀ Φᵀ)/c`` (or the trace ratio) with its worst stage,
    and ``ok`` (within ``accept_tol``).
    """
    N = problem.N
    S = Sigma
    out: dict[str, Any] = {}
    for k in ks:
        lv = problem.levels[k]
        ch = lv.chance
        SG = lv.G[N, : lv.n_pos]
        SN = SG @ S[N] @ SG.T
        Li = np.linalg.inv(np.linalg.cholesky(lv.sigma_d))
        ratio = float(np.linalg.eigvalsh(Li @ SN @ Li.T)[-1])
        d: dict[str, Any] = {
            "terminal_eig": np.linalg.eigvalsh(lv.sigma_d - SN).tolist(),
            "terminal_ratio": ratio,
        }
        ok = ratio <= 1.0 + accept_tol
        if ch.on and ch.stages:
            vals = stage_values(ch.selector, lv.G[list(ch.stages)], S[list(ch.stages)], ch.form) / ch.bound
            worst = int(np.argmax(vals))
            d["chance_ratio"] = float(vals[worst])
            d["chance_worst_stage"] = int(ch.stages[worst])
            ok = ok and d["chance_ratio"] <= 1.0 + accept_tol
        d["ok"] = bool(ok)
        out[lv.name] = d
    return out


def check_imposed(problem: Problem, i: int, Sigma: np.ndarray, accept_tol: float) -> dict[str, Any]:
    """Margins of every bound level ``i`` imposed on itself and on the levels it preserves (docs/method.md 3.5).

    The bounds are those of :func:`hccbench.hcc.bounds.level_bounds` (no back-off): the level's *own* terminal
    bound ``terminal_factor · Σ^d_i`` and chance bound ``chance_factor · c_i``, the preserved higher levels at
    ``Σ^d_k`` and ``c_k``. :func:`check_constraints` checks the real bounds only, which the own bounds are inside
    of (factors ≤ 1): a point can meet ``Σ^d_i`` and still break ``0.95 Σ^d_i``, the room the lower levels were
    promised. Same result layout as :func:`check_constraints` (ratios relative to the imposed bound, so
    ``violation()`` reads both), plus the factors applied.

    Args:
        problem: The problem.
        i: The level whose imposed bounds are checked (0-based).
        Sigma: (N+1, 2n, 2n) covariances of ``δx``.
        accept_tol: Relative tolerance of ``ok``.
    """
    out: dict[str, Any] = {}
    for b in level_bounds(problem, i):
        lv = problem.levels[b.level]
        d = out.setdefault(lv.name, {"terminal_ratio": -np.inf})
        S = Sigma[b.stage]
        if b.kind == "terminal":
            SN = b.rows @ lv.G[b.stage] @ S @ lv.G[b.stage].T @ b.rows.T
            Li = np.linalg.inv(np.linalg.cholesky(np.atleast_2d(b.bound)))
            d["terminal_ratio"] = float(np.linalg.eigvalsh(Li @ SN @ Li.T)[-1])
            d["terminal_factor"] = b.factor
            continue
        ratio = stage_value(b.rows, lv.G[b.stage], S, b.form) / float(b.bound)
        if ratio > d.get("chance_ratio", -np.inf):
            d["chance_ratio"], d["chance_worst_stage"] = float(ratio), int(b.stage)
        d["chance_factor"] = b.factor
    for d in out.values():
        d["ok"] = bool(max(d["terminal_ratio"], d.get("chance_ratio", -np.inf)) <= 1.0 + accept_tol)
    return out


def chance_violations(
    problem: Problem, ks: list[int], Sigma: np.ndarray, imposed: dict[int, list[int]]
) -> dict[int, list[int]]:
    """Stages whose (SDP) ``δx`` covariance violates a chance constraint not yet imposed (generation)."""
    S = Sigma
    new: dict[int, list[int]] = {}
    for k in ks:
        lv = problem.levels[k]
        ch = lv.chance
        if not ch.on:
            continue
        have = set(imposed.get(k, []))
        for t in ch.stages:
            if t not in have and stage_value(ch.selector, lv.G[t], S[t], ch.form) > ch.bound * (1 + 1e-7):
                new.setdefault(k, []).append(t)
    return new
