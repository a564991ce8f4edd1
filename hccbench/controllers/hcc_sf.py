"""``hcc-sf``: HCC in the per-stage covariance (state-feedback) formulation, docs/method.md section 11.

``prepare`` builds the scenario's HCC problem, solves the per-stage level SDPs of :mod:`hccbench.hcc.perstage`
in priority order and returns the state-feedback policy

    u_τ = u^d_τ + v_τ + K_τ (x_τ − x^d_τ),     K_τ = Σ_i Z_{i,τ} K̃_{i,τ},  v_τ = Σ_i Z_{i,τ} v_{i,τ}

(vectorised over the Monte-Carlo batch), the linear-model predictions of every task state and its report
(:class:`hccbench.hcc.report.SolveReport`: per level sizes, times, statuses, objective and exact cost,
relaxation gap, recursion slack, the constraint margins of the exact propagation against the real and the imposed
bounds, and the certified optimality gap ``gap`` against the Riccati dual's lower bound ``dual_bound``; a level
above ``max_gap`` is ``suboptimal``, docs/method.md §11).

Hierarchy definitions (``[hcc] hierarchy``, overridable by the setting ``hierarchy``):

* ``"state"`` — this formulation's own: the higher-priority policies are fixed as *state-feedback gains*
  (they keep reacting to the real state, as OSC and HQP do).
* ``"noise"`` — the history formulation's (``hcc``, docs/method.md 3.3): higher-priority policies fixed as
  *noise feedback*. By default ``hcc-sf`` returns status ``"unsupported"`` naming both definitions (its exact
  per-stage form costs a state of dimension ``2n·i`` for level ``i``). The setting ``noise_hierarchy =
  "augmented"`` solves it exactly on the augmented Markov state ``ξ = [e; ξ_{i−1}]``
  (:class:`hccbench.hcc.perstage.system.TaskSystem`) and executes it with a copy of the higher levels' closed
  loop driven by reconstructed noise (:class:`hccbench.policies.AugmentedPolicy`). Measured against ``hcc``
  (noise hierarchy, no pre-stabiliser, level 1 fixed to the same policy) on the DIPC, N = 10: level 2
  115273.39 vs 115273.42 (chance on), 21498.7 vs 21501.8 (chance off).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from hccbench.conic import ACCURACY_LEVELS, SDPSolver, make_solver
from hccbench.controller import Policy
from hccbench.controllers.perstage import PerStageController, chance_margin_option, chance_option, hierarchy_option
from hccbench.hcc import build
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.results import stack_report
from hccbench.hcc.perstage.stack import sdp_levels, solve_stack
from hccbench.settings import nonnegative, option, positive

if TYPE_CHECKING:
    from hccbench.scenario import Scenario

UNSUPPORTED = "unsupported"
NOISE_MODES = (UNSUPPORTED, "augmented")


@dataclass(frozen=True)
class HCCSFSettings:
    """Settings of ``hcc-sf`` (None: the stack's value); the method's own ones are :class:`SDPOptions` fields."""

    hierarchy: str | None = hierarchy_option()
    noise_hierarchy: str = option(
        UNSUPPORTED, "the noise hierarchy: reported unsupported, or solved on the augmented state", kind="str",
        choices=NOISE_MODES,
    )  # fmt: skip
    chance: str | None = chance_option()
    generation: bool = option(False, "constraint generation for the chance stages", kind="bool")
    recover_rtol: float = option(1e-9, "eigenvalue cut of the gain recovery", kind="float", check=positive,
                                 what="a positive number")  # fmt: skip
    accuracy: str = option("default", "SDP back-end accuracy level", kind="str", choices=ACCURACY_LEVELS)
    accept_tol: float = option(1e-4, "relative tolerance of the exact-propagation check", kind="float",
                               check=positive, what="a positive number")  # fmt: skip
    backoff: float = option(0.0, "initial relative back-off of every bound", kind="float", check=nonnegative,
                            what="a number >= 0")  # fmt: skip
    max_backoff: int = option(2, "re-solves when the exact check fails", kind="int",
                              check=lambda v: v >= 0, what="an integer >= 0")  # fmt: skip
    scaling: str = option("lqr", "scaling of the SDP covariance variables", kind="str", choices=("lqr", "none"))
    max_gap: float = option(1e-3, "largest certified relative optimality gap of an accepted level (Riccati dual "
                            "lower bound; above it: suboptimal)", kind="float", check=positive,
                            what="a positive number")  # fmt: skip
    chance_margin: float | None = chance_margin_option()
    objective_scale: float | None = option(None, "objective divisor (None: automatic)", kind="float",
                                           check=positive, what="a positive number")  # fmt: skip
    time_limit: float | None = option(None, "seconds for the whole stack", kind="float", check=positive,
                                      what="a positive number of seconds")  # fmt: skip

    def sdp_options(self) -> SDPOptions:
        """The method settings of :mod:`hccbench.hcc.perstage.sdp`."""
        return SDPOptions(**{f.name: getattr(self, f.name) for f in fields(SDPOptions)})


class HCCStateFeedback(PerStageController):
    """HCC, per-stage covariance formulation with state-feedback gains (docs/method.md section 11)."""

    name = "hcc-sf"
    description = "HCC, per-stage covariance SDP with state-feedback gains (docs/method.md 11; fast path)"
    uses_sdp = True
    settings_type = HCCSFSettings
    formulation = "hcc-sf"
    ACCEPTED: ClassVar[tuple[str, ...]] = tuple(f.name for f in fields(HCCSFSettings))

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Solve the stack and build the policy; failures are returned as a status, never raised."""
        s = self.config
        hierarchy = self.hierarchy(scenario)
        if hierarchy == "noise" and s.noise_hierarchy != "augmented":
            msg = (
                "hcc-sf solves the 'state' hierarchy (higher priorities fixed as state-feedback gains, docs/method.md "
                "11) and this stack asks for 'noise' (fixed as noise feedback, docs/method.md 3.3, the history "
                "formulation's): use controller 'hcc', the setting hierarchy='state', or noise_hierarchy='augmented'"
            )
            return self.failure(UNSUPPORTED, msg, hierarchy)
        solver = solver if solver is not None else make_solver("clarabel")
        cfg = self.hcc_config(scenario)
        opts = s.sdp_options()
        try:
            problem = build.problem(scenario, cfg)
            res = solve_stack(problem, sdp_levels(solver, opts), hierarchy=hierarchy, time_limit=s.time_limit)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            return self.failure("numerical_error", f"hcc-sf: {type(exc).__name__}: {exc}".splitlines()[0], hierarchy)
        options = {"chance": cfg.chance, "preserve": cfg.preserve, "margin": cfg.margin,
                   "chance_margin": cfg.chance_margin, "generation": opts.generation,
                   "recover_rtol": opts.recover_rtol, "max_gap": opts.max_gap}  # fmt: skip
        report = stack_report(res, self.formulation, solver.spec, options)
        return self.policy(scenario, problem, res, report)
