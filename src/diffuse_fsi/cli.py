"""Command line: thin — parse, validate, call the API. Nothing runs at import.

    diffuse-fsi cases
    diffuse-fsi convergence CASE [--levels 0,1,2,3] [--out DIR] [--quiet]
    diffuse-fsi run CASE [--out DIR] [--preset P] [--set k=v]... [--end-time T] [--restart DIR] [--quiet]
    diffuse-fsi plot DIR
    diffuse-fsi study CASE --eps E1,E2,... [--scale KEY=C]... [--preset P] [--set k=v]... [--end-time T] [--out DIR]

Bad input (unknown case, bad level list, invalid parameters) gives a one-line
error on stderr and exit status 2, before anything is computed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

USAGE_ERROR = 2
RUN_FAILED = 1


class CLIError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise CLIError(message)


def _parse_levels(text: str) -> list[int]:
    try:
        levels = [int(tok) for tok in text.split(",") if tok.strip() != ""]
    except ValueError:
        raise CLIError(f"--levels: expected comma-separated integers like 0,1,2, got {text!r}") from None
    if not levels:
        raise CLIError("--levels: empty level list")
    if any(lv < 0 or lv > 8 for lv in levels):
        raise CLIError(f"--levels: levels must lie in 0..8, got {text!r}")
    if sorted(set(levels)) != levels:
        raise CLIError(f"--levels: levels must be distinct and increasing, got {text!r}")
    return levels


def build_parser() -> argparse.ArgumentParser:
    from diffuse_fsi import __version__

    parser = _Parser(prog="diffuse-fsi", description=(
        "Fully Eulerian diffuse-interface fluid-structure interaction (Navier-Stokes + Cahn-Hilliard + "
        "transport of the left Cauchy-Green tensor) on DOLFINx. Bad input gives one line on stderr and "
        "exit status 2 before anything is computed; a failed run exits with 1."))  # fmt: skip
    parser.add_argument("--version", action="version", version=f"diffuse-fsi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("cases", help="list the built-in cases", description=(
        "List the built-in cases with a one-line description, the command that runs them, their file "
        "(copy it to start a case of your own) and their presets. Writes nothing."))  # fmt: skip
    _add_convergence(sub)
    _add_run(sub)
    _add_study(sub)
    tab = sub.add_parser("tabulate", help="the eps-study table and plot from existing run directories",
                         description=("Write OUT/study.csv, study.json, eps_convergence.json and study.png from existing "
                                      "run directories."))
    tab.add_argument("dirs", nargs="+", metavar="DIR")
    tab.add_argument("--out", required=True, help="where study.csv, study.json, eps_convergence.json, study.png go")
    plot = sub.add_parser("plot", help="rebuild the figures of a run directory from its files", description=(
        "Rebuild DIR/figures/*.png (time series, phi snapshots, streamlines) from DIR's files alone."))
    plot.add_argument("dir")
    return parser


def _add_convergence(sub: Any) -> None:
    conv = sub.add_parser("convergence", help="manufactured-solution convergence study (paper Example 1)",
                          description=(
        "Run the manufactured-solution study of a case (the paper's Example 1: mms-case1, mms-case2) on "
        "the given levels (level i divides the cell size, time.dt and physics.eps by 2^i) and write "
        "OUT/convergence.json (errors and rates), convergence.png, norms.csv and norms.png "
        "(default OUT: results/CASE; an existing study is replaced only with --overwrite)."))  # fmt: skip
    conv.add_argument("case", help="a manufactured case: mms-case1, mms-case2 or a .toml with [manufactured]")
    conv.add_argument("--levels", default="0,1,2,3", help="comma-separated refinement levels (default 0,1,2,3)")
    conv.add_argument("--out", default=None, help="output directory (default results/CASE)")
    conv.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a case key of level 0 (e.g. stabilisation.supg_B=1), repeatable")  # fmt: skip
    conv.add_argument("--quiet", action="store_true", help="no progress bar")
    conv.add_argument("--overwrite", action="store_true", help="replace the results OUT holds")


def _add_run(sub: Any) -> None:
    run = sub.add_parser("run", help="run a case (a built-in name or a .toml file)", description=(
        "Run a case and write, into OUT (default results/NAME): case.toml (the resolved case), "
        "timeseries.csv (one row per step), fields/*.bp (VTX for ParaView), snapshots/, figures/*.png, "
        "checkpoint/ (restart with --restart OUT), cuts.log, remesh.csv, timings.json. A directory that "
        "holds a run is refused unless --restart or --overwrite. Under mpiexec -n K on K ranks."))  # fmt: skip
    run.add_argument("case", nargs="?", help="built-in case name or path to a case .toml")
    run.add_argument("--out", default=None, help="output directory (default results/NAME)")
    run.add_argument("--preset", default=None, help="a preset of the case file, e.g. quick")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a case key (TOML value), repeatable")  # fmt: skip
    run.add_argument("--end-time", type=float, default=None, help="stop at this time instead of time.end")
    run.add_argument("--restart", default=None, metavar="DIR", help="continue the run in DIR from its checkpoint")
    run.add_argument("--overwrite", action="store_true",
                     help="replace the run the output directory holds (its results are deleted)")  # fmt: skip
    run.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_study(sub: Any) -> None:
    st = sub.add_parser("study", help="run a case over a list of eps and tabulate contact time, rebound, ...",
                        description=(
        "Run a case once per interface width eps into OUT/eps_<eps>/ (a run directory each) and write "
        "OUT/study.csv, study.json (contact time, reversal, smallest gap, rebound, final position, drift of "
        "int(phi)), eps_convergence.json (per observable: change per halving of eps, observed order, "
        "Richardson limit) and study.png. An existing study is continued with --continue or replaced with "
        "--overwrite."))  # fmt: skip
    st.add_argument("case", help="built-in case name or path to a case .toml")
    st.add_argument("--eps", required=True, help="comma-separated interface widths, e.g. 0.02,0.01,0.005")
    st.add_argument("--scale", action="append", default=[], metavar="KEY=C",
                    help="set KEY = C * eps for each eps (e.g. mesh.band_h=1.0), repeatable")  # fmt: skip
    st.add_argument("--preset", default=None)
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    st.add_argument("--end-time", type=float, default=None)
    st.add_argument("--out", default=None, help="output directory (default results/NAME-eps-study)")
    st.add_argument("--continue", dest="resume", action="store_true",
                    help="continue the study OUT holds: reuse its finished runs, restart the interrupted ones")  # fmt: skip
    st.add_argument("--overwrite", action="store_true", help="replace the study OUT holds (its results are deleted)")
    st.add_argument("--quiet", action="store_true")


def _cmd_cases() -> int:
    from diffuse_fsi.cases import builtin_case_files
    from diffuse_fsi.config import load_case

    for name, path in sorted(builtin_case_files().items()):
        c = load_case(path)
        command = "diffuse-fsi convergence" if c.manufactured.solution else "diffuse-fsi run"
        presets = f" presets: {', '.join(c.presets)}" if c.presets else ""
        print(f"{name:<22} {c.case.description}  [{command}; {path}]{presets}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from mpi4py import MPI

    from diffuse_fsi.cases import build_mesh, check_resolution, load_builtin_or_file
    from diffuse_fsi.config import ConfigError, load_case
    from diffuse_fsi.io.rundir import RunDirectoryError, refuse_existing

    try:
        if args.restart:
            rdir = Path(args.restart)
            if not (rdir / "case.toml").exists():
                raise CLIError(f"--restart {rdir}: no case.toml there (not a run directory)")
            case = load_case(rdir / "case.toml", args.set)
            out = rdir
        else:
            if not args.case:
                raise CLIError("run: give a CASE (built-in name or .toml) or --restart DIR")
            case = load_builtin_or_file(args.case, args.set, args.preset)
            out = Path(args.out) if args.out else Path("results") / case.case.name
        if args.end_time is not None and not args.end_time > 0:
            raise CLIError(f"--end-time must be > 0, got {args.end_time}")
        if args.restart and args.overwrite:
            raise CLIError("--restart and --overwrite exclude each other")
        if not args.restart and not args.overwrite:
            refuse_existing(out)
        # mesh resolution check before any time stepping
        check_resolution(case, build_mesh(case, MPI.COMM_WORLD))
    except (ConfigError, RunDirectoryError) as exc:
        raise CLIError(str(exc)) from None

    from diffuse_fsi.drivers.run import NonFiniteStateError, run
    from diffuse_fsi.io.checkpoint import CheckpointError
    from diffuse_fsi.scheme import SubIterationError

    try:
        summary = run(case, out, restart=bool(args.restart), overwrite=args.overwrite, end_time=args.end_time,
                      quiet=args.quiet)  # fmt: skip
    except (RunDirectoryError, CheckpointError) as exc:
        raise CLIError(str(exc)) from None
    except NonFiniteStateError as exc:
        if MPI.COMM_WORLD.rank == 0:
            print(f"diffuse-fsi: run failed: {exc}", file=sys.stderr)
        return RUN_FAILED
    except SubIterationError as exc:
        if MPI.COMM_WORLD.rank == 0:
            print(
                f"diffuse-fsi: run failed: {exc}\n"
                f"the last accepted state is checkpointed in {out} (see {out}/FAILED); "
                f"change the case (e.g. --set time.dt=...) and continue with --restart {out}",
                file=sys.stderr,
            )
        return RUN_FAILED
    if MPI.COMM_WORLD.rank == 0:
        state = "stopped" if summary.stopped else "finished"
        print(
            f"{state} at t = {summary.t:.6g} after {summary.steps} steps in {summary.wall_s:.1f} s; "
            f"mean sub-iterations {summary.subiterations_mean:.2f}; "
            f"relative drift of int(phi) {summary.mass_drift_rel:.2e}; results in {out}"
        )
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from mpi4py import MPI

    from diffuse_fsi.cases import load_builtin_or_file
    from diffuse_fsi.config import ConfigError

    try:
        eps_values = [float(e) for e in args.eps.split(",") if e.strip()]
    except ValueError:
        raise CLIError(f"--eps {args.eps!r}: expected comma-separated numbers") from None
    if not eps_values or any(not e > 0 for e in eps_values):
        raise CLIError(f"--eps {args.eps!r}: positive values expected")
    scale = []
    for text in args.scale:
        key, _, c = text.partition("=")
        try:
            scale.append((key.strip(), float(c)))
        except ValueError:
            raise CLIError(f"--scale {text!r}: expected KEY=number") from None
    from diffuse_fsi.drivers.study import eps_overrides, format_table, holds_study, print_convergence, run_study

    try:  # every case of the study is validated before the first is run
        cases = [load_builtin_or_file(args.case, eps_overrides(e, scale, args.set), args.preset) for e in eps_values]
    except ConfigError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.out) if args.out else Path("results") / f"{cases[0].case.name}-eps-study"
    if args.resume and args.overwrite:
        raise CLIError("--continue and --overwrite exclude each other")
    if not (args.resume or args.overwrite) and holds_study(out):
        raise CLIError(f"{out} already holds a study: continue it with --continue, or replace it with --overwrite")
    table = run_study(args.case, eps_values, out, scale=scale, overrides=args.set, preset=args.preset,
                      end_time=args.end_time, quiet=args.quiet, resume=args.resume,
                      overwrite=args.overwrite)  # fmt: skip
    if MPI.COMM_WORLD.rank == 0:
        print(format_table(table))
        print_convergence(out)
        print(f"wrote {out}/study.csv, study.json, eps_convergence.json, study.png")
    return 0


def _cmd_tabulate(args: argparse.Namespace) -> int:
    from diffuse_fsi.config import ConfigError
    from diffuse_fsi.drivers.study import format_table, print_convergence, tabulate_runs

    try:
        table = tabulate_runs([Path(d) for d in args.dirs], Path(args.out))
    except (FileNotFoundError, ConfigError) as exc:
        raise CLIError(str(exc)) from None
    print(format_table(table))
    print_convergence(Path(args.out))
    print(f"wrote {args.out}/study.csv, study.json, eps_convergence.json, study.png")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from diffuse_fsi.io.figures import plot_run

    d = Path(args.dir)
    if not (d / "timeseries.csv").exists():
        raise CLIError(f"{d}: no timeseries.csv (not a run directory)")
    for p in plot_run(d):
        print(p)
    return 0


def _cmd_convergence(args: argparse.Namespace) -> int:
    from mpi4py import MPI

    from diffuse_fsi.cases import load_builtin_or_file
    from diffuse_fsi.config import ConfigError

    levels = _parse_levels(args.levels)
    try:
        case = load_builtin_or_file(args.case, args.set)
    except ConfigError as exc:
        raise CLIError(str(exc)) from None
    if not case.manufactured.solution:
        raise CLIError(f"{args.case}: not a manufactured case (it sets no manufactured.solution); try mms-case1")
    out = Path(args.out) if args.out else Path("results") / case.case.name
    if (out / "convergence.json").exists() and not args.overwrite:
        raise CLIError(f"{out} already holds a convergence study: replace it with --overwrite (or choose --out)")

    from diffuse_fsi.drivers.convergence import format_table, study, write_outputs

    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    bar = None
    if root and not args.quiet:
        from tqdm import tqdm

        from diffuse_fsi.mms import level_size

        total = sum(round(case.time.end / level_size(case, lv)[0]) for lv in levels)
        bar = tqdm(total=total, desc=case.case.name, unit="step")

    def progress(level: int, info: object) -> None:
        if bar is not None:
            bar.set_postfix(level=level, t=f"{info.t:.3f}", subit=info.subiterations)  # type: ignore[attr-defined]
            bar.update(1)

    results, rates = study(case, levels, comm, progress=progress)
    if bar is not None:
        bar.close()
    if root:
        write_outputs(out, case, results, rates)
        print(format_table(case, results, rates))
        print(f"wrote {out}/convergence.json, convergence.png, norms.csv, norms.png")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command == "cases":
            return _cmd_cases()
        if args.command == "convergence":
            return _cmd_convergence(args)
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "plot":
            return _cmd_plot(args)
        if args.command == "study":
            return _cmd_study(args)
        if args.command == "tabulate":
            return _cmd_tabulate(args)
    except CLIError as exc:
        print(f"diffuse-fsi: error: {exc}", file=sys.stderr)
        return USAGE_ERROR
    except Exception as exc:  # ParameterError and friends: named, one line
        from diffuse_fsi.parameters import ParameterError

        if isinstance(exc, ParameterError):
            print(f"diffuse-fsi: error: {exc}", file=sys.stderr)
            return USAGE_ERROR
        raise
    parser.print_help()
    return USAGE_ERROR


if __name__ == "__main__":
    sys.exit(main())
