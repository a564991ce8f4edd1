"""The per-stage covariance formulation of HCC (docs/method.md section 11): ``hcc-sf`` (SDP) and ``hcc-fast`` (dual).

Modules, in the order of a level's solve: :mod:`~hccbench.hcc.perstage.system` (the system a level controls under
the state or noise hierarchy, and the closed loops), :mod:`~hccbench.hcc.perstage.assembly` (its SDP),
:mod:`~hccbench.hcc.perstage.sdp` (solving and accepting it), :mod:`~hccbench.hcc.perstage.dual` and
:mod:`~hccbench.hcc.perstage.dual_solve` (the same level by the Riccati dual), :mod:`~hccbench.hcc.perstage.recovery`
(gains, exact evaluation, checks), :mod:`~hccbench.hcc.perstage.mean` (the mean part),
:mod:`~hccbench.hcc.perstage.stack` (the stack) and :mod:`~hccbench.hcc.perstage.results`.
"""
