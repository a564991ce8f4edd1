"""The history SDP written straight into a conic program (docs/method.md 3.4, S-9 to S-13, T-1).

* cost (S-9): ``J = ‖𝓡_x^{1/2} m‖² + ‖𝓡_x^{1/2} F‖_F² + ‖𝓡_u^{1/2} U^m‖² + ‖𝓡_u^{1/2} U‖_F²``, separable by columns
  of ``ζ``, so its Hessian in the free entries of ``𝐋`` is block diagonal with one block per column
  (:func:`cost_hessian`, default), or auxiliary variables with a diagonal ``P`` (:func:`cost_piece`). Entries
  that depend on no variable go to ``offset``; ``s = 1/√scale`` conditions the objective.
* terminal (S-11): ``[Σ̂ − D Dᵀ, F_var; F_varᵀ, I] ⪰ 0`` where ``F_var`` are the columns of ``S^pos F_{i,N}`` that
  depend on variables and ``D`` the constant ones (the latest noise): the same constraint with a smaller cone;
  a 1-D bound is the SOC ``‖F_var‖ ≤ √(Σ̂ − ‖D‖²)`` (:func:`bound_piece`).
* chance (S-12)/(S-13): the same form with ``Σ̂ = c I`` or the trace SOC ``‖F_var‖_F ≤ √((1−η)ε² − ‖D‖_F²)``.
  Every bound is written in its own units (``Σ̂^{-1/2} F``, bound ``I``), which Clarabel needs.
* mean (S-10) as zero-cone rows (:func:`mean_piece`); torque rows (T-1) as two SOCs each (:func:`torque_pieces`).

A :class:`Piece` is a set of rows ``b − A x ∈ K`` (COO triplets and their cones); :func:`stack_pieces` stacks
them in the cone order every back-end accepts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import Cone
from hccbench.hcc.history.data import SDPBlock, SDPData, TorqueData, cost_operators
from hccbench.hcc.history.loop import stage_rows


@dataclass
class Piece:
    """Rows of the conic problem: sparse ``A`` (COO triplets), ``b`` and their cones."""

    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    b: np.ndarray
    cones: list[Cone]

    @property
    def m(self) -> int:
        """Number of rows."""
        return int(self.b.shape[0])


def empty_piece() -> Piece:
    """A piece without rows."""
    z = np.zeros(0)
    return Piece(z.astype(int), z.astype(int), z, z, [])


class Layout:
    """Variable layout ``x = [𝐯 (P) | l (free entries of 𝐋) | t (cost auxiliaries)]``."""

    def __init__(self, data: SDPData):
        self.data = data
        self.P = data.P
        self.start = data.col_start
        self.loff = data.l_offsets + self.P  # global offsets of each column's entries
        self.n_l = int(data.l_offsets[-1])
        self.t0 = self.P + self.n_l

    def var_columns(self, Ov: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Columns ``c`` whose rows of ``O0 + Ov 𝐋`` depend on variables, with their coefficient blocks."""
        cols, subs = [], []
        for c in range(self.data.r):
            sub = Ov[:, self.start[c] :]
            if sub.size and np.any(sub != 0.0):
                cols.append(c)
                subs.append(sub)
        return np.asarray(cols, dtype=int), subs


def cost_piece(data: SDPData, lay: Layout, s: float) -> tuple[Piece, int, float]:
    """Rows ``t = s·(affine)`` (zero cone) of each variable-dependent cost entry; ``t`` count; offset."""
    rows, cols, vals, b = [], [], [], []
    offset, m, nt = 0.0, 0, 0
    for O0, o0, Ov in cost_operators(data):
        # factor part: column c of O0 + Ov L uses the free entries of column c of L
        for c in range(data.r):
            sub = Ov[:, lay.start[c] :]
            nz = np.any(sub != 0.0, axis=1) if sub.size else np.zeros(Ov.shape[0], dtype=bool)
            offset += s * s * float(np.sum(O0[~nz, c] ** 2))
            k = int(nz.sum())
            if not k:
                continue
            ii, jj = np.nonzero(sub[nz])
            rows += [m + ii, m + np.arange(k)]
            cols += [lay.loff[c] + jj, lay.t0 + nt + np.arange(k)]
            vals += [s * sub[nz][ii, jj], -np.ones(k)]
            b.append(-s * O0[nz, c])
            m += k
            nt += k
        # mean part: o0 + Ov v
        nz = np.any(Ov != 0.0, axis=1) if Ov.size else np.zeros(Ov.shape[0], dtype=bool)
        offset += s * s * float(np.sum(o0[~nz] ** 2))
        k = int(nz.sum())
        if k:
            ii, jj = np.nonzero(Ov[nz])
            rows += [m + ii, m + np.arange(k)]
            cols += [jj, lay.t0 + nt + np.arange(k)]
            vals += [s * Ov[nz][ii, jj], -np.ones(k)]
            b.append(-s * o0[nz])
            m += k
            nt += k
    if not m:
        return empty_piece(), 0, offset
    piece = Piece(
        np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), np.concatenate(b), [Cone("zero", m)]
    )
    return piece, nt, offset


def cost_hessian(data: SDPData, lay: Layout, s: float) -> tuple[sp.csc_matrix, np.ndarray, float]:
    """The same cost as :func:`cost_piece` written as ``½xᵀPx + qᵀx + offset`` in the ``(𝐯, l)`` variables.

    The cost is column-separable (column ``c`` of every expression uses only column ``c`` of ``𝐋``), so
    ``P = 2s² blkdiag_c(Σ_ops O_{v,c}ᵀ O_{v,c})`` is block diagonal with one block per column of ``ζ``.
    """
    nvar = lay.t0
    q = np.zeros(nvar)
    offset = 0.0
    blocks: dict[int, np.ndarray] = {}
    vblock = np.zeros((lay.P, lay.P))
    for O0, o0, Ov in cost_operators(data):
        for c in range(data.r):
            sub = Ov[:, lay.start[c] :]
            if sub.size:
                blocks[c] = blocks.get(c, 0.0) + 2.0 * s * s * (sub.T @ sub)
                q[lay.loff[c] : lay.loff[c] + sub.shape[1]] += 2.0 * s * s * (sub.T @ O0[:, c])
            offset += s * s * float(O0[:, c] @ O0[:, c])
        vblock += 2.0 * s * s * (Ov.T @ Ov)
        q[: lay.P] += 2.0 * s * s * (Ov.T @ o0)
        offset += s * s * float(o0 @ o0)
    mats = [sp.csc_matrix(vblock)] + [sp.csc_matrix(blocks[c]) for c in sorted(blocks)]
    P = sp.block_diag(mats, format="csc") if mats else sp.csc_matrix((nvar, nvar))
    return P, q, offset


def mean_piece(blk: SDPBlock, data: SDPData) -> tuple[Piece, str]:
    """(S-10) ``S^pos G_N (x̄^0_N + ℬ_N 𝒵 𝐯) = target`` (own) or ``S^pos G_N ℬ_N 𝒵 𝐯 = 0`` (preserve)."""
    nx = data.nx
    N = data.N
    if blk.role == "own" and blk.mean_target is None:
        return empty_piece(), ""
    Sel = blk.Spos @ blk.G[N]
    Av = Sel @ stage_rows(data.BZ, N, nx)
    if blk.role == "own":
        rhs = blk.mean_target - Sel @ stage_rows(data.xbar0, N, nx)
    else:
        rhs = np.zeros(Sel.shape[0])
    keep = np.any(Av != 0.0, axis=1)
    bad = ~keep & (np.abs(rhs) > 1e-9 * max(1.0, float(np.abs(rhs).max(initial=0.0))))
    if np.any(bad):
        return empty_piece(), (
            f"task '{blk.name}': terminal mean target not reachable (no input influence on component(s) "
            f"{np.flatnonzero(bad).tolist()})"
        )
    Av, rhs = Av[keep], rhs[keep]
    if not Av.shape[0]:
        return empty_piece(), ""
    ii, jj = np.nonzero(Av)
    return Piece(ii, jj, Av[ii, jj], rhs, [Cone("zero", Av.shape[0])]), ""


NORMALIZE_BOUNDS = True  # write bound constraints in units of the bound (conditioning)


def bound_piece(
    Y0: np.ndarray, Yv: np.ndarray, bound: np.ndarray, lay: Layout, kind: str, what: str
) -> tuple[Piece, str]:
    """``(Y0 + Yv 𝐋)(·)ᵀ ⪯ bound`` (kind ``"psd"``) or ``‖Y0 + Yv 𝐋‖_F² ≤ bound`` (kind ``"trace"``).

    Constant columns ``D`` are folded into the bound; infeasible when the bound minus ``D Dᵀ`` is already
    violated (message naming ``what``). For conditioning the constraint is written in units of the bound:
    ``T = bound^{-1/2}``, ``(T Y)(T Y)ᵀ ⪯ I`` (a congruence, same feasible set).
    """
    if NORMALIZE_BOUNDS:
        if kind == "trace":
            sc = 1.0 / math.sqrt(float(bound))
            Y0, Yv, bound = sc * Y0, sc * Yv, np.asarray(1.0)
        else:
            ev, V = np.linalg.eigh(np.atleast_2d(bound))
            if ev.min() > 0:
                T = (V / np.sqrt(ev)) @ V.T
                Y0, Yv, bound = T @ Y0, T @ Yv, np.eye(ev.shape[0])
    cols, subs = lay.var_columns(Yv)
    const = np.setdiff1d(np.arange(Y0.shape[1]), cols)
    D = Y0[:, const]
    ds = Y0.shape[0]
    if kind == "trace":
        rest = float(bound) - float(np.sum(D * D))
        if rest < 0.0:
            return (
                empty_piece(),
                f"{what}: uncontrollable part tr = {float(np.sum(D * D)):.4g} > bound {float(bound):.4g}",
            )
        if not len(cols):
            return empty_piece(), ""
        # SOC rows: [√rest; vec(F_var)], entry (a, q) at row 1 + q·ds + a
        rows, cc, vv = [], [], []
        b = [np.array([math.sqrt(rest)])]
        for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
            ii, jj = np.nonzero(sub)
            rows.append(1 + q * ds + ii)
            cc.append(lay.loff[c] + jj)
            vv.append(-sub[ii, jj])
            b.append(Y0[:, c])
        m = 1 + ds * len(cols)
        return Piece(
            np.concatenate(rows), np.concatenate(cc), np.concatenate(vv), np.concatenate(b), [Cone("soc", m)]
        ), ""
    S = np.atleast_2d(bound) - D @ D.T
    lam = float(np.linalg.eigvalsh(S)[0])
    if lam < -1e-12 * max(1.0, float(np.abs(np.atleast_2d(bound)).max())):
        lmax = float(np.linalg.eigvalsh(D @ D.T)[-1])
        unit = "x the bound" if NORMALIZE_BOUNDS else "(absolute)"
        return empty_piece(), (
            f"{what}: the covariance no input can influence already violates the bound "
            f"(its largest eigenvalue is {lmax:.4g} {unit})"
        )
    k = len(cols)
    if not k:
        return empty_piece(), ""
    if ds == 1:  # SOC ‖F_var‖ ≤ √(bound − ‖D‖²)
        rows, cc, vv = [], [], []
        b = [np.array([math.sqrt(max(float(S[0, 0]), 0.0))])]
        for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
            jj = np.flatnonzero(sub[0])
            rows.append(np.full(jj.shape[0], 1 + q))
            cc.append(lay.loff[c] + jj)
            vv.append(-sub[0, jj])
            b.append(Y0[:, c])
        return Piece(
            np.concatenate(rows),
            np.concatenate(cc),
            np.concatenate(vv),
            np.concatenate(b),
            [Cone("soc", 1 + k)],
        ), ""
    # PSD [[S, F_var], [F_varᵀ, I_k]] in the canonical layout (upper triangle, column-major, √2 off-diagonal)
    M = np.zeros((ds + k, ds + k))
    M[:ds, :ds] = S
    M[:ds, ds:] = Y0[:, cols]
    M[ds:, :ds] = Y0[:, cols].T
    M[ds:, ds:] = np.eye(k)
    b = conic.svec(M)
    rows, cc, vv = [], [], []
    r2 = math.sqrt(2.0)
    for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
        j = ds + q
        ii, jj = np.nonzero(sub)
        rows.append(j * (j + 1) // 2 + ii)
        cc.append(lay.loff[c] + jj)
        vv.append(-r2 * sub[ii, jj])
    return Piece(np.concatenate(rows), np.concatenate(cc), np.concatenate(vv), b, [Cone("psd", ds + k)]), ""


def terminal_piece(blk: SDPBlock, data: SDPData, lay: Layout) -> tuple[Piece, str]:
    """(S-11) for one block."""
    if blk.terminal_bound is None:
        return empty_piece(), ""
    nx, N = data.nx, data.N
    Sel = blk.Spos @ blk.G[N]
    Y0 = Sel @ stage_rows(data.X0, N, nx)
    Yv = Sel @ stage_rows(data.BZ, N, nx)
    return bound_piece(Y0, Yv, blk.terminal_bound, lay, "psd", f"task '{blk.name}' terminal covariance (τ = {N})")


def chance_piece(blk: SDPBlock, t: int, data: SDPData, lay: Layout) -> tuple[Piece, str]:
    """(S-12) (lmax) or the trace SOC for one block and stage ``t``."""
    nx = data.nx
    Sel = blk.chance_sel @ blk.G[t]
    Y0 = Sel @ stage_rows(data.X0, t, nx)
    Yv = Sel @ stage_rows(data.BZ, t, nx)
    what = f"task '{blk.name}' chance constraint at stage τ = {t}"
    if blk.chance_kind == "trace":
        return bound_piece(Y0, Yv, np.asarray(blk.chance_bound), lay, "trace", what)
    return bound_piece(Y0, Yv, blk.chance_bound * np.eye(Sel.shape[0]), lay, "psd", what)


def torque_pieces(td: TorqueData, t: int, j: int, n: int, lay: Layout) -> list[Piece]:
    """(T-1) for stage ``t``, joint ``j``: ``z σ ≤ κ (u_max − |μ|)`` as two second-order cones.

    With ``F = T0_row + Tv_row 𝐋`` (1 x r) and ``μ = u^d + t0 + Tv_row 𝐯``: ``‖F‖/u ≤ κ(1 − sμ/u)/z`` for
    ``s = ±1``, written in units of ``u = u_max,j``. The columns of ``F`` that no variable touches are folded
    into one constant entry ``‖D‖`` (the norm is unchanged). Cone rows: ``[head; ‖D‖/u; F_var/u]``.
    """
    row = t * n + j
    u = float(td.lim.u_max[j])
    z, kap = td.lim.z, td.kappa
    Y0 = td.T0[row : row + 1] / u
    Yv = td.Tv[row : row + 1] / u
    cols, subs = lay.var_columns(Yv)
    const = np.setdiff1d(np.arange(Y0.shape[1]), cols)
    dnorm = float(np.linalg.norm(Y0[0, const]))
    mu0 = (float(td.lim.u_ref[t, j]) + float(td.t0[row])) / u
    vrow = Yv[0, : lay.P]  # mean per unit 𝐯 (in units of u)
    jv = np.flatnonzero(vrow)
    tail_r, tail_c, tail_v = [], [], []
    tail_b = [np.array([dnorm])]
    for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
        jj = np.flatnonzero(sub[0])
        tail_r.append(np.full(jj.shape[0], 2 + q))
        tail_c.append(lay.loff[c] + jj)
        tail_v.append(-sub[0, jj])
        tail_b.append(Y0[0, [c]])
    pieces = []
    for sgn in (1.0, -1.0):
        head_b = np.array([kap / z * (1.0 - sgn * mu0)])
        rows = np.concatenate([np.zeros(jv.shape[0], dtype=int), *tail_r]) if tail_r else np.zeros(jv.shape[0], int)
        cc = np.concatenate([jv, *tail_c]) if tail_c else jv
        vv = np.concatenate([kap * sgn / z * vrow[jv], *tail_v]) if tail_v else kap * sgn / z * vrow[jv]
        b = np.concatenate([head_b, *tail_b])
        pieces.append(Piece(rows.astype(int), cc.astype(int), vv, b, [Cone("soc", b.shape[0])]))
    return pieces


def torque_statistics(td: TorqueData, L: np.ndarray | None, v: np.ndarray | None, N: int, n: int) -> tuple:
    """Mean deviation and standard deviation (N, n) of the total torque for dense ``𝐋``, ``𝐯`` (None: zero)."""
    F = td.T0 if L is None else td.T0 + td.Tv @ L
    mean = td.t0 if v is None else td.t0 + td.Tv @ v
    return mean.reshape(N, n), np.sqrt(np.sum(F * F, axis=1)).reshape(N, n)


def torque_violations(td: TorqueData, mean: np.ndarray, std: np.ndarray, tol: float) -> set[tuple[int, int]]:
    """``(τ, j)`` with ``z σ > κ (u_max − |μ|)`` (relative tolerance ``tol`` of ``u_max``)."""
    mu = np.abs(td.lim.u_ref + mean)
    out = set()
    for t, j in td.lim.candidates():
        u = td.lim.u_max[j]
        if td.lim.z * std[t, j] > td.kappa * (u - mu[t, j]) + tol * u:
            out.add((t, j))
    return out


def piece_rows(pieces: list[Piece]) -> dict[int, tuple[int, int]]:
    """Row range of each piece (by ``id``) in the order :func:`stack_pieces` stacks them."""
    order = {"zero": 0, "nonneg": 1, "soc": 2, "psd": 3}
    out, off = {}, 0
    for p in sorted([p for p in pieces if p.m], key=lambda p: order[p.cones[0].kind]):
        out[id(p)] = (off, off + p.m)
        off += p.m
    return out


def warm_point(
    pieces: list[Piece], prev: tuple[np.ndarray, np.ndarray, dict[int, tuple[int, int]]] | None
) -> dict[str, np.ndarray] | None:
    """Warm start of a constraint-generation round.

    The previous ``x`` and its duals on the rows it had (zero on the rows added since); the slack defaults to
    ``b − Ax`` in the back-end.
    """
    if prev is None:
        return None
    x, y_prev, rows_prev = prev
    rows = piece_rows(pieces)
    y = np.zeros(max((b for _, b in rows.values()), default=0))
    for pid, (a, b) in rows.items():
        if pid in rows_prev:
            pa, pb = rows_prev[pid]
            y[a:b] = y_prev[pa:pb]
    return {"x": x, "y": y}


def stack_pieces(pieces: list[Piece], nvar: int) -> tuple[sp.csc_matrix, np.ndarray, list[Cone]]:
    """Stack pieces in cone order zero, soc, psd (the order every back-end accepts)."""
    order = {"zero": 0, "nonneg": 1, "soc": 2, "psd": 3}
    pieces = sorted([p for p in pieces if p.m], key=lambda p: order[p.cones[0].kind])
    rows, cols, vals, bs, cones = [], [], [], [], []
    off = 0
    for p in pieces:
        rows.append(p.rows + off)
        cols.append(p.cols)
        vals.append(p.vals)
        bs.append(p.b)
        for k in p.cones:
            if cones and k.kind == "zero" and cones[-1].kind == "zero":
                cones[-1] = Cone("zero", cones[-1].dim + k.dim)
            else:
                cones.append(k)
        off += p.m
    if not pieces:
        return sp.csc_matrix((0, nvar)), np.zeros(0), []
    A = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(off, nvar))
    return A.tocsc(), np.concatenate(bs), cones
