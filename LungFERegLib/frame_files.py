"""The ``frames/`` folder of a run (README, *Frames*): one sub-folder per frame with its
displacement, strain components and J on the reference grid (as the main outputs), the EE lung
mask (so that a frame folder is itself an FE folder for ``lungfereg compare``) and the predicted
mesh, and the table (frames.json, frames.csv) and a ParaView time series (mesh.pvd).

Written inside the run's temporary folder, so it is part of the run's atomic rename. Images on
the reference grid in LPS, (k, j, i[, 3]); meshes LPS mm.
"""

from __future__ import annotations

import csv
import json
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from . import mesh_io, resample
from .frames import TABLE_COLUMNS, Frame
from .geometry import TENSOR_COMPONENTS, ImageGeometry
from .io import write_image
from .mesh import TetMesh
from .progress import Progress
from .threads import thread_budget

log = logging.getLogger(__name__)

#: volume file of each per-tet field of a frame
FRAME_VOLUMES = {**{c: f"strain_{c}.nii.gz" for c in TENSOR_COMPONENTS}, "J": "jacobian.nii.gz"}
#: threads writing one frame's volumes (each holds one volume)
FRAME_WRITERS = 4


def gridded_frames(mesh: TetMesh, frames: list[Frame], geometry: ImageGeometry, fill_margin_mm: float,
                   fields=tuple(FRAME_VOLUMES), convert=None, strain_volumes: str = "nodal"):
    """Yield (frame, inside (k, j, i) bool, displacement (k, j, i, 3) float32 LPS mm, the per-tet
    ``fields`` as float32 volumes built on lookup) for each frame on ``geometry``. The voxel centres
    are located in the EE mesh once; each frame's displacement is interpolated there and filled
    outside the lung like the main output (nearest lung voxel within fill_margin_mm of the lung's
    box); one frame is on the grid at a time. convert: applied to the {field: (m,)} dict first (e.g.
    ``slicer_adapter.strain_to_ras``). strain_volumes: "nodal" (the per-tet values averaged at the
    nodes and interpolated, ``resample.nodal_average``) or "element" (each voxel its tet's value),
    as ``pipeline.STRAIN_VOLUMES``."""
    shape = tuple(geometry.array_shape)
    flat, tet, weights = resample.locate_inside(mesh, geometry)
    inside = np.zeros(shape, dtype=bool)
    inside.reshape(-1)[flat] = True
    margin = int(np.ceil(fill_margin_mm / min(geometry.spacing)))
    for frame in frames:
        grid_u = resample.interpolate_inside(mesh, frame.displacement, shape, flat, tet, weights, np.float32)
        grid_u = resample.fill_outside_nearest(grid_u, inside, geometry, box_margin=margin)
        values = {c: frame.element_strain[c] for c in fields}
        cells = resample.gridded_cell_fields(mesh, shape, flat, tet, weights, convert(values) if convert else values,
                                             np.float32, recover=strain_volumes == "nodal")
        yield frame, inside, grid_u, cells
        del grid_u, cells


def write_frames(folder: Path, mesh: TetMesh, frames: list[Frame], table: list[dict], geometry: ImageGeometry,
                 fill_margin_mm: float, model: str, progress: Progress = None,
                 strain_volumes: str = "nodal") -> list[Path]:
    """Write ``folder`` (created) with frame_NN/ for every frame, frames.json, frames.csv and
    mesh.pvd. The voxel centres are located in the EE mesh once; each frame's displacement is
    interpolated there and filled outside the lung like the main output (nearest lung voxel within
    fill_margin_mm of the lung's box; ``gridded_frames``). One frame is held on the grid at a time.
    Returns the files."""
    folder = Path(folder)
    folder.mkdir()
    written = []
    with ThreadPoolExecutor(max_workers=thread_budget(FRAME_WRITERS), thread_name_prefix="lungfereg-frames") as pool:
        for n, (frame, inside, grid_u, cells) in enumerate(gridded_frames(mesh, frames, geometry, fill_margin_mm,
                                                                          strain_volumes=strain_volumes),
                                                           start=1):
            sub = folder / frame.dir
            sub.mkdir()
            jobs = [pool.submit(write_image, sub / "displacement.nii.gz", grid_u, geometry, True),
                    pool.submit(write_image, sub / "lung_mask.nii.gz", inside.astype(np.uint8), geometry, False)]
            jobs += [pool.submit(lambda c=c, name=name: write_image(sub / name, cells[c], geometry, False))
                     for c, name in FRAME_VOLUMES.items()]
            jobs.append(pool.submit(mesh_io.write_vtu, sub / "mesh_predicted.vtu",
                                    TetMesh(mesh.points + frame.displacement, mesh.tets),
                                    {"displacement": frame.displacement},
                                    {c: frame.element_strain[c] for c in FRAME_VOLUMES}))
            written += [job.result() for job in jobs]
            if progress is not None:
                progress(n / len(frames), f"frame {n}/{len(frames)} written")
    (folder / "frames.json").write_text(json.dumps({"frame": "LPS", "model": model, "frames": table}, indent=2))
    with open(folder / "frames.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=TABLE_COLUMNS)
        writer.writeheader()
        writer.writerows(table)
    write_pvd(folder / "mesh.pvd", [("../mesh_ee.vtu", 0.0)] +
              [(f"{row['dir']}/mesh_predicted.vtu", row["volume_fraction"]) for row in table])
    return written + [folder / "frames.json", folder / "frames.csv", folder / "mesh.pvd"]


def write_pvd(path: Path, datasets: list[tuple[str, float]]) -> Path:
    """A ParaView collection (time series): datasets (relative file, time), the time here the
    frame's volume fraction (0 = EE, 1 = EI)."""
    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
    lines += [f'    <DataSet timestep="{time:.6f}" part="0" file={quoteattr(name)}/>'
              for name, time in sorted(datasets, key=lambda d: d[1])]
    lines += ["  </Collection>", "</VTKFile>", ""]
    Path(path).write_text("\n".join(lines))
    return Path(path)
