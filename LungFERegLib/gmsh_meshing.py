"""Graded tetrahedral meshes of a lung mask with gmsh (optional backend of ``meshing.mesh_mask``).

A uniform lattice cannot hold a wedge thinner than its spacing (the tips of the costophrenic
recesses), so its boundary misses the EI surface there by up to ~20 mm at the default size, and
refining it everywhere costs ~1 M tets for a 3-point gain. A graded mesh puts small elements only
at the boundary: here the surface is the zero set of the mask's smoothed level set (as for the
stuffing mesher), contoured with triangles of the surface size and kept as gmsh's boundary mesh;
gmsh's HXT Delaunay mesher (Marot, Pellerin & Remacle 2019) fills the inside with a size that
grows linearly from the surface size at the boundary to the interior size at a depth of
``GRADING_DEPTH`` interior sizes. Unlike the stuffing mesher there is no angle guarantee: the
interior nodes of tets below ``MIN_ANGLE_DEG`` are moved (``meshing.relax_slivers``), and only
where that leaves one below the bar does gmsh's Netgen optimiser run (it swaps and splits, which
the relaxation cannot, but it costs 10-13 s on ~180 k tets): on the EE masks of COPD 1-3 at the
default sizes HXT and the relaxation reach 10.2-10.8 degrees in 4.5-4.8 s, on N25 three tets stay
at 4.7 degrees and the optimiser then brings them to 10.5.

gmsh (https://gmsh.info, PyPI package ``gmsh``) is GPL-2+; LungFEReg is BSD and does not depend on
it: it is imported only when this backend is asked for.

Conventions: mask boolean (k, j, i) on an ``ImageGeometry``; points (n, 3) LPS mm; tets (m, 4)
node indices, positively oriented.
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np

from . import masks, surfaces
from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, node_components, tet_signed_volumes
from .meshing import dihedral_angles_deg, relax_slivers

log = logging.getLogger(__name__)

#: The element size reaches the interior size this many interior sizes deep into the lung.
GRADING_DEPTH = 3.0
#: gmsh's 3D algorithm: 10 = HXT (Delaunay with its own optimiser; on a COPD lung with 3 mm surface
#: triangles 3x faster than the classic Delaunay (1), whose worst tet is 0.8 degrees). It runs on
#: one thread: with more, HXT's result depends on the thread timing (172 738 or 172 835 tets for
#: the same COPD 1 mask); with one it is reproducible, for 10 % more meshing time.
ALGORITHM_3D = 10
#: The bar on the smallest dihedral angle (degrees) that the mesh must clear.
MIN_ANGLE_DEG = 10.0
#: The optimiser run when HXT and ``meshing.relax_slivers`` leave a tet below ``MIN_ANGLE_DEG``:
#: one pass of gmsh's Netgen optimiser. Run on every mesh (before 2026-12-24) it gave worst angles
#: on the EE masks of N25 / COPD 1-3 of 10.5 / 10.0 / 11.5 / 8.3 degrees with 0 / 1 / 0 / 2 tets
#: below 10 (HXT alone: 4.7 / 9.7 / 9.5 / 9.4 with 9 / 3 / 2 / 2), for 10-13 s more (4.5-4.8 s ->
#: 15-18 s for 160-190 k tets). What stays below 10 degrees has a boundary edge: a surface crease
#: the optimiser may not move.
OPTIMISER = "Netgen"


def _import_gmsh():
    try:
        import gmsh
    except ImportError:
        raise InputError("the gmsh mesher needs the gmsh package (GPL-2+), which is not installed: "
                         "pip install gmsh (in Slicer's Python console: slicer.util.pip_install('gmsh')), "
                         "or use the default mesher (stuffing)") from None
    except OSError as error:  # the wheel's libgmsh needs a few system libraries (libGLU, libXcursor, libXft)
        raise InputError(f"the gmsh package is installed but its library does not load ({error}); install the "
                         "missing system library or use the default mesher (stuffing)") from None
    return gmsh


def _volume_shells(points: np.ndarray, triangles: np.ndarray, min_volume_mm3: float) -> list:
    """The closed shells (connected pieces) of a watertight surface that enclose at least
    ``min_volume_mm3``, each as (points, triangles) over its own vertices. Smoothing can cut a
    thin appendage off a lung: a piece big enough for tets is meshed as a volume of its own (as
    the stuffing mesher would), a smaller speck is dropped, since gmsh fails on it (COPD 3's EI
    surface at 2.3 mm had a 0.2 mm^3 shell of 24 triangles)."""
    _, label = node_components(len(points), triangles)
    shells = []
    for piece in np.unique(label[triangles[:, 0]]):
        own = triangles[label[triangles[:, 0]] == piece]
        used, local = np.unique(own, return_inverse=True)
        volume = surfaces.enclosed_volume(points[used], local.reshape(-1, 3))
        if volume >= min_volume_mm3:
            shells.append((points[used], local.reshape(-1, 3)))
        else:
            log.info("gmsh: dropping a closed surface piece of %d triangles enclosing %.3g mm^3", len(own), volume)
    return shells


def graded_mesh(component_masks: list[np.ndarray], geometry: ImageGeometry, size_mm: float,
                surface_size_mm: float, smoothing_mm: float,
                progress: Callable[[float, str], None] | None = None) -> TetMesh:
    """One graded tet mesh of one or more disjoint masks (each a lung), meshed as separate volumes.

    component_masks: boolean (k, j, i) masks on ``geometry``, pairwise disjoint.
    size_mm: element size deep inside (mm). surface_size_mm: boundary triangle size (mm).
    smoothing_mm: Gaussian sigma of each mask's level set (``masks.lung_level_set``, volume kept),
    whose zero set is contoured at the surface size (``surfaces.level_set_surface``);
    ``meshing.mesher_sizes`` defaults it to surface_size_mm. Less keeps thinner wedges, whose
    tets the fine steps fold: on COPD 1 (with a blurred-mask surface) sigma = 1.5 mm made springs
    stop at the coarse fit, HD 10.5 %, where 3 mm reached 8.3 %.
    Returns a TetMesh (LPS mm; boundary nodes on the smoothed isosurface), only used nodes, its
    tets relaxed (and optimised where needed) to clear ``MIN_ANGLE_DEG`` where they can.
    Raises InputError when gmsh is missing or a surface cannot be meshed.
    """
    if not (np.isfinite(surface_size_mm) and 0 < surface_size_mm <= size_mm):
        raise InputError(f"surface mesh size must be positive and at most the mesh size {size_mm:g} mm "
                         f"(got {surface_size_mm} mm)")
    gmsh = _import_gmsh()
    report = progress or (lambda fraction, message: None)
    boundaries = []
    for n, mask in enumerate(component_masks):
        report(0.3 * n / len(component_masks), f"surface of component {n + 1}/{len(component_masks)}")
        phi = masks.lung_level_set(mask, geometry, smoothing_mm)
        points, triangles = surfaces.level_set_surface(phi, geometry, surface_size_mm)
        if not surfaces.is_watertight(triangles):  # gmsh would only say "HXT 3D mesh failed"
            raise InputError(f"the surface of lung component {n + 1} is not closed at {surface_size_mm:.3g} mm "
                             "(a one-voxel bridge or pinch in the mask); try another --surface-mesh-size or the "
                             "default mesher")
        boundaries += _volume_shells(points, triangles, min_volume_mm3=surface_size_mm**3)
    report(0.3, "gmsh: graded volume mesh")
    # interruptible=False: gmsh must not install a SIGINT handler (it fails off the main thread,
    # e.g. in Slicer's worker or a batch job's thread)
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("lung")
        first_tag, surface_tags = 1, []
        for points, triangles in boundaries:
            tag = gmsh.model.addDiscreteEntity(2)
            gmsh.model.mesh.addNodes(2, tag, np.arange(first_tag, first_tag + len(points)), points.ravel())
            gmsh.model.mesh.addElementsByType(tag, 2, [], (triangles + first_tag).ravel())
            first_tag += len(points)
            surface_tags.append(tag)
            gmsh.model.geo.addVolume([gmsh.model.geo.addSurfaceLoop([tag])])
        gmsh.model.geo.synchronize()
        distance = gmsh.model.mesh.field.add("Distance")
        gmsh.model.mesh.field.setNumbers(distance, "SurfacesList", surface_tags)
        size = gmsh.model.mesh.field.add("Threshold")
        gmsh.model.mesh.field.setNumber(size, "InField", distance)
        for name, value in (("SizeMin", surface_size_mm), ("SizeMax", size_mm), ("DistMin", 0.0),
                            ("DistMax", GRADING_DEPTH * size_mm)):
            gmsh.model.mesh.field.setNumber(size, name, float(value))
        gmsh.model.mesh.field.setAsBackgroundMesh(size)
        for name, value in (("Mesh.MeshSizeExtendFromBoundary", 0), ("Mesh.MeshSizeFromPoints", 0),
                            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.Algorithm3D", ALGORITHM_3D),
                            ("Mesh.Optimize", 1), ("General.NumThreads", 1)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(3)
        report(0.7, "relaxing the worst tets")
        mesh = relax_slivers(_gmsh_tets(gmsh), MIN_ANGLE_DEG)
        worst = float(dihedral_angles_deg(mesh.points, mesh.tets).min())
        if worst < MIN_ANGLE_DEG:
            log.info("gmsh: the worst tet is %.2f degrees after relaxing: running gmsh's %s optimiser", worst,
                     OPTIMISER)
            report(0.75, f"gmsh: optimising the tets ({OPTIMISER})")
            gmsh.model.mesh.optimize(OPTIMISER)
            mesh = relax_slivers(_gmsh_tets(gmsh), MIN_ANGLE_DEG)
    except Exception as error:  # gmsh raises plain Exception with its own message
        raise InputError(f"gmsh could not mesh the lung surface ({error}); try a larger --surface-mesh-size "
                         "or the default mesher") from None
    finally:
        gmsh.finalize()
    log.info("gmsh: %d tets, %d nodes (surface %.3g mm, interior %.3g mm)", mesh.n_tets, mesh.n_nodes,
             surface_size_mm, size_mm)
    return mesh


def _gmsh_tets(gmsh) -> TetMesh:
    """The tets of gmsh's current model as a TetMesh (LPS mm, only used nodes, positively oriented)."""
    node_tags, coordinates, _ = gmsh.model.mesh.getNodes()
    _, tet_nodes = gmsh.model.mesh.getElementsByType(4)
    points = np.zeros((int(node_tags.max()) + 1, 3))
    points[node_tags.astype(np.int64)] = coordinates.reshape(-1, 3)
    used, tets = np.unique(tet_nodes.astype(np.int64), return_inverse=True)
    tets = tets.reshape(-1, 4)
    points = points[used]
    flip = tet_signed_volumes(points, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return TetMesh(points, tets)
