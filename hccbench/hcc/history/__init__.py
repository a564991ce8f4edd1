"""The history formulation of HCC (docs/method.md sections 2-5): ``hcc`` (a level SDP per priority) and ``cs-weighted``.

Modules, in the order of a level's solve: :mod:`~hccbench.hcc.history.lifting` (the pre-stabilised, lifted model
S-4/S-5 of a :class:`~hccbench.hcc.model.Problem`), :mod:`~hccbench.hcc.history.loop` (closed loops of the
disturbance feedback and their Markov realisation), :mod:`~hccbench.hcc.history.data` (a level's SDP data:
cost, the bound blocks of :func:`hccbench.hcc.bounds.level_bounds`, torque rows), :mod:`~hccbench.hcc.history.assembly`
(the conic program), :mod:`~hccbench.hcc.history.solve` (solve with constraint generation) and
:mod:`~hccbench.hcc.history.stack` (the stack, the weighted ablation and the typed reports).
"""
