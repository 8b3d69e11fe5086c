"""Tet meshes (.vtu) and triangle surfaces (.vtp) with fields, as VTK XML files.

Coordinates in the files are LPS millimetres. Each file carries a field-data string array
``SPACE`` = ``"LPS"``, the tag 3D Slicer itself writes into .vtu/.vtp files and reads back
(``vtkMRMLModelStorageNode``), so Slicer loads the files in the right place. On reading, a file
tagged ``SPACE=RAS`` has x and y of its points and of every 3-component array negated (logged);
untagged files are taken as LPS, which is also what Slicer assumes.

Arrays: an (n,) field is stored as a 1-component array, an (n, c) field as a c-component array,
so a displacement (n, 3) is a vector in ParaView and Slicer (it is also set as the active
vectors). Writes are atomic: a temporary file in the same folder, then ``os.replace``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
from vtkmodules.util import numpy_support

from . import vtk_imports as vtk
from .io import InputError, atomic_file
from .mesh import TetMesh, tet_signed_volumes
from .surfaces import from_polydata, to_polydata

log = logging.getLogger(__name__)

SPACE_TAG = "SPACE"
SPACE_VALUE = "LPS"


def to_unstructured_grid(points: np.ndarray, tets: np.ndarray) -> vtk.vtkUnstructuredGrid:
    """Tet mesh (points (n, 3), tets (m, 4) node indices) -> ``vtkUnstructuredGrid`` of VTK_TETRA
    cells; coordinates are copied unchanged (whatever frame they are in)."""
    vtk_points = vtk.vtkPoints()
    vtk_points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    cells = vtk.vtkCellArray()
    offsets = np.arange(0, 4 * tets.shape[0] + 1, 4, dtype=np.int64)
    cells.SetData(numpy_support.numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_support.numpy_to_vtkIdTypeArray(np.ascontiguousarray(tets, dtype=np.int64).ravel(), deep=True))
    grid = vtk.vtkUnstructuredGrid()
    grid.SetPoints(vtk_points)
    grid.SetCells(vtk.VTK_TETRA, cells)
    return grid


def _add_arrays(attributes: vtk.vtkDataSetAttributes, fields: dict[str, np.ndarray] | None, count: int,
                what: str) -> None:
    for name, values in (fields or {}).items():
        values = np.asarray(values)
        if values.ndim not in (1, 2) or values.shape[0] != count:
            raise InputError(f"{what} field {name!r} must have shape ({count},) or ({count}, c), got {values.shape}")
        if values.dtype == bool:
            values = values.astype(np.uint8)
        array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values), deep=True)
        array.SetName(name)
        attributes.AddArray(array)


def _set_active_vectors(attributes: vtk.vtkDataSetAttributes) -> None:
    names = [attributes.GetArrayName(a) for a in range(attributes.GetNumberOfArrays())
             if attributes.GetArray(a).GetNumberOfComponents() == 3]
    if names:
        attributes.SetActiveVectors("displacement" if "displacement" in names else names[0])


def _tag_space(data: vtk.vtkDataObject) -> None:
    space = vtk.vtkStringArray()
    space.SetName(SPACE_TAG)
    space.InsertNextValue(SPACE_VALUE)
    data.GetFieldData().AddArray(space)


def _write_atomic(writer: vtk.vtkXMLWriter, data: vtk.vtkDataObject, path: Path) -> Path:
    path = Path(path)
    with atomic_file(path) as tmp:
        writer.SetInputData(data)
        writer.SetFileName(tmp)
        writer.SetDataModeToAppended()
        writer.SetCompressorTypeToZLib()
        if writer.Write() != 1:
            raise OSError(f"{path}: VTK could not write the file")
    return path


def _read_arrays(attributes: vtk.vtkDataSetAttributes) -> dict[str, np.ndarray]:
    out = {}
    for a in range(attributes.GetNumberOfArrays()):
        array = attributes.GetArray(a)
        if array is None:  # string or other non-numeric arrays
            continue
        values = numpy_support.vtk_to_numpy(array).copy()
        out[attributes.GetArrayName(a)] = values
    return out


def _file_space(data: vtk.vtkDataObject) -> str:
    tag = data.GetFieldData().GetAbstractArray(SPACE_TAG)
    if tag is None or tag.GetNumberOfValues() == 0:
        return "LPS"
    return str(tag.GetValue(0)).upper()


def _read(reader: vtk.vtkXMLReader, path: Path) -> vtk.vtkDataObject:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if not reader.CanReadFile(str(path)):
        raise InputError(f"{path}: not a VTK XML {path.suffix} file")
    reader.SetFileName(str(path))
    reader.Update()
    return reader.GetOutput()


def _to_lps(points: np.ndarray, point_data: dict, cell_data: dict, space: str, path: Path):
    if space == "LPS":
        return points, point_data, cell_data
    if space != "RAS":
        raise InputError(f"{path}: unknown {SPACE_TAG}={space!r}; expected LPS or RAS")
    log.warning("%s is tagged SPACE=RAS: negating x, y of points and of 3-component arrays", path)
    flip = np.array([-1.0, -1.0, 1.0])
    for fields in (point_data, cell_data):
        for name, values in fields.items():
            if values.ndim == 2 and values.shape[1] == 3:
                fields[name] = values * flip
    return points * flip, point_data, cell_data


def write_vtu(path: str | os.PathLike, mesh: TetMesh, point_data: dict[str, np.ndarray] | None = None,
              cell_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write a tet mesh (LPS mm) with node fields (n,) / (n, c) and tet fields (m,) / (m, c) to a
    VTK XML .vtu file, tagged SPACE=LPS. Atomic. Returns the path."""
    grid = to_unstructured_grid(np.asarray(mesh.points, dtype=float), np.asarray(mesh.tets, dtype=np.int64))
    _add_arrays(grid.GetPointData(), point_data, mesh.n_nodes, "point")
    _add_arrays(grid.GetCellData(), cell_data, mesh.n_tets, "cell")
    _set_active_vectors(grid.GetPointData())
    _tag_space(grid)
    return _write_atomic(vtk.vtkXMLUnstructuredGridWriter(), grid, Path(path))


def read_vtu(path: str | os.PathLike) -> tuple[TetMesh, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Read a .vtu tet mesh. Returns (TetMesh in LPS mm with positive tets, point fields
    name -> (n,) / (n, c), cell fields name -> (m,) / (m, c)). Non-tet cells raise InputError."""
    path = Path(path)
    grid = _read(vtk.vtkXMLUnstructuredGridReader(), path)
    if grid.GetNumberOfCells() == 0:
        raise InputError(f"{path}: the mesh has no cells")
    types = grid.GetCellTypes()  # a vtkUnsignedCharArray from VTK 9.6, a vtkCellTypes before
    if not isinstance(types, vtk.vtkDataArray):
        types = grid.GetCellTypesArray()
    types = numpy_support.vtk_to_numpy(types)
    if np.any(types != vtk.VTK_TETRA):
        raise InputError(f"{path}: only linear tetrahedra are supported, found VTK cell types {sorted(set(types.tolist()))}")
    tets = numpy_support.vtk_to_numpy(grid.GetCells().GetConnectivityArray()).astype(np.int64).reshape(-1, 4)
    points = numpy_support.vtk_to_numpy(grid.GetPoints().GetData()).astype(float)
    point_data = _read_arrays(grid.GetPointData())
    cell_data = _read_arrays(grid.GetCellData())
    points, point_data, cell_data = _to_lps(points, point_data, cell_data, _file_space(grid), path)
    negative = tet_signed_volumes(points, tets) < 0
    if negative.any():
        log.info("%s: reordering %d negatively oriented tets", path, int(negative.sum()))
        tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    return TetMesh(points=points, tets=tets), point_data, cell_data


def write_vtp(path: str | os.PathLike, points: np.ndarray, triangles: np.ndarray,
              point_data: dict[str, np.ndarray] | None = None,
              cell_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write a triangle surface (points (p, 3) LPS mm, triangles (t, 3)) with point fields
    (p,) / (p, c) and triangle fields (t,) / (t, c) to a VTK XML .vtp file, tagged SPACE=LPS.
    Atomic. Returns the path."""
    polydata = to_polydata(points, triangles)
    _add_arrays(polydata.GetPointData(), point_data, polydata.GetNumberOfPoints(), "point")
    _add_arrays(polydata.GetCellData(), cell_data, polydata.GetNumberOfCells(), "cell")
    _set_active_vectors(polydata.GetPointData())
    _tag_space(polydata)
    return _write_atomic(vtk.vtkXMLPolyDataWriter(), polydata, Path(path))


def read_vtp(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Read a .vtp triangle surface. Returns (points (p, 3) LPS mm, triangles (t, 3) int64,
    point fields name -> (p,) / (p, c), triangle fields name -> (t,) / (t, c)).
    Surfaces with non-triangle cells raise InputError (their cell fields would not line up)."""
    path = Path(path)
    polydata = _read(vtk.vtkXMLPolyDataReader(), path)
    if polydata.GetNumberOfPoints() == 0:
        raise InputError(f"{path}: the surface has no points")
    n_cells = polydata.GetNumberOfCells()
    points, triangles = from_polydata(polydata)
    if triangles.shape[0] != n_cells:
        raise InputError(f"{path}: only triangle surfaces are supported ({n_cells} cells, "
                         f"{triangles.shape[0]} triangles after triangulation); triangulate it first")
    point_data = _read_arrays(polydata.GetPointData())
    cell_data = _read_arrays(polydata.GetCellData())
    points, point_data, cell_data = _to_lps(points, point_data, cell_data, _file_space(polydata), path)
    return points, triangles, point_data, cell_data


def export_format(suffix: str) -> str:
    """The meshio format written for a file suffix; InputError for a suffix meshio cannot write."""
    import meshio

    if suffix not in meshio.extension_to_filetypes:
        raise InputError(f"meshio cannot write '{suffix}' files; use e.g. .msh, .inp, .xdmf or .vtk")
    return {".msh": "gmsh"}.get(suffix, meshio.extension_to_filetypes[suffix][0])


def export_mesh(path: str | os.PathLike, mesh: TetMesh, point_data: dict[str, np.ndarray] | None = None,
                cell_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write the tet mesh (LPS mm) in a format meshio knows, chosen by the file suffix (``.msh``
    gmsh, ``.inp`` Abaqus, ``.xdmf``, ``.vtk``, ``.med`` ...), for use in other FE software. Fields
    that the format cannot hold are dropped by meshio. Atomic."""
    import meshio

    path = Path(path)
    file_format = export_format(path.suffix)
    out = meshio.Mesh(mesh.points, [("tetra", mesh.tets)],
                      point_data={k: np.asarray(v) for k, v in (point_data or {}).items()},
                      cell_data={k: [np.asarray(v)] for k, v in (cell_data or {}).items()})
    with atomic_file(path) as tmp:
        meshio.write(tmp, out, file_format=file_format)
    return path
