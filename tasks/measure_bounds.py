"""Measure what the arm stacks' bounds are chosen from (issue 12): ``python tasks/measure_bounds.py tasks/X.toml``.

For one task file it runs noisy OSC and HQP on the nonlinear plant (common random numbers, default 1000 runs,
seed 0) and prints, per level: the terminal variance per axis of both, the last-step noise floor, the stack's
``Σ^d`` relative to OSC's terminal covariance (generalised eigenvalues) and to the floor, and the ``Σ^d`` the
stacks' rules give (level 1: 0.5 x OSC's covariance; the levels between: 0.6 x; the last (posture) level:
diagonal, per joint max(2 x OSC's variance, 1.5 x the floor); 3 significant digits). Also the noise-free
reference's terminal error per level, its smallest joint-limit margin, divergences and, with torque limits,
the noisy OSC runs at a bound per stage. The numbers quoted in the ``tasks/*.toml`` comments come from it.
"""

from __future__ import annotations

import argparse

import numpy as np

from hccbench import registry
from hccbench.evaluate import evaluate
from hccbench.scenario import build_scenario, noise_floors
from hccbench.taskfile import load_task_file

LEVEL_ONE, MIDDLE, POSTURE, FLOOR = 0.5, 0.6, 2.0, 1.5  # the stacks' rules (module docstring)


def relative(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Generalised eigenvalues of ``A`` relative to ``B`` (PD): those of ``B^{-1/2} A B^{-1/2}``."""
    Li = np.linalg.inv(np.linalg.cholesky(B))
    return np.linalg.eigvalsh(Li @ A @ Li.T)


def rule_bound(level: int, levels: int, osc: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """The ``Σ^d`` the stacks' rules give from OSC's terminal covariance and the floor (3 significant digits)."""
    sig = np.vectorize(lambda x: float(f"{x:.3g}"))
    if level == levels - 1 and levels > 1:
        return np.diag(sig(np.maximum(POSTURE * np.diag(osc), FLOOR * np.diag(floor))))
    S = sig((LEVEL_ONE if level == 0 else MIDDLE) * osc)
    return 0.5 * (S + S.T)


def fmt(v: np.ndarray) -> str:
    """Compact vector text."""
    return "[" + ", ".join(f"{x:.3g}" for x in np.atleast_1d(v)) + "]"


def main(argv: list[str] | None = None) -> int:
    """Print the measurements of one task file (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", help="TOML task file")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    st = load_task_file(args.task)
    robot = registry.load("robots", st.robot)()
    sc = build_scenario(st, robot=robot, check_floor=False)
    n = robot.n
    print(f"{st.name}: N = {st.horizon}, Δt = {st.dt} s, T = {st.horizon * st.dt:.3f} s, {n} joints")
    for t in st.tasks:
        err = np.linalg.norm(robot.task_value(sc.X_ref[-1][:n], t.map) - t.goal)
        print(f"  reference: {t.name} ends {err:.4g} from its goal")
    margin = np.min(np.minimum(sc.X_ref[:, :n] - robot.q_lower, robot.q_upper - sc.X_ref[:, :n]))
    print(f"  reference: smallest joint-limit margin {margin:.3f} rad; peak |u| {fmt(np.abs(sc.U_ref).max(axis=0))}")
    comp = evaluate(st, args.seed, args.samples, [("osc", None, {}), ("hqp", None, {})], scenario=sc)
    covs = {}
    for r in comp.runs:
        if not r.noise or r.rollouts is None:
            continue
        keep = ~r.rollouts.diverged
        clipped = int(r.rollouts.clipped.sum())
        print(f"  {r.label}: {int((~keep).sum())} of {args.samples} runs diverged, {clipped} torque components clipped")
        if sc.torque_limit is not None and r.label == "osc":
            at = (np.abs(r.rollouts.U) >= sc.torque_limit * (1 - 1e-12)).any(axis=2).sum(axis=0)
            print(f"  osc runs at a torque bound per stage: {at.tolist()}")
        covs[r.label] = [np.atleast_2d(np.cov(xs[keep, -1, : t.dim].T)) for t, xs in zip(st.tasks, r.task_states)]
    for i, (t, F) in enumerate(zip(st.tasks, noise_floors(sc))):
        C, H = covs["osc"][i], covs["hqp"][i]
        to_floor = 1.0 / relative(F, t.sigma_d).max() if np.abs(F).max() > 0 else np.inf
        g = relative(t.sigma_d, C)
        print(f"  [{t.name}] OSC var {fmt(np.diag(C))}, HQP var {fmt(np.diag(H))}, floor {fmt(np.diag(F))}")
        print(f"      Σ^d relative to OSC {g.min():.3f}-{g.max():.3f}; Σ^d ⪰ {to_floor:.3f} x floor")
        S = rule_bound(i, len(st.tasks), C, F)
        last = i == len(st.tasks) - 1 and len(st.tasks) > 1
        print(f"      rule: sigma_d = {np.diag(S).tolist() if last else S.tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
