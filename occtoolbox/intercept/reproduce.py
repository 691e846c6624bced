"""The paper's section 4 study as a library function: Monte Carlo with and without switching, the
table against the paper's numbers, Figs. 3-6 and ``results.json``.

``occtoolbox reproduce`` only parses its arguments, calls :func:`reproduce` and prints
:meth:`ReproduceResult.report` (or ``to_dict()`` with ``--json``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from occtoolbox._version import __version__
from occtoolbox.core._io import check_output_folder, dumps, write_atomic
from occtoolbox.errors import OutputPathError
from occtoolbox.supervision.bounds import conservative_switch_bound, switch_bound

from .scenario import Scenario, load_scenario
from .simulate import load_fleet, simulate

#: The paper's Table (section 4) and the numbers it states.
PAPER = {
    "switching": {"mean_time": 420.41, "ci95": [404.41, 436.41]},
    "no_switching": {"mean_time": 513.95, "ci95": [497.32, 530.57]},
    "max_switches": 9,
    "switch_bound": 64,
}
#: The paper's ratio of mean capture times, switching over no switching.
PAPER_RATIO = 420.41 / 513.95
#: Theorem 1(b)'s threshold in the reproduction's second switching run: switching stops once the
#: active expected time is below it, and the bound (9) then caps the switches of every run.
THRESHOLD = 50.0
#: What :func:`reproduce` writes into its folder.
FIGURES = ("fig3_switch_bound.png", "fig4_trajectories.png", "fig5_expected_times.png",
           "fig6_switch_histogram.png", "results.json")


@dataclass(frozen=True)
class ReproduceResult:
    """The study's numbers (``results``, as written to ``results.json``) and where they went."""

    results: dict
    out: Path
    runs: int
    seed: int
    controllers: tuple

    def to_dict(self) -> dict:
        return self.results

    def __repr__(self) -> str:
        sw, ns = self.results["switching"], self.results["no_switching"]
        return (f"ReproduceResult(switching {sw['mean_time']:.2f}, no switching "
                f"{ns['mean_time']:.2f}, {self.runs} runs, seed {self.seed}, in {str(self.out)!r})")

    def report(self) -> str:
        """The table beside the paper's numbers, as ``occtoolbox reproduce`` prints it."""
        r = self.results
        sw, ns = r["switching"], r["no_switching"]
        paper_sw, paper_ns = PAPER["switching"], PAPER["no_switching"]
        solved = self.controllers
        if len(solved) == 1:
            line = f"controller {'from cache' if solved[0]['hit'] else 'solved'} ({solved[0]['cache']})"
        else:
            hits = sum(e["hit"] for e in solved)
            line = f"{len(solved)} controllers, {hits} from cache, {len(solved) - hits} solved"
        seeds, thr, ens = r["seeds"], r["threshold"], r.get("ensemble")
        extra = [
            f"over {len(seeds['seeds'])} seeds {seeds['seeds'][0]}-{seeds['seeds'][-1]}: switching "
            f"{seeds['switching']['mean']:.2f} (range {seeds['switching']['min']:.2f}-"
            f"{seeds['switching']['max']:.2f}), no switching {seeds['no_switching']['mean']:.2f} "
            f"(range {seeds['no_switching']['min']:.2f}-{seeds['no_switching']['max']:.2f})",
            f"threshold {thr['threshold']:g} (Theorem 1(b)): switching {thr['mean_time']:.2f} "
            f"[{thr['ci95'][0]:.2f}, {thr['ci95'][1]:.2f}], max switches {thr['max_switches']} <= "
            f"bound {thr['switch_bound']}",
        ]
        if ens:
            extra.append(
                f"paper-conditioned ensemble: {ens['draws']} draws x {ens['runs']} runs, ratio "
                f"switching/no switching median {ens['median_ratio']:.3f}, IQR "
                f"[{ens['iqr'][0]:.3f}, {ens['iqr'][1]:.3f}] (paper {PAPER_RATIO:.3f}; fixed "
                f"scenario {sw['mean_time'] / ns['mean_time']:.3f})")
        return "\n".join([
            f"{'':22s}{'occtoolbox':>30s}   {'paper':>26s}",
            f"{'mean time, switching':22s}{sw['mean_time']:10.2f} [{sw['ci95'][0]:7.2f}, "
            f"{sw['ci95'][1]:7.2f}]   {paper_sw['mean_time']:8.2f} [{paper_sw['ci95'][0]:7.2f}, "
            f"{paper_sw['ci95'][1]:7.2f}]",
            f"{'mean time, no switch':22s}{ns['mean_time']:10.2f} [{ns['ci95'][0]:7.2f}, "
            f"{ns['ci95'][1]:7.2f}]   {paper_ns['mean_time']:8.2f} [{paper_ns['ci95'][0]:7.2f}, "
            f"{paper_ns['ci95'][1]:7.2f}]",
            f"{'max switches':22s}{sw['max_switches']:>30d}   {PAPER['max_switches']:>26d}",
            f"{'switch bound (p=0.05)':22s}{r['switch_bound']:>30d}   {PAPER['switch_bound']:>26d}",
            f"{'uncaptured runs':22s}{sw['uncaptured']:>24d} / {ns['uncaptured']:<4d}",
            f"runs {self.runs} each, seed {self.seed}; CIs disjoint: {r['cis_disjoint']}; "
            f"Theorem 1(a) holds in every run: {r['theorem_a_holds']}",
            *extra,
            f"{line}, {r['seconds']['controller']:.1f} s; total {r['seconds']['total']:.1f} s",
            f"figures and results.json in {self.out}/",
        ])


def _shown_run(result) -> int:
    """The run Figs. 4-5 show: one with the typical look of the paper's Fig. 4, three switches (or
    the most there are), and among those the capture time nearest the median."""
    seen = np.bincount(result.switches[result.captured], minlength=4)[:4] \
        if result.captured.any() else [1]
    want = max(k for k in range(len(seen)) if seen[k] > 0)
    candidates = np.flatnonzero((result.switches == want) & result.captured)
    if not candidates.size:
        return 0
    median = np.nanmedian(result.capture_time[candidates])
    return int(candidates[np.argmin(np.abs(result.capture_time[candidates] - median))])


def _seed_spread(controllers, scenario, options, first: dict, seeds: int) -> dict:
    """The fixed scenario's means over ``seeds`` consecutive seeds (the first already run)."""
    means = {"switching": [first["switching"].mean_time()[0]],
             "no_switching": [first["no_switching"].mean_time()[0]]}
    for k in range(1, seeds):
        for key, switching in (("switching", True), ("no_switching", False)):
            result = simulate(controllers, replace(scenario, switching=switching),
                              replace(options, seed=options.seed + k, record_run=None))
            means[key].append(result.mean_time()[0])
    return {"seeds": [options.seed + k for k in range(seeds)],
            **{key: {"means": m, "mean": float(np.mean(m)), "min": float(np.min(m)),
                     "max": float(np.max(m))} for key, m in means.items()}}


def _ensemble(draws: int, runs: int | None, progress: bool) -> dict:
    """The paper-conditioned ensemble (problems/studies/paper_ensemble.toml), in this process."""
    from occtoolbox.problems import path as shipped
    from occtoolbox.solving.cache import cached_controller

    from .study import cell_problem, draw_ratios, load_study, run_cell

    start = time.perf_counter()
    spec = load_study(shipped("studies/paper_ensemble.toml")).with_sizes(runs=runs, draws=draws)
    controller, _, _ = cached_controller(cell_problem(spec, {}), progress=progress)
    rows = run_cell(spec, 0, {}, controller)
    ratio = draw_ratios(rows)
    switching = [r for r in rows if r["mode"] == "switching"]
    q25, q50, q75 = (float(q) for q in np.quantile(ratio, [0.25, 0.5, 0.75]))
    return {"draws": spec.draws, "runs": spec.runs, "seed": spec.seed, "median_ratio": q50,
            "iqr": [q25, q75], "ratios": ratio, "paper_ratio": PAPER_RATIO,
            "zero_switch_fraction": float(np.mean([r["zero_switch_fraction"] for r in switching])),
            "max_switches": int(max(r["max_switches"] for r in switching)),
            "uncaptured": int(sum(r["uncaptured"] for r in rows)),
            "seconds": round(time.perf_counter() - start, 2)}


def reproduce(out: str | Path = "occtoolbox-reproduce", scenario: str | Path | Scenario | None = None,
              runs: int | None = None, seed: int | None = None, overwrite: bool = False,
              progress: bool = False, seeds: int = 5, ensemble_draws: int = 20) -> ReproduceResult:
    """Run the section 4 study and write Figs. 3-6 and ``results.json`` into ``out``.

    Parameters
    ----------
    out : path
        Folder for the figures and ``results.json``; checked before any work.
    scenario : path or Scenario, optional
        Default: the shipped ``problems/five_vehicle_scenario.toml``.
    runs, seed : int, optional
        Override the scenario's Monte Carlo runs (per mode) and seed.
    overwrite : bool
        Replace existing files of the study in ``out`` (otherwise they raise
        :class:`~occtoolbox.errors.OutputExistsError` before anything is computed).
    seeds : int
        The fixed scenario is also run with this many consecutive seeds, and their spread reported.
    ensemble_draws : int
        Draws of the paper-conditioned ensemble (0: none). It uses the paper's problem, so it runs
        only for the shipped scenario.
    """
    from occtoolbox.problems import path as shipped

    from . import figures

    folder = check_output_folder(out, FIGURES, overwrite)  # before any work
    start = time.perf_counter()
    shipped_scenario = scenario is None
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario or shipped("five_vehicle_scenario.toml"))
    controllers, solved = load_fleet(scenario, progress=progress)
    t_solve = time.perf_counter() - start
    changes = {k: v for k, v in (("runs", runs), ("seed", seed)) if v is not None}
    options = replace(scenario.simulation, **changes)
    sims = {key: simulate(controllers, replace(scenario, switching=switching), options,
                          progress=progress)
            for key, switching in (("switching", True), ("no_switching", False))}
    # Figs. 4-5 show one realisation with switches: rerun the same seed recording that run
    pick = _shown_run(sims["switching"])
    shown = simulate(controllers, scenario, replace(options, record_run=pick))
    shown.record["captured"] = bool(shown.captured[pick])
    # the switch bound of Theorem 1(a) over the whole fleet: the smallest and largest U of any
    summaries = [c.summary(p=0.05) for c in {id(c): c for c in controllers}.values()]
    U_min = min(s["U_min"] for s in summaries)
    U_max = max(s["U_max"] for s in summaries)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"cannot create the folder {folder}: {exc.strerror}") from None
    figures.fig3_switch_bound(U_min, U_max, folder / FIGURES[0])
    figures.fig4_trajectories(shown.record, folder / FIGURES[1])
    figures.fig5_expected_times(shown.record, folder / FIGURES[2])
    figures.fig6_histogram(sims["switching"], folder / FIGURES[3])
    spread = _seed_spread(controllers, scenario, options, sims, seeds)
    thresholded = simulate(controllers, replace(scenario, threshold=THRESHOLD),
                           replace(options, record_run=None))
    bounds = [switch_bound(u, THRESHOLD, scenario.p) if u > 0 else 0
              for u in np.asarray(thresholded.log.U_initial)]
    threshold = {"threshold": THRESHOLD, **thresholded.summary(), "switch_bound": max(bounds),
                 "bound_holds": bool(np.all(thresholded.switches <= np.asarray(bounds)))}
    ensemble = _ensemble(ensemble_draws, None, progress) if ensemble_draws and shipped_scenario \
        else None
    results = {
        "switching": sims["switching"].summary(),
        "no_switching": sims["no_switching"].summary(),
        "switch_bound": conservative_switch_bound(U_min, U_max, 0.05),
        "U_min": U_min, "U_max": U_max,
        "cis_disjoint": sims["switching"].mean_time()[1][1] < sims["no_switching"].mean_time()[1][0],
        "theorem_a_holds": bool(sims["switching"].log.theorem_a_holds(options.runs).all()),
        "paper": PAPER,
        "shown_run": pick,
        "seeds": spread,
        "threshold": threshold,
        "ensemble": ensemble,
        "cache": {"hit": all(e["hit"] for e in solved), "file": solved[0]["cache"],
                  "problems": solved},
        "seconds": {"controller": round(t_solve, 2), "total": round(time.perf_counter() - start, 2)},
        "figures": [str(folder / f) for f in FIGURES[:4]],
        "occtoolbox_version": __version__,
    }
    write_atomic(folder / FIGURES[4], dumps(results, indent=2).encode(), overwrite=True)
    return ReproduceResult(results, folder, options.runs, options.seed, tuple(solved))
