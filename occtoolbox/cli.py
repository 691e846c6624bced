"""Command line: ``occtoolbox solve | query | simulate | reproduce | mintime | validate``.

Every computing command takes ``--json`` and then prints exactly one JSON object on stdout; progress
and messages go to stderr. Errors print one line naming the file, key or argument, and exit 2.
Each command imports what it needs when it runs, so ``occtoolbox --help`` starts at once.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from . import __version__
from .errors import ControllerFileError, OcctError, OutputExistsError


def _emit(args, payload: dict, text: str) -> None:
    if args.json:
        print(json.dumps(payload, default=_json_default))
    else:
        print(text)


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


# --------------------------------------------------------------------------- solve
def cmd_solve(args) -> int:
    from .problem_file import load_problem
    from .segment import solve_segment

    problem = load_problem(args.problem)
    out = Path(args.out) if args.out else Path(args.problem).with_suffix(".npz")
    if out.exists() and not args.force:
        raise OutputExistsError(f"{out} exists; pass --force to overwrite it or --out to choose "
                                "another file")
    controller, hjb, bk = solve_segment(problem, method=args.method, progress=not args.quiet)
    for stage, res in (("HJB", hjb), ("Kolmogorov", bk)):
        if not res.success:
            print(f"warning: {stage} did not converge: {res.message}", file=sys.stderr)
    controller.save(out, overwrite=args.force)
    summary = controller.summary(p=0.05)
    payload = {**summary, "file": str(out), "hjb_status": hjb.status, "bk_status": bk.status}
    text = "\n".join([
        f"problem      {problem.name} ({args.problem})",
        f"states       {summary['states']:,}",
        f"HJB          {hjb.method}: {hjb.iterations} iterations, residual {hjb.residual:.3g}, "
        f"error bound {hjb.error_bound:.3g}, {hjb.seconds:.2f} s [{hjb.status}]",
        f"Kolmogorov   {bk.method}: {bk.iterations} iterations, residual {bk.residual:.3g}, "
        f"{bk.seconds:.2f} s [{bk.status}]",
        f"U_max        {summary['U_max']:.4g}",
        f"U_min        {summary['U_min']:.4g}   (outside the target)",
        f"switch bound {summary['switch_bound']}   (Theorem 1, conservative, p = 0.05)",
        f"saved        {out}",
    ])
    _emit(args, payload, text)
    return 0 if hjb.success and bk.success else 1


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
def _controller_for(problem_path: Path, quiet: bool):
    """Solve the segment problem or load it from the user cache keyed by its hash."""
    from .problem_file import load_problem
    from .segment import SegmentController, solve_segment

    problem = load_problem(problem_path)
    # keyed by the problem and the toolbox version: another version may solve differently
    cache = cache_dir() / f"{problem.name}-{problem.hash[:16]}-v{__version__}.npz"
    if cache.is_file():
        try:
            return SegmentController.load(cache, problem=problem), True, cache
        except ControllerFileError as exc:
            print(f"note: cached controller unusable ({exc}); solving again", file=sys.stderr)
    controller, hjb, bk = solve_segment(problem, progress=not quiet)
    if not (hjb.success and bk.success):
        raise OcctError(f"solving {problem_path} did not converge: {hjb.message}; {bk.message}")
    cache.parent.mkdir(parents=True, exist_ok=True)
    controller.save(cache, overwrite=True)  # the cache is ours; a user's files are never touched
    return controller, False, cache


def cache_dir() -> Path:
    base = os.environ.get("OCCTOOLBOX_CACHE") or os.environ.get("XDG_CACHE_HOME")
    return Path(base) / "occtoolbox" if base else Path.home() / ".cache" / "occtoolbox"


def _scenario_options(args, scenario):
    sim = scenario.simulation
    changes = {}
    if getattr(args, "runs", None) is not None:
        changes["runs"] = args.runs
    if getattr(args, "seed", None) is not None:
        changes["seed"] = args.seed
    return replace(sim, **changes) if changes else sim


def cmd_simulate(args) -> int:
    from .intercept import load_scenario, simulate

    scenario = load_scenario(args.scenario)
    if args.no_switching:
        scenario = replace(scenario, switching=False)
    controller, _, _ = _controller_for(scenario.problem, args.quiet)
    options = _scenario_options(args, scenario)
    result = simulate(controller, scenario, options, progress=not args.quiet)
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
    from .intercept import load_scenario, simulate
    from .problems import path as shipped
    from .supervisor import conservative_switch_bound

    out = Path(args.out)
    existing = [f for f in FIGURES if (out / f).exists()]
    if existing and not args.force:
        raise OutputExistsError(f"{out} already holds {', '.join(existing)}; pass --force to "
                                "overwrite or --out to choose another folder")
    start = time.perf_counter()
    scenario = load_scenario(args.scenario or shipped("five_vehicle_scenario.toml"))
    controller, cached, cache = _controller_for(scenario.problem, args.quiet)
    t_solve = time.perf_counter() - start
    options = _scenario_options(args, scenario)
    sims = {}
    for key, switching in (("switching", True), ("no_switching", False)):
        sims[key] = simulate(controller, replace(scenario, switching=switching), options,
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
    shown = simulate(controller, scenario, replace(options, record_run=pick))
    summary = controller.summary(p=0.05)
    u_min, u_max = summary["U_min"], summary["U_max"]
    out.mkdir(parents=True, exist_ok=True)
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
        "cache": {"hit": cached, "file": str(cache)},
        "seconds": {"controller": round(t_solve, 2), "total": round(time.perf_counter() - start, 2)},
        "figures": [str(out / f) for f in FIGURES[:4]],
    }
    (out / FIGURES[4]).write_text(json.dumps(results, indent=2, default=_json_default))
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
        f"controller {'from cache' if cached else 'solved'} ({cache}), {t_solve:.1f} s; "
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
    if args.plot and Path(args.plot).exists() and not args.force:
        raise OutputExistsError(f"{args.plot} exists; pass --force to overwrite it")
    x0 = problem.grid.parse_state(args.state)
    solver = get_solver("casadi-mintime", kind="mintime")
    result = solver.solve(problem, x0=x0, options=MinTimeOptions(intervals=args.intervals))
    trajectory = []
    if result.success:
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
    payload = {"T": _finite(float(result.value)), "status": result.status,
               "converged_guesses": result.info["converged_guesses"], "message": result.message,
               "trajectory": trajectory}
    text = "\n".join([
        f"problem   {problem.name}, from {args.state}",
        f"T*        {float(result.value):.6g}" if result.success else "T*        none",
        f"status    {result.status}: {result.message}",
        f"guesses   {result.info['converged_guesses']} of {len(result.info['attempts'])} converged "
        f"({', '.join(a['guess'] + ': ' + a['status'] for a in result.info['attempts'])})",
    ] + ([f"plot      {args.plot}"] if args.plot and result.success else []))
    _emit(args, payload, text)
    return 0 if result.success else 1


# --------------------------------------------------------------------------- validate
def cmd_validate(args) -> int:
    from . import validation

    if args.plot and Path(args.plot).exists() and not args.force:
        raise OutputExistsError(f"{args.plot} exists; pass --force to overwrite it")
    report = validation.run(quick=args.quick)
    if args.plot and report.convergence:
        validation.plot_convergence(report, args.plot)
    rows = [c.row() for c in report.checks]
    payload = {"passed": report.passed, "quick": args.quick, "checks": rows,
               "convergence": report.convergence}
    _emit(args, payload, validation.format_table(report.checks))
    return 0 if report.passed else 1


# --------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occtoolbox", description=__doc__.splitlines()[0])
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
    p.set_defaults(func=cmd_solve)

    p = common(sub.add_parser("query", help="V, U and u of a saved controller at a state"))
    p.add_argument("file", help="controller file written by solve")
    p.add_argument("--state", required=True, help="e.g. r=204,phi=0,alpha=0 (file units)")
    p.add_argument("--lookup", choices=("nearest", "linear"), default="nearest")
    p.set_defaults(func=cmd_query)

    p = common(sub.add_parser("simulate", help="Monte Carlo of a multi-vehicle scenario"))
    p.add_argument("scenario", help="scenario file (TOML)")
    p.add_argument("--runs", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--no-switching", action="store_true", help="keep the initial segment")
    p.set_defaults(func=cmd_simulate)

    p = common(sub.add_parser("reproduce", help="the paper's section 4 study: table and figures"))
    p.add_argument("--out", default="occtoolbox-reproduce", help="folder for figures and JSON")
    p.add_argument("--runs", type=int, help="runs per mode (default 1000, from the scenario)")
    p.add_argument("--seed", type=int)
    p.add_argument("--force", action="store_true", help="overwrite existing files in --out")
    p.add_argument("--scenario", help="another scenario file (default: the shipped five-vehicle one)")
    p.set_defaults(func=cmd_reproduce)

    p = common(sub.add_parser("mintime", help="deterministic minimum time with CasADi (sigma = 0)"))
    p.add_argument("problem", help="problem file (TOML)")
    p.add_argument("--state", required=True, help="initial state, e.g. r=100,phi=0,alpha=180")
    p.add_argument("--intervals", type=int, default=80, help="multiple-shooting intervals")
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


if __name__ == "__main__":
    sys.exit(main())
