"""Property-based fuzzing: generated expressions, states, problem, scenario, fleet and study files,
controller metadata, and the options of check, converge, export and study either work or raise an
occtoolbox.errors type (or, on the command line, exit 2 with one line), never anything else.

The default suite runs 700 examples in all; ``-m slow`` runs the same properties with 13,500.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from occtoolbox import OcctError, SegmentController, load_problem, problem_from_dict, solve_segment
from occtoolbox.definition.expressions import FUNCTIONS, parse
from occtoolbox.definition.grid import Axis, Grid
from occtoolbox.intercept import load_scenario
from occtoolbox.solving.segment import _digest

from reference_problems import TINY_STUDY

PROBLEM = """
name = "b"
[parameters]
mu = 0.5
sigma = "1.0 + 0*pi"
[[axis]]
name = "x"
lo = 0.0
hi = 2.0
n = 11
[[axis]]
name = "th"
lo = -180
hi = 180
step = 90
periodic = true
units = "deg"
[[control]]
name = "u"
lo = -0.5
hi = 0.5
n = 3
[drift]
x = "mu + u"
th = "0"
[diffusion]
x = "sigma"
th = "0.1"
[target]
x = [1.8, 2.0]
[[avoid]]
x = { le = 0.1 }
[costs]
running = 1
penalty = 10
[solver]
tol = 1e-6
"""

SCENARIO = """
problem = "p.toml"
[pursuer]
x = 0.0
y = 0.0
heading_deg = 0.0
[[vehicle]]
x = 50.0
y = 0.0
heading_deg = 90.0
[switching]
p = 0.05
[simulation]
dt = 1.0
runs = 10
seed = 1
"""

TOKENS = ["x", "y", "u", "pi", "1", "2.5", "1e308", "0", "-", "+", "*", "/", "**", "(", ")", ",", " ",
          *FUNCTIONS, "__import__", ".", "[", "]", "lambda", ":", "'", "=", "<", "if", "nan", "1e999"]
expressions = st.one_of(st.lists(st.sampled_from(TOKENS), max_size=25).map("".join),
                        st.text(max_size=40))
scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 300), st.sampled_from([10**12, -10**12]),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12), expressions)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), inner,
                                                                       max_size=4)), max_leaves=8)


def _paths(obj, prefix=()):
    """Every key path of a nested dict/list document."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw, document: dict):
    """The document with 1-3 random edits: a value replaced, a key deleted or a key added."""
    doc = copy.deepcopy(document)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        node = doc
        for k in path[:-1]:
            node = node[k]
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "replace":
            node[path[-1]] = draw(values)
        elif action == "delete":
            del node[path[-1]]
        elif isinstance(node, dict):
            node[draw(st.text(max_size=8))] = draw(values)
        else:
            node.append(draw(values))
    return doc


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return '""'


def to_toml(doc: dict) -> str:
    """A TOML text for a mutated document (None becomes the empty string; tables become inline)."""
    return "\n".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in doc.items()
                     if v is not None) + "\n"


# ---------------------------------------------------------------- properties
def expression_property(source):
    try:
        expr = parse(source, ["x", "y", "u"])
    except OcctError:
        return
    env = {"x": np.linspace(-1, 1, 4), "y": 0.5, "u": np.array([0.1])}
    expr.evaluate(env)  # must not raise: non-finite results are reported by the callers


GRID = Grid((Axis.from_units("r", 5, 204, n=10), Axis.from_units("phi", -180, 180, step=45,
                                                                  periodic=True, units="deg")))


def state_property(text):
    try:
        x = GRID.parse_state(text)
    except OcctError:
        return
    assert np.all(np.isfinite(x))
    GRID.nearest_index(x)
    GRID.interpolate(np.zeros(GRID.size), x)


BASE = tomllib.loads(PROBLEM)


def problem_property(doc):
    try:
        problem = problem_from_dict(doc, "fuzz.toml")
    except OcctError:
        return
    assert problem.grid.size >= 1


def _load_or_refuse(load, doc, name: str, beside: str | None = None) -> None:
    """Write ``doc`` as TOML (with the base problem file beside it, if asked) and load it: a
    refusal must be an OcctError, anything else fails the property."""
    with tempfile.TemporaryDirectory() as folder:
        if beside is not None:
            (Path(folder) / "p.toml").write_text(beside)
        f = Path(folder) / name
        f.write_text(to_toml(doc))
        try:
            load(f)
        except OcctError:
            pass


def problem_text_property(doc):
    _load_or_refuse(load_problem, doc, "p.toml")


SCENARIO_BASE = tomllib.loads(SCENARIO)


def scenario_property(doc):
    _load_or_refuse(load_scenario, doc, "s.toml", beside=PROBLEM)


_SAVED: dict = {}


def _saved_controller() -> bytes:
    if "bytes" not in _SAVED:
        controller, hjb, bk = solve_segment(problem_from_dict(BASE, "fuzz.toml"))
        assert hjb.success and bk.success
        with tempfile.TemporaryDirectory() as folder:
            f = controller.save(Path(folder) / "c.npz")
            _SAVED["bytes"] = f.read_bytes()
            with np.load(f) as data:
                _SAVED["arrays"] = {k: data[k].copy() for k in data.files}
    return _SAVED["bytes"]


def metadata_property(meta, redigest):
    _saved_controller()
    arrays = dict(_SAVED["arrays"])
    if redigest:
        try:
            meta["digest"] = _digest(meta, arrays)
        except (ValueError, TypeError, AttributeError, RecursionError):
            pass
    try:
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    except (ValueError, TypeError):
        return
    with tempfile.TemporaryDirectory() as folder:
        f = Path(folder) / "c.npz"
        np.savez_compressed(f, **arrays)
        try:
            SegmentController.load(f)
        except OcctError:
            pass


def _meta_documents():
    _saved_controller()
    return json.loads(_SAVED["arrays"]["meta"].tobytes())


# ---------------------------------------------------------------- fleets, studies and options
#: The scenario with a second vehicle, and problems of their own: q1.toml shared, q2.toml the first's.
FLEET = SCENARIO.replace('problem = "p.toml"', 'problem = "q1.toml"').replace(
    "heading_deg = 90.0\n", 'heading_deg = 90.0\nproblem = "q2.toml"\n'
    "[[vehicle]]\nx = -80.0\ny = 30.0\nheading_deg = 0.0\n")
FLEET_BASE = tomllib.loads(FLEET)
STUDY = TINY_STUDY.replace('base = "scenario.toml"', 'base = "s.toml"')
STUDY_BASE = tomllib.loads(STUDY)


def _intercept_files(folder: Path) -> None:
    from reference_problems import coarse_intercept_text

    text = coarse_intercept_text()
    (folder / "q1.toml").write_text(text)
    (folder / "q2.toml").write_text(text.replace("v_G = 0.5", "v_G = 0.6"))
    (folder / "s.toml").write_text(FLEET.replace('problem = "q2.toml"\n', ""))


def fleet_property(doc):
    """A scenario whose vehicles name their own problems: read, and its fleet checked."""
    from occtoolbox.intercept import check_fleet

    with tempfile.TemporaryDirectory() as folder:
        _intercept_files(Path(folder))
        f = Path(folder) / "fleet.toml"
        f.write_text(to_toml(doc))
        try:
            scenario = load_scenario(f)
            check_fleet([load_problem(p) for p in scenario.problems])
        except OcctError:
            pass


def study_property(doc):
    """A study file: read, and everything run_study checks before a cluster starts."""
    pytest.importorskip("pyarrow")
    from occtoolbox.intercept.study import load_study, prepare_study

    with tempfile.TemporaryDirectory() as folder:
        _intercept_files(Path(folder))
        f = Path(folder) / "study.toml"
        f.write_text(to_toml(doc))
        try:
            prepare_study(load_study(f), Path(folder) / "out")
        except OcctError:
            pass


NUMBERS = ["-1", "0", "1", "2", "3", "0.5", "1e-300", "1e300", "nan", "inf", "-inf", "abc", "",
           "10000000000000", "1e3", "0x10", "20"]
STATES = ["x=1,th=0", "x=0.5,th=90", "x=1.9,th=-90", "x=0,th=180", "x=-50,th=0", "x=1000,th=0",
          "x=nan,th=0", "x=1", "th=1", "x=1,x=2", "y=1", "x=", "x=1,th=1e400", "garbage", ""]
#: Options every generated command line starts with, so that most examples get past argparse and
#: into the command; the generated ones follow and override them (argparse keeps the last).
BASELINE = {"check": ["--sample", "2", "--runs", "20", "--dt", "0.05"],
            "converge": ["--levels", "2", "--coarsest", "1"],
            "export": ["--out", "{tmp}/out.nc"], "study": ["--draws", "1", "--runs", "2",
                                                          "--out", "{tmp}/o"]}
def _values(*plausible: str) -> list[str]:
    """An option's values: its plausible ones, twice as likely as each hostile one."""
    return [*plausible, *plausible, *NUMBERS]


OPTIONS = {
    "check": {"--state": STATES, "--sample": _values("1", "2", "3"),
              "--runs": _values("2", "10", "50"), "--dt": _values("0.01", "0.05", "0.1"),
              "--max-time": _values("1", "5", "20"), "--seed": _values("0", "1", "7"),
              "--lookup": ["nearest", "linear", "cubic"], "--edges": ["free", "reflect", "wrap"],
              "--avoid": ["pass", "stop", "x"]},
    "converge": {"--state": STATES, "--levels": _values("2", "3"),
                 "--coarsest": _values("1", "2"), "--method": ["mca-pi", "mca-vi", "nope", ""]},
    "export": {"--format": ["netcdf", "zarr", "c", "pdf"], "--lookup": ["nearest", "linear", "x"],
               "--out": ["{tmp}/out.nc", "{tmp}/store", "{tmp}", "{tmp}/missing/x.nc", "", "{tmp}/c"]},
    "study": {"--draws": _values("1", "2"), "--runs": _values("2", "5"),
              "--workers": _values("1", "2"),
              "--scheduler": ["garbage", "tcp://host:notaport", "http://x:1", "tcp://:", "inproc://",
                              "tls://[::1", "", "tcp://127.0.0.1:8786"],
              "--connect-timeout": _values("1", "0.5"),
              "--out": ["{tmp}/o", "{tmp}/c.npz", "", "{tmp}"]},
}
FLAGS = {"check": ["--json", "--quiet"], "converge": ["--json", "--quiet"],
         "export": ["--json", "--force"], "study": ["--resume", "--force", "--json"]}


@st.composite
def command_lines(draw):
    command = draw(st.sampled_from(sorted(OPTIONS)))
    options = draw(st.lists(st.sampled_from(sorted(OPTIONS[command])), max_size=4, unique=True))
    argv = [command, *BASELINE[command]]
    for option in options:
        argv += [option, draw(st.sampled_from(OPTIONS[command][option]))]
    argv += draw(st.lists(st.sampled_from(FLAGS[command]), max_size=2, unique=True))
    return argv


def _fuzz_files() -> dict:
    """A tiny problem, its controller and a study beside them, made once."""
    if "files" not in _SAVED:
        folder = Path(tempfile.mkdtemp(prefix="occtoolbox-fuzz-"))
        (folder / "p.toml").write_text(PROBLEM)
        (folder / "c.npz").write_bytes(_saved_controller())
        _intercept_files(folder)
        (folder / "study.toml").write_text(STUDY)
        _SAVED["files"] = folder
    return _SAVED["files"]


def option_property(argv):
    """The command line with generated options: exit 0 or 2, one line on stderr for 2, and never an
    exception. A study stops before its cluster would start; its checks are the driver's."""
    import io

    from occtoolbox import cli
    from occtoolbox.intercept import study

    folder = _fuzz_files()
    with tempfile.TemporaryDirectory() as tmp:
        argv = [a.format(tmp=tmp) for a in argv]
        target = {"check": "c.npz", "converge": "p.toml", "export": "c.npz", "study": "study.toml"}
        argv.insert(1, str(folder / target[argv[0]]))
        if argv[0] == "converge" and "--state" not in argv:
            argv += ["--state", "x=1,th=0"]
        err = io.StringIO()
        # in the temporary folder: an empty --out means the default folder, in the working one
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
                contextlib.chdir(tmp), _no_cluster(study, cli):
            try:
                code = cli.main(argv)
            except SystemExit as exit_:  # argparse refuses a value: usage and one error line
                code = exit_.code
            except _ClusterReachedError:
                return
        assert code in (0, 2), (argv, code, err.getvalue()[-300:])
        if code == 2 and not err.getvalue().startswith("usage"):
            lines = [line for line in err.getvalue().splitlines() if line.strip()]
            assert len(lines) == 1, (argv, err.getvalue()[-500:])


class _ClusterReachedError(Exception):
    """Raised where a study would start its cluster: what comes before is the property's."""


@contextlib.contextmanager
def _no_cluster(study, cli):
    real_prepare, real_client = study.prepare_study, cli._scheduler_client

    def prepare_then_stop(*args, **kwargs):
        real_prepare(*args, **kwargs)
        raise _ClusterReachedError

    def address_then_stop(address, timeout, security=None):
        cli.check_scheduler_address(address)
        raise _ClusterReachedError

    study.prepare_study, cli._scheduler_client = prepare_then_stop, address_then_stop
    try:
        yield
    finally:
        study.prepare_study, cli._scheduler_client = real_prepare, real_client


# ---------------------------------------------------------------- the same properties, two sizes
FAST = dict(deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


def _cases(examples: dict):
    """(name, test) pairs for a dict of example counts per property."""
    meta_base = None

    def meta_strategy():
        nonlocal meta_base
        meta_base = meta_base or _meta_documents()
        return st.tuples(mutated(meta_base), st.booleans())

    return {
        "expressions": (given(expressions), expression_property, examples["expressions"]),
        "states": (given(st.one_of(expressions, st.text(max_size=30),
                                   st.builds(lambda a, b: f"r={a},phi={b}", scalars, scalars))),
                   state_property, examples["states"]),
        "problem dicts": (given(mutated(BASE)), problem_property, examples["problems"]),
        "problem files": (given(mutated(BASE)), problem_text_property, examples["files"]),
        "scenario files": (given(mutated(SCENARIO_BASE)), scenario_property, examples["files"]),
        "controller metadata": (None, metadata_property, examples["metadata"], meta_strategy),
        "fleet files": (given(mutated(FLEET_BASE)), fleet_property, examples["fleets"]),
        "study files": (given(mutated(STUDY_BASE)), study_property, examples["studies"]),
        "command options": (given(command_lines()), option_property, examples["options"]),
    }


DEFAULT = {"expressions": 150, "states": 120, "problems": 100, "files": 50, "metadata": 50,
           "fleets": 40, "studies": 60, "options": 80}
SLOW = {"expressions": 3000, "states": 2500, "problems": 2000, "files": 1000, "metadata": 1000,
        "fleets": 700, "studies": 1300, "options": 1000}
assert sum(DEFAULT.values()) + DEFAULT["files"] == 700
assert sum(SLOW.values()) + SLOW["files"] == 13_500


def _run(name: str, examples: dict) -> None:
    case = _cases(examples)[name]
    if name == "controller metadata":
        _, prop, n, strategy = case

        @settings(max_examples=n, **FAST)
        @given(strategy())
        def test(pair):
            prop(*pair)
    else:
        decorator, prop, n = case

        @settings(max_examples=n, **FAST)
        @decorator
        def test(value):
            prop(value)
    test()


NAMES = ["expressions", "states", "problem dicts", "problem files", "scenario files",
         "controller metadata", "fleet files", "study files", "command options"]


@pytest.mark.parametrize("name", NAMES)
def test_fuzz(name):
    _run(name, DEFAULT)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_fuzz_slow(name):
    _run(name, SLOW)
