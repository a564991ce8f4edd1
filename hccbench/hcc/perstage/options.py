"""Settings of the per-stage SDP method (``hcc-sf``), apart from the problem it solves (docs/method.md §11)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SDPOptions:
    """How a level's per-stage SDP is solved and its solution accepted (defaults: docs/method.md 8.1).

    Attributes:
        generation: Constraint generation for the chance stages instead of imposing all at once (on the DIPC at
            N = 30 generation needed 3 rounds and ended with every stage imposed, 2.6x the CPU time).
        recover_rtol: Relative eigenvalue cut of ``Σ_τ`` in the gain recovery
            (:func:`hccbench.hcc.perstage.recovery.recover_gain`).
        objective_scale: Divide the objective by this (None: the largest entry of the cost vector of the scaled
            variables, so that ``max |c| = 1``).
        accuracy: Back-end accuracy level.
        accept_tol: Relative tolerance of the exact-propagation check (constraints met, inaccurate solves
            accepted, back-off re-solves triggered above it).
        backoff: Initial relative back-off of every upper bound (terminal, chance, torque): ``bound·(1 − backoff)``.
        max_backoff: Re-solves allowed when the exact check fails (first at ``accuracy="high"``, then with the
            back-off increased by twice the violation).
        scaling: Diagonal scaling of the SDP covariance variables: ``"lqr"`` or ``"none"``
            (:func:`hccbench.hcc.perstage.assembly.scalings`).
        max_gap: Largest certified relative optimality gap ``(J − L)/|J|`` of an accepted point (``L`` the Riccati
            dual's lower bound, :func:`hccbench.hcc.perstage.certify.certify`); a point above it is reported
            ``suboptimal``. 1e-3: the SDP back-end's own tolerances (1e-8 relative gap and residuals at the default
            accuracy) put an optimum far inside it, while a non-optimal point is judged by the exact checks once
            its cone residuals are within ``LOOSE`` = 1e-3 (:mod:`hccbench.hcc.perstage.sdp`), whose first-order
            effect on the cost is of that size. A back-off ``δ`` of the bounds costs about ``δ Σ tr Λ / J``
            (relative); beyond ``max_gap`` the backed-off point is reported ``suboptimal`` too. Measured (DIPC,
            N = 20, goals [4.0, 0.5], cart 5.0): a point 6.4 % above the optimum had passed every other check.
    """

    generation: bool = False
    recover_rtol: float = 1e-9
    objective_scale: float | None = None
    accuracy: str = "default"
    accept_tol: float = 1e-4
    backoff: float = 0.0
    max_backoff: int = 2
    scaling: str = "lqr"
    max_gap: float = 1e-3
