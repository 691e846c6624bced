"""Stochastic optimal feedback control: solve a problem file, check, plot and export controllers.

Commands: ``occtoolbox solve | query | check | plot | converge | simulate | reproduce | study |
mintime | export | validate | schema | warmup``.

Every computing command takes ``--json`` and then prints exactly one JSON object on stdout; progress
and messages go to stderr. Errors print one line naming the file, key or argument, and exit 2.
Each command imports what it needs when it runs, so ``occtoolbox --help`` starts at once.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
import warnings
from dataclasses import replace
from pathlib import Path

from ._version import __version__
from .core._io import check_output_file, dumps
from .core.checks import MAX_SEED
from .errors import ArgumentError, ConvergenceWarning, OcctError, UnusableResultError

#: How V and U are read at a state (``query``, ``check``): interpolated between the nodes, or at
#: the nearest node. The policy has its own ``--lookup``, as the controller flies it.
VALUE_LOOKUPS = ("linear", "nearest")
VALUE_LOOKUP_HELP = ("how V and U are read at the state: linear (default) interpolates the nodes' "
                     "values, the better estimate between nodes; nearest reads the nearest node")


def _emit(args, payload: dict, text: str) -> None:
    print(dumps(payload) if args.json else text)


# --------------------------------------------------------------------------- solve
def cmd_solve(args) -> int:
    from .chains.chain import build_chain
    from .definition.problem_file import load_problem
    from .solving.segment import solve_segment, unusable_reasons

    started = time.perf_counter()
    problem = load_problem(args.problem)
    out = Path(args.out) if args.out else Path(args.problem).with_suffix(".npz")
    check_output_file(out, args.force)  # before the solve, not after it
    loaded = time.perf_counter()
    # built here so that its time is reported apart from the solvers'; popped from a list as it is
    # handed on, so that solve_segment holds the only reference and can free the chain early
    chain = [build_chain(problem)]
    built = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        # a solve that did not converge is reported once, below, as the error or in the JSON
        warnings.simplefilter("ignore", ConvergenceWarning)
        warnings.simplefilter("always")
        controller, hjb, bk = solve_segment(problem, method=args.method, progress=not args.quiet,
                                            chain=chain.pop())
    solved = time.perf_counter()
    reasons = unusable_reasons(controller, hjb, bk)
    if reasons and not args.allow_unconverged:
        # one message: what the solve warned about a result that is not saved is moot
        raise UnusableResultError(f"{'; '.join(reasons)}. Nothing was written; pass "
                                  "--allow-unconverged to save it anyway")
    for w in caught:
        if not issubclass(w.category, ConvergenceWarning):
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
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
               "bk_method": bk.method, **({"edges": bk.info["edges"]} if "edges" in bk.info else {}),
               "seconds": {k: round(v, 3) for k, v in timings.items()}}
    text = "\n".join([
        f"problem      {problem.name} ({args.problem}), {problem.scheme.name} scheme",
        f"states       {summary['states']:,}",
        f"HJB          {hjb.method}: {hjb.iterations} iterations, residual {hjb.residual:.3g}, "
        f"error bound {_number(hjb.error_bound)}, {hjb.seconds:.2f} s [{hjb.status}]",
        f"Kolmogorov   {bk.method}: {bk.iterations} iterations, residual {bk.residual:.3g}, "
        f"{bk.seconds:.2f} s [{bk.status}]" if problem.target is not None else
        f"Kolmogorov   {bk.message}",
        *([f"edges        {bk.info['edges']}"] if "edges" in bk.info else []),
        f"U_max        {summary['U_max']:.4g}",
        f"U_min        {summary['U_min']:.4g}   (outside the target)",
        f"U error      {_error_text(summary['U_error'])}",
        f"switch bound {summary['switch_bound']}   (Theorem 1, conservative, p = 0.05)",
        f"saved        {out}",
        f"seconds      load {timings['load']:.2f}, chain {timings['chain']:.2f}, HJB "
        f"{timings['hjb']:.2f}, Kolmogorov {timings['bk']:.2f}, save {timings['save']:.2f}; "
        f"total {timings['total']:.2f}",
    ])
    _emit(args, payload, text)
    return 0 if not reasons else 1


def _error_text(summary) -> str:
    if summary is None:
        return ("no a posteriori estimate (bk = 'kolmogorov' on the upwind chain solves one grid; "
                "'kolmogorov-richardson' gives one)")
    return (f"a posteriori estimate: median {summary['median']:.3g} "
            f"({100 * summary['relative_median']:.2g}% of U), 90% of states within "
            f"{100 * summary['relative_p90']:.2g}% of U, max {summary['max']:.3g}")


def _number(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


# --------------------------------------------------------------------------- query
def cmd_query(args) -> int:
    import numpy as np

    from .solving.segment import SegmentController

    controller = SegmentController.load(args.file)
    x = controller.parse_state(args.state)
    controller.grid.require_inside(x, "--state")
    V = float(controller.value(x, args.value_lookup)[0])
    U = float(controller.expected_time(x, args.value_lookup)[0])
    error = controller.expected_time_error(x, args.value_lookup)
    error = None if error is None or not np.isfinite(error[0]) else float(error[0])
    lookup = args.lookup or controller.lookup
    u = controller.control(x, lookup)
    u = float(u[0]) if u.ndim == 1 else u[0].tolist()
    payload = {"V": V, "U": U, "U_error": error, "u": u, "lookup": lookup}
    spread = (f" +- {error:.3g} (a posteriori estimate)" if error is not None else
              "   (no error estimate: solved with bk = 'kolmogorov')")
    _emit(args, payload, f"state {args.state} (control: {lookup} lookup; V and U: "
          f"{args.value_lookup})\nV = {V:.6g}\nU = {U:.6g}"
          f"{spread}\nu = {u}")
    return 0


# --------------------------------------------------------------------------- simulate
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
        f"runs         {s['runs']}  (seed {options.seed}, dt {options.dt}, {result.lookup} lookup)",
        f"mean time    {s['mean_time']:.2f}  95% CI [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
        "  (captured runs)",
        f"switches     histogram {s['switch_histogram']}, max {s['max_switches']}",
        f"uncaptured   {s['uncaptured']} (by max_time = {options.max_time:g})",
    ])
    _emit(args, s, text)
    return 0


# --------------------------------------------------------------------------- reproduce
def cmd_reproduce(args) -> int:
    from .intercept.reproduce import reproduce

    result = reproduce(args.out, args.scenario, runs=args.runs, seed=args.seed, overwrite=args.force,
                       progress=not args.quiet)
    _emit(args, result.to_dict(), result.report())
    return 0


# --------------------------------------------------------------------------- mintime
def cmd_mintime(args) -> int:
    from .definition.problem_file import load_problem
    from .solving.options import MinTimeOptions
    from .solving.registry import get_solver

    problem = load_problem(args.problem)
    if args.plot:
        check_output_file(args.plot, args.force, example="plot.png")
    x0 = problem.grid.parse_state(args.state)
    solver = get_solver("casadi-mintime", kind="mintime", problem=problem)
    result = solver.solve(problem, x0, options=MinTimeOptions(
        intervals=args.intervals, rollout=not args.no_rollout))
    trajectory = []
    if "trajectory" in result.info:  # the best optimum found, confirmed or not
        tr = result.info["trajectory"]
        for k, t in enumerate(tr["t"]):
            point = {"t": float(t)}
            for axis, value in zip(problem.grid.axes, tr["x"][:, k], strict=True):
                point[axis.name] = float(axis.to_display(value))
            u = tr["u"][:, min(k, tr["u"].shape[1] - 1)]
            point.update({name: float(v) for name, v in zip(problem.controls.names, u, strict=True)})
            trajectory.append(point)
        if args.plot:
            from .plots.trajectories import mintime_plot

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
    from .verification import validation

    if args.plot:
        check_output_file(args.plot, args.force, example="plot.png")
    report = validation.run(quick=args.quick)
    if args.plot and report.convergence:
        validation.plot_convergence(report, args.plot)
    rows = [c.row() for c in report.checks]
    payload = {"passed": report.passed, "quick": args.quick, "checks": rows,
               "convergence": report.convergence}
    _emit(args, payload, validation.format_table(report.checks))
    return 0 if report.passed else 1


# --------------------------------------------------------------------------- schema
#: The files that have a JSON Schema: kind -> (module, function). Imported when asked for.
SCHEMAS = {"problem": ("occtoolbox.definition.schema", "problem_schema"),
           "scenario": ("occtoolbox.intercept.schemas", "scenario_schema"),
           "study": ("occtoolbox.intercept.schemas", "study_schema")}


def cmd_schema(args) -> int:
    import importlib

    from .definition.schema import to_json

    module, function = SCHEMAS[args.kind]
    print(to_json(getattr(importlib.import_module(module), function)()), end="")
    return 0


# --------------------------------------------------------------------------- warmup
def cmd_warmup(args) -> int:
    from .warmup import warm_up

    report = warm_up(progress=not args.quiet)
    text = "\n".join([f"compiled or loaded {report['compile_events']} numba kernels in "
                      f"{report['compile_seconds']:.1f} s ({report['seconds']:.1f} s in all); the "
                      "next runs load them from numba's cache"]
                     + [f"  {name}: {row['seconds']:.1f} s, {row['compile_events']} kernels"
                        for name, row in report["stages"].items()])
    _emit(args, report, text)
    return 0


# --------------------------------------------------------------------------- check
#: Closed-loop paths per state that ``check`` flies unless --runs says otherwise.
DEFAULT_CHECK_RUNS = 4000


def cmd_check(args) -> int:
    import numpy as np

    from .solving.segment import SegmentController
    from .verification.closed_loop import DT_SETTLED, closed_loop, plot, sample_states

    if args.plot:
        check_output_file(args.plot, args.force, example="plot.png")
    controller = SegmentController.load(args.controller)
    if controller.problem is None:
        raise OcctError(f"{args.controller} carries no problem definition; solve it from a problem "
                        "file to check it")
    states = [controller.parse_state(s) for s in args.state or []]
    if args.sample:
        states += list(sample_states(controller, args.sample, args.seed).T)
    if not states:
        raise OcctError("give at least one --state or --sample N")
    # without noise every run of a state flies the same path: two give the time, not 4000
    runs = args.runs or (2 if controller.problem.deterministic else DEFAULT_CHECK_RUNS)
    result = closed_loop(controller, np.stack(states, axis=1), runs=runs, dt=args.dt,
                         lookup=args.lookup, seed=args.seed, max_time=args.max_time,
                         edges=args.edges, avoid=args.avoid, progress=not args.quiet,
                         dt_check=args.dt_check, value_lookup=args.value_lookup)
    if args.plot:
        plot(result, args.plot)
    rows = [f"{'state':34s} {'U':>9s} {'MC mean':>9s} {'95% CI':>21s} {'bias':>8s} "
            f"{'reached':>8s} {'avoided':>8s} {'timeout':>8s} {'U error':>8s}"]
    for s in result.states:
        state = ",".join(f"{k}={v:.4g}" for k, v in s.state.items())
        rows.append(f"{state[:34]:34s} {s.U:9.2f} {s.mc_mean:9.2f} [{s.ci95[0]:8.2f}, {s.ci95[1]:8.2f}]"
                    f" {100 * s.bias:7.2f}% {s.reached:8.3f} {s.avoided:8.3f} {s.timeouts:8.3f}"
                    f" {s.U_error:8.2f}{'' if s.within else '  *'}{'' if s.covered is not False else '  !'}"
                    f"{'  ~' if s.dt_settled is False else ''}")
    same = " (no noise: every run is the same)" if runs == 2 and not args.runs else ""
    rows.append(f"{sum(s.within for s in result.states)} of {len(result.states)} states within "
                f"max(2% of MC, CI95) (* outside); dt = {result.dt:g}, {result.lookup} lookup "
                f"(U: {result.value_lookup}), "
                f"{runs} runs per state{same}, seed {result.seed}, {result.seconds:.1f} s")
    bias, bias_se = result.mean_bias
    if np.isfinite(bias):
        rows.append(f"mean bias of U over the states {100 * bias:+.2f}% +- {100 * bias_se:.2f}% "
                    "(one standard error; positive: U above the flight)")
    runs_note = result.runs_note()
    if runs_note:
        rows.append(runs_note)
    covered = result.covered
    if covered is not None:
        rows.append(f"the U error estimate covers |U - MC| (with the CI half-width) at {covered} of "
                    f"{len(result.states)} states (! not covered)")
    if result.dt_settled is not None:
        moved = result.dt_note()
        rows.append(moved + " (~ moved)" if moved else
                    f"halving dt moved no flown mean by more than max({DT_SETTLED:.1%}, CI95)")
    note = result.wall_note()
    if note:
        rows.append(note)
    _emit(args, result.to_dict(), "\n".join(rows))
    return 0


# --------------------------------------------------------------------------- plot
def _slice(text: str) -> tuple[str, str]:

    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise ArgumentError(f"--slice {text!r}: expected NAME=VALUE, e.g. --slice alpha=0")
    return name.strip(), value.strip()


def cmd_plot(args) -> int:
    import numpy as np

    from .core._io import save_figure
    from .plots.slices import slice_data
    from .solving.segment import SegmentController

    check_output_file(args.out, args.force, example="plot.png")  # before any work
    controller = SegmentController.load(args.controller)
    slices = dict(_slice(s) for s in args.slice or [])
    if (args.paths is None) != (args.state is None):
        raise ArgumentError("--paths N and --state go together: N closed-loop paths from the state")
    data, _, at, _ = slice_data(controller, args.what, slices, args.control)
    paths = None
    if args.paths:
        from .verification.closed_loop import closed_loop_paths

        if controller.problem is None:
            raise OcctError(f"{args.controller} carries no problem definition, so its paths cannot "
                            "be flown; solve it from a problem file")
        paths = closed_loop_paths(controller, controller.parse_state(args.state), args.paths,
                                  dt=args.dt, seed_=args.seed)
    figure = controller.plot(args.what, slices, paths=paths, control=args.control)
    save_figure(figure, args.out)
    finite = data[np.isfinite(data)]
    payload = {"file": str(args.out), "what": args.what, "slice": at,
               "range": [float(finite.min()), float(finite.max())] if finite.size else None,
               "paths": 0 if paths is None else int(paths.shape[0])}
    where = ", ".join(f"{k} = {v:g}" for k, v in at.items()) or "the grid"
    text = (f"wrote {args.out}: {args.what} on {where}"
            + (f", range [{payload['range'][0]:.4g}, {payload['range'][1]:.4g}]"
               if payload["range"] else "")
            + (f", {payload['paths']} closed-loop path{'s' * (payload['paths'] != 1)}"
               if paths is not None else ""))
    _emit(args, payload, text)
    return 0


# --------------------------------------------------------------------------- converge
def cmd_converge(args) -> int:
    import numpy as np

    from .definition.problem_file import load_problem
    from .verification.convergence import grid_convergence, plot

    if args.plot:
        check_output_file(args.plot, args.force, example="plot.png")
    problem = load_problem(args.problem)
    states = np.stack([problem.grid.parse_state(s) for s in args.state], axis=1)
    problem.grid.require_inside(states, "--state")
    study = grid_convergence(problem, states, levels=args.levels, coarsest=args.coarsest,
                             method=args.method, progress=not args.quiet)
    if args.plot:
        plot(study, args.plot)
    _emit(args, study.to_dict(), study.report())
    return 0


# --------------------------------------------------------------------------- study
#: Seconds ``occtoolbox study --scheduler`` waits to reach the scheduler, unless --connect-timeout.
SCHEDULER_TIMEOUT = 30


def check_scheduler_address(address: str) -> None:
    """Refuse, before connecting, an address that names no Dask scheduler (one line naming
    --scheduler)."""
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import get_backend

    try:
        scheme, location = parse_address(address)
        get_backend(scheme)
        if scheme in ("tcp", "tls"):
            parse_host_port(location)
    except (ValueError, TypeError) as exc:
        raise ArgumentError(f"--scheduler {address!r} is not a Dask scheduler address ({exc}); give "
                            "one such as tcp://host:8786") from None


TLS_OPTIONS = ("tls_ca_file", "tls_cert", "tls_key")


def _security(args):
    """dask's ``Security`` for a ``tls://`` scheduler, from --tls-ca-file, --tls-cert and --tls-key
    (mutual TLS: the client proves itself with its certificate too), or None for ``tcp://``."""
    given = {name: getattr(args, name) for name in TLS_OPTIONS if getattr(args, name)}
    tls = bool(args.scheduler) and args.scheduler.startswith("tls://")
    flags = ", ".join("--" + name.replace("_", "-") for name in TLS_OPTIONS)
    if given and not tls:
        raise ArgumentError(f"{flags} secure a tls:// scheduler; give --scheduler tls://host:port")
    if not tls:
        return None
    if len(given) != len(TLS_OPTIONS):
        raise ArgumentError(f"--scheduler {args.scheduler} needs {flags}: the CA that signed the "
                            "scheduler's certificate, and this client's certificate and key")
    for name, value in given.items():
        if not Path(value).is_file():
            raise ArgumentError(f"--{name.replace('_', '-')} {value}: no such file")
    from distributed.security import Security

    return Security(tls_ca_file=given["tls_ca_file"], tls_client_cert=given["tls_cert"],
                    tls_client_key=given["tls_key"], require_encryption=True)


def _scheduler_client(address: str, timeout: float, security=None):
    """A client of the scheduler at ``address``; a malformed address or one that does not answer
    within ``timeout`` seconds (a TLS handshake that fails included) is one line naming
    --scheduler."""
    from distributed import Client

    check_scheduler_address(address)
    # Client's own timeout covers the TCP connection, not the handshake after it: a port that
    # accepts and never answers would hold it for minutes, so the wait is bounded here, in a daemon
    # thread that the process may leave behind
    outcome: dict = {}

    def connect() -> None:
        try:
            outcome["client"] = Client(address, timeout=timeout, security=security)
        except Exception as exc:  # handed to the main thread, which raises or reports it
            outcome["error"] = exc

    thread = threading.Thread(target=connect, name="occtoolbox-connect", daemon=True)
    thread.start()
    thread.join(timeout + 2)
    if "client" in outcome:
        return outcome["client"]
    exc = outcome.get("error")
    if exc is not None and not isinstance(exc, OSError | TimeoutError | ValueError):
        raise exc
    why = f" ({str(exc).splitlines()[0][:160]})" if exc is not None else " (no answer)"
    raise OcctError(f"cannot reach the Dask scheduler at {address} within {timeout:g} s{why}; "
                    "check the address, raise --connect-timeout, or run without --scheduler for a "
                    "local cluster")


def cmd_study(args) -> int:
    from .intercept.study import load_study, run_study

    spec = load_study(args.study).with_sizes(runs=args.runs, draws=args.draws)
    client = None
    security = _security(args)
    if args.scheduler:
        client = _scheduler_client(args.scheduler, args.connect_timeout or SCHEDULER_TIMEOUT,
                                   security)
    try:
        result = run_study(spec, client=client, out=args.out or f"occtoolbox-study-{spec.name}",
                           resume=args.resume, overwrite=args.force, workers=args.workers,
                           progress=not args.quiet)
    finally:
        if client is not None:
            client.close()
    s = result.summary
    ratio = s["ratio"]
    lines = [f"study        {s['name']} ({args.study}): {s['cells']} cells x {s['draws']} draws x "
             f"{s['runs']} runs per mode, {s['seconds']:.1f} s",
             f"{'cell':30s} {'median ratio':>12s} {'IQR':>17s}"]
    for cell in s["per_cell"]:
        label = ", ".join(f"{k.removeprefix('parameters.')}={v}" for k, v in cell.items()
                          if k not in ("cell", "draws_done", "median_ratio", "q25", "q75")) or "base"
        if cell["median_ratio"] is None:
            lines.append(f"{label[:30]:30s} {'n/a':>12s}")
        else:
            lines.append(f"{label[:30]:30s} {cell['median_ratio']:12.3f} [{cell['q25']:.3f}, "
                         f"{cell['q75']:.3f}]")
    lines.append(f"all cells    median ratio {ratio['median']:.3f}, IQR [{ratio['q25']:.3f}, "
                 f"{ratio['q75']:.3f}] (paper: 420.41 / 513.95 = 0.818)" if ratio["median"] is not None
                 else "all cells    no ratio (no draw captured in both modes)")
    lines += [f"resume       {note}" for note in s["resume_notes"]]
    lines.append(f"results      {result.out}/results.parquet, summary.json and figures"
                 + ("" if s["complete"] else " (incomplete: rerun with --resume)"))
    _emit(args, s, "\n".join(lines))
    return 0


# --------------------------------------------------------------------------- export
def cmd_export(args) -> int:
    from .export.formats import export_controller
    from .solving.segment import SegmentController

    controller = SegmentController.load(args.controller)
    written = export_controller(controller, args.out, args.format, overwrite=args.force,
                                lookup=args.lookup)
    text = (f"wrote {written['file']} ({args.format}"
            + (f", {written['engine']} engine" if "engine" in written else "")
            + f"): {', '.join(written['variables'])} on axes {', '.join(controller.grid.names)}")
    if "bytes" in written:
        size = written["bytes"]
        text += (f"\ntable        {size['total']:,} bytes ({size['index']:,} of control indices, "
                 f"{size['values']:,} of control values); {size['total_float32']:,} with float "
                 f"values\nlookup       occ_control is {written['lookup']}")
    _emit(args, written, text)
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
    parser = _Parser(prog="occtoolbox", description=__doc__.splitlines()[0],
                     epilog="occtoolbox COMMAND --help describes each command; docs/cli.md has all")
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
    p.add_argument("--lookup", choices=("nearest", "linear"),
                   help="how the control is read (default: as the controller is flown, the "
                   "lookup its U is for: [solver] lookup)")
    p.add_argument("--value-lookup", choices=VALUE_LOOKUPS, default="linear",
                   help=VALUE_LOOKUP_HELP)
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
    p.add_argument("--runs", type=_bounded_int(2, 10**7),
                   help=f"paths per state (default {DEFAULT_CHECK_RUNS}; 2 for a problem without "
                        "noise, whose runs are all the same)")
    p.add_argument("--dt", type=_positive_float, help="Euler-Maruyama step (default: a quarter of "
                   "the median time to cross a cell)")
    p.add_argument("--dt-check", action="store_true", help="fly every state again at dt/2 and "
                   "mark (~) those whose mean moved by more than max(0.5%%, CI95): there dt is too "
                   "large to measure the controller (twice the time)")
    p.add_argument("--lookup", choices=("nearest", "linear"),
                   help="how the policy is read (default: as the controller is flown, the lookup "
                   "its U is for: [solver] lookup)")
    p.add_argument("--value-lookup", choices=VALUE_LOOKUPS, default="linear",
                   help=VALUE_LOOKUP_HELP.replace("V and U", "U and its error estimate"))
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--max-time", type=_positive_float, help="paths running then are timeouts "
                   "(default 10 max U)")
    p.add_argument("--edges", choices=("free", "reflect"), default="free",
                   help="bounded axes: clipped for the lookup only (as flown), or reflecting "
                   "at the grid's edges like a chain without [solver] bk_margin")
    p.add_argument("--avoid", choices=("pass", "stop"), default="pass",
                   help="paths go on through the avoid set (as U assumes) or stop there")
    p.add_argument("--plot", help="PNG of U against the Monte Carlo mean")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_check)

    p = common(sub.add_parser("plot", help="picture of a controller's V, U, error or policy on a "
                              "2-D slice of its grid"))
    p.add_argument("controller", help="controller file written by solve")
    p.add_argument("--what", choices=("U", "V", "error", "policy"), default="U",
                   help="U (expected time as flown, default), V, error (the a posteriori estimate "
                   "of U) or policy")
    p.add_argument("--slice", action="append", help="NAME=VALUE in file units: cut that axis at "
                   "its nearest node; every axis but two (repeat)")
    p.add_argument("--control", help="with --what policy: the control component to draw")
    p.add_argument("--paths", type=_bounded_int(1, 1000), help="draw N closed-loop paths from --state")
    p.add_argument("--state", help="start of the paths, e.g. r=100,phi=0,alpha=180 (file units)")
    p.add_argument("--dt", type=_positive_float, help="Euler-Maruyama step of the paths (default as "
                   "check)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing PNG")
    p.set_defaults(func=cmd_plot)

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

    p = common(sub.add_parser("study", help="a parameter sweep or scenario ensemble on Dask "
                              "(pip install 'occtoolbox[study]')"))
    p.add_argument("study", help="study file (TOML), e.g. problems/studies/p_sweep.toml")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_bounded_int(1, 1024),
                       help="processes of the local cluster (default: one per core)")
    where.add_argument("--scheduler", help="address of an existing Dask scheduler, "
                       "e.g. tcp://host:8786")
    p.add_argument("--connect-timeout", type=_positive_float, metavar="SECONDS",
                   help=f"how long to wait for --scheduler (default {SCHEDULER_TIMEOUT} s)")
    p.add_argument("--tls-ca-file", metavar="PEM", help="with --scheduler tls://...: the CA that "
                   "signed the scheduler's certificate")
    p.add_argument("--tls-cert", metavar="PEM", help="this client's certificate (mutual TLS)")
    p.add_argument("--tls-key", metavar="PEM", help="this client's private key")
    p.add_argument("--out", help="folder for results.parquet, summary.json and figures "
                   "(default: occtoolbox-study-NAME)")
    p.add_argument("--resume", action="store_true", help="compute only the cells --out is missing")
    p.add_argument("--force", action="store_true", help="start again in a non-empty --out")
    p.add_argument("--runs", type=_bounded_int(2, 10**7), help="Monte Carlo runs per draw and mode "
                   "(overrides the file)")
    p.add_argument("--draws", type=_bounded_int(1, 10**6), help="scenario draws per cell "
                   "(overrides the file)")
    p.set_defaults(func=cmd_study)

    p = common(sub.add_parser("export", help="a saved controller as netCDF or zarr (xarray; "
                              "pip install 'occtoolbox[export]')"))
    p.add_argument("controller", help="controller file written by solve")
    p.add_argument("--format", choices=("netcdf", "zarr", "c"), default="netcdf",
                   help="netcdf or zarr (the grids, through xarray), or c (C99 for an embedded "
                        "target: occ_controller.h and occ_controller.c)")
    p.add_argument("--lookup", choices=("nearest", "linear"),
                   help="with --format c: the lookup occ_control calls (both are in the file; "
                   "default: the controller's own, [solver] lookup)")
    p.add_argument("--out", required=True, help="file (.nc), or folder (zarr, c) to write")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_export)

    p = common(sub.add_parser("validate", help="cross-solver validation table"))
    p.add_argument("--quick", action="store_true", help="coarser grids (about a minute)")
    p.add_argument("--plot", help="PNG of the MCA vs CasADi convergence")
    p.add_argument("--force", action="store_true", help="overwrite an existing plot")
    p.set_defaults(func=cmd_validate)

    p = common(sub.add_parser("schema", help="the JSON Schema of a kind of file, for editors "
                              "(problems/*.schema.json are these)"))
    p.add_argument("kind", choices=tuple(SCHEMAS), help="the kind of file")
    p.set_defaults(func=cmd_schema)

    p = common(sub.add_parser("warmup", help="compile every numba kernel now, so that the first "
                              "solve after pip install does not wait for it"))
    p.set_defaults(func=cmd_warmup)
    return parser


def reference_markdown() -> str:
    """The command-line reference page (docs/cli.md), generated from the parser itself."""
    import os

    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # argparse wraps help to the terminal: fix it for the page
    try:
        parser = build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        helps = {a.dest: a.help for a in sub._choices_actions}
        lines = ["# Command line", "",
                 "<!-- generated by occtoolbox.cli.reference_markdown(); tests/test_docs.py checks "
                 "that it is current -->", "",
                 "Every command that computes takes `--json` and then prints exactly one JSON object "
                 "on stdout; progress and messages go to stderr. Errors print one line naming the "
                 "file, key or argument, and exit with status 2.", ""]
        for name, command in sub.choices.items():
            lines += [f"## `occtoolbox {name}`", "", f"{helps[name][0].upper()}{helps[name][1:]}.",
                      "", "```text", command.format_help().strip(), "```", ""]
        return "\n".join(lines)
    finally:
        if saved is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = saved


def _one_line_warning(command: str):
    """Warnings on stderr as one line naming the command, as errors are (no source line)."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"occtoolbox {command}: warning: {message}", file=sys.stderr)
    return show


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C is, so that the same clean-up runs (a compiled
    kernel in progress finishes its call first, as it does for Ctrl-C)."""


def _terminate(signum, frame):
    raise _Terminated


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = (signal.signal(signal.SIGTERM, _terminate)
                if threading.current_thread() is threading.main_thread() else None)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command)
            return args.func(args)
    except OcctError as exc:
        print(f"occtoolbox {args.command}: error: {exc}", file=sys.stderr)
        if getattr(args, "json", False):  # a script reading stdout gets the failure as JSON too
            print(dumps({"error": str(exc), "type": type(exc).__name__, "command": args.command}))
        return 2
    except KeyboardInterrupt as exc:  # every write is atomic, so nothing is left half-written
        terminated = isinstance(exc, _Terminated)
        print(f"\nocctoolbox {args.command}: {'terminated' if terminated else 'interrupted'}; no "
              "output was written or changed after the last complete file", file=sys.stderr)
        return 143 if terminated else 130  # 128 + the signal's number, as a shell reports it
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
