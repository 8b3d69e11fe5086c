"""``lungfereg batch``: run many EE/EI cases from a CSV manifest, one output folder per subject.

Manifest: a CSV file with a header row. Required columns ``subject``, ``ee``, ``ei``; optional
``ct``, ``fixed``, ``ct_ei``, ``stiffness_map``, ``landmarks_ee``, ``landmarks_ei`` (an empty cell
means "not given"; landmark CSVs are read in ``--landmarks-frame``). Relative paths
are relative to the manifest's folder. Each row runs ``runner.run_case`` into ``OUT/<subject>/``; a
failing case is recorded in the summary and does not stop the others. ``OUT/batch_summary.csv``
and ``.json`` hold one row per subject (in manifest order).

Exit codes of ``batch_command``: 0 all cases succeeded, 1 at least one case failed, 2 the manifest
itself is bad (missing or unreadable file, missing columns, empty required cell, bad subject name);
the InputError for 2 names the row and the column.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from .field_of_view import cut_description
from .io import InputError

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = ("subject", "ee", "ei")
OPTIONAL_COLUMNS = ("ct", "fixed", "ct_ei", "stiffness_map", "landmarks_ee", "landmarks_ei")

#: Status of one case in the summary.
STATUS_OK, STATUS_INPUT_ERROR, STATUS_ERROR = "ok", "input_error", "error"

#: Columns of batch_summary.csv, in order. Lengths mm, strain dimensionless, time s; ``fine`` the
#: fine step that ran; ``ei_offset_suggested_HU`` (image step only) the HU offset between the two
#: CTs that the fit would take, a calibration check across subjects (fit.image).
SUMMARY_COLUMNS = ("subject", "status", "error", "nodes", "tets", "inverted_elements", "hausdorff_mm",
                   "hausdorff_percent", "hd95_mm", "mean_mm", "strain_xx_mean", "strain_yy_mean",
                   "strain_zz_mean", "J_mean", "volume_ratio", "ee_inside_ei_fraction", "field_of_view_cut", "fine",
                   "ei_offset_suggested_HU", "time_s", "output")


@dataclass(frozen=True)
class BatchCase:
    """One manifest row with resolved absolute paths (None: column absent or cell empty)."""

    subject: str
    ee: Path
    ei: Path
    ct: Path | None = None
    fixed: Path | None = None
    ct_ei: Path | None = None
    stiffness_map: Path | None = None  # label image for --regional-E
    landmarks_ee: Path | None = None  # matched landmarks, EE and EI files
    landmarks_ei: Path | None = None
    row: int = 0  # 1-based line number in the manifest (header = line 1)
    landmarks_frame: str = "lps"  # the frame of landmark CSV files (--landmarks-frame)


def _check_subject(name: str, line: int, seen: dict[str, int]) -> str:
    if not name:
        raise InputError(f"manifest line {line}, column 'subject': empty; give every row a subject name")
    if name in (".", "..") or any(c in name for c in "/\\\0") or name.startswith("."):
        raise InputError(f"manifest line {line}, column 'subject': {name!r} cannot be a folder name "
                         "(no '/', '\\' or leading '.'); rename the subject")
    if name in seen:
        raise InputError(f"manifest line {line}, column 'subject': {name!r} repeats line {seen[name]}; "
                         "subject names must be unique (they name the output folders)")
    seen[name] = line
    return name


def read_manifest(path: str | Path) -> list[BatchCase]:
    """Parse a batch manifest CSV.

    path: the CSV file. Returns the cases in file order, with paths made absolute relative to
    the manifest's folder. Does not check that the image files exist (a missing image fails only
    its own case). Raises InputError (naming the line and the column) for a missing or unreadable
    manifest, missing required columns, unknown columns, an empty required cell, or a subject name
    that is empty, repeated or not a valid folder name.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: manifest not found; give the path of a CSV file with columns "
                         f"{', '.join(REQUIRED_COLUMNS)}[, {', '.join(OPTIONAL_COLUMNS)}]")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: manifest cannot be read as UTF-8 text ({exc})") from exc
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(f"{path}: manifest header (line 1) lacks column(s) {', '.join(missing)}; the header "
                         f"must contain {', '.join(REQUIRED_COLUMNS)} (optional: {', '.join(OPTIONAL_COLUMNS)})")
    unknown = [c for c in header if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
    if unknown:
        raise InputError(f"{path}: manifest header (line 1) has unknown column(s) {', '.join(unknown)}; "
                         f"allowed: {', '.join(REQUIRED_COLUMNS + OPTIONAL_COLUMNS)}")
    base = path.resolve().parent
    cases, seen = [], {}
    for n, raw in enumerate(reader):
        line = n + 2
        if None in raw:
            raise InputError(f"{path}: manifest line {line} has more cells than the header has columns")
        cells = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        if not any(cells.values()):
            continue  # blank line
        subject = _check_subject(cells["subject"], line, seen)
        for column in ("ee", "ei"):
            if not cells[column]:
                raise InputError(f"{path}: manifest line {line} (subject {subject!r}), column '{column}': empty; "
                                 "give the mask file")

        def resolve(column: str) -> Path | None:
            value = cells.get(column, "")
            if not value:
                return None
            p = Path(value).expanduser()
            return p if p.is_absolute() else base / p

        cases.append(BatchCase(subject, resolve("ee"), resolve("ei"), resolve("ct"), resolve("fixed"),
                               resolve("ct_ei"), resolve("stiffness_map"), resolve("landmarks_ee"),
                               resolve("landmarks_ei"), row=line))
    if not cases:
        raise InputError(f"{path}: manifest has a header but no case rows; add one row per subject")
    return cases


def summary_row(case: BatchCase, out: Path, summary: dict | None, status: str, error: str, time_s: float) -> dict:
    """One batch-summary row (keys ``SUMMARY_COLUMNS``) from a run's summary dict (None if it failed)."""
    row = {c: None for c in SUMMARY_COLUMNS}
    row.update(subject=case.subject, status=status, error=error, time_s=round(time_s, 3), output=str(out))
    if summary is not None:
        mesh, err, strain = summary["mesh"], summary["surface_error"], summary["strain"]
        row.update(nodes=mesh["nodes"], tets=mesh["tets"], inverted_elements=mesh["inverted_elements"],
                   hausdorff_mm=err["hausdorff_mm"], hausdorff_percent=err["hausdorff_percent"],
                   hd95_mm=err["hd95_mm"], mean_mm=err["mean_mm"],
                   strain_xx_mean=strain["xx"]["mean"], strain_yy_mean=strain["yy"]["mean"],
                   strain_zz_mean=strain["zz"]["mean"], J_mean=strain["J"]["mean"],
                   volume_ratio=summary["masks"]["volume_ratio"],
                   ee_inside_ei_fraction=summary["masks"].get("ee_inside_ei_fraction"),
                   field_of_view_cut=cut_description(summary), fine=summary["options"]["fine"],
                   ei_offset_suggested_HU=summary["loads"]["fine_info"].get("ei_offset_suggested_HU"))
    return row


def case_inputs(case: BatchCase):
    """The ``runner.CaseInputs`` of a manifest row."""
    from .runner import CaseInputs

    return CaseInputs(case.ee, case.ei, ct=case.ct, ct_ei=case.ct_ei, fixed=case.fixed,
                      stiffness_map=case.stiffness_map, landmarks_ee=case.landmarks_ee,
                      landmarks_ei=case.landmarks_ei, landmarks_frame=case.landmarks_frame)


def run_batch_case(case: BatchCase, out_dir: Path, options, overwrite: bool = False, progress=None,
                   threads: int | None = None, export_suffixes: tuple[str, ...] = ()) -> dict:
    """Run one case into ``out_dir / case.subject``; never raises for a failing case.

    Returns the summary row: status "ok", "input_error" (bad input: the message says what to fix)
    or "error" (an unexpected failure: exception type, message and the last traceback line).
    threads: cap BLAS/OpenMP/MKL threads and LungFEReg's own pools (``threads.budget``) at this many
    during the case; worker processes of a parallel batch get their share of the cores, so that N
    workers do not each start one PARDISO or assembly thread per core.
    export_suffixes: also write mesh_ee in these meshio formats (``--export-mesh``).
    """
    from contextlib import nullcontext

    from . import runner

    out = Path(out_dir) / case.subject
    t0 = time.perf_counter()
    limits, pools = nullcontext(), nullcontext()
    if threads is not None:
        from threadpoolctl import threadpool_limits

        from .fem import pardiso
        from .threads import budget

        pardiso.available()  # load MKL first: threadpoolctl limits only the libraries already loaded
        limits, pools = threadpool_limits(limits=threads), budget(threads)
    try:
        with limits, pools:
            result = runner.run_case(case_inputs(case), out, options, overwrite=overwrite, progress=progress,
                                     export_suffixes=export_suffixes)
        return summary_row(case, out, result.summary, STATUS_OK, "", time.perf_counter() - t0)
    except InputError as exc:
        return summary_row(case, out, None, STATUS_INPUT_ERROR, str(exc), time.perf_counter() - t0)
    except Exception as exc:  # one broken case must not stop the batch
        where = traceback.format_exc().strip().splitlines()
        message = f"{type(exc).__name__}: {exc}" + (f" ({where[-3].strip()})" if len(where) >= 3 else "")
        log.debug("case %s failed:\n%s", case.subject, "\n".join(where))
        return summary_row(case, out, None, STATUS_ERROR, message, time.perf_counter() - t0)


def _run_on_worker(case: BatchCase, out_dir: Path, options, overwrite: bool, host_threads: dict[str, int],
                   export_suffixes: tuple[str, ...]) -> dict:
    """One Dask task: ``run_batch_case`` with this worker's share of its host's cores; it stops
    at its next stage once cancelled."""
    from .cluster import stop_when_cancelled, worker_thread_share

    return run_batch_case(case, out_dir, options, overwrite, stop_when_cancelled(),
                          worker_thread_share(host_threads), export_suffixes)


@dataclass
class ResumePlan:
    """``--resume``: the rows of subjects whose output is complete and current (skipped), and why
    each other subject runs again; ``replace``: subjects whose earlier complete output is replaced."""

    current: dict[str, dict]
    redo: dict[str, str]
    replace: set[str]


def _provenance_change(recorded: dict | None, now: dict) -> str | None:
    """What differs between a summary's provenance record and the inputs and options now (None: nothing)."""
    if not isinstance(recorded, dict):
        return "its summary.json has no record of its inputs (an earlier version)"
    changes = []
    files, before = now["files"], recorded.get("files", {})
    changes += [f"input {name} changed" for name in sorted(set(files) | set(before))
                if files.get(name) != before.get(name)]
    changes += [f"{name} changed" for name in sorted(now["labels"]) if now["labels"][name] != recorded.get("labels", {}).get(name)]
    options, before = now["options"], recorded.get("options", {})
    differ = sorted(k for k in set(options) | set(before) if options.get(k) != before.get(k))
    if differ:
        changes.append(f"options changed ({', '.join(differ)})")
    if now["export_suffixes"] != recorded.get("export_suffixes"):
        changes.append("--export-mesh changed")
    return "; ".join(changes) or None


def plan_resume(cases: list[BatchCase], out_dir: str | Path, options,
                export_suffixes: tuple[str, ...] = ()) -> ResumePlan:
    """Which subjects ``--resume`` skips: those whose ``OUT/<subject>/summary.json`` exists, whose
    files (its ``files`` list) are all there, and whose provenance (input paths, sizes, mtimes,
    labels, options, export formats; ``runner.provenance``) equals today's. A skipped subject's row
    is rebuilt from its summary.json, with the run time of the earlier batch_summary.json (else the
    run's own total). Every other subject runs again: failed or never run (no folder), or changed
    or incomplete (its folder is replaced once the new one is complete)."""
    from . import runner

    out_dir = Path(out_dir)
    earlier = {}
    try:
        earlier = {r["subject"]: r for r in json.loads((out_dir / "batch_summary.json").read_text())["cases"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    plan = ResumePlan({}, {}, set())
    for case in cases:
        folder = out_dir / case.subject
        try:
            summary = json.loads((folder / "summary.json").read_text())
        except OSError:
            plan.redo[case.subject] = "no complete output"
            continue
        except ValueError:
            summary = {}
        missing = [name for name in summary.get("files", []) if not (folder / name).is_file()]
        if not summary:
            why = "its summary.json cannot be read"
        elif missing:
            why = f"incomplete output (missing {', '.join(missing[:3])})"
        else:
            why = _provenance_change(summary.get("provenance"),
                                     runner.provenance(case_inputs(case), options, export_suffixes))
        if why is not None:
            plan.redo[case.subject] = why
            plan.replace.add(case.subject)
            continue
        before = earlier.get(case.subject, {})
        seconds = before["time_s"] if before.get("status") == STATUS_OK and before.get("time_s") is not None \
            else summary.get("timings_s", {}).get("total", 0.0)
        plan.current[case.subject] = summary_row(case, folder, summary, STATUS_OK, "", seconds)
    for subject, why in plan.redo.items():
        log.info("%s: runs again: %s", subject, why)
    return plan


def _failed_worker_row(case: BatchCase, out_dir: Path, exc: BaseException) -> dict:
    first = (str(exc).strip().splitlines() or [""])[0]
    hint = " (its worker process died on every attempt: out of memory or killed)" \
        if type(exc).__name__ == "KilledWorker" else ""
    return summary_row(case, out_dir / case.subject, None, STATUS_ERROR,
                       f"worker process failed{hint}: {type(exc).__name__}: {first}", 0.0)


#: How often (s) the batch asks the scheduler for progress.
POLL_S = 0.25


def run_batch(cases: list[BatchCase], out_dir: str | Path, options, workers: int = 1, overwrite: bool = False,
              progress=None, on_case_done=None, export_suffixes: tuple[str, ...] = (), scheduler: str | None = None,
              scheduler_file: Path | None = None, resume: ResumePlan | None = None, retries: int = 1,
              on_progress=None, on_start=None) -> list[dict]:
    """Run every case; returns the summary rows in manifest order.

    workers: without a scheduler, 1 runs in this process (with ``progress`` forwarded to each run),
    N > 1 in a Dask ``LocalCluster`` of N worker processes with one thread each and their share of
    the cores; scheduler (an address) or scheduler_file: on that existing Dask cluster instead.
    One task per subject; a failing subject, or one whose worker died ``retries`` + 1 times, is a
    failed row, the others go on. Ctrl-C (KeyboardInterrupt) cancels the tasks not yet finished
    and is raised again; finished subjects keep their complete folders, unfinished ones leave none.
    resume: skip ``resume.current`` (their rows are used as they are), replace ``resume.replace``.
    on_case_done(row, n_done, n_total): as each case finishes (in this process).
    on_progress(n_done, n_failed, n_running, n_total, elapsed_s): a few times a second on a cluster.
    on_start(dashboard_link or None): once the cluster is up.
    export_suffixes: also write each case's mesh_ee in these meshio formats; checked before any case.
    """
    local = scheduler is None and scheduler_file is None
    if local and workers < 1:
        raise InputError(f"--workers must be at least 1 (got {workers})")
    from .mesh_io import export_format

    for suffix in export_suffixes:
        export_format(suffix)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = dict(resume.current) if resume else {}
    replace = resume.replace if resume else set()
    todo = [case for case in cases if case.subject not in rows]
    t0 = time.perf_counter()

    def done(row: dict) -> None:
        rows[row["subject"]] = row
        if on_case_done is not None:
            on_case_done(row, len(rows), len(cases))

    if todo and local and workers == 1:
        for case in todo:
            done(run_batch_case(case, out_dir, options, overwrite or case.subject in replace, progress,
                                export_suffixes=export_suffixes))
    elif todo:
        import uuid

        from . import cluster

        with cluster.open_client(min(workers, len(todo)) if local else None, scheduler, scheduler_file,
                                 retries) as client:
            if on_start is not None:
                on_start(cluster.dashboard_link(client))
            host_threads, token = cluster.threads_per_host(client), uuid.uuid4().hex[:8]
            pending = {client.submit(_run_on_worker, case, out_dir, options, overwrite or case.subject in replace,
                                     host_threads, export_suffixes, key=f"lungfereg-{case.subject}-{token}",
                                     pure=False, priority=len(todo) - i): case for i, case in enumerate(todo)}
            keys = {future.key for future in pending}
            try:
                while pending:
                    for future in [f for f in pending if f.done()]:
                        case = pending.pop(future)
                        try:
                            done(future.result())
                        except Exception as exc:  # the worker died (retries + 1 times), or the cluster went away
                            done(_failed_worker_row(case, out_dir, exc))
                    if on_progress is not None:
                        failed = sum(r["status"] != STATUS_OK for r in rows.values())
                        on_progress(len(rows) - failed, failed, cluster.running(client, keys) if pending else 0,
                                    len(cases), time.perf_counter() - t0)
                    if pending:
                        time.sleep(POLL_S)
            except KeyboardInterrupt:
                log.warning("interrupted: cancelling %d subject(s)", len(pending))
                client.cancel(list(pending), force=True)
                raise
    return [rows[case.subject] for case in cases]


def write_batch_summary(rows: list[dict], out_dir: str | Path, extra: dict | None = None) -> tuple[Path, Path]:
    """Write ``batch_summary.csv`` (columns ``SUMMARY_COLUMNS``) and ``batch_summary.json`` into out_dir."""
    out_dir = Path(out_dir)
    csv_path, json_path = out_dir / "batch_summary.csv", out_dir / "batch_summary.json"
    tmp = csv_path.with_name(".batch_summary.csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        writer.writeheader()
        writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    tmp.replace(csv_path)
    document = {**(extra or {}), "n_cases": len(rows),
                "n_ok": sum(r["status"] == STATUS_OK for r in rows),
                "n_failed": sum(r["status"] != STATUS_OK for r in rows), "cases": rows}
    tmp = json_path.with_name(".batch_summary.json.tmp")
    tmp.write_text(json.dumps(document, indent=2))
    tmp.replace(json_path)
    return csv_path, json_path


def format_batch_table(rows: list[dict]) -> str:
    """Plain-text table of the summary rows."""
    lines = [f"{'subject':<16} {'status':<11} {'tets':>8} {'HD mm':>7} {'HD %':>6} {'HD95':>6} {'mean':>6} "
             f"{'J mean':>7} {'time s':>8}"]
    for r in rows:
        if r["status"] == STATUS_OK:
            lines.append(f"{r['subject']:<16} {r['status']:<11} {r['tets']:>8} {r['hausdorff_mm']:7.2f} "
                         f"{r['hausdorff_percent']:6.2f} {r['hd95_mm']:6.2f} {r['mean_mm']:6.2f} "
                         f"{r['J_mean']:7.3f} {r['time_s']:8.1f}")
        else:
            lines.append(f"{r['subject']:<16} {r['status']:<11} {r['error']}")
    return "\n".join(lines)


def add_batch_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``lungfereg batch`` options (the manifest, --out, where to run, --resume and the run options)."""
    from .arguments import add_regional_stiffness_option, add_run_options

    parser.add_argument("manifest", type=Path,
                        help="CSV with header subject,ee,ei[,ct][,fixed][,ct_ei][,stiffness_map][,landmarks_ee,"
                             "landmarks_ei]; paths relative "
                             "to its folder")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for one output folder per subject, batch_summary.csv/.json and "
                             "cohort_report.png")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", "--jobs", dest="workers", type=int, default=None, metavar="N",
                       help="subjects run at once, in a Dask LocalCluster of N worker processes (default 1: in "
                            "this process, no Dask needed); --jobs is the same")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on this existing Dask cluster (e.g. tcp://node:8786); every worker must see "
                            "the manifest's paths and --out (a shared filesystem)")
    where.add_argument("--scheduler-file", type=Path, default=None, metavar="FILE",
                       help="run on the Dask cluster whose scheduler wrote FILE (dask-jobqueue, dask-mpi, "
                            "dask scheduler --scheduler-file)")
    parser.add_argument("--retries", type=int, default=1, metavar="N",
                        help="local cluster: run a subject whose worker process died (out of memory, killed) up "
                             "to N more times before it counts as failed (default 1)")
    parser.add_argument("--resume", action="store_true",
                        help="skip subjects whose output is complete and made from the same inputs (paths, sizes, "
                             "mtimes) and options; run the failed, incomplete and changed ones again")
    parser.add_argument("--overwrite", action="store_true", help="replace non-empty subject output folders")
    parser.add_argument("--export-mesh", nargs="+", default=[], metavar="SUFFIX",
                        help="also write each subject's mesh_ee in these meshio formats, e.g. .inp (Abaqus) .msh")
    add_run_options(parser)
    add_regional_stiffness_option(parser)


class BatchProgress:
    """The batch's progress on stderr: a line per finished subject and, on a terminal, a live bar
    of subjects done / failed / running and the elapsed time."""

    def __init__(self, enabled: bool = True):
        import sys

        self.enabled, self.stream = enabled, sys.stderr
        self.tty, self.bar = self.stream.isatty(), ""

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()

    def case_done(self, row: dict, n_done: int, n_total: int) -> None:
        if self.enabled:
            detail = f"{row['time_s']:.1f} s" if row["status"] == STATUS_OK else row["error"]
            clear = "\r\033[K" if self.tty and self.bar else ""
            self._write(f"{clear}[{n_done}/{n_total}] {row['subject']}: {row['status']} ({detail})\n{self.bar}")

    def __call__(self, n_done: int, n_failed: int, n_running: int, n_total: int, elapsed_s: float) -> None:
        if not (self.enabled and self.tty):
            return
        width = 30
        filled, bad = int(width * n_done / n_total), int(width * n_failed / n_total)
        minutes, seconds = divmod(int(elapsed_s), 60)
        self.bar = (f"[{'#' * filled}{'x' * bad}{'.' * (width - filled - bad)}] {n_done} done, {n_failed} failed, "
                    f"{n_running} running of {n_total}  {minutes}:{seconds:02d}")
        self._write(f"\r\033[K{self.bar}")

    def close(self) -> None:
        if self.enabled and self.tty and self.bar:
            self._write("\n")
            self.bar = ""


def _check_regional_stiffness(cases: list[BatchCase], moduli_given: bool, manifest: Path) -> None:
    """Before any case runs: --regional-E needs a stiffness_map cell in every row, and a stiffness
    map needs --regional-E (a batch mixing uniform and regional stiffness is refused, not guessed)."""
    with_map = [c.subject for c in cases if c.stiffness_map is not None]
    if moduli_given and len(with_map) < len(cases):
        missing = [c.subject for c in cases if c.stiffness_map is None]
        raise InputError(f"{manifest}: --regional-E needs a label map in column 'stiffness_map' for every row; "
                         f"none for {', '.join(missing)}")
    if with_map and not moduli_given:
        raise InputError(f"{manifest}: column 'stiffness_map' gives label maps ({', '.join(with_map)}) but no "
                         "moduli: add --regional-E LABEL=KPA, or empty the column")


def batch_command(args: argparse.Namespace) -> int:
    """Run ``lungfereg batch`` from parsed arguments; prints the summary table.

    Returns 0 when every case succeeded, 1 when any failed, 130 when interrupted (Ctrl-C: the
    finished subjects keep their folders, ``--resume`` goes on from them). A bad manifest or bad
    run options raise InputError, which the CLI turns into exit status 2.
    """
    import platform
    import sys

    from .arguments import options_from_args
    from .runner import ProgressBar

    options = options_from_args(args)
    cases = [replace(case, landmarks_frame=args.landmarks_frame) for case in read_manifest(args.manifest)]
    local = args.scheduler is None and args.scheduler_file is None
    workers = 1 if args.workers is None else args.workers
    if workers < 1:
        raise InputError(f"--workers must be at least 1 (got {workers})")
    _check_regional_stiffness(cases, bool(options.regional_moduli_kpa), args.manifest)
    if not local or workers > 1:
        from .cluster import import_distributed

        import_distributed("--workers N (N > 1), --scheduler or --scheduler-file")  # before any output
    quiet = args.quiet
    plan = plan_resume(cases, args.out, options, tuple(args.export_mesh)) if args.resume else None
    if plan is not None and not quiet:
        print(f"resume: {len(plan.current)} of {len(cases)} subjects up to date, {len(plan.redo)} to run",
              file=sys.stderr)
    bar = BatchProgress(not quiet)

    def started(link: str | None) -> None:
        if not quiet:
            print(f"dashboard: {link}" if link else "dashboard: none (pip install bokeh for Dask's dashboard)",
                  file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    in_process = local and workers == 1
    try:
        rows = run_batch(cases, args.out, options, workers=workers, overwrite=args.overwrite,
                         progress=ProgressBar(not quiet) if in_process else None, on_case_done=bar.case_done,
                         export_suffixes=tuple(args.export_mesh), scheduler=args.scheduler,
                         scheduler_file=args.scheduler_file, resume=plan, retries=args.retries,
                         on_progress=bar, on_start=started)
    except KeyboardInterrupt:
        bar.close()
        print("lungfereg batch: interrupted; the unfinished subjects were cancelled and left no output folder, "
              "the finished ones are complete; run again with --resume to go on", file=sys.stderr)
        return 130
    bar.close()
    extra = {"manifest": str(Path(args.manifest).resolve()), "options": asdict(options),
             "workers": workers if local else None, "scheduler": args.scheduler,
             "scheduler_file": None if args.scheduler_file is None else str(args.scheduler_file),
             "resumed": sorted(plan.current) if plan else [], "rerun": plan.redo if plan else {},
             "wall_time_s": round(time.perf_counter() - t0, 3), "python": platform.python_version()}
    csv_path, _ = write_batch_summary(rows, args.out, extra)
    from .cohort_report import write_cohort_report

    write_cohort_report(rows, Path(args.out) / "cohort_report.png")
    print(format_batch_table(rows))
    failed = [r["subject"] for r in rows if r["status"] != STATUS_OK]
    print(f"{len(rows) - len(failed)} of {len(rows)} cases succeeded; summary: {csv_path}"
          + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0
