"""Writing the results of one run into an output folder (the CLI contract of ``lungfereg run``).

Everything is written into a temporary sibling folder that is renamed to the output folder only
when complete, so an interrupted run never leaves a folder that looks finished. Images are on the
reference grid, LPS; meshes are LPS mm.
"""

from __future__ import annotations

import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from . import mesh_io
from .geometry import TENSOR_COMPONENTS
from .io import OWNER_FILE, read_image_box, write_image
from .mesh import TetMesh, boundary_facets
from .pipeline import RegistrationResult
from .threads import thread_budget

log = logging.getLogger(__name__)

#: Most threads writing the output meshes and volumes (within ``threads.thread_budget``). Each
#: volume writer holds one volume and its SimpleITK copy (0.7 GB on an 86 M-voxel grid), hence the cap.
VOLUME_WRITERS = 4


def tet_region_labels(mesh: TetMesh, result: RegistrationResult) -> np.ndarray:
    """Per-tet region code: the largest code of the tet's boundary facets, -1 for interior tets."""
    _, owner = boundary_facets(mesh.tets)
    labels = np.full(mesh.n_tets, -1, dtype=np.int32)
    np.maximum.at(labels, owner, result.facet_regions.astype(np.int32))
    return labels


def _volumes(result: RegistrationResult) -> list[tuple[str, Callable[[], np.ndarray], bool]]:
    """(file name, function building the array (k, j, i[, 3]), is_vector) of every output volume.
    The strain volumes are built from the compact cell fields only when written, then freed."""
    def cells(name: str) -> Callable[[], np.ndarray]:
        return lambda: result.grid_strain[name].astype(np.float32, copy=False)

    volumes = [("displacement.nii.gz", lambda: result.grid_displacement.astype(np.float32, copy=False), True)]
    volumes += [(f"strain_{name}.nii.gz", cells(name), False) for name in TENSOR_COMPONENTS]
    volumes += [("jacobian.nii.gz", cells("J"), False)]
    volumes += [(f"principal_strain_{name[1]}.nii.gz", cells(name), False) for name in ("e1", "e2", "e3")]
    volumes += [(f"green_lagrange_{c}.nii.gz", cells(f"E_{c}"), False) for c in TENSOR_COMPONENTS
                if f"E_{c}" in result.grid_strain]
    volumes += [("stress_mean.nii.gz", cells("stress_mean"), False),
                ("stress_von_mises.nii.gz", cells("von_mises"), False)]
    volumes += [("lung_mask.nii.gz", lambda: result.grid_lung_mask.astype(np.uint8), False)]
    return volumes


def write_run_outputs(result: RegistrationResult, folder: Path, figure_extras: dict | None = None,
                      export_suffixes: tuple[str, ...] = (), ct: np.ndarray | str | os.PathLike | None = None) -> None:
    """Write every file of the CLI contract into ``folder`` (which must exist); with
    export_suffixes (e.g. ".inp", ".msh") also mesh_ee<suffix> through meshio; with landmarks also
    landmarks.csv (``landmarks.write_landmarks_csv``). ct: the EE CT that report.png and
    report.html draw the maps over, an array (k, j, i) on the reference grid or the path of its
    file (only the box around the lung is read from it); None: over the lung mask.

    The meshes and the volumes are written by ``VOLUME_WRITERS`` threads while this one draws the
    report: SimpleITK and VTK release the GIL while they compress, which is most of the output
    time on a clinical grid (18 volumes of 86 M voxels: 16 s in one thread), and the report is
    matplotlib's Python. Phantom outputs: 2.4 -> 1.7 s (median of 4) against the meshes written
    first and the report after the volumes. The displacement volume is written first, alone: with
    its SimpleITK copy it is six scalar volumes' worth, and beside the other writers and the report
    it set the run's peak (a 512 x 512 x 600 grid: 8.4 GB)."""
    from . import report

    folder = Path(folder)
    geometry = result.reference_geometry

    def write_volume(name: str, build: Callable[[], np.ndarray], is_vector: bool) -> None:
        write_image(folder / name, build(), geometry, is_vector=is_vector)

    volumes = _volumes(result)
    for volume in (v for v in volumes if v[2]):  # the displacement (3 components and their copy) alone: the peak
        write_volume(*volume)
    scalars = [v for v in volumes if not v[2]]
    with ThreadPoolExecutor(max_workers=thread_budget(VOLUME_WRITERS), thread_name_prefix="lungfereg-writer") as pool:
        pending = [pool.submit(_write_meshes, result, folder, export_suffixes)]
        pending += [pool.submit(write_volume, *volume) for volume in scalars]
        try:
            background = partial(read_image_box, ct) if isinstance(ct, (str, os.PathLike)) else ct
            report.write_report(result, folder / "report.png", extras=figure_extras, ct=background)
        except BaseException:
            for job in pending:
                job.cancel()  # the writers not yet started; leaving the pool waits for the others
            raise
        for job in pending:
            job.result()  # re-raises the error of a failed writer
    if result.landmarks is not None:
        from .landmarks import write_landmarks_csv

        write_landmarks_csv(folder / "landmarks.csv", result.landmarks, result.landmark_residuals)
    if result.frames:
        _write_frames(result, folder)
    summary = dict(result.summary)
    summary["files"] = sorted({p.name for p in folder.iterdir() if p.name != OWNER_FILE} | {"summary.json"})
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))


def _write_frames(result: RegistrationResult, folder: Path) -> None:
    """frames/ (``frame_files.write_frames``) inside the run folder, before its rename."""
    from .frame_files import write_frames
    from .pipeline import FILL_MARGIN_MM

    model = "neo-hookean" if result.summary["options"]["material"] == "neo-hookean" else "linear"
    write_frames(folder / "frames", result.ee_mesh, result.frames, result.summary["frames"],
                 result.reference_geometry, FILL_MARGIN_MM, model,
                 strain_volumes=result.summary["options"]["strain_volumes"])


def _write_meshes(result: RegistrationResult, folder: Path, export_suffixes: tuple[str, ...]) -> None:
    """The EE and predicted EI meshes (VTU, and any meshio exports) and the three surfaces (VTP)."""
    mesh = result.ee_mesh
    cell_data = {name: value for name, value in result.element_strain.items()}
    cell_data["region"] = tet_region_labels(mesh, result)
    if result.element_youngs_modulus_kpa is not None:
        cell_data["youngs_modulus_kPa"] = result.element_youngs_modulus_kpa
    point_data = {"displacement": result.displacement}
    mesh_io.write_vtu(folder / "mesh_ee.vtu", mesh, point_data, cell_data)
    mesh_io.write_vtu(folder / "mesh_ei_predicted.vtu", TetMesh(mesh.points + result.displacement, mesh.tets),
                      point_data, cell_data)
    for suffix in export_suffixes:
        mesh_io.export_mesh(folder / f"mesh_ee{suffix}", mesh, point_data, cell_data)
    nodes = result.boundary_nodes
    local = np.searchsorted(nodes, result.facets)
    length = result.summary["surface_error"]["characteristic_length_mm"]
    node_real = np.ones(len(nodes), bool) if result.surface_node_real is None else result.surface_node_real
    ei_real = (np.ones(len(result.ei_surface_points), bool) if result.ei_surface_real is None
               else result.ei_surface_real)
    mesh_io.write_vtp(folder / "surface_error.vtp", (mesh.points + result.displacement)[nodes], local,
                      {"distance_mm": result.surface_distance_mm,
                       "distance_percent": 100.0 * result.surface_distance_mm / length,
                       "real_surface": node_real.astype(np.uint8)})
    mesh_io.write_vtp(folder / "boundary_regions.vtp", mesh.points[nodes], local, {},
                      cell_data={"region": result.facet_regions.astype(np.int32)})
    mesh_io.write_vtp(folder / "surface_ei.vtp", result.ei_surface_points, result.ei_surface_triangles,
                      {"real_surface": ei_real.astype(np.uint8)})


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
