"""Dynamically consistent null-space bases of the higher-priority tasks (docs/method.md 3.2, S-7).

For task ``i ≥ 2``, ``Z_i`` is an orthonormal basis of ``ker(J_{<i} M^{-1})``, the torques that produce zero
instantaneous acceleration of every higher-priority task at the reference configuration. Rank deficiency
of ``J_{<i}`` (e.g. a frame whose Jacobian loses rank) is handled by the SVD tolerance: ``p_i = n − rank``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla


def nullspace_basis(J_higher: np.ndarray | None, Minv: np.ndarray, rcond: float = 1e-9) -> np.ndarray:
    """Orthonormal basis ``Z`` (n x p) of ``ker(J_{<i} M^{-1})``.

    Args:
        J_higher: Stacked Jacobian of all higher-priority tasks (k x n), or None for task 1.
        Minv: ``M(q)^{-1}`` (n x n).
        rcond: Relative singular-value tolerance for the rank.

    Returns:
        ``Z`` with ``Zᵀ Z = I`` and ``J_{<i} M^{-1} Z = 0``; the identity when ``J_higher`` is None.
    """
    n = Minv.shape[0]
    if J_higher is None or J_higher.shape[0] == 0:
        return np.eye(n)
    return sla.null_space(J_higher @ Minv, rcond=rcond)
