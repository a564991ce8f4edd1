"""Cells of a results store grouped by stack, and the pooled statistics of each group (for every report).

A *group* is one stack configuration: (robot, task, horizon, runs per seed, hash of the full stack config),
so cells of different configurations never mix. Within a group each controller label has one cell per seed;
:func:`pooled_group` pools every label's seeds with :func:`hccbench.metrics.pooled_metrics` (the terminal
samples come from the store) against ``osc`` as the variance-ratio reference and the noise-free ``osc w/o``
terminal positions as the HCC targets ``μ^d_{i,N}`` (or the goals when the stack's ``hcc.target`` is
``goal``).

Units of task axes (:func:`axis_units`): frame and centre-of-mass tasks are positions in m; a joint task's
axis is in m for a prismatic joint and rad for a revolute one (read from the robot's Pinocchio model; "" when
the robot cannot be loaded).
"""

from __future__ import annotations

import functools
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hccbench.metrics import PoolCell, PoolTask, axis_names, pooled_metrics
from hccbench.robot import TaskMapSpec
from hccbench.store import Store, config_key
from hccbench.style import REFERENCE_LABEL

GroupKey = tuple[str, str, int, int, str]
RATIO_REFERENCE = "osc"  # the variance ratios' reference label (OSC with noise, same noise bank)


def stack_hash(c: dict[str, Any]) -> str:
    """Short content hash of a cell's full stack configuration (cells of different configurations never mix)."""
    return config_key((c.get("config") or {}).get("stack") or {})[:8]


def group_key(c: dict[str, Any]) -> GroupKey:
    """Cells are tabulated per (robot, task, horizon, runs, stack configuration)."""
    return (c["robot"], c["task"], int(c["horizon"] or 0), int(c["samples"] or 0), stack_hash(c))


def group_title(k: GroupKey) -> str:
    """Heading of one stack's section (with the configuration hash: a store can hold an older configuration)."""
    return f"{k[0]} / {k[1]} (N = {k[2]}, {k[3]} runs per seed, stack config {k[4]})"


def group_name(k: GroupKey) -> str:
    """Short name of a stack in tables: ``task N=30``."""
    return f"{k[1]} N={k[2]}"


def label_order(labels: Iterable[str]) -> list[str]:
    """``osc w/o``, ``osc``, then the others alphabetically."""
    first = {REFERENCE_LABEL: 0, RATIO_REFERENCE: 1}
    return sorted(set(labels), key=lambda lab: (first.get(lab, 2), lab))


def map_spec(task_cfg: dict[str, Any]) -> TaskMapSpec:
    """The :class:`TaskMapSpec` of a stored task configuration (``config.stack.tasks[i].map``)."""
    m = task_cfg.get("map") or {}
    return TaskMapSpec(
        m.get("kind", "frame"), m.get("target", ""), tuple(m.get("axes", ())), tuple(m.get("joints", ()))
    )


def pool_tasks(cell: dict[str, Any]) -> list[PoolTask]:
    """The tasks of a cell's stack configuration, in priority order."""
    out = []
    for t in (cell.get("config") or {}).get("stack", {}).get("tasks", []):
        out.append(
            PoolTask(
                name=t["name"],
                axes=tuple(axis_names(map_spec(t))),
                goal=np.asarray(t["goal"], dtype=float),
                sigma_d=np.asarray(t["sigma_d"], dtype=float),
                eta=float(t["eta"]),
            )
        )
    return out


@functools.cache
def _joint_kinds(robot: str) -> tuple[str, ...] | None:
    """``"m"`` or ``"rad"`` per velocity index of a registered robot (None when it cannot be loaded)."""
    from hccbench import registry

    try:
        model = registry.load("robots", robot)().model
    except Exception:  # noqa: BLE001 - a report must not need the robot's plugin: units are then left out
        return None
    kinds: list[str] = [""] * model.nv
    for j in range(1, model.njoints):
        jm = model.joints[j]
        short = jm.shortname()
        unit = "m" if short.startswith("JointModelP") else "rad"
        for k in range(jm.nv):
            kinds[jm.idx_v + k] = unit
    return tuple(kinds)


def axis_units(robot: str, task_cfg: dict[str, Any]) -> list[str]:
    """Unit of every axis of a stored task: m for frame/CoM, m or rad per joint of a joint task."""
    spec = map_spec(task_cfg)
    if spec.kind != "joint":
        return ["m"] * spec.dim
    kinds = _joint_kinds(robot)
    return [kinds[j] if kinds is not None and j < len(kinds) else "" for j in spec.joints]


def task_unit(robot: str, task_cfg: dict[str, Any]) -> str:
    """One unit for a whole task (its axes' unit when they agree, else ``m, rad``)."""
    units = list(dict.fromkeys(axis_units(robot, task_cfg)))
    return ", ".join(u for u in units if u)


@dataclass
class Group:
    """One stack configuration of a store.

    Attributes:
        key: :func:`group_key`.
        cells: Every cell of the group.
        by_label: Cells per label, sorted by seed.
        pooled: Per label with at least one ok cell, :func:`hccbench.metrics.pooled_metrics` over its seeds.
        tasks: The stack's tasks.
        units: Unit per task name.
        axis_units: Units per task name, one per axis.
    """

    key: GroupKey
    cells: list[dict[str, Any]]
    by_label: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    pooled: dict[str, dict[str, Any]] = field(default_factory=dict)
    tasks: list[PoolTask] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)
    axis_units: dict[str, list[str]] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        """Labels in report order (:func:`label_order`)."""
        return label_order(self.by_label)

    def ok(self, label: str) -> list[dict[str, Any]]:
        """The label's cells with status ok, by seed."""
        return [c for c in self.by_label.get(label, []) if c["status"] == "ok"]


def _targets(store: Store, g: Group) -> list[np.ndarray] | None:
    """``μ^d_{i,N}``: the goals (``hcc.target = goal``) or the noise-free reference's terminal positions."""
    ok = [c for c in g.cells if c["status"] == "ok"]
    if not ok:
        return None
    hcc = ((ok[0].get("config") or {}).get("stack") or {}).get("hcc") or {}
    if hcc.get("target", "reference") == "goal":
        return [t.goal for t in g.tasks]
    refs = g.ok(REFERENCE_LABEL)
    if not refs:
        return None
    term = store.terminal(refs[0]["cell_key"])
    if any(t.name not in term or term[t.name].shape[0] != 1 for t in g.tasks):
        return None
    return [term[t.name][0] for t in g.tasks]


def _predicted(c: dict[str, Any]) -> dict[str, np.ndarray]:
    """Terminal predicted task-state covariances of a cell (``info.prediction_terminal``; HCC variants)."""
    pred = (c.get("info") or {}).get("prediction_terminal") or {}
    return {t: np.asarray(v["cov"], dtype=float) for t, v in pred.items() if isinstance(v, dict) and "cov" in v}


def _pool_cells(store: Store, cells: list[dict[str, Any]]) -> list[PoolCell]:
    return [
        PoolCell(c["metrics"], store.terminal(c["cell_key"]), store.clipped(c["cell_key"]), _predicted(c))
        for c in cells
    ]


def pooled_group(store: Store, key: GroupKey, cells: list[dict[str, Any]]) -> Group:
    """Group the cells of one stack configuration and pool every label's seeds (see the module docstring)."""
    g = Group(key, cells)
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for c in cells:
        by[c["label"]].append(c)
    g.by_label = {lab: sorted(v, key=lambda c: c["seed"]) for lab, v in by.items()}
    ok_any = [c for c in cells if c["status"] == "ok"]
    if not ok_any:
        return g
    g.tasks = pool_tasks(ok_any[0])
    task_cfgs = ok_any[0]["config"]["stack"]["tasks"]
    g.units = {t["name"]: task_unit(key[0], t) for t in task_cfgs}
    g.axis_units = {t["name"]: axis_units(key[0], t) for t in task_cfgs}
    targets = _targets(store, g)
    ref_cells = g.ok(RATIO_REFERENCE)
    for lab in g.labels:
        mine = g.ok(lab)
        if not mine:
            continue
        if lab == REFERENCE_LABEL:  # one deterministic noise-free run, the same in every seed: not a sample
            mine = mine[:1]
        seeds = [c["seed"] for c in mine]
        ref = [c for c in ref_cells if c["seed"] in seeds] if lab != REFERENCE_LABEL else []
        ref_ok = len(ref) == len(mine) and bool(ref)
        g.pooled[lab] = pooled_metrics(
            lab,
            g.tasks,
            _pool_cells(store, mine),
            targets,
            _pool_cells(store, ref) if ref_ok else None,
            RATIO_REFERENCE,
        )
    return g


def groups(store: Store, cells: list[dict[str, Any]]) -> list[Group]:
    """Every stack configuration of the cells, sorted by :func:`group_key`, pooled."""
    by: dict[GroupKey, list[dict[str, Any]]] = defaultdict(list)
    for c in cells:
        by[group_key(c)].append(c)
    return [pooled_group(store, k, v) for k, v in sorted(by.items())]
