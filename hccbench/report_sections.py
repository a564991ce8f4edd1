"""Sections every study report shares: the provenance block and the per-level SDP diagnostics.

**Provenance.** :func:`environment` describes the software and machine when a study runs (the harness stores
it with every ``hccbench run``): :func:`hccbench.provenance.provenance` (git commit and clean-tree flag,
versions, host-free machine summary) plus the SDP back-ends' versions. :func:`provenance_blocks` renders such
a record, or an older store's flat record, as the Software and Hardware tables; it is the one place that reads
either shape. Host and user names are never printed.

**SDP diagnostics.** :func:`diagnostics_blocks` tabulates :func:`hccbench.sdp_diagnostics.level_diagnostics`
of one representative cell per (stack, controller) (seeds share one preparation): status, method,
iterations, set-up and solve time, objective (only for an ok status), residual checks and certificates.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from typing import Any

from hccbench import provenance
from hccbench.cellgroups import Group, group_name
from hccbench.conic import make_solver
from hccbench.document import Block
from hccbench.fmt import num
from hccbench.sdp_diagnostics import level_diagnostics
from hccbench.style import REFERENCE_LABEL, short_labels

# Versions a sweep records beyond hccbench.provenance.DISTRIBUTIONS (optional back-ends and executors).
EXTRA_DISTRIBUTIONS: tuple[str, ...] = ("proxsuite", "mosek", "distributed")


# ============================================================================================ environment
def environment(solver_specs: Iterable[str] = ()) -> dict[str, Any]:
    """Software and hardware description stored with every ``hccbench run`` and printed in reports.

    :func:`hccbench.provenance.provenance` (git commit and clean-tree flag, versions, host-free machine
    summary, UTC date) plus the versions of the SDP back-ends the run uses and the 1, 5, 15-minute load averages
    (``loadavg``), with the machine's fields also at
    the top level (``cpu``, ``cores``, ``memory_gib``, ``platform``, ``python``, ``blas``) for the readers of
    the older flat record.

    Args:
        solver_specs: SDP back-end specs whose versions to record (e.g. ``["clarabel", "cvxpy:SCS"]``).
    """
    solvers: dict[str, str] = {}
    for spec in solver_specs:
        try:
            solvers[spec] = str(make_solver(spec).version())
        except Exception as exc:  # noqa: BLE001 - an unusable back-end is recorded, not raised
            solvers[spec] = f"unavailable ({type(exc).__name__})"
    prov = provenance.provenance((*provenance.DISTRIBUTIONS, *EXTRA_DISTRIBUTIONS))
    m = prov["machine"]
    try:
        load = [float(x) for x in os.getloadavg()]  # 1, 5, 15-minute load averages when the run starts
    except (OSError, AttributeError):
        load = None
    return {
        **prov,
        "loadavg": load,
        "solvers": solvers,
        "cpu": m.get("cpu"),
        "cores": m.get("logical_cores"),
        "memory_gib": m.get("memory_gib"),
        "platform": m.get("system"),
        "python": m.get("python"),
        "blas": m.get("blas") or {},
    }


# ============================================================================================ provenance
def _normalised(env: Mapping[str, Any]) -> dict[str, Any]:
    """One view of a provenance record: ``provenance.provenance()``'s shape, or the older flat record."""
    m = env.get("machine") if isinstance(env.get("machine"), Mapping) else {}
    git = env.get("git") if isinstance(env.get("git"), Mapping) else {}
    return {
        "commit": git.get("label") or git.get("commit") or "",
        "versions": {k: v for k, v in (env.get("versions") or {}).items() if k != "python"},
        "solvers": env.get("solvers") or {},
        "python": m.get("python") or env.get("python", "?"),
        "platform": m.get("system") or env.get("platform", "?"),
        "blas": m.get("blas") or env.get("blas") or {},
        "cpu": m.get("cpu") or env.get("cpu", "?"),
        "cores": m.get("logical_cores") or env.get("cores", "?"),
        "memory_gib": m.get("memory_gib") or env.get("memory_gib", "?"),
        "date": env.get("date", "?"),
    }


def provenance_blocks(env: Mapping[str, Any], extra_software: Iterable[tuple[str, str]] = ()) -> list[Block]:
    """The Software and Hardware sections of a provenance record.

    Args:
        env: :func:`environment` or ``hccbench.provenance.provenance()`` output.
        extra_software: More ``(name, version)`` rows (e.g. the back-end versions the cells recorded).
    """
    e = _normalised(env)
    rows = [["Python", e["python"]], ["platform", e["platform"]]]
    if e["commit"]:
        rows.insert(0, ["hccbench commit", e["commit"]])  # "<sha>+dirty" for a modified tree
    rows += [[k, v] for k, v in sorted(e["versions"].items())]
    rows += [[f"SDP back-end {k}", v] for k, v in sorted(e["solvers"].items())]
    rows += [[k, v] for k, v in extra_software]
    blas = e["blas"]
    rows.append(["BLAS", " ".join(str(blas.get(k, "")) for k in ("name", "version")).strip() or "?"])
    if blas.get("configuration"):
        rows.append(["BLAS configuration", " ".join(str(blas["configuration"]).split())])
    for key in ("kernel", "threads (client)", "OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if key in blas:
            rows.append([f"BLAS {key}", str(blas[key])])
    hw = [["CPU", str(e["cpu"])], ["cores", str(e["cores"])], ["memory (GiB)", str(e["memory_gib"])]]
    hw.append(["recorded", str(e["date"])])
    return [
        Block("h", 2, "Software"),
        Block("table", ["software", "version"], rows),
        Block("h", 2, "Hardware"),
        Block("table", ["", ""], hw),
    ]


# ============================================================================================ SDP diagnostics
DIAGNOSTICS_HEADER = [
    "stack",
    "controller",
    "level",
    "status",
    "method",
    "iterations",
    "set-up (s)",
    "solve (s)",
    "objective",
    "eq. residual",
    "min LMI eig.",
    "min SOC margin",
    "dual gap (rel.)",
    "bounds met",
]


def diagnostics_rows(groups: Iterable[Group]) -> list[list[str]]:
    """One row per (stack, controller, level) with levels (representative cell: the lowest seed)."""
    rows = []
    for g in groups:
        shorts = short_labels(g.labels)
        order = [t.name for t in g.tasks]
        for lab in g.labels:
            if lab == REFERENCE_LABEL or not g.by_label.get(lab):
                continue
            cell = g.by_label[lab][0]
            for lev in level_diagnostics(cell.get("info"), order):
                rows.append(
                    [
                        group_name(g.key),
                        shorts[lab],
                        lev.task,
                        lev.status + ("" if lev.accepted is None else (" (accepted)" if lev.accepted else "")),
                        lev.method,
                        num(lev.iterations),
                        num(lev.setup_time),
                        num(lev.solve_time),
                        num(lev.objective),
                        num(lev.eq_residual),
                        num(lev.psd_min_eig),
                        num(lev.soc_min),
                        num(lev.dual_gap),
                        num(lev.constraints_met),
                    ]
                )
    return rows


def diagnostics_blocks(groups: Iterable[Group]) -> list[Block]:
    """The per-level diagnostics table, or a sentence when no cell solved levels."""
    rows = diagnostics_rows(groups)
    if not rows:
        return [Block("p", "No cell of this store solved per-level problems (no HCC formulation ran).")]
    return [Block("table", DIAGNOSTICS_HEADER, rows)]


# ============================================================================================ receding horizon
RECEDING_HEADER = [
    "stack",
    "controller",
    "seed",
    "re-solves",
    "failed",
    "wall p50 (s)",
    "wall p99 (s)",
    "CPU p50 (s)",
    "CPU p99 (s)",
    "Δt (s)",
    "within Δt",
]


def receding_rows(cells: Iterable[Mapping[str, Any]]) -> list[list[str]]:
    """One row per cell of a receding-horizon controller (``info["details"]["receding"]["summary"]``, hcc-mpc)."""
    rows = []
    for c in cells:
        info = c.get("info") or {}
        summ = ((info.get("details") or {}).get("receding") or {}).get("summary")
        if not summ:
            continue
        wall, cpu = summ.get("wall") or {}, summ.get("cpu") or {}
        within = summ.get("within_period")
        rows.append(
            [
                f"{c['robot']}/{c['task']} N={c['horizon']}",
                str(c["label"]),
                str(c["seed"]),
                str(summ.get("count", 0)),
                str(summ.get("failures", 0)),
                num(wall.get("p50")),
                num(wall.get("p99")),
                num(cpu.get("p50")),
                num(cpu.get("p99")),
                num(summ.get("control_period")),
                "—" if within is None else f"{100.0 * within:.0f} %",
            ]
        )
    return rows


def receding_blocks(cells: Iterable[Mapping[str, Any]]) -> list[Block]:
    """The re-solve times of the receding-horizon cells against the control period, or a sentence when none ran."""
    rows = receding_rows(cells)
    if not rows:
        return [Block("p", "No receding-horizon controller (hcc-mpc) ran in this store.")]
    return [
        Block(
            "p",
            "Per cell: the re-solves during the rollout (one per re-solve step for the whole batch, docs/method.md"
            " §12 D14), those that failed and kept the plan, and the percentiles of their wall and CPU time"
            " (measurement, re-linearisation, problem build and solve) against the control period Δt.",
        ),
        Block("table", RECEDING_HEADER, rows),
    ]
