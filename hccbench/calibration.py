"""OSC gains calibrated to the paper's noise-free OSC terminal means (issue 15 item 6).

The paper gives no OSC gains ("as in [3]", docs/method.md 6.2, 8), so our documented gains (``dipc_paper``:
``K_p = 16``, ``K_d = 8``, damped-inverse ``λ = (1e-4, 0.2)``) end the noise-free OSC rollout at EE
``(4.479, -0.077)`` and cart ``6.197`` against the paper's ``(4.919, -0.003)`` and ``6.551`` (Table I, OSC
w/o). Since HCC's terminal targets are that rollout's end (``target = "reference"``), every mean and L2 error
of Table I inherits the difference. This module finds gains whose noise-free OSC ends at the paper's numbers.

**Objective.** With ``p = (K_p, K_d, λ_2)`` (``λ_2`` = the cart level's damped-inverse λ; the EE level's
``λ_1`` stays at the file's value) and ``m(p) = (ϑ^{ee}_{x,N}, ϑ^{ee}_{z,N}, ϑ^{cart}_{x,N})`` the terminal
task positions of the noise-free OSC rollout ``X_ref`` on the nominal plant (m),

    J(p) = ‖m(p) − m^paper‖₂²,  m^paper = (4.919, −0.003, 6.551) m,

minimised by Nelder-Mead (:func:`scipy.optimize.minimize`) over ``log p`` (keeps every gain positive),
starting from the stack's own gains, with ``xatol`` = :data:`XATOL` (log units) and ``fatol`` =
:data:`FATOL` (m²). A non-finite rollout scores :data:`PENALTY`.

**Tolerance.** The paper prints its means to 3 decimals, so a calibration is accepted when every terminal mean
is within :data:`CALIBRATION_TOL` = 5·10⁻⁴ m (half the last printed digit) of the paper's value; nothing finer
can be asked of the paper's numbers.

**Not unique.** Three parameters for three numbers: the zero set of ``J`` has several isolated points (from
the documented gains Nelder-Mead reaches about ``(12.25, 3.44, 0.125)``; from ``(29.5, 6.95, 0.208)`` it reaches
another root, about ``(36.7, 7.11, 0.229)``, with the same end point), and nothing in the paper selects one.
The calibrated stack ``dipc_paper_calibrated`` uses the one reached from the documented gains; what the
calibration changes is shown by the paper report's Table I (columns ``OSC w/o (calibrated)``,
``OSC w/ (calibrated)``, ``HCC w/ (calibrated reference)``).

``python -m hccbench.calibration [--task dipc_paper]`` runs the calibration and prints the ``[osc]`` block
of the calibrated task file with the terminal means it reaches.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hccbench.errors import HccbenchError, UsageError
from hccbench.taskfile import TaskStack, resolve_task

# The paper's noise-free OSC terminal means, Table I column "OSC w/o" (EE x, EE y = height, cart x), m.
PAPER_OSC_WO: tuple[float, float, float] = (4.919, -0.003, 6.551)
CALIBRATION_TOL = 5e-4  # m: half the last digit the paper prints (3 decimals)
XATOL = 1e-7  # Nelder-Mead simplex size in log(gain) units
FATOL = 1e-14  # m², change of J between iterations
MAX_ITER = 4000
PENALTY = 1e6  # m², J of a rollout that is not finite
CALIBRATED_TASK = "dipc_paper_calibrated"


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate_osc`.

    Attributes:
        kp: ``K_p`` (1/s²).
        kd: ``K_d`` (1/s).
        damping: Damped-inverse λ per task (the first kept from the stack, the second calibrated).
        means: Terminal means reached ``m(p)`` (m): EE x, EE y, cart x.
        target: ``m^paper`` (m).
        max_error: ``max |m(p) − m^paper|`` (m).
        evaluations: Rollouts evaluated.
        converged: Nelder-Mead's own convergence flag.
    """

    kp: float
    kd: float
    damping: tuple[float, ...]
    means: tuple[float, float, float]
    target: tuple[float, float, float]
    max_error: float
    evaluations: int
    converged: bool

    @property
    def within_tolerance(self) -> bool:
        """Every terminal mean within :data:`CALIBRATION_TOL` of the paper's."""
        return self.max_error <= CALIBRATION_TOL


def _check_stack(stack: TaskStack) -> None:
    if stack.robot != "dipc" or len(stack.tasks) != 2 or stack.tasks[0].dim != 2 or stack.tasks[1].dim != 1:
        raise UsageError(
            f"OSC calibration needs the paper's DIPC stack (robot 'dipc', tasks EE (2-D) and cart (1-D)); "
            f"'{stack.name}' has robot '{stack.robot}' and task dims {[t.dim for t in stack.tasks]}"
        )


def with_gains(stack: TaskStack, kp: float, kd: float, lam2: float) -> TaskStack:
    """``stack`` with OSC gains ``K_p``, ``K_d`` and the cart level's damped-inverse ``λ_2`` replaced."""
    lam1 = stack.damping[0] if stack.damping else 1e-4
    return stack.with_overrides(kp=float(kp), kd=float(kd), damping=(float(lam1), float(lam2)))


def osc_terminal_means(stack: TaskStack, robot: object | None = None) -> np.ndarray:
    """``m(p)``: EE x, EE y (height) and cart x at ``τ = N`` of the noise-free OSC rollout (m), simulated.

    Args:
        stack: The DIPC paper stack with its OSC gains.
        robot: A built robot to reuse (None: built here).
    """
    from hccbench.scenario import build_scenario

    sc = build_scenario(stack, robot=robot, check_floor=False)  # type: ignore[arg-type]
    t = sc.terminal_targets()
    return np.array([t[0][0], t[0][1], t[1][0]], dtype=float)


def calibrate_osc(
    stack: TaskStack | None = None,
    target: Sequence[float] = PAPER_OSC_WO,
    start: Sequence[float] | None = None,
) -> Calibration:
    """Nelder-Mead on ``J(p) = ‖m(p) − m^paper‖₂²`` over ``log p``, ``p = (K_p, K_d, λ_2)`` (module docstring).

    Args:
        stack: The paper stack (default: ``dipc_paper`` as registered).
        target: ``m^paper`` (m).
        start: Starting ``(K_p, K_d, λ_2)`` (default: the stack's own gains).

    Returns:
        The calibrated gains and what they reach (check :attr:`Calibration.within_tolerance`).

    Raises:
        UsageError: Not the DIPC paper stack, or a non-positive starting gain.
    """
    from scipy.optimize import minimize

    from hccbench.scenario import build_scenario

    stack = stack if stack is not None else resolve_task("dipc_paper")
    _check_stack(stack)
    x0 = tuple(start) if start is not None else (stack.kp, stack.kd, stack.damping[1])
    if len(x0) != 3 or not all(float(v) > 0 for v in x0):
        raise UsageError(f"calibration start must be three positive numbers (K_p, K_d, λ_2), got {x0}")
    goal = np.asarray(target, dtype=float)
    robot = build_scenario(stack, check_floor=False).robot

    def objective(logp: np.ndarray) -> float:
        try:
            m = osc_terminal_means(with_gains(stack, *np.exp(logp)), robot)
        except (HccbenchError, FloatingPointError, np.linalg.LinAlgError):
            return PENALTY
        return float(np.sum((m - goal) ** 2)) if np.all(np.isfinite(m)) else PENALTY

    res = minimize(
        objective,
        np.log(np.asarray(x0, dtype=float)),
        method="Nelder-Mead",
        options={"xatol": XATOL, "fatol": FATOL, "maxiter": MAX_ITER, "maxfev": MAX_ITER},
    )
    kp, kd, lam2 = (float(v) for v in np.exp(res.x))
    cal = with_gains(stack, kp, kd, lam2)
    m = osc_terminal_means(cal, robot)
    return Calibration(
        kp,
        kd,
        tuple(float(d) for d in cal.damping),
        (float(m[0]), float(m[1]), float(m[2])),
        (float(goal[0]), float(goal[1]), float(goal[2])),
        float(np.max(np.abs(m - goal))),
        int(res.nfev),
        bool(res.success),
    )


def osc_block(cal: Calibration, digits: int = 7) -> str:
    """The ``[osc]`` block of a task file with the calibrated gains (``digits`` significant digits)."""

    def g(x: float) -> str:
        return f"{x:.{digits}g}"

    return "\n".join(
        [
            "[osc]",
            f"kp = {g(cal.kp)}",
            f"kd = {g(cal.kd)}",
            f"damping = [{', '.join(g(d) for d in cal.damping)}]",
        ]
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hccbench.calibration [--task dipc_paper]``: calibrate and print the ``[osc]`` block."""
    p = argparse.ArgumentParser(prog="python -m hccbench.calibration", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="dipc_paper", help="the DIPC paper stack (default dipc_paper)")
    args = p.parse_args(argv)
    try:
        cal = calibrate_osc(resolve_task(args.task))
    except HccbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(osc_block(cal))
    print(
        f"# terminal means {', '.join(f'{v:.5f}' for v in cal.means)} m vs the paper's "
        f"{', '.join(f'{v:g}' for v in cal.target)} m: max error {cal.max_error:.2e} m "
        f"(tolerance {CALIBRATION_TOL:g} m), {cal.evaluations} rollouts, converged {cal.converged}"
    )
    return 0 if cal.within_tolerance and math.isfinite(cal.max_error) else 1


if __name__ == "__main__":
    raise SystemExit(main())
