"""The scaling sweep's helpers: log-log fits, the history-size estimate and the skip rule, derived stacks."""

from __future__ import annotations

import numpy as np
import pytest

from hccbench import scaling
from hccbench.metrics import clopper_pearson
from hccbench.taskfile import resolve_task


def test_fit_recovers_a_known_exponent_exactly_without_noise():
    x = np.array([10.0, 20.0, 20.0, 30.0, 30.0, 40.0])  # groups cover different ranges of x
    g = ["a", "a", "b", "b", "c", "c"]
    c = {"a": 0.1, "b": 3.0, "c": 40.0}
    y = np.array([c[k] * xi**2.5 for k, xi in zip(g, x, strict=True)])
    fit = scaling.fit_loglog(x, y, g)
    assert fit["slope"] == pytest.approx(2.5, abs=1e-10)
    assert fit["dof"] == 6 - 4
    assert fit["ci"][1] - fit["ci"][0] < 1e-8
    # one common intercept is the wrong model here: the offsets leak into the slope, so the groups matter
    assert abs(scaling.fit_loglog(x, y)["slope"] - 2.5) > 0.5


def test_fit_interval_has_its_coverage():
    """With log-normal noise the 95 % interval covers the true exponent in 95 % of the replications."""
    rng = np.random.default_rng(1)
    x = np.repeat([10.0, 20.0, 30.0, 40.0], 2)
    g = ["r1", "r2"] * 4
    reps, cover = 400, 0
    for _ in range(reps):
        y = np.exp(0.3 * rng.standard_normal(x.size)) * x**1.7 * np.where(np.array(g) == "r1", 1.0, 5.0)
        lo, hi = scaling.fit_loglog(x, y, g)["ci"]
        cover += lo <= 1.7 <= hi
    lo, hi = clopper_pearson(cover, reps, 0.999)
    assert lo <= 0.95 <= hi, f"coverage {cover / reps:.3f}"


def test_fit_without_residual_freedom_has_no_interval():
    fit = scaling.fit_loglog([10.0, 20.0], [1.0, 4.0])
    assert fit["slope"] == pytest.approx(2.0) and fit["ci"] is None and fit["dof"] == 0


def test_history_size_estimate_equals_the_built_sdp():
    """The skip rule's estimate (variables, largest PSD block) equals the task-1 SDP the history code builds."""
    from hccbench.hcc import build
    from hccbench.hcc.history import assembly
    from hccbench.hcc.history.data import level_blocks, make_data
    from hccbench.hcc.history.lifting import build_model
    from hccbench.hcc.history.loop import ClosedLoop
    from hccbench.scenario import build_scenario

    for name, N in (("dipc_paper", 7), ("ur5_reach", 4)):
        stack = scaling.derive_stack(resolve_task(name), 1).with_overrides(horizon=N)
        model = build_model(build.problem(build_scenario(stack)))
        lv = model.levels[0]
        blk = level_blocks(model.problem, 0)[0]
        mu0 = model.model.mu0
        base = ClosedLoop(model.lifted, np.zeros(model.n * N), np.zeros((model.n * N, model.r)), mu0)
        data = make_data("t", model, base, lv.Z, [blk], lv.Ru, "total")
        lay = assembly.Layout(data)
        dims = [c.dim for c in assembly.terminal_piece(blk, data, lay)[0].cones]
        for t in range(1, N):
            dims += [c.dim for c in assembly.chance_piece(blk, t, data, lay)[0].cones]
        est = scaling.stack_history_size(stack, N)
        assert est["n_vars"] == lay.t0, name
        assert est["largest_psd"] == max(dims), name


def test_skip_rule():
    panda = scaling.derive_stack(resolve_task("panda_reach"), 3, "panda_torque")
    e40 = scaling.stack_history_size(panda, 40)
    assert e40["largest_psd"] == 3 + 7 + 39 * 7  # the terminal LMI, "near 290 x 290"
    reason = scaling.skip_reason("hcc", e40)
    assert reason is not None and reason.startswith("skipped") and str(e40["largest_psd"]) in reason
    assert scaling.skip_reason("hcc", scaling.stack_history_size(panda, 20)) is None
    assert scaling.skip_reason("hcc-sf", e40) is None and scaling.skip_reason("hcc-fast", e40) is None
    dipc = scaling.derive_stack(resolve_task("dipc_paper"), 2)
    assert scaling.skip_reason("hcc", scaling.stack_history_size(dipc, 40)) is None
    # the size grows as N² (variables) and N (blocks), so a larger budget never skips more
    sizes = [scaling.stack_history_size(panda, N) for N in (10, 20, 30, 40)]
    assert all(a["n_vars"] < b["n_vars"] and a["largest_psd"] < b["largest_psd"] for a, b in zip(sizes, sizes[1:]))


def test_grid_and_suite_agree_on_the_skipped_cells():
    from hccbench.suites import expand, get_suite

    cells = scaling.grid()
    assert {c.robot for c in cells} == {"dipc", "ur5", "z1", "panda"}
    assert {c.dof for c in cells} == {3, 6, 7} and {c.N for c in cells} == {10, 20, 30, 40}
    assert {c.levels for c in cells if c.robot != "dipc"} == {1, 2, 3}
    skipped = {(c.robot, c.levels, c.N) for c in cells if c.skip}
    assert ("panda", 3, 40) in skipped and ("panda", 3, 30) in skipped and ("dipc", 2, 40) not in skipped
    assert all(c.controller == "hcc" for c in cells if c.skip)
    plans = expand(get_suite("scaling"))
    assert len(plans) == len({(c.robot, c.levels, c.N) for c in cells})
    for p in plans:
        key = (p.stack.robot, len(p.stack.tasks), p.stack.horizon)
        ctrls = {c.controller for c in p.cells}
        assert {"osc", "hcc-sf", "hcc-fast"} <= ctrls
        assert ("hcc" in ctrls) == (key not in skipped), key


def test_derive_stack():
    st = resolve_task("ur5_reach")
    d = scaling.derive_stack(st, 2, "ur5_torque")
    assert [t.name for t in d.tasks] == ["ee", "tool"] and len(d.damping) == 2 and len(d.hqp_damping) == 2
    tq = resolve_task("ur5_torque")
    assert np.array_equal(d.tasks[1].Ru, tq.tasks[1].Ru) and d.tasks[0].sigma_d.tolist() == st.tasks[0].sigma_d.tolist()
    assert d.name == "ur5_reach-Ru-2lvl" and scaling.derive_stack(st, 1).name == "ur5_reach-1lvl"
    with pytest.raises(ValueError, match="levels must be in 1..3"):
        scaling.derive_stack(st, 4)
    with pytest.raises(ValueError, match="does not match"):
        scaling.derive_stack(st, 1, "panda_torque")


def test_trace_ratio():
    rng = np.random.default_rng(0)
    b = rng.standard_normal((300, 3))
    out = scaling.trace_ratio(2.0 * b, b)
    assert (
        out["ratio"] == pytest.approx(4.0) and out["ci"][0] == pytest.approx(4.0) and out["ci"][1] == pytest.approx(4.0)
    )


def test_report_from_the_store_through_the_harness(tmp_path):
    """The wrapper runs the suite into a store and renders every grid cell from it (sizes from the solve report)."""
    out, store = tmp_path / "out", tmp_path / "store"
    argv = ["--robots", "dipc", "--horizons", "10", "--samples", "8", "--jobs", "1", "--quiet", "--allow-dirty"]
    assert scaling.main([*argv, "--store", str(store), "--out", str(out)]) == 0
    import json

    rows = json.loads((out / "results.json").read_text())["rows"]
    grid = scaling.grid(["dipc"], [10])
    assert sorted((r["levels"], r["formulation"]) for r in rows) == sorted((c.levels, c.formulation) for c in grid)
    by = {(r["levels"], r["formulation"]): r for r in rows}
    full = by[(2, "hcc[clarabel]")]
    assert full["status"] == "ok" and full["levels_solved"] == 2 and full["samples"] == 8
    # the size estimate of the skip rule is the built task-1 SDP's largest PSD block
    assert full["largest_psd"] >= scaling.stack_history_size(resolve_task("dipc_paper"), 10)["largest_psd"]
    lo, hi = full["var_ratio_ci"]
    assert lo <= full["var_ratio"] <= hi
    text = (out / "README.md").read_text()
    assert text.count("| dipc | 3 |") == len(grid) and "solve_vs_N.png" in text
    # re-rendering from the store gives the same tables
    assert scaling.main([*argv, "--store", str(store), "--out", str(tmp_path / "again"), "--report-only"]) == 0
    again = (tmp_path / "again" / "README.md").read_text()
    assert again.split("## Fitted")[1].split("## Software")[0] == text.split("## Fitted")[1].split("## Software")[0]
    assert scaling.main(["--robots", "nope", "--allow-dirty"]) == 2
