"""Does HCC keep its covariance promise on the nonlinear robot? (issue 9; ``reports/promise``).

``python -m hccbench.promise --samples 1000 --seeds 0,1 --out reports/promise`` runs every HCC variant on every
built-in scenario with the same noise banks (common random numbers: one bank per seed shared by every
variant), and writes ``promise.json`` (every number), ``README.md`` (the tables) and ``promise.png`` (the plot).

Per scenario, variant and task:

* the promise-kept ratio ``λ_max(Σ̂_{i,N}, Σ^d_i)`` of the nonlinear Monte-Carlo (all seeds pooled) with its 95 %
  percentile-bootstrap interval (:mod:`hccbench.metrics`), and per seed;
* the same ratio for the *linear* model: exact (``pred``, from the policy's predictions) and by Monte-Carlo on
  the linear model (S-2) with the linearised task outputs (S-3) along the variant's own linearisation and the
  same noise (interval shown);
* the empirical chance level ``min_τ P̂(‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i)`` on the nonlinear plant over the stages the
  variant constrains (``1..N−1``, or ``1..N`` with a terminal chance constraint) with its Clopper-Pearson
  interval, and over ``1..N``;
* the hierarchy-violation fraction ``HV_frac`` (docs/method.md 7) against plain ``hcc``'s (the paper's, same horizon);
* the preparation (solve) time and the extra time over the variant's base formulation.

The iteration of ``hcc-iter`` uses its own noise bank (:data:`hccbench.iteration.ITERATION_SEED`), never an
evaluation bank. The history formulation (``hcc``) runs at ``N = 10`` on the arm stacks (its O(N²) SDP at the
stacks' ``N = 30`` takes minutes per solve and is infeasible or diverges there, see the README); every other
variant runs at the stack's own horizon too.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hccbench.controller import Policy
from hccbench.metrics import clopper_pearson, largest_generalized_eig, run_metrics, unbiased_covariance
from hccbench.results import ControllerRun
from hccbench.scenario import Scenario, build_scenario
from hccbench.sim import BatchPolicy, NoiseBank, Plant, Rollouts, linearize, psd_factor, rollout
from hccbench.taskfile import resolve_task

LEVEL = 0.95
N_BOOT = 1000


# ================================================================================================ variants
@dataclass(frozen=True)
class Variant:
    """One HCC variant of the report.

    Attributes:
        key: Short identifier (CLI ``--variants``, JSON).
        label: Table label.
        controller: ``hcc``, ``hcc-sf``, ``hcc-fast`` or ``hcc-iter``.
        settings: Controller settings.
        family: ``"history"`` (solves the history-feedback SDP) or ``"state"`` (per-stage formulation).
        base: Key of the variant whose solve this one extends (extra time is measured against it).
        note: One line for the table of variants.
    """

    key: str
    label: str
    controller: str
    settings: dict[str, Any]
    family: str
    base: str
    note: str


_H = {"null_level": 0.0, "terminal_chance": "stack"}  # history bases: no null level, the stack's chance stages
VARIANTS: tuple[Variant, ...] = (
    Variant(
        "hcc",
        "hcc (reconstruction)",
        "hcc",
        {"execution": "reconstruction"},
        "history",
        "hcc",
        "the paper's HCC: history feedback, noise hierarchy, disturbance reconstruction (P-38)",
    ),
    Variant(
        "hcc-markov",
        "hcc (markov)",
        "hcc",
        {"execution": "markov"},
        "history",
        "hcc",
        "the same SDP solution executed as Markov state feedback (docs/method.md 5)",
    ),
    Variant(
        "hcc-sf",
        "hcc-sf",
        "hcc-sf",
        {"hierarchy": "state"},
        "state",
        "hcc-sf",
        "per-stage covariance SDP, state-feedback hierarchy (docs/method.md 11)",
    ),
    Variant(
        "hcc-fast",
        "hcc-fast",
        "hcc-fast",
        {"hierarchy": "state"},
        "state",
        "hcc-fast",
        "the hcc-sf problem by the Riccati dual method (SDP fallback)",
    ),
    Variant(
        "iter-hcc-relin",
        "hcc-iter[hcc recon, re-linearise only]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", "correction": "none", "tol": 0.0, "iterations": 3, **_H},
        "history",
        "hcc",
        "docs/method.md 5's iterative covariance steering: re-linearise about the closed-loop mean",
    ),
    Variant(
        "iter-hcc",
        "hcc-iter[hcc recon, empirical]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", **_H},
        "history",
        "hcc",
        "the paper's hcc with the bounds corrected by the measured model error",
    ),
    Variant(
        "iter-hcc-curv",
        "hcc-iter[hcc recon, curvature]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", "curvature": True, **_H},
        "history",
        "hcc",
        "the paper's hcc with the bounds corrected by the second-order curvature term",
    ),
    Variant(
        "iter-hcc-markov",
        "hcc-iter[hcc markov, empirical]",
        "hcc-iter",
        {"base": "hcc", "execution": "markov", **_H},
        "history",
        "hcc-markov",
        "history feedback executed as Markov state feedback, bounds corrected",
    ),
    Variant(
        "iter-sf",
        "hcc-iter[hcc-sf, empirical]",
        "hcc-iter",
        {"base": "hcc-sf"},
        "state",
        "hcc-sf",
        "the default configuration on the hcc-sf SDP",
    ),
    Variant(
        "iter-fast-nonull",
        "hcc-iter[hcc-fast, no null level]",
        "hcc-iter",
        {"base": "hcc-fast", "null_level": 0.0},
        "state",
        "hcc-fast",
        "ablation: the default without the residual null-space level",
    ),
    Variant(
        "iter-fast-curv",
        "hcc-iter[hcc-fast, curvature]",
        "hcc-iter",
        {"base": "hcc-fast", "curvature": True},
        "state",
        "hcc-fast",
        "the default with the curvature correction instead of the empirical one",
    ),
    Variant(
        "hcc-iter",
        "hcc-iter (default)",
        "hcc-iter",
        {},
        "state",
        "hcc-fast",
        "the default: hcc-fast, empirical correction, null-space level, terminal chance where solvable",
    ),
)
VARIANT_BY_KEY = {v.key: v for v in VARIANTS}
DEFAULT_VARIANT = "hcc-iter"
PLAIN_HCC = "hcc"

#: Scenario -> horizons per family (the history formulation at N = 10 on the arm stacks).
SCENARIOS: dict[str, dict[str, tuple[int, ...]]] = {
    "dipc_paper": {"history": (30,), "state": (30,)},
    "dipc_gentle": {"history": (30,), "state": (30,)},
    "dipc_paper_long": {"history": (60,), "state": (60,)},
    "panda_reach": {"history": (10,), "state": (10, 30)},
    "ur5_reach": {"history": (10,), "state": (10, 30)},
    "z1_reach": {"history": (10,), "state": (10, 30)},
}


# ================================================================================================ linear model
def linear_rollout(
    plant: Plant, policy: BatchPolicy, X_lin: np.ndarray, U_lin: np.ndarray, X0: np.ndarray, bank: NoiseBank
) -> Rollouts:
    """Run a batch policy on the linear model (S-2) along ``(X_lin, U_lin)`` with the bank's noise.

    ``x_{k+1} = x̄_{k+1} + A_k (x_k − x̄_k) + B_k (u_k − ū_k) + C w_k`` with the exact Jacobians of the
    discrete map (:func:`hccbench.sim.linearize`); the policy's ``observe`` sees the linear states.
    """
    A, B = linearize(plant, X_lin, U_lin)
    S, n2 = X0.shape
    N = U_lin.shape[0]
    X = np.empty((S, N + 1, n2))
    U = np.zeros((S, N, n2 // 2))
    X[:, 0] = X0
    Wh = psd_factor(plant.W)
    C = plant.C
    policy.reset(X0.copy())
    for k in range(N):
        Uk = np.asarray(policy.act(k, X[:, k]), dtype=float)
        U[:, k] = Uk
        w = bank.xi[:, k, : Wh.shape[1]] @ Wh.T
        Xn = X_lin[k + 1] + (X[:, k] - X_lin[k]) @ A[k].T + (Uk - U_lin[k]) @ B[k].T + w @ C.T
        policy.observe(k, X[:, k], Uk, Xn)
        X[:, k + 1] = Xn
    return Rollouts(X, U, np.zeros(S, dtype=bool), np.zeros((S, N), dtype=int))


def linear_task_states(sc: Scenario, X_lin: np.ndarray, X: np.ndarray) -> list[np.ndarray]:
    """Linearised task states ``h_i(x̄_τ) + G_{i,τ} (x_τ − x̄_τ)`` (S-3) of states ``X`` (S, N+1, 2n).

    The task outputs of the linear model: with the true ``g_i`` instead, the curvature of the task maps would
    enter the "linear" column (measured: 3.5x the bound on the Panda's end effector, whose joint spread the
    linear optimum leaves large in directions the linearised output does not see).
    """
    from hccbench.hcc.build import task_output_maps

    out = []
    for tk in sc.stack.tasks:
        G, h, _ = task_output_maps(sc.robot, X_lin, tk.map)
        out.append(h[None] + np.einsum("tij,stj->sti", G, X - X_lin[None]))
    return out


def policy_linearisation(policy: BatchPolicy) -> tuple[np.ndarray, np.ndarray]:
    """The linearisation trajectory a policy was built on (``HistoryPolicy.model`` or ``X_ref/U_ref``)."""
    model = getattr(policy, "model", None)
    if model is not None and hasattr(model, "x_ref"):
        return np.asarray(model.x_ref), np.asarray(model.u_ref)
    return np.asarray(policy.X_ref), np.asarray(policy.U_ref)  # type: ignore[attr-defined]


def _concat(ros: list[Rollouts]) -> Rollouts:
    return Rollouts(
        np.concatenate([r.X for r in ros]),
        np.concatenate([r.U for r in ros]),
        np.concatenate([r.diverged for r in ros]),
        np.concatenate([r.clipped for r in ros]),
    )


# ================================================================================================ one cell
def prepare_variant(sc: Scenario, v: Variant, memo: dict[str, Any]) -> tuple[Policy, float]:
    """Prepare a variant's policy (plain ``hcc`` through the same solve as iteration 0 of ``hcc-iter``)."""
    from hccbench.conic import make_solver

    solver = make_solver("clarabel")
    t0 = time.perf_counter()
    if v.controller == "hcc":
        from hccbench import iteration as it

        s = it.IterSettings(
            base="hcc", execution=v.settings["execution"], null_level=0.0, terminal_chance="stack"
        ).check()
        eps, _, _ = it.base_radii(sc)
        bounds = [np.asarray(t.sigma_d, dtype=float) for t in sc.stack.tasks]
        sol = it.solve_base(sc, sc.X_ref, sc.U_ref, bounds, eps, sc.terminal_targets(), solver, s, None, memo)
        info = {"solve_time": sol.solve_time, "cached": sol.cached, **sol.info}
        pol = Policy(sol.policy, sol.status, dict(sol.predictions), info, sol.message)
        return pol, sol.solve_time
    from hccbench import registry

    ctrl = registry.load("controllers", v.controller)(**v.settings)
    if v.controller == "hcc-iter":
        ctrl.memo = memo  # type: ignore[attr-defined]
    pol = ctrl.prepare(sc, solver)
    return pol, time.perf_counter() - t0


def _task_row(
    sc: Scenario, metr: dict[str, Any], lin: dict[str, Any] | None, per_seed: list[dict[str, float]], stages: list[int]
) -> dict[str, Any]:
    rows = {}
    for tk in sc.stack.tasks:
        t = tk.name
        ch = metr.get(f"{t}.chance") or []
        used = int(metr.get("used") or 0)
        con = [ch[s - 1] for s in stages if s - 1 < len(ch)]
        cmin = min(con) if con else None
        cp = clopper_pearson(int(round(cmin * used)), used, LEVEL) if cmin is not None and used else None
        rows[t] = {
            "promise": metr.get(f"{t}.promise"),
            "promise_ci": metr.get(f"{t}.promise.ci"),
            "promise_seeds": [p.get(t) for p in per_seed],
            "pred_promise": metr.get(f"{t}.pred_promise"),
            "lin_promise": None if lin is None else lin.get(f"{t}.promise"),
            "lin_promise_ci": None if lin is None else lin.get(f"{t}.promise.ci"),
            "chance_constrained": cmin,
            "chance_constrained_ci": None if cp is None else [float(cp[0]), float(cp[1])],
            "chance_constrained_stage": stages[int(np.argmin(con))] if con else None,
            "chance_all": metr.get(f"{t}.chance_min"),
            "chance_all_stage": metr.get(f"{t}.chance_min_stage"),
            "eta": float(tk.eta),
            "l2_target": metr.get(f"{t}.l2_target"),
            "e_mean": metr.get(f"{t}.e_mean"),
        }
    return rows


def run_cell(
    name: str, N: int, v: Variant, seeds: list[int], samples: int, memo: dict[str, Any], sc: Scenario
) -> dict[str, Any]:
    """Prepare one variant on one scenario and evaluate it on every seed's bank (nonlinear and linear)."""
    t0 = time.perf_counter()
    pol, prep = prepare_variant(sc, v, memo)
    out: dict[str, Any] = {
        "scenario": name,
        "N": N,
        "variant": v.key,
        "status": pol.status,
        "message": pol.message,
        "prepare_time": prep,
    }
    info = pol.info or {}
    if v.controller == "hcc-iter":  # the iteration's diagnostics (hccbench.controllers.hcc_iter)
        info = pol.report.details.get("iteration", {}) if pol.report is not None else {}
        out["iterations"] = info.get("iterations")
        out["chosen"] = info.get("chosen")
        out["stop"] = info.get("stop")
        out["promise_per_iteration"] = info.get("promise_per_iteration")
        out["solve_times"] = info.get("solve_times")
        out["cached"] = [any(a.get("cached") for a in it.get("attempts", [])) for it in info.get("iterates", [])]
        out["terminal_chance"] = info.get("terminal_chance")
        out["iter_time"] = info.get("time")
        out["bounds"] = [it.get("bounds") for it in info.get("iterates", [])]
        out["iterates"] = info.get("iterates")
    else:
        out["solve_times"] = [prep]
        out["cached"] = [bool(info.get("cached", False))]
        out["terminal_chance"] = bool(sc.stack.hcc.get("terminal_chance", False))
    if pol.status != "ok" or pol.policy is None:
        out["time"] = time.perf_counter() - t0
        return out
    stages = list(range(1, N)) + ([N] if out["terminal_chance"] else [])
    ros, lros, per_seed = [], [], []
    Xl, Ul = policy_linearisation(pol.policy)
    for seed in seeds:
        bank = sc.bank(seed, samples)
        X0 = sc.initial_states(bank)
        ro = rollout(sc.plant, pol.policy, X0, bank, sc.N, sc.torque_limit)
        ros.append(ro)
        lros.append(linear_rollout(sc.plant, pol.policy, Xl, Ul, X0, bank))
        keep = ~ro.diverged
        ts = sc.task_states(ro.X[keep])
        per_seed.append(
            {
                tk.name: (
                    float(largest_generalized_eig(unbiased_covariance(ts[i][:, -1, : tk.dim]), tk.sigma_d))
                    if keep.sum() >= 2
                    else None
                )
                for i, tk in enumerate(sc.stack.tasks)
            }
        )
    ro_all, lro_all = _concat(ros), _concat(lros)
    run = ControllerRun(v.label, v.controller, "clarabel", "ok", rollouts=ro_all, predictions=dict(pol.predictions))
    run.task_states = sc.task_states(ro_all.X)
    metr = run_metrics(sc, run, n_boot=N_BOOT, seed=0)
    lrun = ControllerRun(v.label + " (linear)", v.controller, "clarabel", "ok", rollouts=lro_all)
    lrun.task_states = linear_task_states(sc, Xl, lro_all.X)
    lin = run_metrics(sc, lrun, n_boot=N_BOOT, seed=0)
    out["samples"] = int(metr["samples"])
    out["diverged"] = int(metr["diverged"])
    out["tasks"] = _task_row(sc, metr, lin, per_seed, stages)
    out["hv"] = {
        k[len("hv_frac.") :]: {"frac": metr[k], "ci": metr.get(k + ".ci")}
        for k in metr
        if k.startswith("hv_frac.") and not k.endswith((".ci", ".ci_method"))
    }
    out["time"] = time.perf_counter() - t0
    return out


# ================================================================================================ campaign
def cells(scenarios: list[str], variants: list[str]) -> list[tuple[str, int, Variant]]:
    """Every (scenario, horizon, variant) of the report, in order."""
    out = []
    for name in scenarios:
        fam = SCENARIOS[name]
        horizons = sorted({N for hs in fam.values() for N in hs})
        for N in horizons:
            for key in variants:
                v = VARIANT_BY_KEY[key]
                if N in fam[v.family]:
                    out.append((name, N, v))
    return out


def _load(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"cells": []}


def _save(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_jsonable))
    tmp.replace(path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def run_campaign(
    scenarios: list[str], variants: list[str], seeds: list[int], samples: int, out: Path, resume: bool = True
) -> dict[str, Any]:
    """Run (or resume) every cell; the JSON is rewritten after each cell."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "promise.json"
    data = _load(path) if resume else {"cells": []}
    data.setdefault("cells", [])
    data["seeds"], data["samples"] = seeds, samples
    done = {(c["scenario"], c["N"], c["variant"]) for c in data["cells"]}
    memos: dict[tuple[str, int], dict[str, Any]] = {}
    scs: dict[tuple[str, int], Scenario] = {}
    for name, N, v in cells(scenarios, variants):
        if (name, N, v.key) in done:
            continue
        key = (name, N)
        if key not in scs:
            scs[key] = build_scenario(resolve_task(name).with_overrides(horizon=N))
        print(f"[promise] {name} N={N} {v.key} ...", flush=True)
        cell = run_cell(name, N, v, seeds, samples, memos.setdefault(key, {}), scs[key])
        worst = max((r["promise"] or math.inf) for r in cell.get("tasks", {"-": {"promise": None}}).values())
        print(f"[promise]   {cell['status']} worst ratio {worst:.3g}, {cell['time']:.0f} s", flush=True)
        data["cells"].append(cell)
        _save(path, data)
    return data


# ================================================================================================ report
def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def _ci(ci: Any, nd: int = 3) -> str:
    if not ci:
        return "–"
    return f"[{_fmt(ci[0], nd)}, {_fmt(ci[1], nd)}]"


def _cell(data: dict[str, Any], name: str, N: int, key: str) -> dict[str, Any] | None:
    for c in data["cells"]:
        if c["scenario"] == name and c["N"] == N and c["variant"] == key:
            return c
    return None


def _median(x: list[float]) -> float | None:
    x = [float(v) for v in x if v is not None]
    return float(np.median(x)) if x else None


def standalone_time(c: dict[str, Any]) -> float:
    """Preparation time of a cell as if run alone: wall time plus the solves it took from the shared memo."""
    cached = sum(
        float(a.get("time", 0.0)) for it in (c.get("iterates") or []) for a in it.get("attempts", []) if a.get("cached")
    )
    return float(c.get("prepare_time") or 0.0) + cached


def base_time(data: dict[str, Any], c: dict[str, Any]) -> float | None:
    """Time of the base formulation solved once.

    hcc-iter's own first solve (same run, same machine load), else the base variant's preparation.
    """
    its = c.get("iterates") or []
    if its and its[0].get("attempts"):
        return float(its[0]["attempts"][0].get("time", 0.0))
    b = _cell(data, c["scenario"], c["N"], VARIANT_BY_KEY[c["variant"]].base)
    return None if b is None or b.get("status") != "ok" else standalone_time(b)


def extra_time(data: dict[str, Any], c: dict[str, Any]) -> float | None:
    """Stand-alone preparation time of a cell minus the time of its base formulation solved once."""
    v = VARIANT_BY_KEY[c["variant"]]
    if v.key == v.base:
        return 0.0
    b = base_time(data, c)
    return None if b is None else standalone_time(c) - b


def own_horizon(name: str) -> int:
    """The horizon of a built-in stack's task file."""
    return int(resolve_task(name).horizon)


def targets(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The target checks of issue 9, per task.

    * the default variant on every scenario at the stack's own horizon: ratio ≤ 1.1 and the constrained chance
      level ≥ η − ½ (its 95 % interval width);
    * the paper's history-feedback ``hcc`` (reconstruction execution) with the promise correction on the DIPC
      paper scenario: ratio ≤ 1.5.
    """
    out = []
    for c in data["cells"]:
        if c.get("status") != "ok" or "tasks" not in c:
            continue
        if c["variant"] == DEFAULT_VARIANT and c["N"] == own_horizon(c["scenario"]):
            lim = 1.1
        elif c["variant"] == "iter-hcc" and c["scenario"] == "dipc_paper" and c["N"] == own_horizon("dipc_paper"):
            lim = 1.5
        else:
            continue
        plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
        for t, r in c["tasks"].items():
            ch, ci = r["chance_constrained"], r["chance_constrained_ci"]
            half = (ci[1] - ci[0]) / 2 if ci else 0.0
            out.append(
                {
                    "scenario": c["scenario"],
                    "N": c["N"],
                    "variant": c["variant"],
                    "task": t,
                    "promise": r["promise"],
                    "promise_ci": r["promise_ci"],
                    "limit": lim,
                    "promise_ok": r["promise"] is not None and r["promise"] <= lim,
                    "chance": ch,
                    "chance_ok": ch is not None and ch >= r["eta"] - half,
                    "eta_minus_half": r["eta"] - half,
                    "plain": None if plain is None or plain.get("status") != "ok" else plain["tasks"][t]["promise"],
                    "diverged": f"{c.get('diverged', 0)}/{c.get('samples', 0)}",
                }
            )
    for c in data["cells"]:  # variants that failed outright at the own horizon count as misses
        if c["variant"] == DEFAULT_VARIANT and c["N"] == own_horizon(c["scenario"]) and c.get("status") != "ok":
            out.append(
                {
                    "scenario": c["scenario"],
                    "N": c["N"],
                    "variant": c["variant"],
                    "task": "(all)",
                    "promise": None,
                    "promise_ci": None,
                    "limit": 1.1,
                    "promise_ok": False,
                    "chance": None,
                    "chance_ok": False,
                    "eta_minus_half": None,
                    "plain": None,
                }
            )
    return out


def _hv_mark(hv: dict[str, Any], ref: float | None) -> str:
    """✓ not worse than plain hcc's, ≈ worse but plain hcc's value inside this interval, ✗ worse."""
    if ref is None or hv.get("frac") is None:
        return ""
    if hv["frac"] <= ref:
        return " ✓"
    ci = hv.get("ci")
    return " ≈" if ci and ci[0] <= ref else " ✗"


def _hv_line(data: dict[str, Any], c: dict[str, Any]) -> str:
    plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
    parts = []
    for pair, hv in (c.get("hv") or {}).items():
        ref = None
        if plain is not None and plain.get("status") == "ok":
            ref = plain["hv"].get(pair, {}).get("frac")
        mark = _hv_mark(hv, ref)
        parts.append(f"{pair}: {_fmt(hv['frac'])} {_ci(hv['ci'])} (hcc {_fmt(ref)}){mark}")
    return "<br>".join(parts) if parts else "–"


def render_readme(data: dict[str, Any], out: Path, command: str) -> str:
    """The README of the report (every number from ``data``)."""
    L: list[str] = []
    seeds, samples = data.get("seeds", []), data.get("samples")
    L.append("# Does HCC keep its covariance promise on the nonlinear robot? (issue 9)\n")
    L.append(
        "Generated by `hccbench.promise` — do not edit by hand; every number is computed from `promise.json` "
        "(written by the same command). Derivations and the choice of the default: `docs/promise.md`.\n"
    )
    L.append("| | |\n|---|---|")
    L.append(f"| command | `{command}` |")
    L.append(f"| Monte-Carlo runs | {samples} per seed and variant, seeds {seeds} (pooled: {samples * len(seeds)}) |")
    L.append("| noise banks | common random numbers: one bank per seed shared by every variant of a scenario |")
    L.append(
        "| hcc-iter's own bank | seed 7919000, 1000 runs (never an evaluation bank: no optimising on the "
        "evaluation samples) |"
    )
    L.append("| SDP back-end | `clarabel` |")
    L.append(f"| git commit | `{data.get('commit', '?')}` |")
    L.append(f"| machine | {data.get('machine', '?')} (2 cores shared with other jobs: times are noisy) |")
    L.append(f"| wall time of the campaign | {_fmt(data.get('wall_time'), 4)} s |")
    L.append(
        "| intervals | 95 %: promise ratios percentile bootstrap over runs (1000 resamples); chance levels "
        "Clopper-Pearson; HV_frac Clopper-Pearson |\n"
    )
    L.append("## Which guarantee holds on which model\n")
    L.append(
        "* **Linear model (S-2) along the linearisation trajectory — guaranteed.** Every HCC variant's SDP "
        "constrains the *linearised* terminal task covariance `G Σ_N Gᵀ ⪯ Σ^d` and the chance constraints "
        "`λ_max(Cov x_τ) ≤ c` on that model: the column *linear* (exact prediction and Monte-Carlo on the "
        "linear model with the same noise) is ≤ 1 up to Monte-Carlo noise for every variant, including the "
        "ones that miss on the robot (a sample λ_max is biased upward where several directions sit at the bound: "
        "1.046 on average for a 3-D covariance exactly at its bound with 2000 runs, the 1.03-1.05 of some arm "
        "rows; the percentile bootstrap does not remove that bias).\n"
        "* **Nonlinear plant — not guaranteed by any variant.** The column *nonlinear* is what the robot does. "
        "`hcc-iter` makes it hold *empirically*: it measures the model error on its own noise bank and "
        "tightens the linear-model bounds until the nonlinear ratio is below 0.95 there, then the evaluation "
        "banks (other seeds) check it. This is a calibration, not a proof: it holds for the noise model, "
        "initial spread and horizon it was calibrated on.\n"
        "* **Chance constraints**: imposed on stages 1..N−1 (docs/method.md 8.1), and at N too where a variant "
        "solves with `terminal_chance` (column *chance stages*); the level over 1..N is shown separately, "
        "the terminal velocities are otherwise free.\n"
    )
    # --- targets
    L.append("## Targets\n")
    tg = targets(data)
    L.append(
        "Default variant at every stack's own horizon (ratio ≤ 1.1, chance level over the constrained stages ≥ "
        "η − ½ CI width), and the paper's history-feedback `hcc` with the promise correction on the DIPC paper "
        "scenario (ratio ≤ 1.5). *plain hcc* = the paper's `hcc` on the same scenario and horizon.\n"
    )
    L.append(
        "| scenario | N | variant | task | nonlinear ratio | 95 % CI | limit | met | plain hcc | chance (constrained) "
        "| η − ½CI | met | diverged runs |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in tg:
        L.append(
            f"| {r['scenario']} | {r['N']} | {VARIANT_BY_KEY[r['variant']].label} | {r['task']} | "
            f"{_fmt(r['promise'])} | {_ci(r['promise_ci'])} | {r['limit']} | {'✓' if r['promise_ok'] else '✗'} | "
            f"{_fmt(r['plain'])} | {_fmt(r['chance'], 4)} | {_fmt(r['eta_minus_half'], 4)} | "
            f"{'✓' if r['chance_ok'] else '✗'} | {r['diverged']} |"
        )
    L.append("")
    L.append("### Hierarchy: HV_frac of the default against plain hcc's\n")
    L.append(
        "✓ = not worse; ≈ = worse but plain hcc's value lies inside the default's 95 % interval; ✗ = worse. Plain "
        "`hcc` runs at N = 10 on the arm stacks only (at their N = 30 its SDP is infeasible or its runs diverge), "
        "so the N = 30 arm rows compare with nothing.\n"
    )
    L.append(
        "| scenario | N | pair | default | 95 % CI | plain hcc | 95 % CI | | plain hcc-fast (the default's base) |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|")
    for c in data["cells"]:
        if c["variant"] != DEFAULT_VARIANT or c.get("status") != "ok":
            continue
        plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
        basec = _cell(data, c["scenario"], c["N"], VARIANT_BY_KEY[DEFAULT_VARIANT].base)
        for pair, hv in (c.get("hv") or {}).items():
            ph = plain["hv"].get(pair) if plain is not None and plain.get("status") == "ok" else None
            bh = basec["hv"].get(pair) if basec is not None and basec.get("status") == "ok" else None
            ref = None if ph is None else ph["frac"]
            L.append(
                f"| {c['scenario']} | {c['N']} | {pair} | {_fmt(hv['frac'])} | {_ci(hv['ci'])} | {_fmt(ref)} | "
                f"{_ci(None if ph is None else ph['ci'])} | {_hv_mark(hv, ref)} | "
                f"{_fmt(None if bh is None else bh['frac'])}{_hv_mark(hv, None if bh is None else bh['frac'])} |"
            )
    L.append("")
    L.append("### Extra solve time\n")
    L.append(
        "Preparation time (s) of a variant as if run alone (all its solves, including one shared with another "
        "variant through the campaign's memo, and for hcc-iter its Monte-Carlo batches on the iteration bank), of "
        "its base formulation solved once (hcc-iter's own first solve, same run), the difference, the number of "
        "solve attempts (an infeasible attempt "
        "at the noise floor is detected in well under a second) and the median time per iterate. One run each on "
        "a shared 2-core machine: noisy.\n"
    )
    L.append(
        "| scenario | N | variant | base | prepare (s) | base prepare (s) | extra (s) | solves | median solve (s) |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|")
    for c in data["cells"]:
        if c["variant"] not in (DEFAULT_VARIANT, "iter-hcc") or c.get("status") != "ok":
            continue
        v = VARIANT_BY_KEY[c["variant"]]
        nsol = sum(len(it.get("attempts", [])) for it in (c.get("iterates") or [])) or len(c.get("solve_times") or [])
        L.append(
            f"| {c['scenario']} | {c['N']} | {v.label} | {v.base} | {_fmt(standalone_time(c))} | "
            f"{_fmt(base_time(data, c))} | {_fmt(extra_time(data, c))} | {nsol} | "
            f"{_fmt(_median(c.get('solve_times') or []))} |"
        )
    L.append("")
    # --- per scenario tables
    L.append("## Per scenario, variant and task\n")
    L.append(
        "ratio = promise-kept ratio `λ_max(Σ̂_N, Σ^d)` (≤ 1: bound kept), nonlinear Monte-Carlo pooled over the "
        "seeds with its 95 % interval, then per seed; *pred* = the linear model's exact prediction; *linear MC* = "
        "Monte-Carlo on the linear model with the same noise. chance = min over the constrained stages of the "
        "fraction of runs inside the ε-ball (and over 1..N). HV = hierarchy-violation fraction (runs whose "
        "higher-priority normalised error exceeds the lower one's) with plain `hcc`'s at the same horizon; "
        "✓ = not worse. Time = preparation (all solves, and for hcc-iter its Monte-Carlo iterations); extra = "
        "minus the base variant's.\n"
    )
    order = [k.key for k in VARIANTS]
    scen = []
    for c in data["cells"]:
        if (c["scenario"], c["N"]) not in scen:
            scen.append((c["scenario"], c["N"]))
    for name, N in scen:
        L.append(f"### {name}, N = {N}\n")
        L.append(
            "| variant | task | ratio nonlinear | 95 % CI | per seed | pred | linear MC | 95 % CI | chance stages "
            "| chance (constrained) | 95 % CI | chance 1..N | HV | iterations | time (s) | extra (s) |"
        )
        L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        cs = sorted(
            [c for c in data["cells"] if c["scenario"] == name and c["N"] == N],
            key=lambda c: order.index(c["variant"]),
        )
        for c in cs:
            lab = VARIANT_BY_KEY[c["variant"]].label
            if c["status"] != "ok" or "tasks" not in c:
                msg = (c.get("message") or "").replace("|", "/")[:160]
                L.append(
                    f"| {lab} | – | **{c['status']}** | {msg} | | | | | | | | | | | {_fmt(c.get('prepare_time'))} | |"
                )
                continue
            its = c.get("iterations")
            it_s = "1" if its is None else f"{its} (chose {c.get('chosen')}, {c.get('stop')})"
            stages = "1..N" if c.get("terminal_chance") else "1..N−1"
            first = True
            for t, r in c["tasks"].items():
                seeds_s = " / ".join(_fmt(p) for p in r["promise_seeds"])
                div = f" ({c['diverged']} diverged)" if first and c.get("diverged") else ""
                L.append(
                    f"| {lab if first else ''}{div} | {t} | {_fmt(r['promise'])} | {_ci(r['promise_ci'])} | "
                    f"{seeds_s} | "
                    f"{_fmt(r['pred_promise'])} | {_fmt(r['lin_promise'])} | {_ci(r['lin_promise_ci'])} | "
                    f"{stages if first else ''} | {_fmt(r['chance_constrained'], 4)} | "
                    f"{_ci(r['chance_constrained_ci'], 4)} | {_fmt(r['chance_all'], 3)} | "
                    f"{_hv_line(data, c) if first else ''} | {it_s if first else ''} | "
                    f"{_fmt(standalone_time(c)) if first else ''} | {_fmt(extra_time(data, c)) if first else ''} |"
                )
                first = False
        L.append("")
    # --- iterations
    L.append("## hcc-iter: the iterations\n")
    L.append(
        "Promise-kept ratio per task on hcc-iter's own noise bank after each solve (iteration 0 = the base "
        "formulation), the solve time of each iterate (s; a solve shared with another variant is marked *) and "
        "the median.\n"
    )
    L.append("| scenario | N | variant | ratios per iteration | solve times (s) | median solve (s) |")
    L.append("|---|---|---|---|---|---|")
    for c in data["cells"]:
        if VARIANT_BY_KEY[c["variant"]].controller != "hcc-iter" or not c.get("promise_per_iteration"):
            continue
        rat = " → ".join(
            "(" + ", ".join(_fmt(x) for x in p) + ")" if p else "failed" for p in c["promise_per_iteration"]
        )
        st = ", ".join(
            _fmt(t) + ("*" if cached else "")
            for t, cached in zip(c.get("solve_times") or [], c.get("cached") or [], strict=False)
        )
        L.append(
            f"| {c['scenario']} | {c['N']} | {VARIANT_BY_KEY[c['variant']].label} | {rat} | {st} | "
            f"{_fmt(_median(c.get('solve_times') or []))} |"
        )
    L.append("")
    L.append("## Variants\n")
    L.append("| key | label | controller settings | note |")
    L.append("|---|---|---|---|")
    for v in VARIANTS:
        L.append(f"| `{v.key}` | {v.label} | `{v.controller}` `{json.dumps(v.settings)}` | {v.note} |")
    L.append("")
    L.append("![promise-kept ratio per variant and scenario](promise.png)\n")
    L.append(data.get("notes", ""))
    text = "\n".join(L) + "\n"
    (out / "README.md").write_text(text)
    return text


def plot(data: dict[str, Any], out: Path) -> Path:
    """Ratio per variant and scenario (one panel per scenario and horizon, one marker per task, 95 % CI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = []
    for c in data["cells"]:
        if (c["scenario"], c["N"]) not in scen:
            scen.append((c["scenario"], c["N"]))
    order = [v.key for v in VARIANTS]
    ncol = 3
    nrow = max(1, math.ceil(len(scen) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.0 * ncol, 3.6 * nrow), squeeze=False)
    markers = "osD^v"
    for ax, (name, N) in zip(axes.ravel(), scen, strict=False):
        cs = sorted(
            [c for c in data["cells"] if c["scenario"] == name and c["N"] == N and c.get("tasks")],
            key=lambda c: order.index(c["variant"]),
        )
        labels = [c["variant"] for c in cs]
        tasks = list(cs[0]["tasks"]) if cs else []
        for j, t in enumerate(tasks):
            xs, ys, lo, hi = [], [], [], []
            for x, c in enumerate(cs):
                r = c["tasks"][t]
                if r["promise"] is None:
                    continue
                ci = r["promise_ci"] or [r["promise"], r["promise"]]
                xs.append(x + (j - (len(tasks) - 1) / 2) * 0.18)
                ys.append(r["promise"])
                lo.append(max(r["promise"] - ci[0], 0.0))
                hi.append(max(ci[1] - r["promise"], 0.0))
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt=markers[j % len(markers)], ms=4, capsize=2, label=t)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(1.1, color="g", lw=0.8, ls="--")
        ax.axhline(1.5, color="r", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(f"{name}, N = {N}", fontsize=9)
        ax.set_ylabel("λ_max(Σ̂_N, Σ^d)", fontsize=8)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(scen) :]:
        ax.set_visible(False)
    fig.tight_layout()
    path = out / "promise.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        return sha.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def main(argv: list[str] | None = None) -> int:
    """Command line: run (resumable) and render the report."""
    p = argparse.ArgumentParser(prog="python -m hccbench.promise", description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000, help="Monte-Carlo runs per seed (default 1000)")
    p.add_argument("--seeds", default="0,1", help="comma-separated evaluation seeds (default 0,1)")
    p.add_argument("--out", default="reports/promise", help="output directory")
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated scenarios")
    p.add_argument("--variants", default=",".join(VARIANT_BY_KEY), help="comma-separated variant keys")
    p.add_argument("--fresh", action="store_true", help="ignore the cells already in OUT/promise.json")
    p.add_argument("--render-only", action="store_true", help="only re-render README.md and the plot")
    a = p.parse_args(argv)
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds must be comma-separated integers, got {a.seeds!r}")
    scen = [s for s in a.scenarios.split(",") if s]
    for s in scen:
        if s not in SCENARIOS:
            p.error(f"unknown scenario '{s}' (valid: {', '.join(SCENARIOS)})")
    var = [v for v in a.variants.split(",") if v]
    for v in var:
        if v not in VARIANT_BY_KEY:
            p.error(f"unknown variant '{v}' (valid: {', '.join(VARIANT_BY_KEY)})")
    if a.samples < 10:
        p.error(f"--samples must be >= 10, got {a.samples}")
    out = Path(a.out)
    command = "python -m hccbench.promise " + " ".join(argv if argv is not None else sys.argv[1:])
    t0 = time.perf_counter()
    if a.render_only:
        data = _load(out / "promise.json")
    else:
        data = run_campaign(scen, var, seeds, a.samples, out, resume=not a.fresh)
        data["wall_time"] = float(data.get("wall_time", 0.0)) + (time.perf_counter() - t0)
        data["commit"] = _commit()
        data["machine"] = platform.processor() or platform.machine()
        _save(out / "promise.json", data)
    notes = out / "notes.md"
    data["notes"] = notes.read_text() if notes.exists() else ""
    render_readme(data, out, data.get("command", command) if a.render_only else command)
    if not a.render_only:
        data["command"] = command
        data.pop("notes", None)
        _save(out / "promise.json", data)
    plot(data, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
