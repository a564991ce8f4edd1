"""Two independent paths agree: the production HCC SDPs vs a second implementation written directly in cvxpy.

The second path (``tests/crosscheck_hcc.py``) re-derives docs/method.md sections 1-4 without the production lifting
or assembly code: explicit products ``Φ(t, s)`` for (S-4), the thin exogenous factor (S-5), a full-size
causal ``𝐋_i`` times a 0/1 mask, ``cp.sum_squares`` for (S-9), ``cp.bmat(...) >> 0`` for (S-11)/(S-12) on
*all* chance stages (no constraint generation) and the preservation constraints of §3.5.

What is compared, per registered usable back-end (``clarabel``, ``scs``, ``cvxpy:CLARABEL``):

1. Task-1 optimal cost: the same convex problem on both sides.
2. Task-2 optimal cost **on the same task-1 policy** (the production ``𝐋_1`` is fixed in the cvxpy model):
   isolates the task-2 SDP (preservation, charged pre-stabiliser reaction, null-space basis).
3. Task-2 optimal cost end to end (each path on its own ``𝐋_1``). Under the noise-feedback hierarchy the
   task-2 problem depends on the task-1 *solution*, not only its value: an interior-point stop at relative
   gap 1e-8 fixes ``J_1`` to ~1e-9 but ``𝐋_1`` only to ~2e-6 (measured, ``‖Δ𝐋_1‖/‖𝐋_1‖``), and ``J_2`` moves
   by ~5x that (DIPC N = 30: 9e-6 between the two default-accuracy paths, while check 2 agrees to 7e-9).
   Hence a wider tolerance for this check only.
4. The production policy evaluated in the cvxpy path's model (numpy, no solver): its cost equals the
   production ``objective`` (the reported number is the exact (S-9) value of the returned policy), every
   terminal/chance/preserved constraint holds, and ``𝐋`` is causal.

Tolerances (relative). Interior point (``clarabel``, ``cvxpy:CLARABEL``): 1e-5 for checks 1-2 and 1e-4 for
check 3. Clarabel stops at gap/feasibility 1e-8 of the *equilibrated* problem; in the original units an
accepted production point violates the normalised LMIs by up to ~2e-7 (measured; the back-end's own
acceptance check allows 1e-6) and its cost moves by (sensitivity ~1-3) x that: measured ≤ 4.2e-7 for check 2,
≤ 1.5e-9 for check 1, ≤ 9.1e-6 for check 3. SCS: 1e-4 / 1e-3 (first-order method at the back-end's default
accuracy; measured ≤ 1.8e-6 for checks 1-2 and ≤ 1.4e-5 for check 3). Constraint residuals of the production
solution in check 4, relative to the bound: ``2ε + ε²`` for the point's own verified cone residual ``ε`` (which
the production accepts up to the back-end's ``verify_tol`` or ``accept_tol``), or constraint generation's
``cg_tol`` for a stage it left out (:func:`bound_tolerance`).

The checks that need no production code (the cvxpy model against a Riccati recursion and the lifting against
a direct simulation of the linear recursion) run even when the production modules are missing.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from crosscheck_hcc import (
    blkdiag,
    build_model,
    evaluate_torques,
    lifted_matrices,
    riccati_cost,
    solve_stack_cvxpy,
    tvlqr_gains,
)

from hccbench import registry
from hccbench.conic import make_solver
from hccbench.hcc import build
from hccbench.hcc import config as hcc_config
from hccbench.hcc.history.lifting import build_model as prod_model
from hccbench.hcc.history.solve import solve_sdp
from hccbench.hcc.history.stack import HistoryOptions, solve_stack
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.sim import linearize, psd_factor
from hccbench.taskfile import parse_task_stack, resolve_task

BACKENDS = ("clarabel", "scs", "cvxpy:CLARABEL")
# (same-input, end-to-end) relative cost tolerances; see the module docstring. Constraint residuals: bound_tolerance.
TOL = {"ip": (1e-5, 1e-4), "scs": (1e-4, 1e-3)}


def kind(backend: str) -> str:
    return "scs" if backend.split(":")[-1].lower() == "scs" else "ip"


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-12)


# ----------------------------------------------------------------------------------------- scenarios
@pytest.fixture(scope="module")
def dipc30():
    """DIPC paper scenario, N = 30, chance constraints off."""
    return build_scenario(resolve_task("dipc_paper").with_overrides(hcc={"chance": "off"}))


@pytest.fixture(scope="module")
def dipc10():
    """DIPC paper scenario at N = 10 (reference recomputed over T = 0.33 s), chance constraints on."""
    return build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"chance": "lmax"}))


def ur5_stack(horizon: int = 6):
    """UR5, 2 reachable levels: EE position (3-D) over the elbow height (1-D), chance constraints on."""
    robot = registry.load("robots", "ur5")()
    q0 = robot.q_default
    ee0 = robot.task_value(q0, TaskMapSpec("frame", "ee"))
    el0 = robot.task_value(q0, TaskMapSpec("frame", "elbow", axes=(2,)))
    doc = {
        "stack": {"robot": "ur5", "horizon": horizon, "dt": 0.05},
        "initial": {"q_cov": 1e-3},
        "noise": {"W": 1e-3},
        "hcc": {"chance": "lmax", "hierarchy": "noise"},
        "task": [
            {
                "name": "ee",
                "map": "frame",
                "frame": "ee",
                "goal": list(ee0 + [0.05, -0.04, 0.03]),
                "sigma_d": 4e-4,
                "eps": 0.18,
            },
            {
                "name": "elbow",
                "map": "frame",
                "frame": "elbow",
                "axes": ["z"],
                "goal": list(el0 + [0.05]),
                "sigma_d": 4e-4,
                "eps": 0.06,
            },
        ],
    }
    return parse_task_stack(doc, "<crosscheck>", "ur5_crosscheck", robot=robot), robot


@pytest.fixture(scope="module")
def ur5():
    stack, robot = ur5_stack()
    return build_scenario(stack, robot)


# ------------------------------------------------------------------ checks of the cvxpy path on its own
def test_lifted_matrices_reproduce_the_linear_recursion(dipc30):
    """𝒜 δx_0 + ℬ δ𝐮 + 𝒞 𝐰 from the explicit products equals stepping δx_{τ+1} = Ā δx_τ + B δu_τ + C w_τ."""
    sc = dipc30
    A, B = linearize(sc.plant, sc.X_ref, sc.U_ref)
    K = tvlqr_gains(A, B)
    Abar = A + B @ K
    C = sc.plant.C
    calA, calB, calC = lifted_matrices(Abar, B, C)
    rng = np.random.default_rng(0)
    N, nx, nu = B.shape
    x0, u, w = rng.normal(size=nx), rng.normal(size=(N, nu)), rng.normal(size=(N, C.shape[1]))
    x = [x0]
    for t in range(N):
        x.append(Abar[t] @ x[-1] + B[t] @ u[t] + C @ w[t])
    lifted = calA @ x0 + calB @ u.ravel() + calC @ w.ravel()
    assert np.allclose(lifted, np.concatenate(x), rtol=1e-10, atol=1e-10 * np.abs(lifted).max())
    # strictly block lower triangular: input/noise at s first affects stage s + 1
    for t in range(N + 1):
        assert not np.any(calB[t * nx : (t + 1) * nx, t * nu :])
        assert not np.any(calC[t * nx : (t + 1) * nx, t * C.shape[1] :])


@pytest.mark.parametrize("prestabilize", [False, True])
def test_single_task_without_active_bounds_is_the_lqr_optimum(dipc30, prestabilize):
    """Task 1 alone, chance off, Σ^d x 1e6: the SDP optimum is the Riccati cost with Q_τ = G_τᵀ R_x G_τ.

    Causal disturbance feedback and state feedback are equivalent on the linear model, so the SDP over 𝐋_1
    must reach (and cannot beat) the stochastic LQR cost; with the pre-stabiliser the torque charged to task 1
    is the total one, so the optimum is the same (pure re-parameterisation, docs/method.md 2).
    """
    sc = dipc30
    res = solve_stack_cvxpy(sc, chance="off", prestabilize=prestabilize, n_tasks=1, terminal_scale=1e6)
    assert res[0]["status"] == "optimal"
    A, B = linearize(sc.plant, sc.X_ref, sc.U_ref)
    n, task = sc.robot.n, sc.stack.tasks[0]
    Q = []
    for t in range(sc.N + 1):
        G = sc.robot.task_output_jacobian(sc.X_ref[t, :n], sc.X_ref[t, n:], task.map)
        Q.append(G.T @ task.Rx @ G)
    S0 = np.zeros((2 * n, 2 * n))
    S0[:n, :n] = sc.stack.q_cov
    C = sc.plant.C
    J_lqr = riccati_cost(A, B, Q, task.Ru, S0, C @ sc.stack.W @ C.T)
    assert rel(res[0]["objective"], J_lqr) < 1e-6, (res[0]["objective"], J_lqr)
    assert rel(res[0]["solver_value"], res[0]["objective"]) < 1e-6


def test_terminal_bound_is_met_and_active_with_the_margin(dipc30, mine_dipc30):
    """At the optimum Σ_N ⪯ 0.95 Σ^d (own bound, preserving default), active in every direction on the DIPC;
    task 2 keeps task 1's terminal covariance within Σ^d (preservation)."""
    t1, t2 = dipc30.stack.tasks
    for rec, task in zip(mine_dipc30, (t1, t2), strict=True):
        sig = 0.95 * task.sigma_d
        ev = np.linalg.eigvalsh(sig - rec["cov_N"])
        assert ev.min() > -1e-7 * np.abs(sig).max()
        assert ev.max() < 1e-5 * np.abs(sig).max()  # active: the cost pushes the covariance to the bound
        assert rec["causality"] == 0.0
    ev = np.linalg.eigvalsh(t1.sigma_d - mine_dipc30[1]["cov_N_all"][t1.name])
    assert ev.min() > -1e-7 * np.abs(t1.sigma_d).max()


@pytest.fixture(scope="module")
def mine_dipc30(dipc30):
    res = solve_stack_cvxpy(dipc30, chance="off")
    assert [r["status"] for r in res] == ["optimal", "optimal"]
    return res


# ------------------------------------------------------------------------------- against the production path
def usable(backend: str) -> tuple[bool, str]:
    name = backend.split(":")[0]
    if name not in registry.names("solvers"):
        return False, f"back-end {name!r} not registered"
    for info in registry.info("solvers"):
        if info.name == name:
            return bool(info.usable), info.reason
    return False, "no registry info"


def production(sc, backend: str, options: dict | None = None, accuracy: str = "default"):
    """The production history formulation on a scenario; ``options`` may hold [hcc] keys and solve settings."""
    ok, reason = usable(backend)
    if not ok:
        pytest.skip(f"{backend}: {reason}")
    opts = dict(options or {})
    cfg = {k: opts.pop(k) for k in list(opts) if k in hcc_config.KEYS}
    problem = build.problem(sc, sc.stack.hcc.replace(**cfg) if cfg else None)
    hopts = HistoryOptions.from_mapping({"hierarchy": sc.stack.hcc.hierarchy, **opts})
    return solve_stack(prod_model(problem), make_solver(backend), accuracy=accuracy, options=hopts)


def torques(sol) -> list[tuple[np.ndarray, np.ndarray]]:
    """Production per-task torque contributions ``𝒵_i 𝐋_i``, ``𝒵_i 𝐯_i`` (basis independent)."""
    return [(blkdiag(t.Z) @ t.L, blkdiag(t.Z) @ t.v) for t in sol.tasks]


# Two evaluations of one policy (production lifting, this module's explicit products) agree to rounding: the
# cost bookkeeping check below asserts 1e-9 relative, so 1e-9 is what a covariance may differ by between them.
ROUNDING = 1e-9


def bound_tolerance(task_solution) -> float:
    """Relative violation of an imposed bound that a production task's *accepted* point may show.

    Every bound is imposed in units of itself, ``[[I − D Dᵀ, F], [Fᵀ, I]] ⪰ 0`` (hccbench/hcc/history/assembly.py
    ``bound_piece``; an SOC when the block is 1-D), and the accepted point's cones hold to its verified
    residual ``ε`` (``info["verification"]``: the smallest eigenvalue over all PSD cones, the smallest SOC
    margin), which the production accepts only up to the back-end's ``verify_tol`` x max(1, ‖b‖∞) (optimal:
    1e-6 for Clarabel) or ``accept_tol`` x that (inaccurate: 1e-5). ``M + εI ⪰ 0`` gives, by the Schur
    complement, ``D Dᵀ + F Fᵀ ⪯ (1 + ε)² I``: the bound is met to ``2ε + ε²`` relative. A chance stage that
    constraint generation left out holds only to its ``cg_tol`` (1e-6 relative, ``solve_sdp``). Measured on
    the DIPC, N = 10, chance_margin 1 (AMD EPYC, Haswell kernel): ε = 6.5e-7 on task 2, violation 1.29e-6
    = 2ε; a 1 % error of the production's covariance (1e-2) stays far outside.
    """
    ver = task_solution.info.get("verification") or {}
    eps = max(0.0, -float(ver.get("psd_min_eig", 0.0)), -float(ver.get("soc_min", 0.0)))
    cg_tol = float(inspect.signature(solve_sdp).parameters["cg_tol"].default)
    return max(cg_tol, 2.0 * eps + eps**2) + ROUNDING


def check_production_solution(sc, sol, chance: bool, margin: float, chance_margin: float, prestabilize: bool = True):
    """Check 4: the production policy in the cvxpy path's model (cost bookkeeping, constraints, causality)."""
    m = build_model(sc, prestabilize)
    tasks = sc.stack.tasks
    ev = evaluate_torques(m, sc, torques(sol))
    for i, (e, t) in enumerate(zip(ev, sol.tasks, strict=True)):
        assert rel(e["objective"], t.objective) < 1e-9, (t.name, e["objective"], t.objective)
        assert e["causality"] == 0.0, t.name
        tol_res = bound_tolerance(t)
        for j in range(i + 1):
            tj = tasks[j]
            bound = (margin if j == i else 1.0) * tj.sigma_d
            ev_b = np.linalg.eigvalsh(bound - e["cov_N_all"][tj.name])
            # Σ ⪯ (1 + tol)·bound implies eig(bound − Σ) ≥ −tol·λ_max(bound)
            assert ev_b.min() > -tol_res * np.linalg.eigvalsh(bound)[-1], (t.name, tj.name, ev_b, tol_res)
            assert np.allclose(e["mean_N_all"][tj.name], m.target_offset[j], atol=1e-7)
            if chance:
                c = (chance_margin if j == i else 1.0) * m.c[j]
                worst = e["lmax_all"][tj.name][1:-1].max()
                assert worst <= c * (1 + tol_res), (t.name, tj.name, worst, c, tol_res)


def compare(
    sc, backend, chance: str, mine, options=None, chance_margin: float = 1.0, accuracy="default", prestabilize=True
):
    sol = production(sc, backend, options, accuracy)
    assert sol.status == "ok", (sol.status, sol.message)
    same, e2e = TOL[kind(backend)]
    names = [t.name for t in sol.tasks]
    assert names == [t.name for t in sc.stack.tasks]
    # 1. task 1
    assert rel(mine[0]["objective"], sol.tasks[0].objective) < same, (mine[0]["objective"], sol.tasks[0].objective)
    # 2. task 2 on the production task-1 policy
    fixed = solve_stack_cvxpy(
        sc, chance=chance, chance_margin=chance_margin, fixed=[torques(sol)[0]], prestabilize=prestabilize
    )
    assert fixed[1]["status"] in ("optimal", "optimal_inaccurate"), fixed[1]["status"]
    assert rel(fixed[1]["objective"], sol.tasks[1].objective) < same, (fixed[1]["objective"], sol.tasks[1].objective)
    # 3. end to end
    assert rel(mine[1]["objective"], sol.tasks[1].objective) < e2e, (mine[1]["objective"], sol.tasks[1].objective)
    # 4. the production solution, evaluated independently
    check_production_solution(sc, sol, chance == "lmax", sc.stack.hcc["margin"], chance_margin, prestabilize)
    return sol


def test_prestabiliser_gains_agree(dipc30):
    A, B = linearize(dipc30.plant, dipc30.X_ref, dipc30.U_ref)
    K = tvlqr_gains(A, B)
    Kp = prod_model(build.problem(dipc30)).K_pre
    assert np.abs(K - Kp).max() < 1e-9 * np.abs(K).max()


@pytest.mark.parametrize("backend", BACKENDS)
def test_dipc_n30_chance_off_costs_agree(dipc30, mine_dipc30, backend):
    compare(dipc30, backend, "off", mine_dipc30)


@pytest.fixture(scope="module")
def mine_dipc10(dipc10):
    # the production default applies the own-task margin to the own chance bound too (chance_margin = margin)
    res = solve_stack_cvxpy(dipc10, chance="lmax", chance_margin=dipc10.stack.hcc["margin"])
    assert [r["status"] for r in res] == ["optimal", "optimal"]
    return res


@pytest.mark.parametrize("backend", BACKENDS)
def test_dipc_n10_chance_on_costs_agree(dipc10, mine_dipc10, backend):
    compare(dipc10, backend, "lmax", mine_dipc10, chance_margin=dipc10.stack.hcc["margin"])


def test_dipc_n10_chance_on_without_chance_margin_agrees(dipc10):
    """docs/method.md's literal definition (margin on the terminal bound only): ``chance_margin = 1``.

    Task 1's chance constraints are then active at ``c_1`` on every stage 1..N−1 and task 2 must preserve them
    at the same ``c_1``: ``𝐋_2 = 0`` sits on the boundary of nine active LMIs and both paths stop
    ``inaccurate`` on task 2 with Clarabel (measured). Checked here: task 1, and task 2 on the same task-1
    policy, where the cvxpy path reaches ``optimal``.
    """
    sol = production(dipc10, "clarabel", {"chance_margin": 1.0})
    assert sol.status == "ok", (sol.status, sol.message)
    mine = solve_stack_cvxpy(dipc10, chance="lmax", chance_margin=1.0, n_tasks=1)
    assert rel(mine[0]["objective"], sol.tasks[0].objective) < TOL["ip"][0]
    fixed = solve_stack_cvxpy(dipc10, chance="lmax", chance_margin=1.0, fixed=[torques(sol)[0]])
    assert fixed[1]["status"] == "optimal", fixed[1]["status"]
    # An accepted "inaccurate" production point violates the preserved task-1 chance LMIs by up to its
    # accept_tol (1e-5; measured 6.9e-6), which lowers its cost by the same relative order (measured 7.7e-6).
    inaccurate = sol.tasks[1].status == "inaccurate"
    tol = 1e-4 if inaccurate else TOL["ip"][0]
    assert rel(fixed[1]["objective"], sol.tasks[1].objective) < tol, (fixed[1]["objective"], sol.tasks[1].objective)
    check_production_solution(dipc10, sol, True, dipc10.stack.hcc["margin"], 1.0)


def test_hcc_controller_reports_the_same_costs_and_predictions(dipc30, mine_dipc30):
    """The ``hcc`` controller plugin: per-task objectives and terminal position covariance predictions.

    The predictions of the executed closed loop are compared with the cvxpy path's model evaluated on the same
    policy (tight), the objectives with the cvxpy optimum (tolerances as above).
    """
    ctrl = registry.load("controllers", "hcc")()
    pol = ctrl.prepare(dipc30, make_solver("clarabel"))
    assert pol.status == "ok", pol.message
    names = [t.name for t in dipc30.stack.tasks]
    J = [pol.report.level(nm).objective for nm in names]
    assert rel(J[0], mine_dipc30[0]["objective"]) < TOL["ip"][0]
    assert rel(J[1], mine_dipc30[1]["objective"]) < TOL["ip"][1]
    sol = production(dipc30, "clarabel")
    assert [t.objective for t in sol.tasks] == J  # the controller runs the same deterministic solve
    final = evaluate_torques(build_model(dipc30), dipc30, torques(sol))[-1]["cov_N_all"]
    for task in dipc30.stack.tasks:
        ni = task.dim
        pred = pol.predictions[task.name].cov[-1][:ni, :ni]
        assert np.allclose(pred, final[task.name], rtol=1e-8, atol=1e-10 * np.abs(task.sigma_d).max())


def test_dipc_n30_without_prestabiliser_agrees():
    """Pre-stabilisation off on both sides (DIPC, N = 30, chance off; Clarabel).

    Task 1 reaches the same optimum as with the pre-stabiliser up to the open-loop conditioning (measured
    3e-7 apart), but task 2 is a different problem (measured 1246 vs 95216): under the noise-feedback hierarchy
    ``K^pre`` is part of the fixed task-1 policy and reacts to task 2's torque outside task 2's null space.
    """
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(hcc={"chance": "off", "prestabilize": False}))
    mine = solve_stack_cvxpy(sc, chance="off", prestabilize=False)
    assert [r["status"] for r in mine] == ["optimal", "optimal"]
    compare(sc, "clarabel", "off", mine, prestabilize=False)


@pytest.fixture(scope="module")
def mine_ur5(ur5):
    res = solve_stack_cvxpy(ur5, chance="lmax", chance_margin=ur5.stack.hcc["margin"])
    assert [r["status"] for r in res] == ["optimal", "optimal"]
    return res


@pytest.mark.parametrize("backend", BACKENDS)
def test_ur5_two_levels_chance_on_costs_agree(ur5, mine_ur5, backend):
    compare(ur5, backend, "lmax", mine_ur5, chance_margin=ur5.stack.hcc["margin"])


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["clarabel", "scs"])
def test_dipc_n30_chance_on_costs_agree(backend):
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(hcc={"chance": "lmax"}))
    mine = solve_stack_cvxpy(sc, chance="lmax", chance_margin=sc.stack.hcc["margin"])
    assert [r["status"] for r in mine] == ["optimal", "optimal"]
    compare(sc, backend, "lmax", mine, chance_margin=sc.stack.hcc["margin"])


def test_psd_factor_is_thin(dipc30):
    """The exogenous factor has exactly r_0 + N n_w columns (no zero columns, docs/method.md 2)."""
    m = build_model(dipc30)
    assert m.Azeta.shape[1] == psd_factor(dipc30.stack.q_cov).shape[1] + dipc30.N * psd_factor(dipc30.stack.W).shape[1]
    assert np.linalg.norm(m.Azeta, axis=0).min() > 0
