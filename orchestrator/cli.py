"""The `coopcl` command line: run, sweep, build-fmu, fmu-info, plot, animate, list, validate, compare, cache.

Exit codes: 0 done (compare: every signal in its band); 1 compare found a difference; 2 a
user's mistake (bad scenario, missing or unusable file or folder), one line on stderr; 3 a run
that diverged or failed (its log is kept; a study exits 3 while any of its runs is failed,
after all the others ran); 130 interrupted (Ctrl-C or SIGTERM). Tracebacks are for our bugs only.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import warnings
from pathlib import Path

from . import installed_version as _version
from .runfolder import FolderLock, check_out_dir
from .scenario import ScenarioError, builtin_names, dumps_toml, load_scenario, parse_override

EXIT_DIFFERENT, EXIT_USAGE, EXIT_DIVERGED, EXIT_INTERRUPTED = 1, 2, 3, 130


def _load(args):
    """The scenario of ``args.scenario`` with every ``--set KEY=VALUE`` applied, validated as the file is."""
    overrides = dict(parse_override(text) for text in args.set)
    return load_scenario(args.scenario, **overrides)


def _cmd_run(args) -> int:
    scn = _load(args)
    out = check_out_dir(args.out) if args.out is not None else default_run_folder(scn, bool(args.set))
    from .master import run_checked

    progress = sys.stderr.isatty() and not args.quiet
    view = None
    if args.gui:
        from .gui import LiveView, ViewError

        try:
            view = LiveView(scn)  # the run's recorder gives it the log's columns
        except ViewError as exc:
            raise ScenarioError(str(exc)) from None
    try:  # a setup problem is a ScenarioError (exit 2), the actuator's saturation a warning (main prints it)
        res = run_checked(scn, out, controller=args.controller, log_every_step=args.log_every_step,
                          progress=progress, fmu_path=Path(args.fmu) if args.fmu else None, view=view,
                          plot=args.plot, overwrite=args.overwrite)
    finally:
        if view is not None:
            view.close()
    s = res.summary
    plant = s.get("plant", {})
    if plant.get("path") == "numpy reference" and not os.environ.get("PYTEST_CURRENT_TEST"):
        print(f"coopcl: the plant ran its numpy reference, not the C core: {plant.get('why')}", file=sys.stderr)
    if res.status == "completed":
        if not args.quiet:
            print(f"{scn['name']}: completed {s['t_final']:g} s in {s['wall_time_s']:.2f} s wall "
                  f"({s['real_time_factor']:.1f}x real time) -> {out}")
            print(_headline(s))
        return 0
    if res.status == "failed":
        kept = f"its log.csv is kept in {out}"
    elif s.get("rows"):
        kept = f"log up to t = {s['t_final']:g} s kept in {out}"
    else:
        kept = f"no rows logged, see {out}"
    print(f"coopcl: {scn['name']}: {res.status}: {res.message}; {kept}", file=sys.stderr)
    return EXIT_INTERRUPTED if res.status == "interrupted" else EXIT_DIVERGED


def default_run_folder(scn, overridden: bool) -> Path:
    """``runs/NAME``; a scenario changed by ``--set``: ``runs/NAME-set-DIGEST``, DIGEST the first 8 hex digits of
    the SHA-256 of its resolved scenario.toml (so it never lands on the unchanged scenario's run)."""
    if not overridden:
        return Path("runs") / scn["name"]
    import hashlib

    return Path("runs") / f"{scn['name']}-set-{hashlib.sha256(dumps_toml(scn).encode()).hexdigest()[:8]}"


def _headline(s: dict) -> str:
    """The run's result in one line: velocity error, the estimates the controller outputs, contact-force error."""
    from .summary import headline

    return "  final: " + ", ".join(headline(s))


def _cmd_sweep(args) -> int:
    from .sweep import iter_runs, load_study, run_study

    study = load_study(args.study, expand=not args.dry_run)  # every run resolved (and checked) before anything runs
    if args.workers is not None and args.workers < 1:
        raise ScenarioError(f"--workers: must be >= 1, got {args.workers}")
    cores = os.cpu_count() or 1
    if args.workers is not None and args.workers > 4 * cores:
        # each worker is a process with its own PyBullet world: past the cores they only queue
        raise ScenarioError(f"--workers: {args.workers} processes on {cores} cores would only wait for each other "
                            f"(at most {4 * cores} here; a bigger cluster is --scheduler ADDRESS)")
    if args.workers is not None and args.scheduler:
        raise ScenarioError("--workers: only for the local cluster; a --scheduler cluster has its own workers")
    if args.dry_run:
        for spec in iter_runs(study):  # each as it is made (and checked): the first lines come at once
            print(spec.name, " ".join(f"{k}={json.dumps(v)}" for k, v in spec.params.items()), flush=True)
        return 0
    out = check_out_dir(args.out, "study folder") if args.out is not None else Path("runs") / study.name
    res = run_study(study, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                    progress=not args.quiet, plot=not args.no_plot)
    done = f"{res.completed} completed, {res.failed} failed"
    if res.skipped:
        done += f", {res.skipped} already done"
    if res.interrupted:
        by = f" by {res.interrupted_by}" if res.interrupted_by else ""
        if not res.started:
            print(f"coopcl: {study.name}: interrupted{by} before any run started; nothing written", file=sys.stderr)
        else:
            print(f"coopcl: {study.name}: interrupted{by}: {done} of {res.total} runs; continue with --resume "
                  f"(study.csv in {out} lists what is done)", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not args.quiet:
        print(f"{study.name}: {res.total} runs: {done} in {res.wall_time_s:.1f} s wall -> {out / 'study.csv'}")
        for f in res.figures:
            print(f"  {f}")
    if res.failed_in_study:
        print(f"coopcl: {study.name}: {res.failed_in_study} of {res.total} runs failed; see status and reason in "
              f"{out / 'study.csv'}", file=sys.stderr)
        return EXIT_DIVERGED
    return 0


def _cmd_build(args) -> int:
    from coopcl.controller_fmu.build import BuildError, build_fmu

    if args.python and args.fmi != 2:
        raise ScenarioError("--python: the pythonfmu flavour is FMI 2.0 only (drop --fmi 3)")
    check_out_dir(args.out, "folder for the FMU")  # a file, a dangling link, /proc: one line, before the build
    try:
        path = build_fmu(args.agents, args.out, fmi_version=args.fmi, flavour="python" if args.python else "native",
                         platforms=args.platforms)
    except (BuildError, ValueError) as exc:
        raise ScenarioError(str(exc)) from None
    print(path)
    return 0


def _cmd_fmu_info(args) -> int:
    from .fmu_info import FmuInfoError, header_lines, markdown_table, text_table, variable_rows

    try:
        rows = variable_rows(args.fmu)
        if args.markdown:
            print(markdown_table(rows))
        else:
            print("\n".join(header_lines(args.fmu)))
            print()
            print(text_table(rows))
    except FmuInfoError as exc:
        raise ScenarioError(str(exc)) from None
    return 0


def _cmd_plot(args) -> int:
    from .plots import plot_run

    from .compare import CompareError, read_log

    run = Path(args.run_dir)
    if not (run / "log.csv").is_file():
        raise ScenarioError(f"{run}: no log.csv in this folder (is it a run folder?)")
    load_scenario(run / "scenario.toml")  # the truth the figures are drawn against
    try:
        read_log(run / "log.csv")  # a log with rows of numbers, or one line saying what is wrong
    except CompareError as exc:
        raise ScenarioError(str(exc)) from None
    with FolderLock(run, "plot"):  # not while a run rewrites the folder
        paths = plot_run(run)
    for p in paths:
        print(p)
    return 0


def _size(text: str) -> tuple[int, int]:
    """--size WIDTHxHEIGHT"""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, e.g. 960x540, got {text!r}") from None
    return w, h


def _cmd_animate(args) -> int:
    from .animate import AnimationError, animate_run

    run = Path(args.run_dir)
    lock = FolderLock(run, "animation") if run.is_dir() else None  # not while a run rewrites the folder
    try:
        if lock is not None:
            lock.acquire()
        res = animate_run(args.run_dir, args.out, fps=args.fps, speed=args.speed, start=args.start,
                          duration=args.duration, size=args.size, progress=sys.stderr.isatty() and not args.quiet)
    except AnimationError as exc:
        raise ScenarioError(str(exc)) from None
    finally:
        if lock is not None:
            lock.release()
    if not args.quiet:
        print(f"{res.path}: {res.frames} frames ({res.format}), {res.seconds:g} s of the run, "
              f"drawn in {res.wall_s:.1f} s")
    return 0


def _cmd_list(args) -> int:
    for name in builtin_names():
        scn = load_scenario(name)
        print(f"{name:24s} {scn['description']}")
    from .sweep import builtin_studies, load_study

    for name in builtin_studies():
        study = load_study(name)
        print(f"{name:24s} study: {len(study.runs)} runs of {study.base} (coopcl sweep {name})")
    return 0


def _cmd_validate(args) -> int:
    scn = _load(args)
    from .controllers import ControllerError
    from .master import SetupError, check_setup, each_line

    try:  # the blocks as a run would connect them: the wiring by name, the controller's parameters
        check_setup(scn)
    except SetupError as exc:  # every problem of the wiring at once, one line each
        raise ScenarioError(each_line(f"{scn.source}: ", str(exc))) from None
    except ControllerError as exc:
        raise ScenarioError(str(exc)) from None
    print(dumps_toml(scn), end="")  # what a run of it would write to scenario.toml
    return 0


def _cmd_cache(args) -> int:
    from .cache import CacheError, cache_contents, cache_path, clear_cache

    root = cache_path()
    try:
        if args.action == "path":
            print(root)
        elif args.action == "clear":
            contents, busy = clear_cache(root)
            gone = len(contents.builds) - len(busy)
            print(f"{root}: removed {gone} build{'s' if gone != 1 else ''}"
                  + (f", left {len(busy)} in use by another process" if busy else ""))
        else:
            print(root)
            print(f"  {cache_contents(root).describe()} (COOPCL_CACHE, else the platform's user cache folder; "
                  f"`coopcl cache clear` "
                  f"empties it, every build is made again on first use)")
    except CacheError as exc:
        raise ScenarioError(str(exc)) from None
    return 0


def _cmd_compare(args) -> int:
    from .compare import CompareError, compare_logs

    try:
        cmp = compare_logs(args.a, args.b, rtol=args.rtol, atol=args.atol, signals=args.signals,
                           on_common_times=args.on_common_times)
    except CompareError as exc:
        raise ScenarioError(str(exc)) from None
    print(cmp.report(verbose=args.verbose))
    return 0 if cmp.ok else EXIT_DIFFERENT


class _Parser(argparse.ArgumentParser):
    """argparse with a usage mistake as one line (``coopcl: run: ... (see coopcl run --help)``), exit 2."""

    def error(self, message: str):
        where = self.prog.removeprefix("coopcl").strip()
        self.exit(EXIT_USAGE, f"coopcl: {where + ': ' if where else ''}{message} (see {self.prog} --help)\n")


SCENARIO_HELP = "a built-in scenario's name (see coopcl list) or a scenario TOML file"
SET_HELP = ("change one scenario key as if the file said so, e.g. --set payload.mass=2.0 --set agents[1].drag=[0.1,"
            "0.1,0.1] (VALUE is read as a TOML value, else as a bare string; repeatable; default: none)")


class _VersionAction(argparse.Action):
    """``--version``: argparse's "version" action with the version read only when it is asked for (the
    package metadata is not read by every command)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"coopcl {_version()}")  # to stdout, as argparse's own action
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="coopcl", description="Cooperative payload transport with a "
                "concurrent-learning controller FMU and a PyBullet plant.")
    p.add_argument("--version", action=_VersionAction, help="print coopcl's version and exit")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run a scenario (built-in name or TOML path)",
                       description="Run a scenario and write its run folder: log.csv, summary.json, scenario.toml "
                       "(as resolved), fmu.json, and the figures with --plot.")
    r.add_argument("scenario", help=SCENARIO_HELP)
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    r.add_argument("--out", help="run folder (default: runs/NAME; with --set, runs/NAME-set-DIGEST, DIGEST from the "
                   "resolved scenario)")
    r.add_argument("--overwrite", action="store_true", help="replace a completed or diverged run of another "
                   "scenario in --out (default: refuse it; a run of the same scenario is always replaced)")
    r.add_argument("--controller", choices=("fmu", "inprocess", "python"), default=None,
                   help="fmu: through the native controller FMU; inprocess: the same C controller "
                        "without the FMI layer; python: the readable Python reference (default: the scenario's "
                        "controller.mode, itself \"fmu\" by default)")
    r.add_argument("--fmu", help="use this controller FMU instead of the cached build (default: the cached build "
                   "for the scenario's number of agents)")
    r.add_argument("--log-every-step", action="store_true",
                   help="log every communication step (default: every log_interval)")
    r.add_argument("--plot", action="store_true", help="write the figures into the run folder (default: no "
                   "figures; coopcl plot draws them later)")
    r.add_argument("--gui", action="store_true", help="watch the run live in PyBullet's GUI, paced to real time "
                   "(a view of the logged rows: the physics and the log are the same as without it; default: "
                   "headless)")
    r.add_argument("--quiet", action="store_true", help="print nothing but warnings and errors (default: a "
                   "progress bar on a terminal and a line of results)")
    r.set_defaults(fn=_cmd_run)
    sw = sub.add_parser("sweep", help="run a study (grid / Monte Carlo over a scenario) on a Dask cluster")
    sw.add_argument("study", help="study TOML file, or a built-in study's name (see coopcl list)")
    sw.add_argument("--out", help="study folder (default: runs/NAME)")
    sw.add_argument("--workers", type=int, default=None,
                    help="worker processes of the local cluster (default: one per core)")
    sw.add_argument("--scheduler", default=None,
                    help="address of a running Dask scheduler (tcp://host:port) or its scheduler file (.json) "
                         "(default: a local cluster)")
    sw.add_argument("--resume", action="store_true", help="skip runs whose folders are complete (default: run "
                    "every run)")
    sw.add_argument("--dry-run", action="store_true", help="list the runs and their parameters, run nothing")
    sw.add_argument("--no-plot", action="store_true", help="do not write the study's figures (default: write them)")
    sw.add_argument("--quiet", action="store_true", help="print nothing but warnings and errors")
    sw.set_defaults(fn=_cmd_sweep)
    b = sub.add_parser("build-fmu", help="build the controller FMU for N agents")
    b.add_argument("--agents", type=int, required=True, help="number of agents N (required)")
    b.add_argument("--out", default=".", help="folder to write the FMU into (default: %(default)s)")
    b.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default: %(default)s)")
    b.add_argument("--python", action="store_true",
                   help="the pythonfmu flavour: wraps the Python reference controller_fmu/core.py (FMI 2.0; runs "
                        "only in a host with CPython and numpy; default: the native FMU)")
    b.add_argument("--platforms", default="host",
                   help="host: this machine's binary, compiled with its C compiler; all: x86_64-linux (glibc 2.17), "
                        "aarch64-linux, x86_64-windows, x86_64-darwin and aarch64-darwin, cross-compiled with zig "
                        "(pip install 'coopcl[cross]'); or a comma-separated list of those (default: %(default)s)")
    b.set_defaults(fn=_cmd_build)
    fi = sub.add_parser("fmu-info", help="print an FMU's variables as a table (name, causality, type, unit, "
                        "start, description)")
    fi.add_argument("fmu", help="an FMU file (.fmu) or the folder it was extracted to")
    fi.add_argument("--markdown", action="store_true", help="only the table, as Markdown (the docs'; default: a "
                    "header and a text table)")
    fi.set_defaults(fn=_cmd_fmu_info)
    pl = sub.add_parser("plot", help="write the figures of a run folder")
    pl.add_argument("run_dir", help="a run folder (log.csv and scenario.toml), e.g. runs/paper-example-1")
    pl.set_defaults(fn=_cmd_plot)
    from .animate_defaults import DEFAULTS as AD

    an = sub.add_parser("animate", help="write a video of a run folder's flight (MP4, or GIF without ffmpeg)",
                        description="Draw the run from its log.csv: payload, agents (quadrotors at their attitude), "
                        "contact springs, v^d, a time stamp and the estimates' errors; the camera follows the "
                        "payload. Headless.")
    an.add_argument("run_dir", help="a run folder (log.csv and scenario.toml), e.g. runs/paper-example-1")
    an.add_argument("--out", help="the video, ending in .mp4 or .gif (default: RUN_DIR/animation.mp4, "
                    "or animation.gif when no ffmpeg is found)")
    an.add_argument("--fps", type=int, default=AD["fps"], help="frames per second of video (default: %(default)s)")
    an.add_argument("--speed", type=float, default=AD["speed"],
                    help="simulated seconds per second of video: 0.5 is slow motion (default: %(default)s)")
    an.add_argument("--start", type=float, default=AD["start"], help="first simulated time shown, s "
                    "(default: %(default)s)")
    an.add_argument("--duration", type=float, default=AD["duration"],
                    help="simulated seconds shown (default: to the end of the log)")
    an.add_argument("--size", type=_size, default=AD["size"], metavar="WxH",
                    help="frame size in pixels, even numbers (default: %s)" % "x".join(map(str, AD["size"])))
    an.add_argument("--quiet", action="store_true", help="print nothing but errors")
    an.set_defaults(fn=_cmd_animate)
    ls = sub.add_parser("list", help="list the built-in scenarios and studies")
    ls.set_defaults(fn=_cmd_list)
    v = sub.add_parser("validate", help="check a scenario without running it; print it as resolved",
                       description="Validate a scenario (its keys, its controller's parameters and the wiring of its "
                       "blocks by name) and print it as resolved, every default filled in: the scenario.toml a run "
                       "of it writes (exit 0), or one line naming the key and the reason (exit 2).")
    v.add_argument("scenario", help=SCENARIO_HELP)
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    v.set_defaults(fn=_cmd_validate)
    c = sub.add_parser("compare", help="compare two logs signal by signal: exit 0 if every signal is in the band, "
                       "1 if not, 2 if they cannot be compared", description="Compare two logs on the same time grid "
                       "(or, with --on-common-times, on the times both hold), never interpolating. A signal passes "
                       "when |a - b| <= atol + rtol * (its largest |value| in either file) at every compared time; "
                       "NaN or inf passes only where both files hold it. Symmetric in A and B.")
    c.add_argument("a", help="a log.csv (or any CSV with a time column first)")
    c.add_argument("b", help="the log to compare it with")
    c.add_argument("--rtol", type=float, default=1e-6, help="band relative to each signal's largest |value| "
                   "(default %(default)g)")
    c.add_argument("--atol", type=float, default=1e-12, help="absolute band (default %(default)g)")
    c.add_argument("--signals", help="comma-separated names or glob patterns, e.g. 'payload.*,agent[[]1].F.*' "
                   "(each must match a signal; default: every signal)")
    c.add_argument("--on-common-times", action="store_true", help="compare only at the times both logs hold "
                   "(e.g. a 10-ms log against a reference that keeps every 4th row); they must span the same times")
    c.add_argument("--verbose", action="store_true", help="list passing signals too (default: the failing ones)")
    c.set_defaults(fn=_cmd_compare)
    ca = sub.add_parser("cache", help="where coopcl keeps the controllers and FMUs it compiles; clear it",
                        description="coopcl compiles the controller and its FMUs on first use and keeps them in a "
                        "cache folder: $COOPCL_CACHE, else the platform's user cache folder (~/.cache/coopcl on "
                        "Linux). Every file it holds is checked against the SHA-256 recorded when it was built. "
                        "Clearing it only costs the next run a "
                        "compile; a folder that is not coopcl's cache is refused.")
    ca.add_argument("action", nargs="?", choices=("show", "path", "clear"), default="show",
                    help="show: the folder and what it holds; path: the folder only; clear: remove every build in "
                         "it (default: %(default)s)")
    ca.set_defaults(fn=_cmd_cache)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"coopcl: warning: {message}", file=sys.stderr)


def _terminate(signum, frame):
    raise KeyboardInterrupt  # SIGTERM (kill, a batch system's limit) is handled as Ctrl-C: exit 130


def main(argv: list[str] | None = None) -> int:
    try:
        signal.signal(signal.SIGTERM, _terminate)  # first of all; a run's loop and a sweep install their own
    except ValueError:  # not the main thread (main called from a thread): leave it
        pass
    try:
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:
        print("coopcl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    warnings.showwarning = _show_warning  # one line on stderr, no source line
    try:
        return args.fn(args)
    except ScenarioError as exc:
        print("\n".join(f"coopcl: {line}" for line in str(exc).splitlines() or [""]), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("coopcl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. `coopcl sweep STUDY --dry-run | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # the file system failed under a run (disk full, a folder removed): say what and where
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"coopcl: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_DIVERGED


def console_main() -> None:
    """The `coopcl` command: ``main()``, then the process's exit.

    A process that loaded a pythonfmu FMU's binary exits without the C libraries' exit-time
    finalizers (Python's own atexit functions still run, and stdout and stderr are flushed):
    pythonfmu 0.7's ``finalizePythonInterpreter`` reads an object that its own static
    destructor has already freed (valgrind: "Invalid read of size 4 ... 8 bytes inside a block
    of size 128 free'd"), which can abort a run that completed, its files all written, with
    "corrupted double-linked list" and exit code 134 instead of 0.
    """
    code = main()
    if _pythonfmu_loaded():
        import atexit

        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    sys.exit(code)


def _pythonfmu_loaded() -> bool:
    try:
        with open("/proc/self/maps") as fh:
            return "pythonfmu-export" in fh.read()
    except OSError:  # not Linux: no /proc, and no finalizer known to misbehave
        return False


if __name__ == "__main__":
    console_main()
