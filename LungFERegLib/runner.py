"""One case from files to an output folder: read the inputs, ``pipeline.register``, write the
outputs atomically. ``lungfereg run``, ``demo`` and every ``batch`` worker call ``run_case``.

Paths are files on disk; the library reads and writes LPS (ITK) images (README, *Outputs*).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from .io import InputError


@dataclass(frozen=True)
class CaseInputs:
    """The input files of one case (None: not given). ee, ei: lung masks (any non-zero voxel, or
    the ``*_label`` value); ct: the reference image whose grid the outputs use, and the EE CT of the
    image step; ct_ei: the EI CT; fixed, diaphragm: region masks; stiffness_map: an integer label
    image for ``options.regional_moduli_kpa``; landmarks_ee, landmarks_ei: matched points (CSV,
    .mrk.json or .fcsv, ``landmarks.read_landmarks``), CSV files in ``landmarks_frame`` (lps or ras)."""

    ee: Path
    ei: Path
    ct: Path | None = None
    ct_ei: Path | None = None
    fixed: Path | None = None
    diaphragm: Path | None = None
    stiffness_map: Path | None = None
    ee_label: int | None = None
    ei_label: int | None = None
    fixed_label: int | None = None
    landmarks_ee: Path | None = None
    landmarks_ei: Path | None = None
    landmarks_frame: str = "lps"

    def paths(self) -> dict[str, Path | None]:
        """name -> path of every input file (the labels and the landmark frame left out), in field order."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if not f.name.endswith("_label") and f.name != "landmarks_frame"}


def provenance(inputs: CaseInputs, options, export_suffixes: tuple[str, ...] = ()) -> dict:
    """What a run's outputs are made from, JSON-ready, for ``lungfereg batch --resume``: each input
    file's resolved path, size and mtime (ns; None for a file that cannot be read), the labels and
    the landmark files' frame, the options and the export formats. Recorded in summary.json as ``provenance``."""
    files = {}
    for name, path in inputs.paths().items():
        if path is not None:
            try:
                stat = Path(path).stat()
                files[name] = {"path": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}
            except OSError:
                files[name] = None
    labels = {f.name: getattr(inputs, f.name) for f in fields(inputs)
              if f.name.endswith("_label") or f.name == "landmarks_frame"}  # how the files are read
    record = {"files": files, "labels": labels, "options": asdict(options), "export_suffixes": sorted(export_suffixes)}
    return json.loads(json.dumps(record))  # tuples as lists: equal to the record read back


class ProgressBar:
    """A text progress bar on stderr (one line per stage when stderr is not a terminal)."""

    def __init__(self, enabled: bool = True):
        self.enabled, self.tty = enabled, sys.stderr.isatty()
        self.last_stage, self.t0 = None, time.perf_counter()

    def __call__(self, fraction: float, message: str) -> None:
        if not self.enabled:
            return
        if self.tty:
            filled = int(30 * fraction)
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {100 * fraction:5.1f}% {message[:60]:<60}")
            if fraction >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
        else:
            stage = message.split(":")[0]
            if stage != self.last_stage:
                self.last_stage = stage
                sys.stderr.write(f"[{100 * fraction:5.1f}% {time.perf_counter() - self.t0:6.1f} s] {stage}\n")


def run_case(inputs: CaseInputs, out: Path, options, overwrite: bool = False, progress=None, figure_extras=None,
             export_suffixes: tuple[str, ...] = ()):
    """Read ``inputs``, run the pipeline with ``options`` (``pipeline.RegistrationOptions``), write
    the output folder ``out`` atomically (never over a non-empty one unless ``overwrite``). Returns
    the ``RegistrationResult``. figure_extras(result): extra panels of the picture report;
    export_suffixes: also write mesh_ee in these meshio formats."""
    from . import io, outputs, pipeline
    from .landmarks import read_landmark_pairs
    from .mesh_io import export_format

    ee, ei, ct, ct_ei = inputs.ee, inputs.ei, inputs.ct, inputs.ct_ei
    fixed, diaphragm, stiffness_map = inputs.fixed, inputs.diaphragm, inputs.stiffness_map
    if options.fine == "image" and (ct is None or ct_ei is None):
        raise InputError("--fine image needs the EE CT (--ct) and the EI CT (--ct-ei)")
    if (inputs.landmarks_ee is None) != (inputs.landmarks_ei is None):
        raise InputError("landmarks come in pairs: give both --landmarks-ee and --landmarks-ei, or neither")
    landmarks = (None if inputs.landmarks_ee is None else
                 read_landmark_pairs(inputs.landmarks_ee, inputs.landmarks_ei, inputs.landmarks_frame))
    for suffix in export_suffixes:
        export_format(suffix)
    record = provenance(inputs, options, export_suffixes)  # before reading: a file changed meanwhile is redone
    use_images = options.fine == "image" or (options.fine == "auto" and ct is not None and ct_ei is not None)
    tmp = io.prepare_output_folder(out, overwrite, list(inputs.paths().values()))
    heartbeat = io.owner_heartbeat(tmp)

    def report(fraction: float, message: str) -> None:
        heartbeat()
        if progress is not None:
            progress(fraction, message)

    try:
        ee_mask, ee_geometry = io.read_mask(ee, inputs.ee_label)
        ei_mask, ei_geometry = io.read_mask(ei, inputs.ei_label)
        fixed_mask = fixed_geometry = diaphragm_mask = diaphragm_geometry = None
        images = {}
        if fixed is not None:
            fixed_mask, fixed_geometry = io.read_mask(fixed, inputs.fixed_label)
        if diaphragm is not None:
            diaphragm_mask, diaphragm_geometry = io.read_mask(diaphragm)
        reference = io.geometry_of_file(ct) if ct is not None else ee_geometry
        if stiffness_map is not None:
            images["stiffness_labels"], images["stiffness_geometry"] = io.read_label_image(stiffness_map)
        if use_images:
            images["ee_ct"], _ = io.read_image(ct)
            images["ei_ct"], images["ei_ct_geometry"] = io.read_image(ct_ei)
        result = pipeline.register(ee_mask, ee_geometry, ei_mask, ei_geometry, options,
                                   fixed_mask=fixed_mask, fixed_geometry=fixed_geometry,
                                   reference_geometry=reference, progress=report,
                                   diaphragm_mask=diaphragm_mask, diaphragm_geometry=diaphragm_geometry,
                                   landmarks=landmarks, **images)
        result.summary["inputs"] = {name: str(path) if path else None for name, path in inputs.paths().items()}
        result.summary["provenance"] = record
        outputs.write_run_outputs(result, tmp, figure_extras=figure_extras(result) if figure_extras else None,
                                  export_suffixes=export_suffixes, ct=images.get("ee_ct", ct))  # the report's background
        io.commit_output_folder(tmp, out)
        return result
    finally:
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
