"""``pipeline``: thin command line over the stages (parse, load config, call a stage).

Every run ends with one of the exit codes of :class:`pipeline.errors.ExitCode` (table in
``docs/reference/exit-codes.md``); an error is one line on stderr, a traceback only with ``--debug``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import signal
import sys
from pathlib import Path

from pipeline import catalog, cluster, progress as watch, remote, store
from pipeline.config import Workflow
from pipeline.workflow import load_workflow
from pipeline.errors import ConfigError
from pipeline.errors import ExitCode, InputError, PipelineError
from pipeline.paths import FMU_DIR
from pipeline.provenance import package_version
from pipeline.traffic.export import export_fcd

# dask's address schemes; a scheduler address is scheme://host:port
_SCHEDULER_RE = re.compile(r"^(tcp|tls|ucx|ws|wss)://[^\s:/]+:(\d{1,5})$")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line (exit code INPUT)."""

    def error(self, message: str):
        print(f"error: {self.prog}: {message} (see --help)", file=sys.stderr)
        sys.exit(ExitCode.INPUT)


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--workers {text!r}: expected a whole number >= 1")
    if n < 1:
        raise argparse.ArgumentTypeError(f"--workers {n}: expected a whole number >= 1 "
                                         f"(omit it for one per core)")
    return n


def _scheduler(text: str) -> str:
    m = _SCHEDULER_RE.match(text)
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise argparse.ArgumentTypeError(
            f"--scheduler {text!r}: expected a dask scheduler address like tcp://host:8786")
    return text


def _verbosity_args(p: argparse.ArgumentParser) -> None:
    """``-q`` / ``-v`` of every command: the level of the ``pipeline`` logger
    (pipeline/progress.py); errors are one line on stderr at every level."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quiet", "-q", action="store_true",
                   help="no progress display (warnings and errors only)")
    g.add_argument("--verbose", "-v", action="store_true",
                   help="more detail: expected cost of every scenario, simulated-time reports, "
                        "the cluster")


def _workflow_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workflow", "-w", required=True, help="study definition (workflows/*.toml)")
    p.add_argument("--out", "-o", help="output folder, or an fsspec URL such as s3://bucket/prefix "
                                       "(docs/howto/remote-output.md; default: the workflow's "
                                       "study.out)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a workflow value, e.g. --set study.flows_vph=[1000,2000]")
    p.add_argument("--workers", type=_workers,
                   help="parallel processes, >= 1 (default: one per core)")
    p.add_argument("--rerun-stale", action="store_true",
                   help="recompute the stored partitions made under other settings (default: "
                        "stop and say what changed)")


def build_parser() -> argparse.ArgumentParser:
    """The ``pipeline`` argument parser (``docs/generate.py`` writes the CLI reference from it)."""
    ap = _Parser(prog="pipeline", description=__doc__)
    ap.add_argument("--debug", action="store_true", help="print tracebacks of errors")
    # The version the fingerprints of every result record (pipeline.provenance).
    ap.add_argument("--version", action="version", version=f"%(prog)s {package_version()}",
                    help="print the package version and exit")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run a stage of the study")
    rsub = run.add_subparsers(dest="stage", required=True, parser_class=_Parser)
    for name, hlp in (("traffic", "SUMO runs -> trajectories/, scenarios.parquet"),
                      ("energy", "trajectories -> energy/, fleet.parquet (dask)"),
                      ("study", "traffic, energy and report in one go, resumable")):
        e = rsub.add_parser(name, help=hlp)
        _verbosity_args(e)
        _workflow_args(e)
        e.add_argument("--scheduler", type=_scheduler,
                       help="address of a dask distributed scheduler, tcp://host:port "
                            "(default: a local cluster)")
        if name == "energy":
            e.add_argument("--trajectories", metavar="PATH",
                           help="speed traces to evaluate: another run's folder, SUMO FCD XML, "
                                "or CSV/Parquet with time_s, speed_mps (pipeline/energy/sources.py)")

    en = sub.add_parser("energy", help="one-off energy evaluations")
    esub = en.add_subparsers(dest="energy_cmd", required=True, parser_class=_Parser)
    ec = esub.add_parser("cycle", help="one trace file (EPA cycle CSV, CSV, Parquet, FCD XML) "
                                       "through one powertrain")
    _verbosity_args(ec)
    ec.add_argument("file", help="trace file")
    ec.add_argument("--powertrain", "-p", required=True, help="cv, ev, hev or a declared table")
    ec.add_argument("--workflow", "-w", help="workflow declaring the powertrain (default: none)")
    ec.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")

    f = sub.add_parser("fmus", help="powertrain FMUs")
    fsub = f.add_subparsers(dest="fmu_cmd", required=True, parser_class=_Parser)
    b = fsub.add_parser("build", help="compile vehicle_models/* into fmus/*.fmu and validate")
    _verbosity_args(b)
    b.add_argument("--dest", help="output folder (default: fmus/ of the source checkout; "
                                  "installed from a wheel: the user cache the pipeline uses)")
    b.add_argument("--force", action="store_true", help="rebuild even if up to date")
    b.add_argument("--fmi", choices=("2", "3", "both"), default="both",
                   help="FMI version(s) to build (default both; FMI 2 builds go to DEST/fmi2)")
    c = fsub.add_parser("capability", help="CV, EV, HEV acceleration capability vs the traffic's (MPC bounds, humans' max)")
    _verbosity_args(c)
    c.add_argument("--dest", help="output folder (default: capability/ in the FMU folder)")

    pl = sub.add_parser("plot", help="time-space density and speed plots of one scenario")
    _verbosity_args(pl)
    pl.add_argument("--out", "-o", required=True, help="a traffic output folder or URL")
    pl.add_argument("--scenario", "-s", action="append", help="scenario id (default: all)")
    pl.add_argument("--window-s", type=float, help="plot only the first N s of the window")

    ex = sub.add_parser("export", help="stored data in other formats")
    xsub = ex.add_subparsers(dest="export_cmd", required=True, parser_class=_Parser)
    xf = xsub.add_parser("fcd", help="a scenario's trajectories as SUMO FCD XML with x/y")
    _verbosity_args(xf)
    xf.add_argument("--out", "-o", required=True, help="a traffic output folder or URL")
    xf.add_argument("--scenario", "-s", required=True, help="scenario id")
    xf.add_argument("--dest", help="file to write (default: OUT/fcd/<scenario>.fcd.xml)")

    rp = sub.add_parser("report", help="figures and tables from a finished study folder")
    _verbosity_args(rp)
    rp.add_argument("--out", "-o", required=True, help="a study output folder or URL")
    return ap


def _load(args) -> tuple[Workflow, Path | str]:
    """The workflow and ``--out``: a local folder, or an fsspec URL (pipeline/remote.py)."""
    wf = load_workflow(args.workflow, args.overrides)
    out = args.out if args.out is not None else wf.study.out
    if not str(out).strip():
        raise InputError("--out: empty output folder name; give a folder, e.g. --out runs/x")
    return wf, (str(out) if remote.is_url(str(out)) else Path(out).expanduser())


def _rows_outcome(out: Path, stage: str) -> int:
    """ROWS_FAILED when a scenario had collisions (traffic, study) or a stored energy row is
    failed (energy, study); each stage answers for its own datasets."""
    import pyarrow.parquet as pq

    code = ExitCode.OK
    scen = catalog.scenarios.path(out)
    if stage in ("traffic", "study") and scen.exists():
        n_coll = sum(c or 0 for c in store.read_table(scen, columns=["collisions"])
                     .column("collisions").to_pylist())
        if n_coll:
            print(f"traffic: {n_coll} collision(s) in {scen} (docs/method.md section 2: none allowed): "
                  f"results are not trustworthy", file=sys.stderr)
            code = ExitCode.ROWS_FAILED
    fleet = catalog.fleet.path(out)
    energy_stage = stage in ("energy", "study")
    if energy_stage and fleet.exists() and "n_failed" in pq.read_schema(fleet).names:
        n_failed = sum(store.read_table(fleet, columns=["n_failed"]).column("n_failed")
                       .to_pylist())
        if n_failed:
            print(f"energy: {n_failed} vehicle-powertrain row(s) failed (reason and detail "
                  f"columns of {catalog.energy.path(out)}); what succeeded was written",
                  file=sys.stderr)
            code = ExitCode.ROWS_FAILED
    if energy_stage and fleet.exists() and "status" in pq.read_schema(fleet).names:
        t = store.read_table(fleet, columns=["scenario_id", "powertrain", "status", "reason"])
        bad = [r for r in t.to_pylist() if r["status"] == "failed"]
        if bad:
            print(f"energy: {len(bad)} scenario-powertrain row(s) of {fleet} failed, e.g. "
                  f"{bad[0]['scenario_id']} {bad[0]['powertrain']}: {bad[0]['reason']}",
                  file=sys.stderr)
            code = ExitCode.ROWS_FAILED
    return code


def _run(args) -> int:
    wf, out = _load(args)
    if args.scheduler:  # before anything is written; any service on the port, bounded
        cluster.probe(args.scheduler)
    # A URL runs on its local mirror, synchronised with the remote (pipeline/remote.py); a
    # local folder is used as it is.
    create = args.stage != "energy" or bool(getattr(args, "trajectories", None))
    with remote.output(out, create=create) as local:
        return _run_in(args, wf, local)


def _run_in(args, wf: Workflow, out: Path) -> int:
    progress = not args.quiet
    if args.stage == "traffic":
        from pipeline.study import run_traffic_as_defined

        table = run_traffic_as_defined(wf, out, workers=args.workers, progress=progress,
                                       scheduler=args.scheduler, rerun_stale=args.rerun_stale)
        print(table[["scenario_id", "supported_flow_vph", "mean_travel_time_s",
                     "collisions"]].to_string(index=False))
        print(remote.display(f"wrote {catalog.trajectories.path(out)}/ and "
                             f"{catalog.scenarios.path(out)}"))
    elif args.stage == "energy":
        from pipeline.energy.stage import run_energy

        if args.trajectories:
            _import_trajectories(args.trajectories, wf, out)

        fleet = run_energy(wf, out, scheduler=args.scheduler, workers=args.workers,
                           progress=progress, rerun_stale=args.rerun_stale)
        print(remote.display(f"wrote {catalog.energy.path(out)}/ and {catalog.fleet.path(out)} "
                             f"({len(fleet)} rows)"))
    else:
        from pipeline.study import run_study

        index = run_study(wf, out, scheduler=args.scheduler, workers=args.workers,
                          progress=progress, rerun_stale=args.rerun_stale)
        print(remote.display(f"report: {index.with_suffix('.html')} (Markdown: {index.name})"))
    return _rows_outcome(out, args.stage)


def _import_trajectories(path: str, wf: Workflow, out: Path) -> None:
    """``--trajectories``: bring the traces into ``out`` (checked, reported) before the stage."""
    from pipeline.energy import sources

    src = Path(path).expanduser()
    # A trace file is read and checked before the output folder is created or locked.
    traces, report = (None, None) if src.is_dir() else sources.read_traces(src, wf.road.step_s)
    existed = out.exists()
    out = store.resolve_out(out, create=True)
    before = {d.name for d in catalog.trajectories.path(out).glob("scenario_id=*")}
    try:
        with store.output_lock(out):
            if src.is_dir():
                n = sources.link_dataset(src, out)
                print(f"{src}: trajectories dataset, {n} scenario(s)", file=sys.stderr)
            else:
                sources.write_traces(traces, src, out)
                # what was read from the file (not progress): shown with -q too
                print(report.line(), file=sys.stderr)
    except BaseException:
        # A refused import leaves --out as it was: a folder made for it is removed (its .lock
        # included), and partitions it had already linked in are taken out again.
        if not existed:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for d in catalog.trajectories.path(out).glob("scenario_id=*"):
                if d.name not in before:
                    shutil.rmtree(d, ignore_errors=True)
        raise


# The tables the report reads, and the command that rebuilds each.
_REPORT_INPUTS = {catalog.scenarios: "pipeline run traffic", catalog.fleet: "pipeline run energy",
                  catalog.normalisation: "pipeline run traffic"}


def _check_report_inputs(out: Path) -> None:
    """A damaged input table of the report is moved to quarantine and named with the command
    that rebuilds it (exit 7), before the report reads anything."""
    for dataset, command in _REPORT_INPUTS.items():
        path = dataset.path(out)
        if path.is_file() and (why := store.verify_file(path)) is not None:
            moved = store.quarantine(path, out)
            raise store.MissingPartitionError(
                f"{path}: corrupt Parquet file ({why}); moved to {moved}; run `{command}` "
                f"(same workflow and --out) to rebuild it, then `pipeline report`", ExitCode.CORRUPT)


def _energy(args) -> int:
    from pipeline.energy.oneoff import evaluate_file, exit_code, format_results

    wf = load_workflow(args.workflow, args.overrides)
    report, results = evaluate_file(Path(args.file), args.powertrain, wf)
    print(report.line())
    print(format_results(args.powertrain, results))
    return exit_code(results)


def _plot(args) -> int:
    if remote.is_url(args.out):
        with remote.output(args.out, create=False) as local:
            return _plot_in(args, local)
    return _plot_in(args, Path(args.out))


def _plot_in(args, out: Path) -> int:
    from pipeline.report.plots import speed_figure, time_space_figure, trajectory_figure

    ids = args.scenario or catalog.trajectories.list_partitions(out)
    if not ids:
        raise ConfigError(f"{out}: no trajectories found (run `pipeline run traffic` first)")
    known = set(catalog.trajectories.list_partitions(out))
    for sid in ids:
        if sid not in known:
            raise ConfigError(f"{out}: no scenario '{sid}'; known: {', '.join(sorted(known))}")
        plots = catalog.plots.path(out)
        a = time_space_figure(out, sid, plots / f"{sid}_timespace.png", args.window_s)
        b = speed_figure(out, sid, plots / f"{sid}_speed.png", args.window_s)
        c = trajectory_figure(out, sid, plots / f"{sid}_trajectories.png", args.window_s)
        print(remote.display(f"{a}\n{b}\n{c}"))
    return 0


def _fmus(args) -> int:
    if args.fmu_cmd == "build":
        from pipeline.fmus.command import build_command

        fmi = (2, 3) if args.fmi == "both" else (int(args.fmi),)
        return build_command(Path(args.dest) if args.dest else FMU_DIR, args.force, fmi)
    from pipeline.energy.capability import write_capability_map

    for p in write_capability_map(Path(args.dest) if args.dest else FMU_DIR / "capability"):
        print(p)
    return 0


def _terminate_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # A scheduler's or user's SIGTERM, or a closed terminal's SIGHUP, stops a run like Ctrl-C
    # does: workers are stopped and finished work is kept for the resume.
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    signal.signal(signal.SIGHUP, _terminate_as_interrupt)
    cluster.set_debug(args.debug)
    watch.configure(-1 if args.quiet else 1 if args.verbose else 0)
    try:
        if args.cmd == "run":
            return _run(args)
        if args.cmd == "plot":
            return _plot(args)
        if args.cmd == "fmus":
            return _fmus(args)
        if args.cmd == "energy":
            return _energy(args)
        if args.cmd == "export":
            with remote.output(args.out, create=False) as local:
                out = store.resolve_out(local, create=False)
                with store.output_lock(out):
                    dest = export_fcd(out, args.scenario, Path(args.dest) if args.dest else None)
                    print(remote.display(str(dest)))
            return ExitCode.OK
        if args.cmd == "report":
            from pipeline.report.report import write_report
            from pipeline.study import record_report

            with remote.output(args.out, create=False) as local:
                out = store.resolve_out(local, create=False)
                with store.output_lock(out):
                    _check_report_inputs(out)
                    index = write_report(out)
                    record_report(out)
                    print(remote.display(f"{index.with_suffix('.html')} (Markdown: {index.name})"))
            return ExitCode.OK
    except KeyboardInterrupt:
        print("\ninterrupted: finished work is kept; run the same command again to resume",
              file=sys.stderr)
        return ExitCode.INTERRUPTED
    except Exception as e:  # noqa: BLE001 - every error ends as one line and an exit code
        if args.debug:
            import traceback

            traceback.print_exc()
            if isinstance(e, cluster.TaskFailed) and e.detail:
                print(f"worker side:\n{e.detail}", file=sys.stderr)
        return _report_error(e, args.debug)
    return ExitCode.INTERNAL


def _report_error(e: BaseException, debug: bool) -> int:
    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    first = remote.display(first)  # a remote --out is named by its URL, not its mirror
    if isinstance(e, PipelineError):
        print(f"error: {first}", file=sys.stderr)
        return e.exit_code
    if isinstance(e, FileNotFoundError):  # a missing input file or dataset
        print(f"error: {first}", file=sys.stderr)
        return ExitCode.INPUT
    if isinstance(e, PermissionError):
        print(f"error: {e.filename or ''}: permission denied ({first}); fix the permissions "
              f"or choose another --out", file=sys.stderr)
        return ExitCode.INPUT
    hint = "" if debug else " (run with --debug for the traceback)"
    print(f"internal error: {type(e).__name__}: {first}{hint}", file=sys.stderr)
    return ExitCode.INTERNAL


if __name__ == "__main__":
    sys.exit(main())
