"""Time of one receding-horizon re-solve of ``hcc-mpc`` (docs/method.md §12 D14), against the control period.

One re-solve at step 15 of N = 30 from a batch of 200 runs of the one-shot plan: batch moments, the noise-free
rollout of the plan from the mean (re-linearisation), the problem build with consistent targets and the warm
dual solve of every level. The same batch and plan every round (``setup`` restores the first plan).
"""

from __future__ import annotations

import pytest

from hccbench.controllers.hcc_mpc import HCCMPC, RecedingPolicy
from hccbench.sim import rollout

STEP, SAMPLES = 15, 200


@pytest.mark.parametrize("warm", [True, False], ids=["warm", "cold"])
@pytest.mark.parametrize("task", ["dipc_paper", "panda_reach"])
def test_receding_resolve(benchmark, get_scenario, task, warm):
    sc = get_scenario(task)
    pol = HCCMPC(warm=warm).prepare(sc)
    policy = pol.policy
    assert isinstance(policy, RecedingPolicy)
    bank = sc.bank(0, SAMPLES)
    policy.steps = frozenset()  # roll the one-shot plan to STEP without re-solving
    X = rollout(sc.sim_plant, policy, sc.initial_states(bank), bank, STEP).X[:, STEP].copy()

    def setup():
        policy.plan = policy.first
        policy.log["resolves"] = []

    benchmark.group = "receding re-solve"
    benchmark.extra_info.update(rt="mpc", robot=sc.robot.name, task=task, horizon=sc.N - STEP, samples=SAMPLES,
                                warm=warm, control_period=sc.stack.dt)  # fmt: skip
    benchmark.pedantic(policy._resolve, args=(STEP, X), setup=setup, rounds=5, iterations=1)
    assert policy.log["resolves"][-1]["status"] == "ok", policy.log["resolves"][-1]
