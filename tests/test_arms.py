"""The ``arms`` suite (issue 12) and the rules of its targets report (:mod:`hccbench.arms`)."""

from __future__ import annotations

import numpy as np

from hccbench import arms, suites
from hccbench.cellgroups import Group
from hccbench.metrics import PoolTask


def test_arms_suite_runs_every_arm_stack_nominal_and_mismatched_with_the_default_hcc() -> None:
    suite = suites.get_suite("arms")
    plans = suites.expand(suite)
    names = {p.stack.name for p in plans}
    assert names == {*arms.ARM_STACKS, *(f"{t}-mm10" for t in arms.ARM_STACKS)}
    for p in plans:
        assert p.samples == arms.SAMPLES and p.stack.horizon == p.file_horizon  # each stack at its own horizon
        ctrls = {(c.controller, tuple(sorted(c.settings.items()))) for c in p.cells if not c.reference}
        default = (suites.DEFAULT_HCC_NAME, tuple(sorted(suites.DEFAULT_HCC_SETTINGS.items())))
        assert ctrls == {("osc", ()), ("hqp", ()), default}
        mm = p.stack.mismatch
        assert (mm is not None and mm.mass == mm.inertia == arms.MISMATCH) == p.stack.name.endswith("-mm10")
    assert sorted({p.seed for p in plans}) == list(arms.SEEDS)


def _group(pm: dict, osc: dict, task: str = "panda_reach") -> Group:
    tasks = [
        PoolTask("ee", ("x", "y"), np.zeros(2), np.eye(2), 0.99),
        PoolTask("posture", ("q0",), np.zeros(1), np.eye(1), 0.95),
    ]
    cell = {"controller": suites.DEFAULT_HCC_NAME, "settings": dict(suites.DEFAULT_HCC_SETTINGS), "status": "ok",
            "prepare_time": 3.0, "seed": 0}  # fmt: skip
    osc_cell = {"controller": "osc", "settings": {}, "status": "ok", "prepare_time": 0.0, "seed": 0}
    return Group(("panda", task, 30, 1000, "h"), [cell, osc_cell], {"hcc": [cell], "osc": [osc_cell]},
                 {"hcc": pm, "osc": osc}, tasks)  # fmt: skip


BASE = {
    "ee.var_ratio_x": 45.0, "ee.var_ratio_x.ci": [40.0, 55.0],
    "ee.var_ratio_y": 49.0, "ee.var_ratio_y.ci": [44.0, 59.0],
    "ee.promise": 1.05, "ee.promise.ci": [0.98, 1.15], "posture.promise": 0.6, "posture.promise.ci": [0.5, 0.7],
    "ee.chance_min": 0.985, "ee.chance_min.ci": [0.97, 0.995],  # η − half width = 0.99 − 0.0125 = 0.9775
    "posture.chance_min": 1.0, "posture.chance_min.ci": [0.996, 1.0],
    "hv_frac.ee>posture": 0.30, "hv_frac.ee>posture.ci": [0.27, 0.33],
    "diverged": 0, "samples": 2000,
}  # fmt: skip
OSC = {"hv_frac.ee>posture": 0.31}


def _rows(pm: dict, task: str = "panda_reach") -> dict[str, arms.TargetRow]:
    return {r.target.split(" ")[0]: r for r in arms.targets([_group(pm, OSC, task)])}


def test_targets_met_at_the_stated_rules() -> None:
    rows = _rows(BASE)
    assert [r.met for r in rows.values()] == [True] * 5
    assert rows["level-1"].measured.startswith("0.49") and "ee.y" in rows["level-1"].note


def test_each_target_is_missed_just_past_its_rule() -> None:
    cases = {
        "level-1": {"ee.var_ratio_y": 50.5},  # point above 0.5x
        "promise": {"posture.promise.ci": [0.5, 1.21]},  # an interval upper end above 1.2
        "no": {"diverged": 1},
        "chance": {"ee.chance_min": 0.977},  # below η − half width (0.9775)
        "hierarchy-violation": {"hv_frac.ee>posture": 0.32},
    }
    for key, change in cases.items():
        rows = _rows({**BASE, **change})
        assert rows[key].met is False, key
        assert all(r.met for k, r in rows.items() if k != key), key
    # the variance interval's upper end must stay below 0.6x
    assert _rows({**BASE, "ee.var_ratio_x.ci": [40.0, 60.0]})["level-1"].met is False


def test_the_mismatched_plant_has_the_looser_targets() -> None:
    rows = _rows({**BASE, "ee.var_ratio_y": 69.0, "ee.promise": 1.29}, "panda_reach-mm10")
    assert set(rows) == {"level-1", "promise"} and rows["level-1"].met and rows["promise"].met
    rows = _rows({**BASE, "ee.var_ratio_y": 71.0, "ee.promise": 1.31}, "panda_reach-mm10")
    assert not rows["level-1"].met and not rows["promise"].met
