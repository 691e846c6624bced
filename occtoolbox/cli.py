"""Command line: ``occtoolbox solve | query | check | converge | simulate | reproduce | mintime |
validate``.

Every computing command takes ``--json`` and then prints exactly one JSON object on stdout; progress
and messages go to stderr. Errors print one line naming the file, key or argument, and exit 2.
Each command imports what it needs when it runs, so ``occtoolbox --help`` starts at once.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

from ._io import check_output_file, check_output_folder, write_atomic
from ._version import __version__
from .checks import MAX_SEED
from .errors import OcctError, OutputPathError, UnusableResultError


def strict_json(obj):
    """``obj`` as plain JSON data: numpy scalars and arrays become numbers and lists, and every
    non-finite number (NaN, +-inf) becomes ``null``, so that any JSON reader accepts the output."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy scalars and arrays
        return strict_json(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def dumps(payload, **kwargs) -> str:
    return json.dumps(strict_json(payload), allow_nan=False, **kwargs)


def _emit(args, payload: dict, text: str) -> None:
    print(dumps(payload) if args.json else text)




# --------------------------------------------------------------------------- solve
def cmd_solve(args) -> int:
    from .problem_file import load_problem
    from .segment import solve_segment, unusable_reasons

    started = time.perf_counter()
    problem = load_problem(args.problem)
    out = Path(args.out) if args.out else Path(args.problem).with_suffix(".npz")
    check_output_file(out, args.force)  # before the solve, not after it
    loaded = time.perf_counter()
    _ = problem.chain  # built here so that its time is reported apart from the solvers'
    built = time.perf_counter()
    controller, hjb, bk = solve_segment(problem, method=args.method, progress=not args.quiet)
    solved = time.perf_counter()
    reasons = unusable_reasons(controller, hjb, bk)
    if reasons and not args.allow_unconverged:
        raise UnusableResultError(f"{'; '.join(reasons)}. Nothing was written; pass "
                                  "--allow-unconverged to save it anyway")
    for reason in reasons:
        print(f"warning: {reason} (saved because of --allow-unconverged)", file=sys.stderr)
    controller.save(out, overwrite=args.force)
    saved = time.perf_counter()
    summary = controller.summary(p=0.05)
    # seconds of this command after the interpreter and the package were imported
    timings = {"load": loaded - started, "chain": built - loaded, "hjb": hjb.seconds,
               "bk": bk.seconds, "solve_other": solved - built - hjb.seconds - bk.seconds,
               "save": saved - solved, "total": saved - started}
    payload = {**summary, "file": str(out), "hjb_status": hjb.status, "bk_status": bk.status,
               "usable": not reasons, "scheme": problem.scheme.name,
               "seconds": {k: round(v, 3) for k, v in timings.items()}}
    text = "\n".join([
        f"problem      {problem.name} ({args.problem}), {problem.scheme.name} scheme",
        f"states       {summary['states']:,}",
        f"HJB          {hjb.method}: {hjb.iterations} iterations, residual {hjb.residual:.3g}, "
        f"error bound {_number(hjb.error_bound)}, {hjb.seconds:.2f} s [{hjb.status}]",
        f"Kolmogorov   {bk.method}: {bk.iterations} iterations, residual {bk.residual:.3g}, "
        f"{bk.seconds:.2f} s [{bk.status}]",
        f"U_max        {summary['U_max']:.4g}",
        f"U_min        {summary['U_min']:.4g}   (outside the target)",
        f"switch bound {summary['switch_bound']}   (Theorem 1, conservative, p = 0.05)",
        f"saved        {out}",
        f"seconds      load {timings['load']:.2f}, chain {timings['chain']:.2f}, HJB "
        f"{timings['hjb']:.2f}, Kolmogorov {timings['bk']:.2f}, save {timings['save']:.2f}; "
        f"total {timings['total']:.2f}",
    ])
    _emit(args, payload, text)
    return 0 if not reasons else 1


def _number(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


# --------------------------------------------------------------------------- query
def cmd_query(args) -> int:
    from .segment import SegmentController

    controller = SegmentController.load(args.file)
    x = controller.parse_state(args.state)
    V = float(controller.value(x, args.lookup)[0])
    U = float(controller.expected_time(x, args.lookup)[0])
    u = controller.control(x, args.lookup)
    u = float(u[0]) if u.ndim == 1 else u[0].tolist()
    payload = {"V": V, "U": U, "u": u}
    _emit(args, payload, f"state {args.state} ({args.lookup} lookup)\nV = {V:.6g}\nU = {U:.6g}\n"
          f"u = {u}")
    return 0


# --------------------------------------------------------------------------- simulate
def _controllers_line(solved: list) -> str:
    if len(solved) == 1:
        return f"controller {'from cache' if solved[0]['hit'] else 'solved'} ({solved[0]['cache']})"
    hits = sum(e["hit"] for e in solved)
    return f"{len(solved)} controllers, {hits} from cache, {len(solved) - hits} solved"


def _scenario_options(args, scenario):
    sim = scenario.simulation
    changes = {}
    if getattr(args, "runs", None) is not None:
        changes["runs"] = args.runs
    if getattr(args, "seed", None) is not None:
        changes["seed"] = args.seed
    return replace(sim, **changes) if changes else sim


def cmd_simulate(args) -> int:
    from .intercept import load_fleet, load_scenario, simulate

    scenario = load_scenario(args.scenario)
    if args.no_switching:
        scenario = replace(scenario, switching=False)
    controllers, _ = load_fleet(scenario, progress=not args.quiet)
    options = _scenario_options(args, scenario)
    result = simulate(controllers, scenario, options, progress=not args.quiet)
    s = result.summary()
    text = "\n".join([
        f"scenario     {args.scenario} ({'switching' if scenario.switching else 'no switching'}, "
        f"p = {scenario.p})",
        f"runs         {s['runs']}  (seed {options.seed}, dt {options.dt}, {options.lookup} lookup)",
        f"mean time    {s['mean_time']:.2f}  95% CI [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
        "  (captured runs)",
        f"switches     histogram {s['switch_histogram']}, max {s['max_switches']}",
        f"uncaptured   {s['uncaptured']} (by max_time = {options.max_time:g})",
    ])
    _emit(args, s, text)
    return 0


# --------------------------------------------------------------------------- reproduce
PAPER = {
    "switching": {"mean_time": 420.41, "ci95": [404.41, 436.41]},
    "no_switching": {"mean_time": 513.95, "ci95": [497.32, 530.57]},
    "max_switches": 9,
    "switch_bound": 64,
}
FIGURES = ("fig3_switch_bound.png", "fig4_trajectories.png", "fig5_expected_times.png",
           "fig6_switch_histogram.png", "results.json")


def cmd_reproduce(args) -> int:
    import numpy as np

    from . import figures
    from .intercept import load_fleet, load_scenario, simulate
    from .problems import path as shipped
    from .supervisor import conservative_switch_bound

    out = check_output_folder(args.out, FIGURES, args.force)  # before any work
    start = time.perf_counter()
    scenario = load_scenario(args.scenario or shipped("five_vehicle_scenario.toml"))
    controllers, solved = load_fleet(scenario, progress=not args.quiet)
    t_solve = time.perf_counter() - start
    options = _scenario_options(args, scenario)
    sims = {}
    for key, switching in (("switching", True), ("no_switching", False)):
        sims[key] = simulate(controllers, replace(scenario, switching=switching), options,
                             progress=not args.quiet)
    # Figs. 4-5 show one realisation with switches: rerun the same seed recording that run.
    # Show a run with the typical look of the paper's Fig. 4: three switches (or the most there
    # are), and among those the capture time nearest the median.
    sw = sims["switching"]
    seen = np.bincount(sw.switches[sw.captured], minlength=4)[:4] if sw.captured.any() else [1]
    want = max(k for k in range(len(seen)) if seen[k] > 0)
    candidates = np.flatnonzero((sw.switches == want) & sw.captured)
    median = np.nanmedian(sw.capture_time[candidates]) if candidates.size else 0.0
    pick = int(candidates[np.argmin(np.abs(sw.capture_time[candidates] - median))]) \
        if candidates.size else 0
    shown = simulate(controllers, scenario, replace(options, record_run=pick))
    shown.record["captured"] = bool(shown.captured[pick])
    # the switch bound of Theorem 1(a) over the whole fleet: the smallest and largest U of any
    summaries = [c.summary(p=0.05) for c in {id(c): c for c in controllers}.values()]
    u_min = min(s["U_min"] for s in summaries)
    u_max = max(s["U_max"] for s in summaries)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"cannot create the folder {out}: {exc.strerror}") from None
    figures.fig3_switch_bound(u_min, u_max, out / FIGURES[0])
    figures.fig4_trajectories(shown.record, out / FIGURES[1])
    figures.fig5_expected_times(shown.record, out / FIGURES[2])
    figures.fig6_histogram(sims["switching"], out / FIGURES[3])
    results = {
        "switching": sims["switching"].summary(),
        "no_switching": sims["no_switching"].summary(),
        "switch_bound": conservative_switch_bound(u_min, u_max, 0.05),
        "U_min": u_min, "U_max": u_max,
        "cis_disjoint": sims["switching"].mean_time()[1][1] < sims["no_switching"].mean_time()[1][0],
        "theorem_a_holds": bool(sims["switching"].log.theorem_a_holds(options.runs).all()),
        "paper": PAPER,
        "shown_run": pick,
        "cache": {"hit": all(e["hit"] for e in solved), "file": solved[0]["cache"],
                  "problems": solved},
        "seconds": {"controller": round(t_solve, 2), "total": round(time.perf_counter() - start, 2)},
        "figures": [str(out / f) for f in FIGURES[:4]],
    }
    write_atomic(out / FIGURES[4], dumps(results, indent=2).encode(), overwrite=True)
    sw, ns = results["switching"], results["no_switching"]
    text = "\n".join([
        f"{'':22s}{'occtoolbox':>30s}   {'paper':>26s}",
        f"{'mean time, switching':22s}{sw['mean_time']:10.2f} [{sw['ci95'][0]:7.2f}, {sw['ci95'][1]:7.2f}]"
        f"   {420.41:8.2f} [{404.41:7.2f}, {436.41:7.2f}]",
        f"{'mean time, no switch':22s}{ns['mean_time']:10.2f} [{ns['ci95'][0]:7.2f}, {ns['ci95'][1]:7.2f}]"
        f"   {513.95:8.2f} [{497.32:7.2f}, {530.57:7.2f}]",
        f"{'max switches':22s}{sw['max_switches']:>30d}   {9:>26d}",
        f"{'switch bound (p=0.05)':22s}{results['switch_bound']:>30d}   {64:>26d}",
        f"{'uncaptured runs':22s}{sw['uncaptured']:>24d} / {ns['uncaptured']:<4d}",
        f"runs {options.runs} each, seed {options.seed}; CIs disjoint: {results['cis_disjoint']}; "
        f"Theorem 1(a) holds in every run: {results['theorem_a_holds']}",
        f"{_controllers_line(solved)}, {t_solve:.1f} s; "
        f"total {results['seconds']['total']:.1f} s",
        f"figures and results.json in {out}/",
    ])
    _emit(args, results, text)
    return 0


# --------------------------------------------------------------------------- mintime
def cmd_mintime(args) -> int:
    from .problem_file import load_problem
    from .registry import get_solver
    from .solvers.casadi_mintime import MinTimeOptions

    problem = load_problem(args.problem)
    if args.plot:
        check_output_file(args.plot, args.force)
    x0 = problem.grid.parse_state(args.state)
    solver = get_solver("casadi-mintime", kind="mintime")
    result = solver.solve(problem, x0=x0, options=MinTimeOptions(
        intervals=args.intervals, rollout=not args.no_rollout))
    trajectory = []
    if "trajectory" in result.info:  # the best optimum found, confirmed or not
        tr = result.info["trajectory"]
        for k, t in enumerate(tr["t"]):
            point = {"t": float(t)}
            for axis, value in zip(problem.grid.axes, tr["x"][:, k], strict=True):
                point[axis.name] = float(value / axis.scale)
            u = tr["u"][:, min(k, tr["u"].shape[1] - 1)]
            point.update({name: float(v) for name, v in zip(problem.controls.names, u, strict=True)})
            trajectory.append(point)
        if args.plot:
            from .figures import mintime_plot

            mintime_plot(problem, result, args.plot)
    info = result.info
    payload = {"T": float(result.value), "status": result.status,
               "converged_guesses": info["converged_guesses"], "message": result.message,
               "local_optima": info["local_optima"], "rollout": info["rollout"],
               "violation": result.residual, "trajectory": trajectory}
    found = math.isfinite(float(result.value))
    optima = ", ".join(f"{o['T']:.6g} ({len(o['guesses'])})" for o in info["local_optima"])
    text = "\n".join([
        f"problem   {problem.name}, from {args.state}",
        f"T*        {float(result.value):.6g}" + ("" if result.success else " (not confirmed)")
        if found else "T*        none",
        f"status    {result.status}: {result.message}",
        f"optima    {optima or 'none'}  (value (guesses reaching it))",
        f"guesses   {info['converged_guesses']} of {len(info['attempts'])} converged",
    ] + ([f"plot      {args.plot}"] if args.plot and found else []))
    _emit(args, payload, text)
    return 0 if result.success else 1


# --------------------------------------------------------------------------- validate
def cmd_validate(args) -> int:
    from . import validation

    if args.plot:
        check_output_file(args.plot, args.force)
    report = validation.run(quick=args.quick)
    if args.plot and report.convergence:
        validation.plot_convergence(report, args.plot)
    rows = [c.row() for c in report.checks]
    payload = {"passed": report.passed, "quick": args.quick, "checks": rows,
               "convergence": report.convergence}
    _emit(args, payload, validation.format_table(report.checks))
    return 0 if report.passed else 1


# --------------------------------------------------------------------------- check
def cmd_check(args) -> int:
    import numpy as np

    from .closed_loop import closed_loop, plot, sample_states
    from .segment import SegmentController

    if args.plot:
        check_output_file(args.plot, args.force)
    controller = SegmentController.load(args.controller)
    if controller.problem is None:
        raise OcctError(f"{args.controller} carries no problem definition; solve it from a problem "
                        "file to check it")
    states = [controller.parse_state(s) for s in args.state or []]
    if args.sample:
        states += list(sample_states(controller, args.sample, args.seed).T)
    if not states:
        raise OcctError("give at least one --state or --sample N")
    result = closed_loop(controller, np.stack(states, axis=1), runs=args.runs, dt=args.dt,
                         lookup=args.lookup, seed=args.seed, max_time=args.max_time,
                         edges=args.edges, avoid=args.avoid, progress=not args.quiet)
    if args.plot:
        plot(result, args.plot)
    rows = [f"{'state':34s} {'U':>9s} {'MC mean':>9s} {'95% CI':>21s} {'bias':>8s} "
            f"{'reached':>8s} {'avoided':>8s} {'timeout':>8s}"]
    for s in result.states:
        state = ",".join(f"{k}={v:.4g}" for k, v in s.state.items())
        rows.append(f"{state[:34]:34s} {s.U:9.2f} {s.mc_mean:9.2f} [{s.ci95[0]:8.2f}, {s.ci95[1]:8.2f}]"
                    f" {100 * s.bias:7.2f}% {s.reached:8.3f} {s.avoided:8.3f} {s.timeouts:8.3f}"
                    f"{'' if s.within else '  *'}")
    rows.append(f"{sum(s.within for s in result.states)} of {len(result.states)} states within "
                f"max(2% of MC, CI95) (* outside); dt = {result.dt:g}, {result.lookup} lookup, "
                f"{args.runs} runs per state, seed {result.seed}, {result.seconds:.1f} s")
    _emit(args, result.to_dict(), "\n".join(rows))
    return 0


# --------------------------------------------------------------------------- converge
def cmd_converge(args) -> int:
    import numpy as np

    from .convergence import grid_convergence, plot
    from .problem_file import load_problem

    if args.plot:
        check_output_file(args.plot, args.force)
    problem = load_problem(args.problem)
    states = np.stack([problem.grid.parse_state(s) for s in args.state], axis=1)
    study = grid_convergence(problem, states, levels=args.levels, coarsest=args.coarsest,
                             method=args.method, progress=not args.quiet)
    if args.plot:
        plot(study, args.plot)
    _emit(args, study.to_dict(), study.report())
    return 0


# --------------------------------------------------------------------------- parser
def _bounded_int(minimum: int, maximum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not minimum <= value <= maximum:
            raise argparse.ArgumentTypeError(f"{value} is outside [{minimum}, {maximum:,}]")
        return value

    parse.__name__ = "integer"
    return parse


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{value} must be a positive finite number")
    return value


RUNS = _bounded_int(1, 10**9)
SEED = _bounded_int(0, MAX_SEED)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors, like every other error of the command line."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="occtoolbox", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"occtoolbox {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
        p.add_argument("--quiet", action="store_true", help="no progress on stderr")
        return p

    p = common(sub.add_parser("solve", help="solve the HJB and Kolmogorov equations of a problem file"))
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--out", help="controller file to write (default: PROBLEM.npz)")
    p.add_argument("--method", help="HJB solver (default from the file: mca-pi)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--allow-unconverged", action="store_true",
                   help="save the controller even if a solve did not converge or it is unusable")
    p.set_defaults(func=cmd_solve)

    p = common(sub.add_parser("query", help="V, U and u of a saved controller at a state"))
    p.add_argument("file", help="controller file written by solve")
    p.add_argument("--state", required=True, help="e.g. r=204,phi=0,alpha=0 (file units)")
    p.add_argument("--lookup", choices=("nearest", "linear"), default="nearest")
    p.set_defaults(func=cmd_query)

    p = common(sub.add_parser("simulate", help="Monte Carlo of a multi-vehicle scenario"))
    p.add_argument("scenario", help="scenario file (TOML)")
    p.add_argument("--runs", type=RUNS)
    p.add_argument("--seed", type=SEED)
    p.add_argument("--no-switching", action="store_true", help="keep the initial segment")
    p.set_defaults(func=cmd_simulate)

    p = common(sub.add_parser("reproduce", help="the paper's section 4 study: table and figures"))
    p.add_argument("--out", default="occtoolbox-reproduce", help="folder for figures and JSON")
    p.add_argument("--runs", type=RUNS, help="runs per mode (default 1000, from the scenario)")
    p.add_argument("--seed", type=SEED)
    p.add_argument("--force", action="store_true", help="overwrite existing files in --out")
    p.add_argument("--scenario", help="another scenario file (default: the shipped five-vehicle one)")
    p.set_defaults(func=cmd_reproduce)

    p = common(sub.add_parser("check", help="closed-loop Monte Carlo of a controller against its U"))
    p.add_argument("controller", help="controller file written by solve")
    p.add_argument("--state", action="append", help="initial state in file units, e.g. "
                   "r=100,phi=0,alpha=180 (repeat for more)")
    p.add_argument("--sample", type=_bounded_int(1, 100_000), help="also N random grid states "
                   "outside the target and avoid set")
    p.add_argument("--runs", type=_bounded_int(2, 10**7), default=4000, help="paths per state")
    p.add_argument("--dt", type=_positive_float, help="Euler-Maruyama step (default: a quarter of "
                   "the median time to cross a cell)")
    p.add_argument("--lookup", choices=("nearest", "linear"), default="nearest")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--max-time", type=_positive_float, help="paths running then are timeouts "
                   "(default 10 max U)")
    p.add_argument("--edges", choices=("free", "reflect"), default="free",
                   help="bounded axes: clipped for the lookup only, or reflecting like the chain")
    p.add_argument("--avoid", choices=("pass", "stop"), default="pass",
                   help="paths go on through the avoid set (as U assumes) or stop there")
    p.add_argument("--plot", help="PNG of U against the Monte Carlo mean")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_check)

    p = common(sub.add_parser("converge", help="grid-convergence study of U: order and "
                              "extrapolated value"))
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--state", action="append", required=True,
                   help="state in file units, e.g. r=100,phi=0,alpha=180 (repeatable)")
    p.add_argument("--levels", type=_bounded_int(1, 8), default=3,
                   help="number of grids, each with half the step of the one before (default 3)")
    p.add_argument("--coarsest", type=_positive_float, default=1.0,
                   help="step of the coarsest grid in multiples of the file's (default 1: the "
                   "file's grid, then finer ones as memory allows; 4 with 3 levels ends at it)")
    p.add_argument("--method", help="HJB solver (default from the file)")
    p.add_argument("--plot", help="PNG of U against h with the extrapolated values")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_converge)

    p = common(sub.add_parser("mintime", help="deterministic minimum time with CasADi (sigma = 0)"))
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--state", required=True, help="initial state, e.g. r=100,phi=0,alpha=180")
    p.add_argument("--intervals", type=_bounded_int(2, 100_000), default=80,
                   help="multiple-shooting intervals")
    p.add_argument("--no-rollout", action="store_true",
                   help="skip the guess from the coarse sigma = 0 MCA policy (faster; the best "
                        "value is then confirmed only by two guesses reaching it)")
    p.add_argument("--plot", help="PNG file for the state and control trajectories")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_mintime)

    p = common(sub.add_parser("validate", help="cross-solver validation table"))
    p.add_argument("--quick", action="store_true", help="coarser grids (about a minute)")
    p.add_argument("--plot", help="PNG of the MCA vs CasADi convergence")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_validate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except OcctError as exc:
        print(f"occtoolbox {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # every write is atomic, so nothing is left half-written
        print(f"\nocctoolbox {args.command}: interrupted; no output was written or changed "
              "after the last complete file", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
