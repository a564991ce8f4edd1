"""OSC gains calibrated to the paper's noise-free OSC terminal means (hccbench.calibration, issue 15 item 6).

The tolerance is the paper's own precision: it prints its means to 3 decimals, so a calibration is accepted
within half the last digit, ``CALIBRATION_TOL = 5e-4`` m. Every check simulates the noise-free OSC rollout
(nothing is read from a stored result).
"""

from __future__ import annotations

import numpy as np
import pytest

from hccbench.calibration import (
    CALIBRATED_TASK,
    CALIBRATION_TOL,
    PAPER_OSC_WO,
    calibrate_osc,
    osc_terminal_means,
    with_gains,
)
from hccbench.errors import UsageError
from hccbench.paper import PAPER_TABLE_I
from hccbench.taskfile import resolve_task


def test_paper_targets_are_table_one_osc_without_noise() -> None:
    r = PAPER_TABLE_I["results"]
    assert PAPER_OSC_WO == (r[(1, "mean", 0)]["OSC w/o"], r[(1, "mean", 1)]["OSC w/o"], r[(2, "mean", 0)]["OSC w/o"])


def test_calibrated_task_file_reaches_the_papers_means() -> None:
    """The registered calibrated stack, simulated: its OSC w/o ends within the tolerance of the paper's numbers."""
    m = osc_terminal_means(resolve_task(CALIBRATED_TASK))
    assert np.all(np.abs(m - np.asarray(PAPER_OSC_WO)) <= CALIBRATION_TOL), m
    # and the documented gains do not (the difference the calibration removes is far above the tolerance)
    m0 = osc_terminal_means(resolve_task("dipc_paper"))
    assert np.max(np.abs(m0 - np.asarray(PAPER_OSC_WO))) > 100 * CALIBRATION_TOL


def test_calibrated_file_differs_from_the_paper_stack_only_in_the_osc_gains() -> None:
    a, b = resolve_task("dipc_paper").config(), resolve_task(CALIBRATED_TASK).config()
    differ = sorted(k for k in a if a[k] != b[k])
    assert differ == ["damping", "description", "kd", "kp", "name"], differ
    assert a["damping"][0] == b["damping"][0]  # the EE level's λ_1 is not calibrated


def test_calibration_from_the_documented_gains_gives_the_file_and_is_not_unique() -> None:
    """Nelder-Mead from the documented gains ends at the task file's gains; from another start at another root."""
    cal = calibrate_osc()
    assert cal.within_tolerance and cal.converged, cal
    st = resolve_task(CALIBRATED_TASK)
    # the file holds this calibration's point (7 significant digits), up to where the simplex stops (XATOL)
    assert (cal.kp, cal.kd, cal.damping[1]) == pytest.approx((st.kp, st.kd, st.damping[1]), rel=1e-4)
    # re-simulating the returned gains gives the means it reports
    assert np.allclose(osc_terminal_means(with_gains(resolve_task("dipc_paper"), cal.kp, cal.kd, cal.damping[1])),
                       cal.means, rtol=0, atol=1e-12)  # fmt: skip
    other = calibrate_osc(start=(29.5, 6.95, 0.208))
    assert other.within_tolerance
    assert abs(other.kp - cal.kp) > 1.0  # another root: three gains for three numbers


def test_calibration_needs_the_dipc_paper_stack() -> None:
    with pytest.raises(UsageError, match="robot 'panda'"):
        calibrate_osc(resolve_task("panda_reach"))
    with pytest.raises(UsageError, match="three positive numbers"):
        calibrate_osc(start=(1.0, -2.0, 0.1))
