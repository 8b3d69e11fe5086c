"""``lungfereg batch``: manifest parsing, per-case failure isolation, summaries, parallel runs on
a real Dask LocalCluster (two worker processes), --resume, a killed worker, Ctrl-C.

Two tiny synthetic cases (two ellipsoid lungs on a 40^3 grid with anisotropic voxels and direction
diag(-1, -1, 1); EI = EE scaled about a superior point) run the real pipeline with a coarse mesh
(about 2 s each).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import meshio
import numpy as np
import pytest

from LungFERegLib import arguments, batch, cli, runner
from LungFERegLib.fem import pardiso
from LungFERegLib.field_of_view import cut_description
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError, write_image

N = 40
GEOMETRY = ImageGeometry((N, N, N), (2.0, 1.8, 2.2), (30.0, 20.0, -40.0), (-1.0, 0, 0, 0, -1.0, 0, 0, 0, 1.0))
RUN_OPTIONS = ["--mesh-size", "6", "--fine", "none", "--quiet"]


def _lungs(points: np.ndarray, centre: np.ndarray, semi: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for side in (-1.0, 1.0):
        inside |= np.sum(((points - centre - [side * 17.0, 0, 0]) / semi) ** 2, axis=1) <= 1.0
    return inside


def _write_case(folder: Path, stretch: tuple[float, float, float], semi=(13.0, 22.0, 30.0)) -> float:
    """EE: two ellipsoids; EI: EE mapped by x -> f + s (x - f). Returns the EI/EE volume ratio prod(s)."""
    folder.mkdir(parents=True, exist_ok=True)
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in GEOMETRY.size), indexing="ij"), -1).reshape(-1, 3)
    points = GEOMETRY.index_to_lps(ijk.astype(float))
    centre = points.mean(axis=0)
    f, s = centre + [0.0, 0.0, 20.0], np.asarray(stretch)
    ee = _lungs(points, centre, np.asarray(semi))
    ei = _lungs(f + (points - f) / s, centre, np.asarray(semi))

    def kji(mask):
        return mask.reshape(GEOMETRY.size).transpose(2, 1, 0).astype(np.uint8)

    write_image(folder / "ee.nii.gz", kji(ee), GEOMETRY)
    write_image(folder / "ei.nii.gz", kji(ei) * 2, GEOMETRY)  # label 2: "all non-zero" must be used
    return float(np.prod(s))


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("batch_data")
    ratios = {"alpha": _write_case(root / "data" / "alpha", (1.05, 1.05, 1.12)),
              "beta": _write_case(root / "data" / "beta", (1.03, 1.04, 1.06), semi=(12.0, 20.0, 28.0))}
    manifest = root / "manifest.csv"
    manifest.write_text("subject,ee,ei,fixed\n"
                        "alpha,data/alpha/ee.nii.gz,data/alpha/ei.nii.gz,\n"
                        f"beta,{root / 'data/beta/ee.nii.gz'},data/beta/ei.nii.gz,\n"
                        "gamma,data/gamma/ee.nii.gz,data/alpha/ei.nii.gz,\n")
    return {"root": root, "manifest": manifest, "ratios": ratios}


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lungfereg batch")
    batch.add_batch_arguments(parser)
    return parser.parse_args(argv)


def _read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_manifest_paths_resolve_relative_to_its_folder(cases):
    parsed = batch.read_manifest(cases["manifest"])
    assert [c.subject for c in parsed] == ["alpha", "beta", "gamma"]
    root = cases["root"].resolve()
    assert parsed[0].ee == root / "data/alpha/ee.nii.gz" and parsed[0].ee.exists()
    assert parsed[1].ee == cases["root"] / "data/beta/ee.nii.gz"  # absolute path kept
    assert parsed[0].fixed is None and parsed[0].ct is None  # empty cell / absent column
    assert [c.row for c in parsed] == [2, 3, 4]


def test_manifest_stiffness_map_column_reaches_the_run(cases, tmp_path):
    """A per-subject stiffness label map (column stiffness_map) with --regional-E for the batch."""
    from LungFERegLib.io import read_image

    mask, geometry = read_image(cases["root"] / "data" / "alpha" / "ee.nii.gz")
    write_image(tmp_path / "labels.nii.gz", (mask > 0).astype(np.uint8) * 3, geometry)
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"subject,ee,ei,stiffness_map\nalpha,{cases['root'] / 'data/alpha/ee.nii.gz'},"
                        f"{cases['root'] / 'data/alpha/ei.nii.gz'},labels.nii.gz\n")
    assert batch.read_manifest(manifest)[0].stiffness_map == tmp_path / "labels.nii.gz"
    out = tmp_path / "out"
    assert batch.batch_command(_parse([str(manifest), "--out", str(out), *RUN_OPTIONS, "--regional-E", "3=2"])) == 0
    regional = json.loads((out / "alpha" / "summary.json").read_text())["options"]["regional_E_kPa"]
    assert regional["3"]["E_kPa"] == 2.0 and regional["3"]["tets"] > 0
    uniform = tmp_path / "uniform.csv"  # a row without a map: refused before any case runs
    uniform.write_text(manifest.read_text().replace(",labels.nii.gz", ","))
    with pytest.raises(InputError, match="column 'stiffness_map' for every row; none for alpha"):
        batch.batch_command(_parse([str(uniform), "--out", str(tmp_path / "o2"), *RUN_OPTIONS, "--regional-E", "3=2"]))
    with pytest.raises(InputError, match="add --regional-E"):
        batch.batch_command(_parse([str(manifest), "--out", str(tmp_path / "o3"), *RUN_OPTIONS]))
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()


def test_batch_isolates_a_failing_case_and_writes_the_summary(cases, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(InputError, match="meshio cannot write '.xyz'"):  # before any case runs
        batch.batch_command(_parse([str(cases["manifest"]), "--out", str(out), "--export-mesh", ".xyz", *RUN_OPTIONS]))
    assert not out.exists()
    status = batch.batch_command(_parse([str(cases["manifest"]), "--out", str(out), "--export-mesh", ".msh",
                                         *RUN_OPTIONS]))
    assert status == 1  # gamma fails

    rows = _read_csv(out / "batch_summary.csv")
    assert [r["subject"] for r in rows] == ["alpha", "beta", "gamma"]
    assert list(rows[0]) == list(batch.SUMMARY_COLUMNS)
    ok = {r["subject"]: r for r in rows if r["status"] == "ok"}
    assert set(ok) == {"alpha", "beta"}
    gamma = rows[2]
    assert gamma["status"] == "input_error" and "gamma/ee.nii.gz" in gamma["error"] and "not found" in gamma["error"]
    assert gamma["tets"] == "" and not (out / "gamma").exists()

    for name, row in ok.items():
        summary = json.loads((out / name / "summary.json").read_text())
        assert int(row["tets"]) == summary["mesh"]["tets"] > 1000
        assert int(row["inverted_elements"]) == 0
        assert float(row["hausdorff_mm"]) >= float(row["hd95_mm"]) >= float(row["mean_mm"]) > 0
        assert float(row["hausdorff_percent"]) == pytest.approx(summary["surface_error"]["hausdorff_percent"])
        # the EI lung is the EE lung scaled: the fitted mean J follows the known volume ratio
        ratio = cases["ratios"][name]
        assert float(row["volume_ratio"]) == pytest.approx(ratio, rel=0.03)
        assert float(row["ee_inside_ei_fraction"]) == summary["masks"]["ee_inside_ei_fraction"] > 0.9
        assert float(row["J_mean"]) == pytest.approx(ratio, rel=0.06)
        assert float(row["strain_zz_mean"]) > 0 and float(row["time_s"]) > 0
        assert row["fine"] == "none" and row["ei_offset_suggested_HU"] == ""  # no image step, no offset
        assert (out / name / "displacement.nii.gz").exists()
        exported = meshio.read(out / name / "mesh_ee.msh")
        assert exported.cells_dict["tetra"].shape[0] == summary["mesh"]["tets"]
    # the stronger vertical stretch of alpha shows in its mean zz strain
    assert float(ok["alpha"]["strain_zz_mean"]) > float(ok["beta"]["strain_zz_mean"])

    document = json.loads((out / "batch_summary.json").read_text())
    assert document["n_cases"] == 3 and document["n_ok"] == 2 and document["n_failed"] == 1
    assert [c["subject"] for c in document["cases"]] == ["alpha", "beta", "gamma"]
    assert document["options"]["mesh_size_mm"] == 6.0 and document["options"]["fine"] == "none"

    # an existing non-empty subject folder is an input error of that case unless --overwrite
    again = batch.batch_command(_parse([str(cases["manifest"]), "--out", str(out), *RUN_OPTIONS]))
    rows = _read_csv(out / "batch_summary.csv")
    assert again == 1 and rows[0]["status"] == "input_error" and "--overwrite" in rows[0]["error"]


def test_parallel_jobs_match_the_in_process_run(cases, tmp_path):
    parsed = batch.read_manifest(cases["manifest"])[:2]
    options = arguments.options_from_args(_parse([str(cases["manifest"]), "--out", "x", *RUN_OPTIONS]))
    serial = batch.run_batch(parsed[:1], tmp_path / "serial", options, workers=1)
    parallel = batch.run_batch(parsed, tmp_path / "parallel", options, workers=2, export_suffixes=(".inp",))
    assert [r["status"] for r in parallel] == ["ok", "ok"]
    assert all((tmp_path / "parallel" / name / "mesh_ee.inp").is_file() for name in ("alpha", "beta"))
    assert [r["subject"] for r in parallel] == ["alpha", "beta"]
    for key in ("nodes", "tets", "hausdorff_mm", "hd95_mm", "J_mean"):
        assert parallel[0][key] == pytest.approx(serial[0][key], rel=1e-6)


def test_unexpected_errors_are_reported_apart_from_input_errors(cases, tmp_path):
    case = batch.read_manifest(cases["manifest"])[0]
    row = batch.run_batch_case(case, tmp_path, options=None)  # a programming error, not bad input
    assert row["status"] == "error" and row["error"].startswith("AttributeError")
    assert row["nodes"] is None


def test_parallel_workers_run_with_their_share_of_threads_in_every_library(cases, tmp_path, monkeypatch):
    """threads (the --jobs N workers' share of the cores): BLAS, OpenMP and MKL (PARDISO, loaded
    lazily) and LungFEReg's own pools (assembly, writers) all run that many threads during the
    case, so N jobs do not oversubscribe the cores; the previous setting is back afterwards."""
    from threadpoolctl import threadpool_info

    from LungFERegLib import threads

    monkeypatch.setenv(threads.THREADS_VARIABLE, "7")
    seen, budgets = {}, []

    def record_threads(*args, **kwargs):
        seen.update({info["internal_api"]: info["num_threads"] for info in threadpool_info()})
        budgets.append(threads.thread_budget(4))
        raise InputError("stop after recording")

    monkeypatch.setattr(runner, "run_case", record_threads)
    case = batch.read_manifest(cases["manifest"])[0]
    for share in (1, 2):
        seen.clear()
        row = batch.run_batch_case(case, tmp_path, options=None, threads=share)
        assert row["status"] == "input_error" and seen and set(seen.values()) == {share}, seen
        assert ("mkl" in seen) == pardiso.available(), seen
    assert budgets == [1, 2] and threads.thread_budget(4) == 4 and threads.thread_budget(8) == 7


def test_thread_budget_follows_the_affinity_and_the_variable(monkeypatch):
    from LungFERegLib import threads

    monkeypatch.delenv(threads.THREADS_VARIABLE, raising=False)
    assert threads.thread_budget(64) == min(64, threads.available_cores()) and threads.thread_budget(1) == 1
    monkeypatch.setenv(threads.THREADS_VARIABLE, "3")
    assert threads.thread_budget(64) == 3 and threads.thread_budget(1) == 1  # each pool keeps its cap
    with threads.budget(2):
        assert threads.thread_budget(4) == 2
    assert threads.thread_budget(4) == 3
    monkeypatch.setattr(threads, "available_cores", lambda: 64)
    assert threads.worker_share(2) == 32 and threads.worker_share(100) == 1
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(threads.THREADS_VARIABLE, bad)
        with pytest.raises(InputError, match="not a positive integer"):
            threads.thread_budget(4)


@pytest.mark.parametrize("text, expected", [
    ("subject,ee\nalpha,a.nii.gz\n", "lacks column(s) ei"),
    ("subject,ee,ei,ct_mask\nalpha,a.nii.gz,b.nii.gz,c.nii.gz\n", "unknown column(s) ct_mask"),
    ("subject,ee,ei\nalpha,a.nii.gz,b.nii.gz\nbeta,,b.nii.gz\n", "line 3 (subject 'beta'), column 'ee'"),
    ("subject,ee,ei\nalpha,a.nii.gz,b.nii.gz\nalpha,c.nii.gz,d.nii.gz\n", "line 3, column 'subject'"),
    ("subject,ee,ei\n../up,a.nii.gz,b.nii.gz\n", "line 2, column 'subject'"),
    ("subject,ee,ei\n", "no case rows"),
])
def test_bad_manifest_names_the_row_and_column(tmp_path, text, expected):
    manifest = tmp_path / "m.csv"
    manifest.write_text(text)
    with pytest.raises(InputError) as info:
        batch.batch_command(_parse([str(manifest), "--out", str(tmp_path / "out"), *RUN_OPTIONS]))
    assert expected in str(info.value)
    assert not (tmp_path / "out").exists()  # nothing ran


def test_bad_manifest_exits_with_status_2_through_the_cli(tmp_path, capsys):
    assert cli.main(["batch", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "manifest not found" in capsys.readouterr().err
    (tmp_path / "m.csv").write_text("subject,ee\nalpha,a.nii.gz\n")
    assert cli.main(["batch", str(tmp_path / "m.csv"), "--out", str(tmp_path / "o")]) == 2


def test_summary_row_carries_the_fine_step_and_the_suggested_hu_offset(tmp_path):
    """An image-step run's row says which fine step ran and the HU offset between its CTs that the
    fit would take (the calibration check of fit.image), so miscalibrated pairs stand out."""
    stats = {c: {"mean": 0.1, "std": 0.01} for c in ("xx", "yy", "zz", "J")}
    summary = {"mesh": {"nodes": 10, "tets": 20, "inverted_elements": 0},
               "surface_error": {"hausdorff_mm": 1.0, "hausdorff_percent": 2.0, "hd95_mm": 0.5, "mean_mm": 0.1},
               "strain": stats, "masks": {"volume_ratio": 1.3}, "options": {"fine": "image"},
               "loads": {"fine_info": {"ei_offset_suggested_HU": -17.5}}}
    case = batch.BatchCase("s1", tmp_path / "ee.nii.gz", tmp_path / "ei.nii.gz")
    row = batch.summary_row(case, tmp_path / "s1", summary, batch.STATUS_OK, "", 1.0)
    assert list(row) == list(batch.SUMMARY_COLUMNS)
    assert row["field_of_view_cut"] is None  # a summary without field_of_view (before issue 31)
    cut = {"ee": {"cut": False, "faces": []},
           "ei": {"cut": True, "faces": [{"direction": "inferior"}, {"direction": "left"}]}}
    assert cut_description({**summary, "field_of_view": cut}) == "EI: inferior, left"
    assert cut_description({"field_of_view": {**cut, "ei": cut["ee"]}}) == ""
    assert row["fine"] == "image" and row["ei_offset_suggested_HU"] == -17.5
    summary["options"]["fine"], summary["loads"]["fine_info"] = "pressure-field", {}
    row = batch.summary_row(case, tmp_path / "s1", summary, batch.STATUS_OK, "", 1.0)
    assert row["fine"] == "pressure-field" and row["ei_offset_suggested_HU"] is None


# --- Dask: a LocalCluster of two worker processes, --resume, a killed worker, Ctrl-C -----------------


@pytest.fixture()
def cohort(tmp_path) -> dict:
    """Three subjects: alpha and beta as above, broken with an empty EI mask."""
    root = tmp_path / "cohort"
    ratios = {"alpha": _write_case(root / "alpha", (1.05, 1.05, 1.12)),
              "beta": _write_case(root / "beta", (1.03, 1.04, 1.06), semi=(12.0, 20.0, 28.0))}
    _write_case(root / "broken", (1.03, 1.04, 1.06))
    write_image(root / "broken" / "ei.nii.gz", np.zeros((N, N, N), np.uint8), GEOMETRY)
    manifest = root / "manifest.csv"
    manifest.write_text("subject,ee,ei\n" + "".join(f"{s},{s}/ee.nii.gz,{s}/ei.nii.gz\n"
                                                    for s in ("alpha", "beta", "broken")))
    return {"root": root, "manifest": manifest, "ratios": ratios, "out": tmp_path / "out"}


def _batch(cohort: dict, *extra: str) -> tuple[int, list[dict], dict]:
    status = cli.main(["batch", str(cohort["manifest"]), "--out", str(cohort["out"]), *RUN_OPTIONS, *extra])
    return (status, _read_csv(cohort["out"] / "batch_summary.csv"),
            json.loads((cohort["out"] / "batch_summary.json").read_text()))


def _stamp(folder: Path) -> tuple:
    return (folder / "summary.json").stat().st_ino, (folder / "summary.json").stat().st_mtime_ns


def _is_complete(folder: Path) -> bool:
    summary = json.loads((folder / "summary.json").read_text())
    return all((folder / name).is_file() for name in summary["files"])


def test_local_cluster_isolates_a_broken_subject_and_resumes_only_what_changed(cohort):
    status, rows, document = _batch(cohort, "--workers", "2")
    assert status == 1 and document["workers"] == 2
    assert [(r["subject"], r["status"]) for r in rows] == [("alpha", "ok"), ("beta", "ok"), ("broken", "input_error")]
    assert "mask is empty" in rows[2]["error"] and "broken/ei.nii.gz" in rows[2]["error"]
    out = cohort["out"]
    assert not (out / "broken").exists() and not list(out.glob(".broken.*"))  # no folder, no leftovers
    for row in rows[:2]:  # the failure did not touch the others: each is a complete, correct result
        assert _is_complete(out / row["subject"])
        assert float(row["J_mean"]) == pytest.approx(cohort["ratios"][row["subject"]], rel=0.06)
        recorded = json.loads((out / row["subject"] / "summary.json").read_text())["provenance"]
        assert recorded["files"]["ei"]["size"] == (cohort["root"] / row["subject"] / "ei.nii.gz").stat().st_size
    from matplotlib.image import imread

    assert imread(out / "cohort_report.png").shape[:2] == (810, 1260)  # 14 x 9 in at 90 dpi

    stamps = {s: _stamp(out / s) for s in ("alpha", "beta")}
    again, resumed, document = _batch(cohort, "--workers", "2", "--resume")
    assert again == 1 and document["resumed"] == ["alpha", "beta"]
    assert document["rerun"] == {"broken": "no complete output"}  # the failed one runs again
    assert {s: _stamp(out / s) for s in ("alpha", "beta")} == stamps  # nothing recomputed
    assert [{k: v for k, v in r.items() if r["status"] == "ok" or k != "time_s"} for r in resumed] == \
        [{k: v for k, v in r.items() if r["status"] == "ok" or k != "time_s"} for r in rows]

    ratio = _write_case(cohort["root"] / "beta", (1.08, 1.08, 1.15), semi=(12.0, 20.0, 28.0))  # beta's scans change
    _, changed, document = _batch(cohort, "--workers", "2", "--resume")
    assert document["resumed"] == ["alpha"] and document["rerun"]["beta"] == "input ee changed; input ei changed"
    assert _stamp(out / "alpha") == stamps["alpha"] and _stamp(out / "beta") != stamps["beta"]
    assert changed[0] == resumed[0] and _is_complete(out / "beta")
    assert float(changed[1]["volume_ratio"]) == pytest.approx(ratio, rel=0.03) != float(rows[1]["volume_ratio"])

    cases = batch.read_manifest(cohort["manifest"])  # other options: everything is redone
    stiffer = arguments.options_from_args(_parse([str(cohort["manifest"]), "--out", "x", *RUN_OPTIONS, "--E", "2"]))
    plan = batch.plan_resume(cases, out, stiffer)
    assert not plan.current and plan.redo["alpha"] == "options changed (youngs_modulus_kpa)"
    assert plan.replace == {"alpha", "beta"}


def _kill_when_running(folder: Path, subject: str, killed: list, timeout_s: float = 120.0) -> None:
    """SIGKILL the worker process that runs ``subject``: the one its partial folder's owner file names."""
    import os
    import signal
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not killed:
        for owner in folder.glob(f".{subject}.partial-*/.lungfereg-owner"):
            try:
                pid = int(owner.read_text().split()[1])
            except (OSError, IndexError, ValueError):
                continue
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
        time.sleep(0.01)


def test_a_worker_killed_mid_subject_fails_that_subject_and_the_batch_finishes(cohort):
    import os
    import threading

    cases = [c for c in batch.read_manifest(cohort["manifest"]) if c.subject != "broken"]
    cases.append(batch.BatchCase("gamma", cases[0].ee, cases[0].ei))
    options = arguments.options_from_args(_parse([str(cohort["manifest"]), "--out", "x", *RUN_OPTIONS]))
    out, killed = cohort["out"], []
    killer = threading.Thread(target=_kill_when_running, args=(out, "beta", killed), daemon=True)
    killer.start()
    rows = batch.run_batch(cases, out, options, workers=2, retries=0)
    killer.join()
    assert len(killed) == 1 and killed[0] != os.getpid()  # a worker process, not this one
    assert [(r["subject"], r["status"]) for r in rows] == [("alpha", "ok"), ("beta", "error"), ("gamma", "ok")]
    assert "KilledWorker" in rows[1]["error"] and "died" in rows[1]["error"]
    assert not (out / "beta").exists() and _is_complete(out / "alpha") and _is_complete(out / "gamma")
    assert list(out.glob(".beta.partial-*"))  # the killed run's hidden partial folder, never complete-looking

    plan = batch.plan_resume(cases, out, options)  # --resume: only beta runs again, its leftovers go
    assert set(plan.current) == {"alpha", "gamma"} and set(plan.redo) == {"beta"}
    rows = batch.run_batch(cases, out, options, workers=1, resume=plan)
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert _is_complete(out / "beta") and not list(out.glob(".beta.partial-*"))


def test_ctrl_c_on_an_existing_cluster_cancels_and_leaves_no_complete_looking_folder(cohort, tmp_path, capsys):
    """Through --scheduler-file (an existing cluster, as dask-jobqueue writes it): Ctrl-C exits with
    130 and no batch summary; every subject folder there is complete; --resume finishes the batch."""
    import _thread
    import threading
    import time

    import distributed

    import logging

    acknowledged = threading.Event()  # the batch logged "interrupted: cancelling": it took the Ctrl-C

    class Acknowledgement(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.getMessage().startswith("interrupted: cancelling"):
                acknowledged.set()

    def interrupt_when_running() -> None:
        end = time.monotonic() + 120
        while time.monotonic() < end and not list(cohort["out"].glob(".*.partial-*")):
            time.sleep(0.01)
        # press Ctrl-C again until the batch takes it: in a full suite run one simulated interrupt
        # (no real signal) was sometimes lost, and the batch then finished (3 of 4 runs on 2026-12-24)
        while not acknowledged.is_set() and time.monotonic() < end and list(cohort["out"].glob(".*.partial-*")):
            _thread.interrupt_main()
            acknowledged.wait(0.5)

    import signal

    handler = Acknowledgement(level=logging.WARNING)
    logging.getLogger("LungFERegLib.batch").addHandler(handler)
    # _thread.interrupt_main does nothing while SIGINT is not handled by Python (SIG_DFL, as a
    # library may leave it): give it Python's own handler for the test
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as local, \
            distributed.Client(local) as client:
        scheduler_file = tmp_path / "scheduler.json"
        client.write_scheduler_file(str(scheduler_file))
        threading.Thread(target=interrupt_when_running, daemon=True).start()
        try:
            status = cli.main(["batch", str(cohort["manifest"]), "--out", str(cohort["out"]), *RUN_OPTIONS,
                               "--scheduler-file", str(scheduler_file)])
        finally:
            logging.getLogger("LungFERegLib.batch").removeHandler(handler)
            signal.signal(signal.SIGINT, previous_handler)
        assert status == 130 and "--resume" in capsys.readouterr().err
        assert not (cohort["out"] / "batch_summary.csv").exists()
        for folder in cohort["out"].iterdir():
            if not folder.name.startswith("."):
                assert _is_complete(folder), folder
        while any(client.run(lambda dask_worker: len(dask_worker.state.executing)).values()):
            time.sleep(0.05)  # Dask cannot stop a thread: a cancelled subject stops at its next stage
        stopped = [s for s in ("alpha", "beta") if not (cohort["out"] / s).exists()]
        assert stopped and not list(cohort["out"].glob(".*.partial-*"))  # ... and removes its partial folder
        status, rows, document = _batch(cohort, "--scheduler-file", str(scheduler_file), "--resume")
    assert status == 1 and [r["status"] for r in rows] == ["ok", "ok", "input_error"]
    assert document["scheduler_file"] == str(scheduler_file) and document["workers"] is None


def test_without_dask_more_workers_is_a_one_line_error_naming_the_install(cohort, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    for where in (["--workers", "2"], ["--scheduler", "tcp://127.0.0.1:1"]):
        assert cli.main(["batch", str(cohort["manifest"]), "--out", str(cohort["out"]), *where]) == 2
        err = capsys.readouterr().err
        assert "pip install lungfereg[cluster]" in err and err.count("\n") == 1
    assert not cohort["out"].exists()  # refused before any subject ran
    one = cohort["root"] / "one.csv"
    one.write_text("subject,ee,ei\nalpha,alpha/ee.nii.gz,alpha/ei.nii.gz\n")
    assert cli.main(["batch", str(one), "--out", str(cohort["out"]), *RUN_OPTIONS]) == 0  # one worker: no Dask


def test_batch_options_refuse_conflicts_and_name_the_fix(cohort, capsys):
    with pytest.raises(SystemExit):
        _parse([str(cohort["manifest"]), "--out", "x", "--workers", "2", "--scheduler", "tcp://h:8786"])
    assert "not allowed with argument" in capsys.readouterr().err
    assert _parse([str(cohort["manifest"]), "--out", "x", "--jobs", "3"]).workers == 3  # --jobs: an alias
    with pytest.raises(InputError, match="--workers must be at least 1"):
        batch.batch_command(_parse([str(cohort["manifest"]), "--out", str(cohort["out"]), "--workers", "0"]))
    missing = cohort["root"] / "nothing.json"
    with pytest.raises(InputError, match="scheduler file not found"):
        batch.batch_command(_parse([str(cohort["manifest"]), "--out", str(cohort["out"]), *RUN_OPTIONS,
                                    "--scheduler-file", str(missing)]))


def test_cohort_report_lists_the_failures(tmp_path):
    from LungFERegLib import cohort_report

    rows = [{"subject": "a", "status": "ok", "error": "", "J_mean": 1.2, "time_s": 3.0},
            {"subject": "b", "status": "input_error", "error": "b/ei.nii.gz: mask is empty " * 20}]
    lines = cohort_report.failure_lines(rows)
    assert lines[0].startswith("b (input_error): b/ei.nii.gz: mask is empty") and len(lines) == 3
    assert lines[-1].endswith("...")
    assert list(cohort_report.column_values(rows, "J_mean")) == [1.2]
    assert cohort_report.column_values(rows, "hd95_mm").size == 0
    assert cohort_report.write_cohort_report(rows, tmp_path / "c.png").stat().st_size > 10_000


def test_progress_bar_shows_done_failed_running_and_the_elapsed_time():
    import io

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = batch.BatchProgress()
    bar.stream, bar.tty = Terminal(), True
    bar(2, 1, 1, 4, 65.4)
    bar.case_done({"subject": "delta", "status": "ok", "time_s": 3.25}, 4, 4)
    bar.close()
    text = bar.stream.getvalue()
    assert "[###############xxxxxxx........] 2 done, 1 failed, 1 running of 4  1:05" in text
    assert "\r\033[K[4/4] delta: ok (3.2 s)\n[###" in text and text.endswith("\n")  # the line, then the bar again
    quiet = batch.BatchProgress(enabled=False)
    quiet.stream = Terminal()
    quiet(1, 0, 1, 2, 1.0)
    assert quiet.stream.getvalue() == ""
