"""HCC numerics on one problem layer: pure functions of arrays, no robots, task files or Monte Carlo.

* the problem: :mod:`~hccbench.hcc.model` (linear model, levels, cost terms, :class:`~hccbench.hcc.model.Problem`),
  :mod:`~hccbench.hcc.config` (the ``[hcc]`` settings), :mod:`~hccbench.hcc.chance` and :mod:`~hccbench.hcc.chi`
  (chance specifications), :mod:`~hccbench.hcc.bounds`, :mod:`~hccbench.hcc.rows`, :mod:`~hccbench.hcc.torque`
  (what each level imposes, with its margins), :mod:`~hccbench.hcc.floors` (noise floors);
* building it: :mod:`~hccbench.hcc.build` (from a robot scenario), :mod:`~hccbench.hcc.api` (from arrays: the public
  solver API), :mod:`~hccbench.hcc.nullspace`, :mod:`~hccbench.hcc.curvature`;
* solving it: :mod:`~hccbench.hcc.riccati` (every LQR/Riccati recursion), :mod:`~hccbench.hcc.stack` (the one
  priority loop), :mod:`~hccbench.hcc.perstage` (``hcc-sf``, ``hcc-fast``), :mod:`~hccbench.hcc.history`
  (``hcc``, ``cs-weighted``), :mod:`~hccbench.hcc.report` (typed results).

docs/architecture.md, "The HCC problem layer", draws the layer.
"""
