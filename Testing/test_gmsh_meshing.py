"""The optional graded mesher (gmsh): geometry, grading, quality, and what it buys at thin parts."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import grid_around, rotation
from test_meshing import CENTRE, boundary_is_closed_manifold, ellipsoid_mask

from LungFERegLib import masks, meshing
from LungFERegLib.distance import mesh_hausdorff_floor
from LungFERegLib.io import InputError
from LungFERegLib.mesh import boundary_facets, node_components, tet_signed_volumes
from LungFERegLib.surfaces import mask_surface


def _gmsh_or_skip():
    try:
        import gmsh  # noqa: F401
    except (ImportError, OSError) as error:
        pytest.skip(f"gmsh not usable here: {error}")


OBLIQUE = tuple(rotation([1, -2, 0.5], 35.0).ravel())


def edge_lengths(points, tets):
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    return np.linalg.norm(points[tets[:, pairs[:, 0]]] - points[tets[:, pairs[:, 1]]], axis=2)


def test_graded_mesh_of_an_oblique_anisotropic_ellipsoid():
    """Boundary on the ellipsoid, volume of the ellipsoid, positive tets, a closed boundary, small
    elements at the surface and large ones inside."""
    _gmsh_or_skip()
    axes = np.array([18.0, 14.0, 11.0])
    mask, g = ellipsoid_mask(axes, (0.8, 1.1, 1.6), OBLIQUE)
    mesh = meshing.mesh_mask(mask, g, size_mm=6.0, mesher="gmsh", surface_size_mm=2.0)
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    assert (volumes > 0).all()
    assert volumes.sum() == pytest.approx(4 / 3 * np.pi * axes.prod(), rel=0.015)
    assert boundary_is_closed_manifold(mesh.tets)
    facets, _ = boundary_facets(mesh.tets)
    edges = np.unique(np.sort(facets[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    surface = np.unique(facets)
    radial = np.linalg.norm((mesh.points[surface] - CENTRE) / axes, axis=1)  # 1 on the ellipsoid
    assert np.abs(radial - 1).max() * axes.min() < 0.6  # mm, about the voxel size
    quality = meshing.mesh_quality(mesh)
    assert quality.inverted_elements == 0 and quality.n_components == 1
    assert quality.min_dihedral_deg > 10.0
    # graded: boundary edges about the surface size, tets more than 6 mm deep about the interior size
    boundary_edges = np.linalg.norm(mesh.points[edges[:, 0]] - mesh.points[edges[:, 1]], axis=1)
    centroids = mesh.points[mesh.tets].mean(axis=1)
    depth = 1 - np.linalg.norm((centroids - CENTRE) / axes, axis=1)  # ~ depth / semi-axis
    deep = depth * axes.min() > 6.0
    assert 1.5 < np.median(boundary_edges) < 2.6
    assert np.median(edge_lengths(mesh.points, mesh.tets[deep])) > 2.0 * np.median(boundary_edges)
    again = meshing.mesh_mask(mask, g, size_mm=6.0, mesher="gmsh", surface_size_mm=2.0)
    assert np.array_equal(again.tets, mesh.tets) and np.array_equal(again.points, mesh.points)  # reproducible


def test_two_lungs_stay_two_volumes():
    _gmsh_or_skip()
    g = grid_around(CENTRE, 30.0, (1.0, 1.2, 1.5), tuple(rotation([0, 0, 1], 180.0).ravel()))
    x = g.voxel_centres_lps() - CENTRE
    left = np.linalg.norm(x - [-13, 0, 0], axis=-1) < 9
    right = np.linalg.norm((x - [13, 2, 1]) / [1, 1.3, 1.5], axis=-1) < 8
    mesh = meshing.mesh_mask(left | right, g, size_mm=4.0, mesher="gmsh")
    n, labels = node_components(mesh.n_nodes, mesh.tets)
    assert n == 2
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    per_part = np.bincount(labels[mesh.tets[:, 0]], weights=volumes)
    assert sorted(per_part) == pytest.approx(sorted([masks.mask_volume_mm3(m, g) for m in (left, right)]), rel=0.03)


def test_graded_mesh_holds_a_fin_the_lattice_cannot():
    """A 1.6 mm fin on a sphere: the lattice at h = 4 mm misses its tip by > 5 mm (its floor);
    the graded mesh of the same interior size with 1 mm boundary triangles holds it."""
    _gmsh_or_skip()
    direction = rotation([1, 2, 3], 25.0)
    geometry = grid_around((4.0, -3.0, 2.0), 23.0, (0.5, 0.6, 0.7), tuple(direction.ravel()))
    body = (geometry.voxel_centres_lps() - np.array([4.0, -3.0, 2.0])) @ direction
    fin = (np.abs(body[..., 2]) <= 0.8) & (np.abs(body[..., 1]) <= 6.0) & (body[..., 0] > 0) & (body[..., 0] <= 21.0)
    mask = (np.linalg.norm(body, axis=-1) <= 11.0) | fin
    truth = mask_surface(mask, geometry, size_mm=min(geometry.spacing))[0]
    lattice = mesh_hausdorff_floor(mask, geometry, 4.0, truth, characteristic_length_mm=22.0)
    graded = mesh_hausdorff_floor(mask, geometry, 4.0, truth, characteristic_length_mm=22.0, mesher="gmsh",
                                  surface_size_mm=1.0)
    assert lattice["b_to_a_max"] > 5.0
    assert graded["hausdorff_mm"] < 0.4 * lattice["hausdorff_mm"]
    assert graded["mesher"] == "gmsh" and graded["surface_size_mm"] == 1.0


def test_graded_mesher_input_errors(monkeypatch):
    mask, g = ellipsoid_mask((8.0, 8.0, 8.0), (1.0, 1.0, 1.0), OBLIQUE)
    with pytest.raises(InputError, match="unknown mesher"):
        meshing.mesh_mask(mask, g, size_mm=3.0, mesher="tetgen")
    with pytest.raises(InputError, match="--mesher gmsh"):
        meshing.mesh_mask(mask, g, size_mm=3.0, surface_size_mm=1.0)
    with pytest.raises(InputError, match="at most the mesh size"):
        meshing.mesh_mask(mask, g, size_mm=3.0, mesher="gmsh", surface_size_mm=4.0)
    monkeypatch.setitem(sys.modules, "gmsh", None)  # as if gmsh were not installed
    with pytest.raises(InputError, match="pip install gmsh"):
        meshing.mesh_mask(mask, g, size_mm=3.0, mesher="gmsh")


def test_register_with_the_graded_mesher_fits_the_phantom_closer_than_the_lattice():
    """On the phantom (oblique grid), the pressure-field fit on a graded mesh (3 mm inside, 1 mm at
    the boundary, ~15 k tets) reaches a lower Hausdorff distance than on the 2 mm lattice (~10 k
    tets): measured 4.9 % against 7.6 %, mean 0.23 mm both."""
    _gmsh_or_skip()
    from LungFERegLib import phantom, pipeline

    case = phantom.make_phantom(seed=0, direction="oblique")
    results = {}
    for mesher, size in (("stuffing", 2.0), ("gmsh", 3.0)):
        results[mesher] = pipeline.register(
            case.ee_mask, case.geometry, case.ei_mask, case.geometry,
            pipeline.RegistrationOptions(mesh_size_mm=size, fine="pressure-field", mesher=mesher),
            fixed_mask=case.fixed_mask, fixed_geometry=case.geometry).summary
    graded, lattice = results["gmsh"], results["stuffing"]
    assert graded["options"]["mesher"] == "gmsh" and graded["options"]["surface_mesh_size_mm"] == pytest.approx(1.0)
    assert graded["options"]["smoothing_mm"] == pytest.approx(1.0)
    assert lattice["options"]["surface_mesh_size_mm"] is None
    assert graded["mesh"]["inverted_elements"] == 0 and graded["mesh"]["min_dihedral_deg"] > 10.0
    assert graded["surface_error"]["hausdorff_percent"] < 0.8 * lattice["surface_error"]["hausdorff_percent"]
    assert graded["surface_error"]["mean_mm"] < 1.2 * lattice["surface_error"]["mean_mm"]


def test_mesher_options_on_the_command_line():
    from LungFERegLib.arguments import options_from_args as _options_from
    from LungFERegLib.cli import build_parser

    run = ["run", "--ee", "a.nii", "--ei", "b.nii", "--out", "o"]
    options = _options_from(build_parser().parse_args([*run, "--mesher", "gmsh", "--surface-mesh-size", "2.5"]))
    assert options.mesher == "gmsh" and options.surface_mesh_size_mm == 2.5
    assert _options_from(build_parser().parse_args(run)).mesher == "stuffing"
    with pytest.raises(InputError, match="--mesher gmsh"):
        _options_from(build_parser().parse_args([*run, "--surface-mesh-size", "2.5"]))
    with pytest.raises(InputError, match="positive"):
        _options_from(build_parser().parse_args([*run, "--mesher", "gmsh", "--surface-mesh-size", "-1"]))
    with pytest.raises(SystemExit):
        build_parser().parse_args([*run, "--mesher", "tetgen"])


def test_a_piece_cut_off_by_smoothing_is_meshed_on_its_own_and_a_speck_is_dropped():
    """A sphere with a blob on a 0.8 mm tendril: smoothing cuts the tendril, so the one mask
    component has two closed shells. A blob big enough for tets becomes its own volume (as with
    the stuffing mesher); a speck smaller than one tet is dropped instead of failing gmsh."""
    _gmsh_or_skip()
    from LungFERegLib.gmsh_meshing import _volume_shells
    from LungFERegLib.surfaces import level_set_surface

    g = grid_around((0.0, 0.0, 0.0), 30.0, (0.7, 0.8, 0.9), OBLIQUE)
    x = g.voxel_centres_lps()
    tendril = (np.abs(x[..., 1]) < 0.4) & (np.abs(x[..., 2]) < 0.4) & (x[..., 0] > 0) & (x[..., 0] < 22)
    for blob_radius, pieces in ((4.5, 2), (3.2, 1)):
        mask = (np.linalg.norm(x, axis=-1) < 14) | tendril | (np.linalg.norm(x - [22, 0, 0], axis=-1) < blob_radius)
        assert masks.clean_lung_mask(mask, g)[1] == 1  # one mask component
        phi = masks.lung_level_set(masks.clean_lung_mask(mask, g)[0], g, 2.0)
        shells = _volume_shells(*level_set_surface(phi, g, 2.0), min_volume_mm3=0.0)
        assert len(shells) == 2  # the tendril is gone from the smoothed surface
        mesh = meshing.mesh_mask(mask, g, size_mm=6.0, mesher="gmsh", surface_size_mm=2.0)
        assert node_components(mesh.n_nodes, mesh.tets)[0] == pieces
        assert (tet_signed_volumes(mesh.points, mesh.tets) > 0).all()


def test_gmsh_optimiser_runs_only_where_the_relaxed_mesh_misses_the_angle_bar(monkeypatch, caplog):
    """HXT and the sliver relaxation clear 10 degrees on a smooth ellipsoid without gmsh's
    optimiser; with a bar they cannot clear, the optimiser runs and the mesh stays a valid one of
    the same volume, with no tet worse than the unoptimised mesh's worst."""
    _gmsh_or_skip()
    from LungFERegLib import gmsh_meshing

    axes = np.array([18.0, 14.0, 11.0])
    mask, g = ellipsoid_mask(axes, (0.8, 1.1, 1.6), OBLIQUE)
    with caplog.at_level("INFO", logger="LungFERegLib.gmsh_meshing"):
        plain = meshing.mesh_mask(mask, g, size_mm=6.0, mesher="gmsh", surface_size_mm=2.0)
    assert "optimiser" not in caplog.text
    assert meshing.mesh_quality(plain).min_dihedral_deg > gmsh_meshing.MIN_ANGLE_DEG
    caplog.clear()
    monkeypatch.setattr(gmsh_meshing, "MIN_ANGLE_DEG", 60.0)  # no tet mesh reaches it
    with caplog.at_level("INFO", logger="LungFERegLib.gmsh_meshing"):
        optimised = meshing.mesh_mask(mask, g, size_mm=6.0, mesher="gmsh", surface_size_mm=2.0)
    assert "running gmsh's Netgen optimiser" in caplog.text
    assert not (optimised.n_tets == plain.n_tets and np.array_equal(optimised.points, plain.points))
    quality = meshing.mesh_quality(optimised)
    assert quality.inverted_elements == 0 and boundary_is_closed_manifold(optimised.tets)
    assert quality.volume_mm3 == pytest.approx(meshing.mesh_quality(plain).volume_mm3, rel=1e-3)
    assert quality.min_dihedral_deg >= meshing.mesh_quality(plain).min_dihedral_deg - 1e-9
