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
    """

    generation: bool = False
    recover_rtol: float = 1e-9
    objective_scale: float | None = None
    accuracy: str = "default"
    accept_tol: float = 1e-4
    backoff: float = 0.0
    max_backoff: int = 2
    scaling: str = "lqr"
