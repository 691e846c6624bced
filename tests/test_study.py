"""Studies on Dask (issue 11): the same table for any number of workers, an external scheduler, a
resumed run after kill -9 of the whole process group, and a worker killed mid-task; every case with
a real LocalCluster of processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed", reason="the study extra is not installed")
pytest.importorskip("pyarrow", reason="the study extra is not installed")

from occtoolbox import ProblemFileError
from occtoolbox.errors import ArgumentError, OutputExistsError
from occtoolbox.intercept import study as study_module
from occtoolbox.intercept.study import load_study, run_study

from reference_problems import TINY_STUDY, coarse_intercept_text

STUDY = TINY_STUDY


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("study")
    # the workers (other processes, started with this environment) keep their controllers here
    saved = os.environ.get("OCCTOOLBOX_CACHE")
    os.environ["OCCTOOLBOX_CACHE"] = str(folder / "cache")
    (folder / "coarse.toml").write_text(coarse_intercept_text())
    from occtoolbox.problems import path

    scenario = path("five_vehicle_scenario.toml").read_text()
    (folder / "scenario.toml").write_text(
        scenario.replace('problem = "multi_vehicle_intercept.toml"', 'problem = "coarse.toml"'))
    (folder / "study.toml").write_text(STUDY)
    yield folder
    if saved is None:
        os.environ.pop("OCCTOOLBOX_CACHE", None)
    else:
        os.environ["OCCTOOLBOX_CACHE"] = saved


def rows(result) -> list[dict]:
    return result.table().to_pylist()


@pytest.fixture(scope="module")
def reference(study_dir):
    """The uninterrupted run on two workers."""
    return run_study(load_study(study_dir / "study.toml"), out=study_dir / "reference", workers=2)


def test_reference_run_is_complete_and_tidy(reference):
    s = reference.summary
    assert s["complete"] and s["cells"] == 4 and s["rows"] == 4 * 3 * 2
    table = rows(reference)
    assert {r["mode"] for r in table} == {"switching", "no_switching"}
    # common random numbers: both modes of a draw share the scenario seed
    by_draw = {}
    for r in table:
        by_draw.setdefault((r["cell"], r["draw"]), set()).add(r["seed"])
    assert all(len(seeds) == 1 for seeds in by_draw.values())
    # every draw meets the conditions: the first active vehicle is beyond R_max
    assert all(r["first_active_r"] > 204 for r in table)
    # two distinct segments (v_G 0.4 and 0.5), each solved once
    assert len(list((reference.out / "controllers").glob("*.npz"))) == 2
    for name in study_module.FIGURES:
        assert (reference.out / name).stat().st_size > 5_000


def test_one_worker_and_an_external_scheduler_give_the_same_table(study_dir, reference):
    from distributed import Client, LocalCluster

    spec = load_study(study_dir / "study.toml")
    one = run_study(spec, out=study_dir / "one", workers=1)
    assert rows(one) == rows(reference)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        external = run_study(spec, client=client, out=study_dir / "external")
    assert rows(external) == rows(reference)


def test_resume_after_kill_9_of_the_process_group(study_dir, reference):
    out = study_dir / "killed"
    command = [sys.executable, "-m", "occtoolbox", "study", str(study_dir / "study.toml"),
               "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=study_dir)  # not the checkout's occtoolbox/
    deadline = time.time() + 240
    cells = out / "cells"
    while time.time() < deadline and not (cells.is_dir() and list(cells.glob("cell-*.parquet"))):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in cells.glob("cell-*.parquet")}
    assert 1 <= len(done) < 4, done
    assert not (out / "results.parquet").exists()
    with pytest.raises(OutputExistsError, match="--resume"):
        run_study(load_study(study_dir / "study.toml"), out=out, workers=1)
    resumed = run_study(load_study(study_dir / "study.toml"), out=out, workers=1, resume=True)
    assert rows(resumed) == rows(reference)
    for name, mtime in done.items():  # the cells written before the kill were not computed again
        assert (cells / name).stat().st_mtime_ns == mtime


def test_a_worker_killed_mid_task_is_retried(study_dir, reference, monkeypatch):
    marker = study_dir / "fault-happened"
    monkeypatch.setenv(study_module.FAULT_ONCE_ENV, str(marker))  # inherited by the workers
    result = run_study(load_study(study_dir / "study.toml"), out=study_dir / "fault", workers=2)
    assert marker.is_file()  # one task did kill its worker process
    assert rows(result) == rows(reference)


def test_a_folder_that_is_not_a_study_is_never_cleared(study_dir, tmp_path):
    from occtoolbox.errors import OutputPathError

    mine = tmp_path / "mine"
    (mine / "cells").mkdir(parents=True)
    (mine / "cells" / "notes.txt").write_text("a user's file")
    spec = load_study(study_dir / "study.toml")
    for kwargs in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(OutputExistsError, match="holds no study"):
            run_study(spec, out=mine, workers=1, **kwargs)
    assert (mine / "cells" / "notes.txt").read_text() == "a user's file"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputPathError, match="is a file"):
        run_study(spec, out=tmp_path / "file", workers=1)


def test_rows_are_the_simulators_own_numbers(study_dir, reference):
    """An independent recomputation of two rows: the draw's scenario simulated directly, outside
    Dask, gives the study's mean time, CI and switch counts."""
    from dataclasses import replace

    from occtoolbox.intercept.simulate import simulate
    from occtoolbox.solving.cache import cached_controller

    spec = load_study(study_dir / "study.toml")
    cell = spec.cells()[3]
    controller = cached_controller(study_module.cell_problem(spec, cell))[0]
    scenario, _ = study_module._draw_scenario(spec, cell, 2, controller)
    table = {(r["cell"], r["draw"], r["mode"]): r for r in rows(reference)}
    for mode, switching in (("switching", True), ("no_switching", False)):
        result = simulate(controller, replace(scenario, switching=switching))
        row = table[(3, 2, mode)]
        mean, (lo, hi) = result.mean_time()
        assert (row["mean_time"], row["ci_lo"], row["ci_hi"]) == (mean, lo, hi)
        assert row["switch_counts"] == np.bincount(result.switches).tolist()
        assert row["p"] == cell["p"] == scenario.p


def test_impossible_conditions_and_an_unreachable_scheduler_give_one_line(study_dir, tmp_path,
                                                                          capsys, monkeypatch):
    from occtoolbox import cli

    for name in ("coarse.toml", "scenario.toml"):
        (tmp_path / name).write_text((study_dir / name).read_text())
    # every vehicle beyond R_max, but exactly one must be inside
    (tmp_path / "study.toml").write_text(STUDY.replace("r = { uniform = [30.0, 204.0] }",
                                                       "r = { uniform = [300.0, 400.0] }"))
    assert cli.main(["study", str(tmp_path / "study.toml"), "--out", str(tmp_path / "o"),
                     "--workers", "1", "--quiet", "--draws", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "met the conditions" in err[0] and "widen" in err[0], err
    # the corrected study then starts in the folder of the failed start: no cell was done there,
    # so it is neither "another study's results" nor in need of --force
    (tmp_path / "study.toml").write_text(STUDY)
    assert cli.main(["study", str(tmp_path / "study.toml"), "--out", str(tmp_path / "o"),
                     "--workers", "1", "--quiet", "--draws", "1", "--runs", "20"]) == 0
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(cli, "SCHEDULER_TIMEOUT", 2)
    assert cli.main(["study", str(study_dir / "study.toml"), "--out", str(tmp_path / "o2"),
                     "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot reach the Dask scheduler" in err[-1], err


def test_sizes_from_the_command_line_override_the_file(study_dir):
    spec = load_study(study_dir / "study.toml").with_sizes(runs=20, draws=1)
    assert (spec.runs, spec.draws) == (20, 1)
    assert spec.digest() != load_study(study_dir / "study.toml").digest()


@pytest.mark.parametrize("edit, key", [
    ('"parameters.v_G" = [0.4, 0.5]', "axes.parameters.nope"),
    ("p = [0.05, 0.2]", "axes.speed"),
    ("p = [0.05, 0.2]", "axes.p"),
    ('conditions = ["one_inside_rmax", "first_outside_rmax"]', "scenario.conditions"),
    ('base = "scenario.toml"', "base"),
    ("p = [0.05, 0.2]", "axes.dt"),
])
def test_bad_study_files_name_the_key(study_dir, tmp_path, edit, key):
    replacement = {
        "axes.parameters.nope": '"parameters.nope" = [1.0]',
        "axes.speed": "speed = [1.0]",
        "axes.p": "p = [1.5]",
        "scenario.conditions": 'conditions = ["everyone_inside"]',
        "base": 'base = "missing.toml"',
        "axes.dt": "p = [0.05, 0.2]\ndt = [1.0, 1e9]",  # beyond any max_time: no step at all
    }[key]
    for name in ("coarse.toml", "scenario.toml"):
        (tmp_path / name).write_text((study_dir / name).read_text())
    (tmp_path / "study.toml").write_text(STUDY.replace(edit, replacement))
    with pytest.raises(ProblemFileError, match=key.replace(".", r"\.")):
        load_study(tmp_path / "study.toml")


def test_sizes_that_would_give_no_rows_are_refused(study_dir):
    """--draws 0 (or a library call with draws=0) would be a "complete" study of no rows."""
    spec = load_study(study_dir / "study.toml")
    for sizes in ({"draws": 0}, {"runs": 1}, {"draws": "ten"}):
        with pytest.raises(ArgumentError):
            spec.with_sizes(**sizes)


def test_shipped_studies_parse():
    from occtoolbox.problems import path

    sweep = load_study(path("studies/p_sweep.toml"))
    assert len(sweep.cells()) == 8 and sweep.distribution.conditions
    ensemble = load_study(path("studies/paper_ensemble.toml"))
    assert ensemble.cells() == [{}] and ensemble.draws >= 20
    assert Path(ensemble.base.problem).name == "multi_vehicle_intercept.toml"


def test_cells_split_into_pieces_give_the_same_table(study_dir, reference, monkeypatch):
    """A cell with more draws than a task takes is split (the 1000-draw ensemble is one cell); the
    split is invisible in the results."""
    monkeypatch.setattr(study_module, "DRAWS_PER_TASK", 2)
    spec = load_study(study_dir / "study.toml")
    assert study_module.pieces(spec)[:2] == [(0, 0, 2), (0, 2, 3)]
    split = run_study(spec, out=study_dir / "split", workers=2)
    assert len(list((split.out / "cells").glob("*.parquet"))) == 8 and split.summary["complete"]
    assert rows(split) == rows(reference)


def test_a_resume_sets_aside_every_file_that_is_not_its_own(study_dir, reference):
    """Cells are recognised by the digest and piece written in them, not by their names: a
    truncated cell, another piece under a cell's name, a stray copy, a damaged study.json and a
    damaged controller are each reported, moved to set-aside/ and recomputed, and the resumed
    table equals the uninterrupted one."""
    import shutil

    out = study_dir / "tampered"
    shutil.copytree(reference.out, out)
    cells, controllers = out / "cells", out / "controllers"
    truncated = cells / "cell-00000-0000000.parquet"
    truncated.write_bytes(truncated.read_bytes()[:100])
    shutil.copy(cells / "cell-00002-0000000.parquet", cells / "cell-00001-0000000.parquet")
    shutil.copy(cells / "cell-00002-0000000.parquet", cells / "cell-00002-0000000 (copy).parquet")
    (cells / "cell-00003-0000000.parquet").unlink()  # so that its controller is needed again
    damaged = next(iter(sorted(controllers.glob("*.npz"))))
    damaged.write_bytes(damaged.read_bytes()[:1000])
    (out / "study.json").write_text("{not json")
    resumed = run_study(load_study(study_dir / "study.toml"), out=out, workers=1, resume=True)
    assert rows(resumed) == rows(reference)
    notes = resumed.summary["resume_notes"]
    assert len(notes) == 5, notes
    for name, why in (("cell-00000-0000000.parquet", "cannot be read as parquet"),
                      ("cell-00001-0000000.parquet", "another piece"),
                      ("cell-00002-0000000 (copy).parquet", "no piece of this study"),
                      (damaged.name, "not an occtoolbox controller"),
                      ("study.json", "damaged")):
        assert any(name in note and why in note for note in notes), (name, notes)
    aside = sorted(p.name for p in (out / "set-aside").rglob("*") if p.is_file())
    assert aside == sorted(["cell-00000-0000000.parquet", "cell-00001-0000000.parquet",
                            "cell-00002-0000000 (copy).parquet", damaged.name])
    assert resumed.summary["complete"]


def test_scheduler_addresses_that_cannot_work_give_one_line(study_dir, tmp_path, capsys):
    """A malformed address is refused before any connection; a port that accepts and never answers
    is given up after --connect-timeout, not after minutes."""
    import socket

    from occtoolbox import cli

    for address, words in (("garbage", "not a Dask scheduler address"),
                           ("tcp://host:notaport", "not a Dask scheduler address"),
                           ("http://127.0.0.1:8787", "unknown address scheme")):
        assert cli.main(["study", str(study_dir / "study.toml"), "--out", str(tmp_path / "o"),
                         "--scheduler", address, "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--scheduler" in err[0] and words in err[0], err
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)  # the kernel accepts the connection; nobody ever answers
        port = silent.getsockname()[1]
        start = time.perf_counter()
        assert cli.main(["study", str(study_dir / "study.toml"), "--out", str(tmp_path / "o"),
                         "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1",
                         "--quiet"]) == 2
        waited = time.perf_counter() - start
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "within 1 s" in err[0] and "--connect-timeout" in err[0], err
    assert waited < 20, waited
    assert not (tmp_path / "o").exists()


def test_more_workers_than_cores_are_capped_with_a_word():
    cores = os.cpu_count() or 1
    with pytest.warns(UserWarning, match=f"more than this machine's {cores} cores"):
        assert study_module._local_workers(cores + 1000) == cores
    assert study_module._local_workers(None) == cores


@pytest.mark.parametrize("name", ["a/../../escaped", "x" * 300, ".hidden", ""])
def test_a_study_name_must_name_one_folder(study_dir, tmp_path, name):
    for file in ("coarse.toml", "scenario.toml"):
        (tmp_path / file).write_text((study_dir / file).read_text())
    (tmp_path / "study.toml").write_text(STUDY.replace('name = "tiny"', f'name = "{name}"'))
    with pytest.raises(ProblemFileError, match=r"key 'name'.*cannot name a folder"):
        load_study(tmp_path / "study.toml")


def test_checks_run_in_the_driver_and_errors_in_tasks_keep_their_type(study_dir, tmp_path):
    """A Monte Carlo too large is refused before the folder is made; an occtoolbox error raised
    inside a task (ResourceError is a MemoryError, which Dask cannot rebuild) reaches the driver as
    the same type and message, with no worker log of it."""
    from distributed import Client, LocalCluster

    from occtoolbox.errors import OutputPathError, ResourceError
    from occtoolbox.intercept.simulate import check_size

    spec = load_study(study_dir / "study.toml").with_sizes(runs=10**7)
    with pytest.raises(ResourceError, match="vehicle-steps"):
        run_study(spec, out=tmp_path / "big", workers=1)
    assert not (tmp_path / "big").exists()
    (tmp_path / "file").write_text("a user's file")
    with pytest.raises(OutputPathError, match="cannot write the study folder"):
        run_study(load_study(study_dir / "study.toml"), out=tmp_path / "file" / "sub", workers=1)
    assert (tmp_path / "file").read_text() == "a user's file"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        value = client.submit(study_module._guarded, check_size, 10**8, 5, 10**6).result()
    with pytest.raises(ResourceError, match="vehicle-steps") as caught:
        study_module._unguarded(value)
    assert type(caught.value) is ResourceError
    problem = study_module._guarded(load_study, tmp_path / "missing.toml")
    with pytest.raises(ProblemFileError, match=r"missing\.toml"):
        study_module._unguarded(problem)


def test_a_swept_parameter_is_blamed_for_its_own_values_and_may_be_unquoted(study_dir, tmp_path):
    for file in ("coarse.toml", "scenario.toml"):
        (tmp_path / file).write_text((study_dir / file).read_text())
    quoted = '"parameters.v_G" = [0.4, 0.5]'
    (tmp_path / "plain.toml").write_text(STUDY.replace(quoted, "parameters.v_G = [0.4, 0.5]"))
    plain = load_study(tmp_path / "plain.toml")
    assert plain.cells() == load_study(study_dir / "study.toml").cells()
    (tmp_path / "bad.toml").write_text(STUDY.replace(quoted, '"parameters.v_G" = [0.4, "fast"]'))
    with pytest.raises(ProblemFileError, match=r"bad\.toml, key 'axes\.parameters\.v_G'.*'fast'"):
        run_study(load_study(tmp_path / "bad.toml"), out=tmp_path / "o", workers=1)
    assert not (tmp_path / "o").exists()  # refused before the folder was made


def _tls_files(folder: Path, name: str) -> dict:
    """A CA made here, and one certificate and key it signed for 127.0.0.1 (scheduler, workers
    and client alike), as PEM files."""
    import datetime
    import ipaddress

    x509 = pytest.importorskip("cryptography.x509", reason="the TLS test needs cryptography")
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    def pem_key(key):
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    now = datetime.datetime.now(datetime.UTC)
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"occtoolbox test CA {name}")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
            .issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([
                x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")]),
                critical=False)
            .sign(ca_key, hashes.SHA256()))
    files = {"ca": folder / f"{name}-ca.pem", "cert": folder / f"{name}-cert.pem",
             "key": folder / f"{name}-key.pem"}
    files["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    files["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    files["key"].write_bytes(pem_key(key))
    return files


def test_a_tls_scheduler_with_mutual_certificates_gives_the_same_table(study_dir, reference,
                                                                        tmp_path, capsys):
    """--scheduler tls://... with --tls-ca-file, --tls-cert and --tls-key, on loopback with a CA
    made in the test; without the files, or with another CA's, one line and no run."""
    from distributed import LocalCluster
    from distributed.security import Security

    from occtoolbox import cli

    good, other = _tls_files(tmp_path, "good"), _tls_files(tmp_path, "other")
    security = Security(tls_ca_file=str(good["ca"]), tls_scheduler_cert=str(good["cert"]),
                        tls_scheduler_key=str(good["key"]), tls_worker_cert=str(good["cert"]),
                        tls_worker_key=str(good["key"]), tls_client_cert=str(good["cert"]),
                        tls_client_key=str(good["key"]), require_encryption=True)
    study = str(study_dir / "study.toml")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, protocol="tls://",
                      host="127.0.0.1", security=security, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://")
        tls = ["--tls-ca-file", str(good["ca"]), "--tls-cert", str(good["cert"]),
               "--tls-key", str(good["key"])]
        assert cli.main(["study", study, "--out", str(tmp_path / "o"), "--scheduler", address,
                         "--quiet", *tls]) == 0
        assert rows(load_result(tmp_path / "o")) == rows(reference)
        capsys.readouterr()
        assert cli.main(["study", study, "--out", str(tmp_path / "o2"), "--scheduler", address,
                         "--quiet"]) == 2
        assert "needs --tls-ca-file" in capsys.readouterr().err
        wrong = ["--tls-ca-file", str(other["ca"]), "--tls-cert", str(other["cert"]),
                 "--tls-key", str(other["key"])]
        assert cli.main(["study", study, "--out", str(tmp_path / "o3"), "--scheduler", address,
                         "--connect-timeout", "3", "--quiet", *wrong]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "cannot reach the Dask scheduler" in err[0], err
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


def load_result(out: Path):
    return study_module.StudyResult(out, {})


def test_figures_of_a_study_where_nothing_was_captured_say_so_without_a_warning(tmp_path):
    """Every run timed out (a dt far too large, say): the figures are still drawn, each with a word
    where its data would be, and matplotlib's empty-legend warning does not reach the user."""
    import warnings
    from types import SimpleNamespace

    from occtoolbox.intercept.study_figures import FIGURES, draw_all

    cells = [{"p": 0.05}, {"p": 0.2}]
    spec = SimpleNamespace(cells=lambda: cells, name="none", draws=1, runs=2,
                           base=SimpleNamespace(p=0.05))
    rows = [{"cell": c, "draw": 0, "mode": mode, "mean_time": None, "switch_counts": []}
            for c in range(2) for mode in ("switching", "no_switching")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paths = draw_all(spec, rows, tmp_path)
    assert [p.name for p in paths] == list(FIGURES) and all(p.stat().st_size > 0 for p in paths)


def test_a_swept_value_that_makes_the_segment_unusable_is_blamed_on_its_axis(study_dir):
    """A ground vehicle five times faster than the pursuer, backwards, leaves 0.5% of the states
    able to reach the target: the study names the swept axis and value, not the problem file."""
    text = (study_dir / "study.toml").read_text()
    assert '"parameters.v_G" = [0.4, 0.5]' in text
    bad = study_dir / "unusable.toml"
    bad.write_text(text.replace('"parameters.v_G" = [0.4, 0.5]', '"parameters.v_G" = [0.4, -5.0]'))
    with pytest.raises(ProblemFileError, match=r"axes\.parameters\.v_G.*v_G = -5\.0 gives an unusable"):
        run_study(load_study(bad), out=study_dir / "unusable", workers=1)
