"""Command-line interface: ``hccbench list | run | report | export | view | compare``.

Thin by design: argument parsing and dispatch (``set_defaults(func=...)``); the work lives in the modules
it calls. Every user mistake ends in one line on stderr and exit code 2, never a traceback.

Exit codes (:mod:`hccbench.errors`): 0 success; 1 an error that is not the user's (a plugin that fails to load,
a report that cannot be written); 2 bad input, including an unreachable ``--scheduler`` and an unwritable
``--output``; 3 ``hccbench run`` finished with failed cells (the count is printed; ``--allow-failures`` exits 0);
130 interrupted (Ctrl-C), completed cells kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from hccbench import __version__, registry
from hccbench.errors import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_USAGE, HccbenchError, UsageError
from hccbench.overrides import parse_set

DEFAULT_OUT = "runs/latest"
DEFAULT_TIME_LIMIT = 1800.0  # s; keep equal to hccbench.harness.DEFAULT_TIME_LIMIT (a test checks it)
RECORD_THRESHOLD = 24  # keep equal to hccbench.harness.RECORD_THRESHOLD (a test checks it)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"hccbench: error: {message}\n")


def _csv(value: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got '{value}'")
    return items


def _int_list(value: str) -> list[int]:
    try:
        return [int(v) for v in _csv(value)]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got '{value}'") from exc


def _nonneg_int(value: str) -> int:
    try:
        v = int(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer, got '{value}'") from exc
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _horizon(value: str) -> int:
    try:
        v = int(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected an integer horizon, got '{value}'") from exc
    if v < 2:
        raise argparse.ArgumentTypeError(f"expected a horizon >= 2, got {v}")
    return v


def _pos_float(value: str) -> float:
    try:
        v = float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got '{value}'") from exc
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {value}")
    return v


BACKEND_COLUMN = {
    registry.BACKEND_REQUIRED: "yes",
    registry.BACKEND_FALLBACK: "fallback only",
    registry.BACKEND_NONE: "no",
}


def _print_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_lines=False)
    for col in columns:
        table.add_column(col)
    for r in rows:
        table.add_row(*r)
    Console(width=160).print(table)


def cmd_list(args: argparse.Namespace) -> int:
    """``hccbench list KIND``: table (default) or JSON of the registered plugins (suites: with their size)."""
    if args.kind == "suites":
        return _list_suites(args)
    rows = registry.info(args.kind)
    if args.json:
        print(json.dumps([r.as_dict() for r in rows], indent=2))
        return 0
    cols = ["name", "usable", "description", "distribution"]
    if args.kind == "controllers":  # --solver multiplies the controllers that solve with the back-end only
        cols.insert(2, "SDP back-end")
    table = []
    for r in rows:
        row = [r.name, "yes" if r.usable else f"no: {r.reason}", r.description, r.distribution]
        if args.kind == "controllers":
            row.insert(2, BACKEND_COLUMN.get(r.sdp_backend, "?"))
        table.append(row)
    _print_table(f"hccbench {args.kind}", cols, table)
    return 0


def _list_suites(args: argparse.Namespace) -> int:
    """``hccbench list suites``: name, description, comparisons, cells and horizons of every registered suite."""
    from hccbench import suites

    rows = []
    for name in suites.suite_names():
        try:
            rows.append(suites.summary(suites.get_suite(name)))
        except HccbenchError as exc:  # a suite whose tasks or plugins are missing here is listed with the reason
            rows.append({"name": name, "description": "", "error": str(exc)})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    table = []
    for r in rows:
        if "error" in r:
            table.append([r["name"], f"not usable: {r['error']}", "", "", ""])
            continue
        hs = ", ".join(map(str, r["horizons"]))
        table.append([r["name"], r["description"], str(r["comparisons"]), str(r["cells"]), hs])
    _print_table("hccbench suites", ["name", "description", "comparisons", "cells", "horizons N"], table)
    return 0


def validate_run_names(args: argparse.Namespace) -> None:
    """Check every robot, task, controller and solver name against the registries (no import).

    Raises:
        UnknownPluginError: The first unknown name (message lists the valid ones).
    """
    _resolve_tasks_dirs(args)
    for r in args.robot or []:
        registry.check_name("robots", r)
    for t in args.task or []:
        if t.endswith(".toml") or os.sep in t:
            if not os.path.isfile(t):
                raise UsageError(f"task file '{t}' does not exist")
        else:
            registry.check_name("tasks", t)
    for c in args.controller or []:
        registry.check_name("controllers", c)
    for s in args.solver or []:
        registry.check_name("solvers", s.partition(":")[0])
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UsageError(f"--out '{args.out}' is a file, not a directory")
    if args.scheduler and args.executor != "dask":
        raise UsageError(f"--scheduler {args.scheduler} needs --executor dask (the local executor has no scheduler)")
    parse_set(args.set or [])


def _resolve_tasks_dirs(args: argparse.Namespace) -> None:
    """``--tasks-dir DIR``: a ``--task NAME`` that is ``DIR/NAME.toml`` becomes that path (first folder wins).

    Raises:
        UsageError: A ``--tasks-dir`` that is not a directory.
    """
    dirs = getattr(args, "tasks_dir", None) or []
    for d in dirs:
        if not os.path.isdir(d):
            raise UsageError(f"--tasks-dir '{d}' is not a directory")
    if not dirs or not args.task:
        return
    resolved = []
    for t in args.task:
        if not (t.endswith(".toml") or os.sep in t):
            hit = next(
                (os.path.join(d, f"{t}.toml") for d in dirs if os.path.isfile(os.path.join(d, f"{t}.toml"))), None
            )
            t = hit or t
        resolved.append(t)
    args.task = resolved


def cmd_run(args: argparse.Namespace) -> int:
    """``hccbench run``: validate, then hand over to the harness (``--dry-run``: list the cells only)."""
    validate_run_names(args)
    from hccbench import harness

    if args.dry_run:
        print("\n".join(harness.dry_run(args)))
        return 0
    return int(harness.run_command(args) or 0)


def cmd_report(args: argparse.Namespace) -> int:
    """``hccbench report [DIR]`` (default runs/latest)."""
    from hccbench.report import report_command

    return int(report_command(args) or 0)


def cmd_export(args: argparse.Namespace) -> int:
    """``hccbench export [DIR]`` (default runs/latest): writes the wide table, prints its path."""
    from hccbench.store import export

    print(export(args.dir, args.format, args.output))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    """``hccbench compare RUN_A RUN_B``: the same cells in two stores, metric differences, what changed."""
    from hccbench.compare import compare_stores, render

    cmp = compare_stores(args.run_a, args.run_b, args.metric or ())
    print(json.dumps(cmp.as_dict(), indent=2) if args.json else "\n".join(render(cmp, args.all)))
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    """``hccbench view DIR [CELL]``."""
    from hccbench.recording import view_command

    return int(view_command(args) or 0)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by the docs test)."""
    p = _Parser(prog="hccbench", description="Benchmark HCC against OSC and HQP on robots and SDP back-ends.")
    p.add_argument("--version", action="version", version=f"hccbench {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    pl = sub.add_parser("list", help="list registered robots, tasks, controllers, solvers or suites")
    pl.add_argument("kind", choices=list(registry.KINDS))
    pl.add_argument("--json", action="store_true", help="machine-readable JSON list")
    pl.set_defaults(func=cmd_list)

    pr = sub.add_parser("run", help="run a sweep (default: the built-in 'default' suite)")
    pr.add_argument("--suite", default=None, help="named suite (default: 'default'; `hccbench list suites`)")
    pr.add_argument("--robot", type=_csv, help="robots to keep (comma-separated)")
    pr.add_argument("--task", type=_csv, help="task stacks: registered names or paths to TOML files")
    pr.add_argument("--controller", type=_csv, help="controllers (comma-separated)")
    pr.add_argument(
        "--solver",
        type=_csv,
        help="SDP back-ends, e.g. clarabel,scs,cvxpy:SCS: one cell each for the controllers that solve with the"
        " back-end (`hccbench list controllers`; not hcc-fast, which uses it only as a fallback)",
    )
    pr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="CONTROLLER.KEY=VALUE",
        help="a declared controller setting, e.g. osc.kp=25 (TOML value; repeatable)",
    )
    seeds = pr.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, help="one seed")
    seeds.add_argument("--seeds", type=_int_list, help="several seeds (comma-separated)")
    pr.add_argument("--samples", type=_nonneg_int, help="Monte-Carlo runs per cell")
    pr.add_argument(
        "--horizon",
        type=_horizon,
        default=None,
        help="override every stack's horizon N (>= 2; printed; default: each task file's own)",
    )
    pr.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    pr.add_argument("--jobs", type=_nonneg_int, default=None, help="parallel worker processes (default: all cores)")
    pr.add_argument("--executor", choices=["local", "dask"], default="local")
    pr.add_argument("--scheduler", default=None, help="Dask scheduler address (with --executor dask)")
    rec = pr.add_mutually_exclusive_group()
    rec.add_argument(
        "--record",
        dest="record",
        action="store_true",
        default=None,
        help=f"write .rrd recordings (default: on for sweeps of at most {RECORD_THRESHOLD} comparisons)",
    )
    rec.add_argument("--no-record", dest="record", action="store_false", help="do not write recordings")
    pr.add_argument("--rerun", action="store_true", help="redo cells already in the store")
    pr.add_argument(
        "--dry-run", action="store_true", help="list the cells and which are done; run nothing, write nothing"
    )
    pr.add_argument(
        "--allow-failures", action="store_true", help="exit 0 even when cells failed (default: exit 3 and the count)"
    )
    pr.add_argument("--no-report", dest="report", action="store_false", help="do not write DIR/report.md at the end")
    pr.add_argument(
        "--time-limit",
        type=_pos_float,
        default=None,
        help=f"time limit per job (one comparison, or one shared SDP preparation) in seconds (default"
        f" {DEFAULT_TIME_LIMIT:g}); a job over it is killed and its cells recorded as 'timeout'",
    )
    pr.add_argument(
        "--sdp-time-limit",
        type=_pos_float,
        default=None,
        help="SDP time limit in seconds, passed to the SDP controllers that take one (hcc, cs-weighted: for the"
        " whole stack of SDPs)",
    )
    pr.add_argument("--accuracy", choices=["low", "default", "high"], default="default", help="SDP accuracy")
    pr.add_argument("--execution", choices=["reconstruction", "markov"], default=None, help="HCC execution mode")
    pr.add_argument("--hqp-solver", default=None, help="QP solver of the HQP baseline (qpsolvers name)")
    pr.add_argument(
        "--tasks-dir",
        action="append",
        default=[],
        help="extra folder of TOML task files: --task NAME finds DIR/NAME.toml",
    )
    log = pr.add_mutually_exclusive_group()
    log.add_argument("--quiet", action="store_true", help="no progress output")
    log.add_argument("--plain", action="store_true", help="plain log lines instead of a live display")
    pr.set_defaults(func=cmd_run)

    prep = sub.add_parser("report", help="write DIR/report.md (and plots) from a results store")
    prep.add_argument("dir", nargs="?", default=DEFAULT_OUT, help=f"output directory of a run (default {DEFAULT_OUT})")
    prep.add_argument("--format", choices=["md", "html"], default="md")
    prep.add_argument(
        "--template",
        default="sweep",
        help="report template: 'sweep' (DIR/report.md) or a study's (e.g. 'paper', written to --out)",
    )
    prep.add_argument("--out", default=None, help="report directory of a study template (e.g. reports/paper)")
    prep.add_argument(
        "--allow-dirty",
        action="store_true",
        help="study templates: render from a modified work tree (recorded as '+dirty', with a banner)",
    )
    prep.set_defaults(func=cmd_report)

    pe = sub.add_parser("export", help="export DIR/results.sqlite to CSV or Parquet")
    pe.add_argument("dir", nargs="?", default=DEFAULT_OUT, help=f"output directory of a run (default {DEFAULT_OUT})")
    pe.add_argument("--format", choices=["csv", "parquet"], default="csv")
    pe.add_argument("--output", default=None, help="output file (default DIR/results.<format>)")
    pe.set_defaults(func=cmd_export)

    pv = sub.add_parser("view", help="print (and run, with a display) the rerun command for a recording")
    pv.add_argument("dir")
    pv.add_argument("cell", nargs="?", default=None)
    pv.set_defaults(func=cmd_view)

    pc = sub.add_parser("compare", help="the same cells in two stores: metric differences with CIs, what changed")
    pc.add_argument("run_a", metavar="RUN_A", help="output directory of run A")
    pc.add_argument("run_b", metavar="RUN_B", help="output directory of run B")
    pc.add_argument("--metric", action="append", default=[], help="compare metrics whose name contains this")
    pc.add_argument("--all", action="store_true", help="also list metrics that did not change")
    pc.add_argument("--json", action="store_true", help="machine-readable JSON")
    pc.set_defaults(func=cmd_compare)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hccbench`` script.

    Returns:
        Exit code (see the module docstring): 0 success, 1 other failures, 2 usage errors, 3 failed cells, 130
        interrupted.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        if args.command is None:
            # `hccbench` alone prints help; `hccbench run` is the main job.
            parser.print_help()
            return 0
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"hccbench: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except HccbenchError as exc:
        print(f"hccbench: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("hccbench: interrupted; completed cells are kept in the store", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
