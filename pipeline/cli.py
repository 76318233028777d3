"""``pipeline``: thin command line over the stages (parse, load config, call a stage)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from pipeline.config import ConfigError, Workflow, load_workflow


def _workflow_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workflow", "-w", required=True, help="study definition (workflows/*.toml)")
    p.add_argument("--out", "-o", help="output folder (default: the workflow's study.out)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a workflow value, e.g. --set study.flows_vph=[1000,2000]")
    p.add_argument("--workers", type=int, help="parallel processes (default: one per core)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress display")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pipeline", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    run = sub.add_parser("run", help="run a stage of the study")
    rsub = run.add_subparsers(dest="stage", required=True)
    for name, hlp in (("traffic", "SUMO runs -> trajectories/, scenarios.parquet"),
                      ("energy", "trajectories -> energy/, fleet.parquet (dask)"),
                      ("study", "traffic, energy and report in one go, resumable")):
        e = rsub.add_parser(name, help=hlp)
        _workflow_args(e)
        e.add_argument("--scheduler", help="address of a dask distributed scheduler "
                                           "(default: a local cluster)")

    f = sub.add_parser("fmus", help="powertrain FMUs")
    fsub = f.add_subparsers(dest="fmu_cmd", required=True)
    b = fsub.add_parser("build", help="compile vehicle_models/* into fmus/*.fmu and validate")
    b.add_argument("--dest", default="fmus", help="output folder (default: fmus)")
    b.add_argument("--force", action="store_true", help="rebuild even if up to date")
    b.add_argument("--fmi", choices=("2", "3", "both"), default="both",
                   help="FMI version(s) to build (default both; FMI 2 builds go to DEST/fmi2)")
    c = fsub.add_parser("capability", help="CV acceleration capability map vs the MPC bounds")
    c.add_argument("--dest", default="fmus/capability", help="output folder")

    pl = sub.add_parser("plot", help="time-space density and speed plots of one scenario")
    pl.add_argument("--out", "-o", required=True, help="a traffic output folder")
    pl.add_argument("--scenario", "-s", action="append", help="scenario id (default: all)")
    pl.add_argument("--window-s", type=float, help="plot only the first N s of the window")

    rp = sub.add_parser("report", help="figures and tables from a finished study folder")
    rp.add_argument("--out", "-o", required=True, help="a study output folder")
    return ap


def _load(args) -> tuple[Workflow, Path]:
    wf = load_workflow(args.workflow, args.overrides)
    return wf, Path(args.out or wf.study.out)


def _run(args) -> int:
    wf, out = _load(args)
    progress = not args.quiet
    if args.stage == "traffic":
        from pipeline.traffic.stage import run_traffic

        table = run_traffic(wf, out, workers=args.workers, progress=progress,
                            scheduler=args.scheduler)
        print(table[["scenario_id", "supported_flow_vph", "mean_travel_time_s",
                     "collisions"]].to_string(index=False))
        print(f"wrote {out}/trajectories/ and {out}/scenarios.parquet")
    elif args.stage == "energy":
        from pipeline.energy.stage import run_energy

        fleet = run_energy(wf, out, scheduler=args.scheduler, workers=args.workers,
                           progress=progress)
        print(f"wrote {out}/energy/ and {out}/fleet.parquet ({len(fleet)} rows)")
    else:
        from pipeline.study import run_study

        index = run_study(wf, out, scheduler=args.scheduler, workers=args.workers,
                          progress=progress)
        print(f"report: {index}")
    return 0


def _plot(args) -> int:
    from pipeline import store
    from pipeline.report.plots import speed_figure, time_space_figure, trajectory_figure

    out = Path(args.out)
    ids = args.scenario or store.list_partitions(out, "trajectories")
    if not ids:
        raise ConfigError(f"{out}: no trajectories found (run `pipeline run traffic` first)")
    known = set(store.list_partitions(out, "trajectories"))
    for sid in ids:
        if sid not in known:
            raise ConfigError(f"{out}: no scenario '{sid}'; known: {', '.join(sorted(known))}")
        a = time_space_figure(out, sid, out / "plots" / f"{sid}_timespace.png", args.window_s)
        b = speed_figure(out, sid, out / "plots" / f"{sid}_speed.png", args.window_s)
        c = trajectory_figure(out, sid, out / "plots" / f"{sid}_trajectories.png", args.window_s)
        print(f"{a}\n{b}\n{c}")
    return 0


def _fmus(args) -> int:
    if args.fmu_cmd == "build":
        from pipeline.fmus import build_command

        fmi = (2, 3) if args.fmi == "both" else (int(args.fmi),)
        return build_command(Path(args.dest), args.force, fmi)
    from pipeline.energy.capability import write_capability_map

    for p in write_capability_map(Path(args.dest)):
        print(p)
    return 0


def _terminate_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # A scheduler's or user's SIGTERM stops a run the way Ctrl-C does: workers are stopped
    # and finished work is kept for the resume.
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        if args.cmd == "run":
            return _run(args)
        if args.cmd == "plot":
            return _plot(args)
        if args.cmd == "fmus":
            return _fmus(args)
        if args.cmd == "report":
            from pipeline.report.report import write_report

            print(write_report(Path(args.out)))
            return 0
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished work is kept; run the same command again to resume",
              file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
