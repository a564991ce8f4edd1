"""Sections every study report shares: the provenance block and the per-level SDP diagnostics.

**Provenance.** :func:`environment` describes the software and machine when a study runs (the harness stores
it with every ``hccbench run``); :func:`provenance_blocks` renders such a record, or the record of
``hccbench.provenance.provenance()`` (keys ``git``, ``versions``, ``machine``, ``date``), as the Software and
Hardware tables. It is the one place that reads either shape. Host and user names are never printed.

**SDP diagnostics.** :func:`diagnostics_blocks` tabulates :func:`hccbench.sdp_diagnostics.level_diagnostics`
of one representative cell per (stack, controller) (seeds share one preparation): status, method,
iterations, set-up and solve time, objective (only for an ok status), residual checks and certificates.
"""

from __future__ import annotations

import datetime as _dt
import getpass
import os
import platform
import sys
from collections.abc import Iterable, Mapping
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from hccbench.cellgroups import Group, group_name
from hccbench.conic import make_solver
from hccbench.document import Block
from hccbench.fmt import num
from hccbench.sdp_diagnostics import level_diagnostics
from hccbench.style import REFERENCE_LABEL, short_labels

DISTRIBUTIONS: tuple[str, ...] = (
    "hccbench",
    "numpy",
    "scipy",
    "pin",
    "matplotlib",
    "rerun-sdk",
    "qpsolvers",
    "daqp",
    "proxsuite",
    "cvxpy",
    "clarabel",
    "scs",
    "mosek",
    "distributed",
)


# ============================================================================================ environment
def _dist_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return ""


def _first_value(path: str, key: str) -> str | None:
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                if line.startswith(key):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def _blas() -> dict[str, Any]:
    out: dict[str, Any] = {}
    try:
        cfg = np.show_config(mode="dicts")  # type: ignore[call-arg]
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        out = {"name": b.get("name", ""), "version": b.get("version", "")}
        if b.get("openblas configuration"):
            out["configuration"] = b["openblas configuration"]
    except Exception:  # noqa: BLE001 - older numpy: leave it out
        pass
    try:
        from threadpoolctl import threadpool_info  # optional: the thread counts numpy's BLAS really uses

        out["threads (client)"] = [d.get("num_threads") for d in threadpool_info()]
    except ImportError:
        out["threads (client)"] = (
            os.environ.get("OMP_NUM_THREADS") or os.environ.get("OPENBLAS_NUM_THREADS") or "default"
        )
    return out


def environment(solver_specs: Iterable[str] = ()) -> dict[str, Any]:
    """Software and hardware description stored with every ``hccbench run`` and printed in reports.

    Args:
        solver_specs: SDP back-end specs whose versions to record (e.g. ``["clarabel", "cvxpy:SCS"]``).

    Returns:
        JSON-ready dict: ``versions``, ``solvers``, ``blas``, ``cpu``, ``cores``, ``memory_gib``,
        ``platform``, ``python``, ``date``, ``run_by``.
    """
    solvers: dict[str, str] = {}
    for spec in solver_specs:
        try:
            solvers[spec] = str(make_solver(spec).version())
        except Exception as exc:  # noqa: BLE001
            solvers[spec] = f"unavailable ({type(exc).__name__})"
    try:
        user = getpass.getuser()
    except Exception:  # noqa: BLE001
        user = "?"
    mem = _first_value("/proc/meminfo", "MemTotal:")
    return {
        "versions": {d: v for d in DISTRIBUTIONS if (v := _dist_version(d))},
        "solvers": solvers,
        "blas": _blas(),
        "cpu": _first_value("/proc/cpuinfo", "model name") or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "memory_gib": round(int(mem.split()[0]) / 1024**2, 1) if mem else None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "run_by": f"{user}@{platform.node()}",
    }


# ============================================================================================ provenance
def _normalised(env: Mapping[str, Any]) -> dict[str, Any]:
    """One view of either record shape (see the module docstring)."""
    if "machine" in env:  # hccbench.provenance.provenance()
        m = env.get("machine") or {}
        git = env.get("git") or {}
        commit = git.get("commit") or "unknown"
        return {
            "commit": f"{commit}+dirty" if git.get("dirty") else commit,
            "versions": env.get("versions") or {},
            "solvers": env.get("solvers") or {},
            "python": m.get("python", "?"),
            "platform": m.get("system", "?"),
            "blas": m.get("blas") or {},
            "cpu": m.get("cpu", "?"),
            "cores": m.get("logical_cores", "?"),
            "memory_gib": m.get("memory_gib", "?"),
            "date": env.get("date", "?"),
        }
    return {
        "commit": env.get("commit", ""),
        "versions": env.get("versions") or {},
        "solvers": env.get("solvers") or {},
        "python": env.get("python", "?"),
        "platform": env.get("platform", "?"),
        "blas": env.get("blas") or {},
        "cpu": env.get("cpu", "?"),
        "cores": env.get("cores", "?"),
        "memory_gib": env.get("memory_gib", "?"),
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
        rows.insert(0, ["hccbench commit", e["commit"]])
    rows += [[k, v] for k, v in sorted(e["versions"].items())]
    rows += [[f"SDP back-end {k}", v] for k, v in sorted(e["solvers"].items())]
    rows += [[k, v] for k, v in extra_software]
    blas = e["blas"]
    rows.append(["BLAS", " ".join(str(blas.get(k, "")) for k in ("name", "version")).strip() or "?"])
    if blas.get("configuration"):
        rows.append(["BLAS configuration", " ".join(str(blas["configuration"]).split())])
    if "threads (client)" in blas:
        rows.append(["BLAS threads (client)", str(blas["threads (client)"])])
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
