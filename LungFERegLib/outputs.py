"""Writing the results of one run into an output folder (the CLI contract of ``lungfereg run``).

Everything is written into a temporary sibling folder that is renamed to the output folder only
when complete, so an interrupted run never leaves a folder that looks finished. Images are on the
reference grid, LPS; meshes are LPS mm.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from . import mesh_io
from .geometry import TENSOR_COMPONENTS
from .io import write_image
from .mesh import TetMesh, boundary_facets
from .pipeline import RegistrationResult

log = logging.getLogger(__name__)


def tet_region_labels(mesh: TetMesh, result: RegistrationResult) -> np.ndarray:
    """Per-tet region code: the largest code of the tet's boundary facets, -1 for interior tets."""
    _, owner = boundary_facets(mesh.tets)
    labels = np.full(mesh.n_tets, -1, dtype=np.int32)
    np.maximum.at(labels, owner, result.facet_regions.astype(np.int32))
    return labels


def write_run_outputs(result: RegistrationResult, folder: Path, figure_extras: dict | None = None,
                      export_suffixes: tuple[str, ...] = ()) -> None:
    """Write every file of the CLI contract into ``folder`` (which must exist); with
    export_suffixes (e.g. ".inp", ".msh") also mesh_ee<suffix> through meshio."""
    from . import report

    folder = Path(folder)
    geometry = result.reference_geometry

    def volume(name: str) -> np.ndarray:  # built now (GriddedCellFields), written, then freed
        return result.grid_strain[name].astype(np.float32, copy=False)

    write_image(folder / "displacement.nii.gz", result.grid_displacement.astype(np.float32, copy=False), geometry,
                is_vector=True)
    for name in TENSOR_COMPONENTS:
        write_image(folder / f"strain_{name}.nii.gz", volume(name), geometry)
    write_image(folder / "jacobian.nii.gz", volume("J"), geometry)
    for name in ("e1", "e2", "e3"):
        write_image(folder / f"principal_strain_{name[1]}.nii.gz", volume(name), geometry)
    for name in (f"E_{c}" for c in TENSOR_COMPONENTS):
        if name in result.grid_strain:
            write_image(folder / f"green_lagrange_{name[2:]}.nii.gz", volume(name), geometry)
    write_image(folder / "lung_mask.nii.gz", result.grid_lung_mask.astype(np.uint8), geometry)

    mesh = result.ee_mesh
    cell_data = {name: value for name, value in result.element_strain.items()}
    cell_data["region"] = tet_region_labels(mesh, result)
    point_data = {"displacement": result.displacement}
    mesh_io.write_vtu(folder / "mesh_ee.vtu", mesh, point_data, cell_data)
    mesh_io.write_vtu(folder / "mesh_ei_predicted.vtu", TetMesh(mesh.points + result.displacement, mesh.tets),
                      point_data, cell_data)
    for suffix in export_suffixes:
        mesh_io.export_mesh(folder / f"mesh_ee{suffix}", mesh, point_data, cell_data)
    nodes = result.boundary_nodes
    local = np.searchsorted(nodes, result.facets)
    length = result.summary["surface_error"]["characteristic_length_mm"]
    mesh_io.write_vtp(folder / "surface_error.vtp", (mesh.points + result.displacement)[nodes], local,
                      {"distance_mm": result.surface_distance_mm,
                       "distance_percent": 100.0 * result.surface_distance_mm / length})
    mesh_io.write_vtp(folder / "boundary_regions.vtp", mesh.points[nodes], local, {},
                      cell_data={"region": result.facet_regions.astype(np.int32)})
    mesh_io.write_vtp(folder / "surface_ei.vtp", result.ei_surface_points, result.ei_surface_triangles, {})
    summary = dict(result.summary)
    summary["files"] = sorted(p.name for p in folder.iterdir()) + ["report.png", "summary.json"]
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    report.write_report(result, folder / "report.png", extras=figure_extras)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
