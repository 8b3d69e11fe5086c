"""Boundary regions and load fitting on an ellipsoid mesh with a known answer."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import skfem
from scipy.spatial import cKDTree

from LungFERegLib import distance, fem, fit, regions, surfaces
from LungFERegLib.io import InputError
from LungFERegLib.mesh import TetMesh, boundary_facets, tet_signed_volumes


def ellipsoid_mesh(radii=(20.0, 15.0, 25.0), refine: int = 3, centre=(0.0, 0.0, 0.0)) -> TetMesh:
    m = skfem.MeshTet.init_ball(refine)
    points = m.p.T * np.asarray(radii) + np.asarray(centre)
    tets = m.t.T.copy()
    negative = tet_signed_volumes(points, tets) < 0
    tets[negative] = tets[negative][:, [1, 0, 2, 3]]
    return TetMesh(points, tets)


def two_lungs() -> TetMesh:
    right = ellipsoid_mesh(centre=(-30.0, 0.0, 0.0))
    left = ellipsoid_mesh(centre=(30.0, 0.0, 0.0))
    return TetMesh(np.vstack([right.points, left.points]), np.vstack([right.tets, left.tets + right.n_nodes]))


def test_boundary_facets_point_outward():
    mesh = ellipsoid_mesh()
    facets, owner = boundary_facets(mesh.tets)
    normals, _ = regions.facet_normals(mesh.points, facets)
    centroids = mesh.points[facets].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", normals, centroids) > 0)
    # the owner tet's fourth node lies on the inner side of its facet
    inner = mesh.tets[owner]
    assert np.all(np.isin(facets, inner).all(axis=1))


def test_automatic_regions_on_two_lungs():
    mesh = two_lungs()
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, mesh_size_mm=3.0)
    centroids = mesh.points[facets].mean(axis=1)
    normals, _ = regions.facet_normals(mesh.points, facets)
    lab = labelled.labels
    # the base of each lung is diaphragm, the lateral walls rib cage, the medial walls mediastinal
    base = normals[:, 2] < -0.9
    assert np.mean(lab[base] == regions.DIAPHRAGM) > 0.95
    lateral = np.abs(normals[:, 0]) > 0.9
    lateral &= np.sign(centroids[:, 0]) == np.sign(normals[:, 0])
    assert np.mean(lab[lateral] == regions.RIB_CAGE) > 0.95
    medial = (np.abs(normals[:, 0]) > 0.9) & (np.sign(centroids[:, 0]) != np.sign(normals[:, 0]))
    assert np.mean(np.isin(lab[medial], [regions.MEDIASTINAL, regions.FIXED])) > 0.95
    # the automatic hilum anchors both lungs on their medial side
    assert labelled.fixed_source == "automatic hilum"
    for lung in (0, 1):
        fixed = (labelled.facet_lung == lung) & (lab == regions.FIXED)
        assert fixed.sum() > 3
        assert np.all(np.abs(centroids[fixed, 0]) < 30.0)  # medial half of each lung
    fem.check_anchored(mesh, labelled.fixed_nodes)


def test_fixed_mask_that_misses_a_lung_is_an_error():
    from LungFERegLib.geometry import ImageGeometry

    mesh = two_lungs()
    facets, _ = boundary_facets(mesh.tets)
    geometry = ImageGeometry((80, 40, 60), (1.0, 1.0, 1.0), (-40.0, -20.0, -30.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))
    fixed = np.zeros(geometry.array_shape, bool)
    fixed[25:35, 15:25, 25:35] = True  # around x = -15 mm: the medial wall of the right lung only
    with pytest.raises(InputError, match="does not touch lung component"):
        regions.label_boundary(mesh, facets, 3.0, fixed_mask=fixed, fixed_geometry=geometry)


@pytest.fixture(scope="module")
def fitted_case():
    mesh = ellipsoid_mesh()
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 3.0)
    stiffness = fem.assemble_stiffness(mesh, 1.0, 0.3)
    fixed_dofs = fem.node_dofs(labelled.fixed_nodes)
    solver = fem.make_solver(stiffness, fixed_dofs, method="direct")
    patterns = fit.region_load_patterns(mesh, labelled)
    return mesh, facets, labelled, solver, patterns


def problem_for(mesh, labelled, target, solver=None, solver_method="auto", size_mm=3.0):
    """The ``FitProblem`` of a test case: E = 1 kPa, nu = 0.3, K assembled here (its factor the
    case's ``solver`` when given, else a direct one)."""
    stiffness = fem.assemble_stiffness(mesh, 1.0, 0.3)
    solver = solver or fem.make_solver(stiffness, fem.node_dofs(labelled.fixed_nodes), method="direct")
    return fit.FitProblem(mesh, labelled, fit.surface_nodes(mesh, labelled), target, stiffness, solver, 1.0, 0.3,
                          size_mm, float(np.ptp(mesh.points[:, 2])), solver_method)


def with_load(coarse, patterns):
    """The coarse fit with its load (3n,) mN: the sum of its patterns at their fitted magnitudes."""
    coarse.load = sum(coarse.magnitudes[p.name] * p.load for p in patterns)
    return coarse


def test_fit_recovers_known_magnitudes(fitted_case):
    """Data made by the same linear model: the fit must find the magnitudes that made it."""
    mesh, facets, labelled, solver, patterns = fitted_case
    # one ellipsoid is one lung without a neighbour: no medial wall, so no mediastinal pattern
    assert [p.name.split("/")[1] for p in patterns] == [
        "diaphragm", "rib_cage_lateral", "rib_cage_anterior", "rib_cage_posterior"]
    truth = np.array([0.2, 0.1, 0.05, 0.15])
    units = fit.coarse.unit_solutions(solver, patterns, mesh.n_nodes)
    deformed = mesh.points + units @ truth
    nodes = np.unique(facets)
    target = fit.target_surface(deformed[nodes], np.searchsorted(nodes, facets), max_edge_mm=1.5)
    surf = fit.surface_nodes(mesh, labelled)
    result = fit.fit_loads(solver, mesh, patterns, surf, target)
    found = np.array(list(result.magnitudes.values()))
    np.testing.assert_allclose(found, truth, atol=0.01)
    sens = units[surf.nodes]
    floor = fit.terms.linearised_mismatch(surf.reference + sens @ truth, sens, surf, target, target.tree)[2]
    assert result.rms_residual_mm <= 1.02 * floor
    assert result.history[0] > 10 * result.rms_residual_mm


def test_paper_basis_and_bounds(fitted_case):
    """The paper's two pressures: tension-only bounds hold even when the data want compression."""
    mesh, facets, labelled, solver, _ = fitted_case
    patterns = fit.region_load_patterns(mesh, labelled, basis="paper")
    assert [p.name for p in patterns] == ["diaphragm", "rib_cage"]
    units = fit.coarse.unit_solutions(solver, patterns, mesh.n_nodes)
    deformed = mesh.points + units @ np.array([-0.1, 0.1])  # diaphragm pushing in
    nodes = np.unique(facets)
    target = fit.target_surface(deformed[nodes], np.searchsorted(nodes, facets), max_edge_mm=2.0)
    result = fit.fit_loads(solver, mesh, patterns, fit.surface_nodes(mesh, labelled), target)
    assert result.magnitudes["diaphragm"] >= 0.0
    assert result.magnitudes["rib_cage"] > 0.05


def test_linearised_mismatch_is_exact_for_the_backward_quadratic(fitted_case):
    """The 3-rows-per-node form of the EI->EE term has the same gradient as the plain sum."""
    mesh, facets, labelled, solver, patterns = fitted_case
    rng = np.random.default_rng(0)
    units = fit.coarse.unit_solutions(solver, patterns, mesh.n_nodes)
    surf = fit.surface_nodes(mesh, labelled)
    nodes = np.unique(facets)
    target = fit.target_surface((mesh.points + units @ np.full(len(patterns), 0.1))[nodes],
                                    np.searchsorted(nodes, facets))
    sens = units[surf.nodes]
    a = rng.uniform(0.0, 0.2, len(patterns))
    positions = surf.reference + sens @ a
    jac, res, rms = fit.terms.linearised_mismatch(positions, sens, surf, target, target.tree)
    # brute-force backward term with the same correspondences
    from scipy.spatial import cKDTree

    _, fwd = target.tree.query(positions)
    _, bwd = cKDTree(positions).query(target.points)
    w_f = 0.5 * surf.areas / surf.areas.sum()
    w_b = 0.5 * target.areas / target.areas.sum()
    d_f = np.einsum("ij,ij->i", target.normals[fwd], positions - target.points[fwd])
    d_b = np.einsum("ij,ij->i", target.normals, positions[bwd] - target.points)
    assert rms == pytest.approx(np.sqrt(np.sum(w_f * d_f**2) + np.sum(w_b * d_b**2)))
    g_f = np.einsum("i,ij,ijk->k", w_f * d_f, target.normals[fwd], sens)
    g_b = np.einsum("i,ij,ijk->k", w_b * d_b, target.normals, sens[bwd])
    np.testing.assert_allclose(jac.T @ res, g_f + g_b, rtol=1e-8, atol=1e-12)


def test_subdivide_keeps_the_surface():
    mesh = ellipsoid_mesh(refine=1)
    facets, _ = boundary_facets(mesh.tets)
    nodes = np.unique(facets)
    points, triangles = mesh.points[nodes], np.searchsorted(nodes, facets)
    fine_points, fine_triangles = fit.problem.subdivide(points, triangles)
    assert len(fine_triangles) == 4 * len(triangles)
    _, area = regions.facet_normals(points, triangles)
    _, fine_area = regions.facet_normals(fine_points, fine_triangles)
    assert fine_area.sum() == pytest.approx(area.sum())
    assert fit.problem.vertex_areas(fine_points, fine_triangles).sum() == pytest.approx(area.sum())


def test_grid_subsample_spacing():
    rng = np.random.default_rng(1)
    points = rng.uniform(0, 50, size=(5000, 3))
    chosen = points[fit.pressure_field.grid_subsample(points, 10.0)]
    # one sample per occupied 10 mm cell
    assert len(chosen) == len(np.unique(np.floor(points / 10.0), axis=0))


def test_touching_lungs_in_one_mesh_get_both_medial_walls_and_two_hila():
    """Masks whose lungs touch give one mesh component: the medial wall of each side must still be
    mediastinal and each side must get its own hilum."""
    mesh = two_lungs()
    facets, _ = boundary_facets(mesh.tets)
    one_component = np.zeros(len(facets), dtype=int)
    labels = regions.automatic_labels(mesh.points, facets, one_component, normal_radius_mm=6.0)
    centroids = mesh.points[facets].mean(axis=1)
    normals, _ = regions.facet_normals(mesh.points, facets)
    medial = (np.abs(normals[:, 0]) > 0.9) & (np.sign(centroids[:, 0]) != np.sign(normals[:, 0]))
    lateral = (np.abs(normals[:, 0]) > 0.9) & (np.sign(centroids[:, 0]) == np.sign(normals[:, 0]))
    assert np.mean(labels[medial] == regions.MEDIASTINAL) > 0.95
    assert np.mean(labels[lateral] == regions.RIB_CAGE) > 0.95
    hila = regions.automatic_hilum(mesh.points, facets, labels, one_component, radius_mm=5.0)
    assert (hila & (centroids[:, 0] < 0)).sum() > 3 and (hila & (centroids[:, 0] > 0)).sum() > 3
    assert np.all(np.abs(centroids[hila, 0]) < 30.0)


def test_phantom_regions_follow_the_anatomy():
    """On the phantom: the caudal-facing base is diaphragm, the lateral walls rib cage and the
    medial walls (facing the other lung) mediastinal or the fixed hilum; the hilum mask anchors
    both lungs."""
    from LungFERegLib import meshing, phantom

    from LungFERegLib import masks

    case = phantom.make_phantom(seed=1, direction="oblique")
    mesh = meshing.mesh_mask(case.ee_mask, case.geometry, size_mm=1.0)  # about the default size
    quality = meshing.mesh_quality(mesh)  # the meshing bars hold on the phantom too
    assert quality.inverted_elements == 0 and quality.n_below_10_deg == 0 and quality.min_dihedral_deg >= 10.0
    assert quality.n_components == 2
    mask_volume = masks.mask_volume_mm3(case.ee_mask, case.geometry)
    assert abs(quality.volume_mm3 - mask_volume) <= 0.01 * mask_volume
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 1.0, fixed_mask=case.fixed_mask, fixed_geometry=case.geometry)
    normals = regions.smoothed_facet_normals(mesh.points, facets, 4.0, labelled.facet_lung)
    centroids = mesh.points[facets].mean(axis=1)
    midline = mesh.points[:, 0].mean()
    lab = labelled.labels
    base = normals[:, 2] < -0.9
    assert np.mean(lab[base] == regions.DIAPHRAGM) > 0.9
    outward_x = np.sign(centroids[:, 0] - midline) * normals[:, 0]
    assert np.mean(lab[outward_x > 0.9] == regions.RIB_CAGE) > 0.9
    assert np.mean(np.isin(lab[outward_x < -0.9], [regions.MEDIASTINAL, regions.FIXED])) > 0.9
    assert labelled.fixed_source == "mask"
    fem.check_anchored(mesh, labelled.fixed_nodes)


def test_smoothed_normals_summed_per_cube_match_the_facet_by_facet_sum():
    """A dense surface under a wide radius (two ellipsoid lungs, refined 4x, radius 12 mm: many
    facets per cube) takes the per-cube path; its normals stay within 4 deg of the exact
    facet-by-facet Gaussian average and never mix the lungs. A radius of a few facets takes the
    exact path, bit for bit."""
    right, left = ellipsoid_mesh(refine=4, centre=(-22.0, 0.0, 0.0)), ellipsoid_mesh(refine=4, centre=(22.0, 0.0, 0.0))
    mesh = TetMesh(np.vstack([right.points, left.points]), np.vstack([right.tets, left.tets + right.n_nodes]))
    facets, _ = boundary_facets(mesh.tets)
    lung = (mesh.points[facets[:, 0], 0] > 0).astype(int)
    normals, areas = regions.facet_normals(mesh.points, facets)
    centroids = mesh.points[facets].mean(axis=1)

    def exact(radius):
        summed = regions.surface_smoothing_weights(centroids, radius, lung) @ (normals * areas[:, None])
        return summed / np.linalg.norm(summed, axis=1)[:, None]

    cube = np.floor((centroids - centroids.min(axis=0)) / 3.0)
    assert len(facets) >= regions.CUBE_FACETS * len(np.unique(np.column_stack([lung, cube]), axis=0))
    fast = regions.smoothed_facet_normals(mesh.points, facets, 12.0, lung)
    angle = np.degrees(np.arccos(np.clip(np.sum(fast * exact(12.0), axis=1), -1.0, 1.0)))
    assert angle.max() < 4.0 and angle.mean() < 1.0, (angle.max(), angle.mean())
    # the lungs 44 mm apart, medial walls 4 mm apart: mixing them would tilt the medial normals
    medial = (np.abs(normals[:, 0]) > 0.95) & (np.sign(centroids[:, 0]) != np.sign(normals[:, 0]))
    assert np.all(np.sign(fast[medial, 0]) == np.sign(normals[medial, 0]))
    np.testing.assert_array_equal(regions.smoothed_facet_normals(mesh.points, facets, 2.0, lung), exact(2.0))
    # edge cases: no facets; a dense cube of zero-area facets (no 0 / 0 centre)
    assert regions.smoothed_facet_normals(mesh.points, facets[:0], 12.0).shape == (0, 3)
    far = np.vstack([mesh.points, [[500.0, 500.0, 500.0]]])  # a cube holding only zero-area facets
    degenerate = np.vstack([facets, np.full((5, 3), mesh.n_nodes)])
    assert np.all(np.isfinite(regions.smoothed_facet_normals(far, degenerate, 12.0, np.r_[lung, np.ones(5, int)])))


# --------------------------------------------------------------------------- lung shifts (--hilum translate)

def test_translation_modes_are_stress_free_unit_shifts_per_lung():
    mesh = two_lungs()
    names, units = fit.coarse.translation_modes(mesh)
    assert names == [f"lung{c}/shift_{a}" for c in (0, 1) for a in "xyz"]
    assert units.shape == (mesh.n_nodes, 3, 6)
    right = np.arange(mesh.n_nodes) < mesh.n_nodes // 2
    np.testing.assert_array_equal(units[right, :, :3], np.broadcast_to(np.eye(3), (right.sum(), 3, 3)))
    assert not units[right, :, 3:].any() and not units[~right, :, :3].any()
    stiffness = fem.assemble_stiffness(mesh, 1.0, 0.3)
    forces = stiffness @ units.reshape(3 * mesh.n_nodes, 6)
    assert np.abs(forces).max() < 1e-9 * np.abs(stiffness).max()  # rigid: no stress, no strain


def test_fit_recovers_loads_and_a_shift_of_each_lung():
    """Two lungs inflated by known pressures and each moved by its own translation: with shifts
    the fit finds both; without them the fixed hilum cannot follow and the residual stays large."""
    mesh = two_lungs()
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 3.0)
    solver = fem.make_solver(fem.assemble_stiffness(mesh, 1.0, 0.3),
                                   fem.node_dofs(labelled.fixed_nodes), method="direct")
    patterns = fit.region_load_patterns(mesh, labelled)
    truth = np.linspace(0.05, 0.2, len(patterns))
    shifts = {"lung0": [1.5, -2.0, 3.0], "lung1": [-1.0, 0.5, 4.0]}
    _, modes = fit.coarse.translation_modes(mesh)
    deformed = (mesh.points + fit.coarse.unit_solutions(solver, patterns, mesh.n_nodes) @ truth
                + modes @ np.concatenate(list(shifts.values())))
    nodes = np.unique(facets)
    target = fit.target_surface(deformed[nodes], np.searchsorted(nodes, facets), max_edge_mm=1.5)
    surf = fit.surface_nodes(mesh, labelled)
    shifted = fit.fit_loads(solver, mesh, patterns, surf, target, shifts=True)
    assert set(shifted.magnitudes) == {p.name for p in patterns}  # the shifts are not loads
    np.testing.assert_allclose(list(shifted.magnitudes.values()), truth, atol=0.01)
    for lung, value in shifts.items():
        np.testing.assert_allclose(shifted.info["hilum_shift_mm"][lung], value, atol=0.3)  # surface 1.5 mm apart
    np.testing.assert_allclose(shifted.displacement[labelled.fixed_nodes],
                               deformed[labelled.fixed_nodes] - mesh.points[labelled.fixed_nodes], atol=0.3)
    all_units = np.concatenate([fit.coarse.unit_solutions(solver, patterns, mesh.n_nodes), modes], axis=2)[surf.nodes]
    exact = np.concatenate([truth, *shifts.values()])
    floor = fit.terms.linearised_mismatch(surf.reference + all_units @ exact, all_units, surf, target, target.tree)[2]
    assert shifted.rms_residual_mm <= 1.02 * floor
    pinned = fit.fit_loads(solver, mesh, patterns, surf, target)
    assert "hilum_shift_mm" not in pinned.info
    assert pinned.rms_residual_mm > 2 * floor

    # the pressure field refits the shifts on top of the coarse ones and reports their sum; its
    # many local tractions can stand in for part of a shift, hence the looser tolerance
    field = fit.fine_pressure_field(problem_for(mesh, labelled, target, solver), shifted,
                                    fit.PressureFieldOptions(spacing_mm=12.0, shifts=True))
    for lung, value in shifts.items():
        np.testing.assert_allclose(field.info["hilum_shift_mm"][lung], value, atol=0.5)
    assert field.rms_residual_mm <= 1.05 * shifted.rms_residual_mm


@pytest.mark.parametrize("step", ["springs", "hyperelastic", "hyperelastic-released", "displacement"])
def test_fine_steps_keep_a_shifted_hilum_where_the_coarse_fit_put_it(fitted_case, step):
    """The EI lung is the EE lung translated. Starting from that translation (the coarse fit with
    shifts), the springs, the hyperelastic and the prescribed-displacement steps must keep the
    hilum there, and, since nothing is left to fit, leave the lung rigid: no strain. A released
    hilum too: the shifted state is balanced (no reaction, no spring pulls), so it stays put."""
    mesh, facets, labelled, _, _ = fitted_case
    t = np.array([2.0, -1.0, 3.0])
    nodes = np.unique(facets)
    target = fit.target_surface(mesh.points[nodes] + t, np.searchsorted(nodes, facets), max_edge_mm=1.5)
    coarse = fit.FitResult(np.broadcast_to(t, mesh.points.shape).copy(), {}, 1, 0.0,
                           info={"hilum_shift_mm": {"lung0": list(t)}}, load=np.zeros(3 * mesh.n_nodes))
    problem = problem_for(mesh, labelled, target)
    if step == "springs":
        result = fit.fine_springs(problem, coarse, fit.SpringsOptions(stiffness_kpa_per_mm=1.0 / 3.0))
    elif step.startswith("hyperelastic"):
        result = fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(
            stiffness_kpa_per_mm=1.0 / 3.0, release_hilum=step.endswith("released")))
    else:
        result = fit.fine_displacement(problem, coarse, fit.DisplacementOptions(smoothing_mm=6.0))
    np.testing.assert_allclose(result.displacement[labelled.fixed_nodes], np.broadcast_to(t, (len(labelled.fixed_nodes), 3)),
                               atol=1e-9 if not step.endswith("released") else 1e-3)
    gradient = fem.displacement_gradient(mesh, result.displacement)
    assert np.abs(gradient).max() < 0.02


def test_spring_planes_energy_gradient_and_hessian_agree_with_the_linear_spring_system(fitted_case):
    """The springs' gradient is their energy's derivative (central differences) and the Hessian is
    exact (the energy is quadratic for fixed correspondences), with and without backward springs;
    EI points nearest to a fixed node, within its reach, get no backward spring;
    ``surface_spring_system`` is the same forward quadratic in the displacement."""
    mesh, facets, labelled, _, _ = fitted_case
    nodes = np.unique(facets)
    target = fit.target_surface(1.1 * mesh.points[nodes], np.searchsorted(nodes, facets), max_edge_mm=3.0)
    surf = fit.surface_nodes(mesh, labelled)
    rng = np.random.default_rng(4)
    u = 0.5 * rng.normal(size=mesh.points.shape)
    x = mesh.points + u
    forward = 0.3 * surf.areas
    for backward in (None, 0.2 * target.areas):
        planes = fit.spring_planes(x[surf.nodes], surf, target, target.tree, forward, backward)
        assert len(planes.nodes) == len(surf.nodes) + (0 if backward is None else len(target.points))
        direction, h = rng.normal(size=x.shape), 1e-5
        slope = (planes.energy(x + h * direction) - planes.energy(x - h * direction)) / (2 * h)
        gradient = planes.gradient(x)
        assert abs(slope - gradient @ direction.ravel()) <= 1e-6 * abs(slope)
        np.testing.assert_allclose(planes.hessian(mesh.n_nodes) @ direction.ravel(),
                                   planes.gradient(x + direction) - gradient, atol=1e-9 * np.abs(gradient).max())

    def backward_count(reach):
        return len(fit.spring_planes(x[surf.nodes], surf, target, target.tree, forward, 0.2 * target.areas,
                                         fixed_positions=x[labelled.fixed_nodes], fixed_reach_mm=reach).nodes)

    # EI points by the hilum pull nothing, unless they are beyond the fixed nodes' reach
    assert len(surf.nodes) < backward_count(np.inf) < backward_count(3.0) < backward_count(0.0) == len(planes.nodes)
    # far_power: EI points farther than far_scale from the node they pull pull (d / scale)^p harder
    far = fit.spring_planes(x[surf.nodes], surf, target, target.tree, forward, 0.2 * target.areas,
                                far_power=2.0, far_scale_mm=1.5)
    d, _ = cKDTree(x[surf.nodes]).query(target.points)
    np.testing.assert_allclose(far.weights[len(surf.nodes):], 0.2 * target.areas * np.maximum(1.0, d / 1.5) ** 2)
    assert (d > 1.5).any() and (d < 1.5).any()
    np.testing.assert_allclose(far.weights[:len(surf.nodes)], forward)  # the forward springs as they were
    # far_forward: a node farther than far_scale from its nearest EI vertex pulls (d / scale)^p harder too
    both = fit.spring_planes(x[surf.nodes], surf, target, target.tree, forward, 0.2 * target.areas,
                             far_power=2.0, far_scale_mm=1.5, far_forward=True)
    to_target, _ = target.tree.query(x[surf.nodes])
    np.testing.assert_allclose(both.weights[:len(surf.nodes)], forward * np.maximum(1.0, to_target / 1.5) ** 2)
    np.testing.assert_allclose(both.weights[len(surf.nodes):], far.weights[len(surf.nodes):])
    assert (to_target > 1.5).any() and (to_target < 1.5).any()
    S, r = fit.terms.surface_spring_system(u, surf, target, target.tree, mesh.n_nodes, spring=forward)
    planes = fit.spring_planes(x[surf.nodes], surf, target, target.tree, forward)
    np.testing.assert_allclose(S @ u.ravel() - r, planes.gradient(x), atol=1e-9 * np.abs(r).max())


def test_springs_past_a_rim_pull_along_the_line_of_sight():
    """A flat EI patch (z = 0, |x|, |y| <= 10 mm, normals +z). A node above the patch keeps its
    plane spring; a node in the patch's plane 5 mm beyond its edge, which a plane spring leaves
    where it is, is pulled toward the edge once the spring turns to the line of sight
    (``plane_reach_mm``), fully beyond twice the reach, half-way at 1.5 reaches."""
    grid = np.linspace(-10.0, 10.0, 41)
    xs, ys = np.meshgrid(grid, grid, indexing="ij")
    points = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    target = fit.TargetSurface(points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), np.full(len(points), 0.25))
    nodes = np.array([[0.0, 0.0, 2.0], [15.0, 0.0, 0.0], [11.5, 0.0, 0.0]])
    surf = fit.SurfaceNodes(np.arange(3), nodes, np.ones(3))
    plain = fit.spring_planes(nodes, surf, target, target.tree, np.ones(3))
    bent = fit.spring_planes(nodes, surf, target, target.tree, np.ones(3), plane_reach_mm=1.0)
    np.testing.assert_allclose(plain.gradient(nodes).reshape(-1, 3)[1:], 0.0, atol=1e-12)  # planes: no pull
    np.testing.assert_allclose(bent.normals[0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(bent.gradient(nodes).reshape(-1, 3)[0], plain.gradient(nodes).reshape(-1, 3)[0])
    assert abs(bent.normals[1] @ [1.0, 0.0, 0.0]) == pytest.approx(1.0)  # a plane's normal: either sign
    pull = -bent.gradient(nodes).reshape(-1, 3)[1]
    np.testing.assert_allclose(pull, [-5.0, 0.0, 0.0], atol=1e-12)  # to the edge vertex (10, 0, 0)
    assert abs(bent.normals[2] @ np.array([-1.0, 0.0, 1.0])) / np.sqrt(2.0) == pytest.approx(1.0)


def bump_case(fitted_case):
    """The EE ellipsoid's boundary inflated by 10 % with a narrow 12 mm bump at its base (a recess
    the EE lung does not fill) as the EI surface, and the coarse fit to it: (boundary nodes,
    target, surface nodes, coarse fit, coarse load)."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes = np.unique(facets)
    triangles = np.searchsorted(nodes, facets)
    points = mesh.points[nodes]
    normals = surfaces.vertex_normals(points, triangles)
    bump = 12.0 * np.exp(-np.sum((points - [0.0, 0.0, -25.0]) ** 2, axis=1) / (2 * 5.0**2))
    target = fit.target_surface(1.1 * points + bump[:, None] * normals, triangles, max_edge_mm=1.0)
    surf = fit.surface_nodes(mesh, labelled)
    coarse = with_load(fit.fit_loads(solver, mesh, patterns, surf, target), patterns)
    return nodes, target, surf, coarse, coarse.load


def test_hyperelastic_fit_reaches_into_a_bump_that_forward_springs_miss(fitted_case):
    """The EI surface has a bump the EE lung does not fill (``bump_case``). The forward springs
    slide past the bump; the two-way hyperelastic springs reach into it, fit the whole surface
    closer and invert no element (measured: bump-side node-set distance 10.1 coarse, 7.7 springs,
    4.2 mm hyperelastic; RMS residual 0.35 and 0.14 mm, smallest J 1.00 and 0.95)."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes, target, surf, coarse, load = bump_case(fitted_case)
    problem = problem_for(mesh, labelled, target, solver)
    springs = fit.fine_springs(problem, coarse, fit.SpringsOptions(stiffness_kpa_per_mm=1 / 3))
    hyper = fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3))

    def unreached(result):  # the farthest EI point from the predicted boundary nodes, mm
        return distance.directed_distances(target.points, mesh.points[nodes] + result.displacement[nodes]).max()

    assert unreached(hyper) < 0.65 * unreached(springs) < 0.65 * unreached(coarse)
    assert hyper.rms_residual_mm < 0.6 * springs.rms_residual_mm
    assert fit.inverted_elements(mesh, hyper.displacement) == 0
    assert hyper.history[-1] < hyper.history[0] and hyper.info["line_search_steps"][0] > 0
    np.testing.assert_array_equal(hyper.displacement[labelled.fixed_nodes], 0.0)
    amg = fit.fine_hyperelastic(replace(problem, solver_method="amg"), coarse,
                                fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3))  # the large meshes' solver
    np.testing.assert_allclose(amg.displacement, hyper.displacement, atol=1e-3)


def test_hyperelastic_fit_stops_when_its_energy_settles_and_keeps_its_least_energy_state(fitted_case):
    """Re-found correspondences can cycle instead of converging. On the bump case the two-way
    energy settles within ten iterations and then alternates between two states for ever
    (measured: -1352.619 and -1352.559 uJ from the twelfth on), so the state after a fixed count
    depends on its parity. The fit stops once ``patience`` iterations gain less than ``tolerance``
    and returns the least-energy state it visited: the same state for any count beyond the stop,
    and within ``tolerance`` of the least energy of a fit that never stops early (measured: both
    keep the state after 12 Newton steps; two runs of one fit differ by 3e-15 mm, round-off)."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes, target, surf, coarse, load = bump_case(fitted_case)

    problem = problem_for(mesh, labelled, target, solver)

    def run(**options):
        return fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3, **options))

    settled, longer, never = run(iterations=30), run(iterations=60), run(iterations=30, patience=30)
    assert settled.info["stopped"] == "energy settled" and len(settled.info["line_search_steps"]) < 30
    np.testing.assert_allclose(settled.displacement, longer.displacement, atol=1e-9)  # round-off apart
    assert settled.info["returned_iteration"] == longer.info["returned_iteration"]
    assert never.info["stopped"] == "iterations" and len(never.info["line_search_steps"]) == 30
    energies = np.array(never.info["energy_uJ"])  # Pi of the states after 0, 1, ..., 30 Newton steps
    assert len(energies) == 31 and np.ptp(energies[-6:]) > 1e-6 * abs(energies[-1])  # it cycles
    forward = never.info["forward_iterations"]
    assert never.info["returned_iteration"] == forward + int(np.argmin(energies[forward:]))
    least = energies[never.info["returned_iteration"]]
    kept = settled.info["energy_uJ"][settled.info["returned_iteration"]]
    assert least - 1e-12 * abs(least) <= kept <= least + fit.hyperelastic.HYPERELASTIC_TOLERANCE * abs(least)  # round-off
    np.testing.assert_allclose(settled.displacement, never.displacement, atol=0.05)  # mm
    assert settled.rms_residual_mm == settled.history[settled.info["returned_iteration"]]


def test_hyperelastic_fit_starts_from_a_folded_coarse_fit_relaxed_around_the_fold(fitted_case):
    """The neo-Hookean energy is undefined at J <= 0, so a coarse fit that folds elements (the
    linear model does on fine surfaces) is relaxed around the fold toward each lung's rigid hilum
    motion until every tet keeps J >= 0.05, the rest of it kept, and the step then fits the surface
    as it does from a clean start (measured: relaxed to 0.19 within R = 8.8 mm of the kink, nodes
    beyond 4R untouched; RMS residual 0.0587 vs 0.0588 mm from the clean start, farthest EI point
    4.218 mm both, at the fixed hilum; no inverted element; the hilum keeps its 3 mm shift)."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes = np.unique(facets)
    target = fit.target_surface(1.1 * mesh.points[nodes], np.searchsorted(nodes, facets), max_edge_mm=1.0)
    surf = fit.surface_nodes(mesh, labelled)
    coarse = with_load(fit.fit_loads(solver, mesh, patterns, surf, target), patterns)
    shift = np.array([0.0, 0.0, 3.0])  # a rigidly shifted hilum (--hilum translate)
    clean = fit.FitResult(coarse.displacement + shift, coarse.magnitudes, 1, coarse.rms_residual_mm, load=coarse.load)
    folded_u = clean.displacement.copy()
    free = np.setdiff1d(surf.nodes, labelled.fixed_nodes)
    kinked = free[np.argmax(mesh.points[free, 0])]  # the lateral tip: push it through the lung's middle
    folded_u[kinked] -= [12.0, 0.0, 0.0]
    assert fit.inverted_elements(mesh, folded_u) > 0
    folded = fit.FitResult(folded_u, coarse.magnitudes, 1, coarse.rms_residual_mm, load=coarse.load)

    start, scale, radius = fit.admissible_start(mesh, labelled, folded.displacement)
    assert 0.0 <= scale < 1.0 and radius is not None and fit.inverted_elements(mesh, start) == 0
    np.testing.assert_allclose(start[labelled.fixed_nodes], clean.displacement[labelled.fixed_nodes])
    far = np.linalg.norm(mesh.points - mesh.points[kinked], axis=1) > 4 * radius  # only the fold is relaxed
    assert far.sum() > 50
    np.testing.assert_allclose(start[far], folded_u[far], atol=1e-3 * np.abs(folded_u).max())
    assert fit.admissible_start(mesh, labelled, clean.displacement)[1:] == (1.0, None)

    problem = problem_for(mesh, labelled, target, solver)
    fits = [fit.fine_hyperelastic(problem, c, fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3))
            for c in (clean, folded)]

    def unreached(result):  # the farthest EI point from the predicted boundary nodes, mm
        return distance.directed_distances(target.points, mesh.points[nodes] + result.displacement[nodes]).max()

    assert fits[1].info["start_scale"] == scale and fits[0].info["start_scale"] == 1.0
    assert fits[1].info["start_radius_mm"] == radius
    assert fit.inverted_elements(mesh, fits[1].displacement) == 0
    assert fits[1].rms_residual_mm < 1.05 * fits[0].rms_residual_mm
    assert unreached(fits[1]) < 1.05 * unreached(fits[0])
    np.testing.assert_allclose(fits[1].displacement[labelled.fixed_nodes],
                               np.broadcast_to(shift, (len(labelled.fixed_nodes), 3)))


def test_a_released_hilum_follows_an_ei_hilum_that_is_no_shifted_copy(fitted_case):
    """The EI surface is the EE ellipsoid inflated by 10 % with its hilum region pushed 4 mm further
    out (the EI hilum is not a moved copy of the EE one, as on the real scans). Held fixed, the hilum
    stays off it; released (``release_hilum``), it carries the coarse reaction as a load, follows
    the surface springs, reports how far it moved and inverts no element (measured: hilum nodes at
    most 4.8 mm from the EI surface held, 0.6 mm released; boundary mean 0.25 -> 0.06 mm; the hilum
    moved 3.3 mm on average)."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes = np.unique(facets)
    triangles = np.searchsorted(nodes, facets)
    points = mesh.points[nodes]
    normals = surfaces.vertex_normals(points, triangles)
    centre = mesh.points[labelled.fixed_nodes].mean(axis=0)
    dent = 4.0 * np.exp(-np.sum((points - centre) ** 2, axis=1) / (2 * 6.0**2))
    target = fit.target_surface(1.1 * points + dent[:, None] * normals, triangles, max_edge_mm=1.0)
    surf = fit.surface_nodes(mesh, labelled)
    coarse = with_load(fit.fit_loads(solver, mesh, patterns, surf, target), patterns)
    problem = problem_for(mesh, labelled, target, solver)
    held, released = (fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3,
                                                                                     release_hilum=release))
                      for release in (False, True))

    def off_surface(result, which):  # distance (mm) of boundary nodes to the EI tangent plane nearest them
        x = mesh.points[which] + result.displacement[which]
        _, nearest = target.tree.query(x)
        return np.abs(np.einsum("ij,ij->i", target.normals[nearest], x - target.points[nearest]))

    hilum = labelled.fixed_nodes
    assert off_surface(held, hilum).min() > 2.0
    assert off_surface(released, hilum).max() < 0.25 * off_surface(held, hilum).max()
    assert off_surface(released, nodes).mean() < 0.6 * off_surface(held, nodes).mean()
    assert fit.inverted_elements(mesh, released.displacement) == 0
    assert not held.info["hilum_released"] and "hilum_motion_mm" not in held.info
    assert released.info["hilum_released"] and released.info["hilum_motion_mm"]["mean"] > 1.0
    amg = fit.fine_hyperelastic(replace(problem, solver_method="amg"), coarse, fit.HyperelasticOptions(
        stiffness_kpa_per_mm=1 / 3, release_hilum=True))  # no Dirichlet dofs left: the tethers hold
    np.testing.assert_allclose(amg.displacement, released.displacement, atol=1e-3)


def test_line_of_sight_and_far_power_pull_the_surface_further_into_a_narrow_recess():
    """A finer ellipsoid (32 k tets, 2.5 mm boundary edges) and an EI surface with a bump 12 mm
    high and 3 mm wide (a recess tip). The bump's flanks face sideways, so their tangent planes
    pass by the nodes below them: turning those springs toward the line of sight brings the
    predicted surface closer to the tip, and so does stiffening the backward springs of the far EI
    points (``far_power`` 4), with no element inverted (measured: farthest EI point 4.3 mm with
    plane springs, 3.5 with line of sight, 3.2 with far power 4 too)."""
    mesh = ellipsoid_mesh(refine=4)
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 1.5)
    solver = fem.make_solver(fem.assemble_stiffness(mesh, 1.0, 0.3),
                                   fem.node_dofs(labelled.fixed_nodes), method="direct")
    patterns = fit.region_load_patterns(mesh, labelled)
    nodes = np.unique(facets)
    triangles = np.searchsorted(nodes, facets)
    points = mesh.points[nodes]
    bump = 12.0 * np.exp(-np.sum((points - [0.0, 0.0, -25.0]) ** 2, axis=1) / (2 * 3.0**2))
    target = fit.target_surface(1.1 * points + bump[:, None] * surfaces.vertex_normals(points, triangles),
                                    triangles, max_edge_mm=0.7)
    surf = fit.surface_nodes(mesh, labelled)
    coarse = with_load(fit.fit_loads(solver, mesh, patterns, surf, target), patterns)
    problem = problem_for(mesh, labelled, target, solver, size_mm=1.5)
    planes, uniform, boosted = (fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(
                                    stiffness_kpa_per_mm=1 / 1.5, far_power=power, line_of_sight=sight))
                                for power, sight in ((0, False), (0, True), (4, True)))

    def unreached(result):  # the farthest EI point from the predicted boundary nodes, mm
        return distance.directed_distances(target.points, mesh.points[nodes] + result.displacement[nodes]).max()

    assert unreached(boosted) < 0.93 * unreached(uniform) < 0.9 * 0.93 * unreached(planes)
    assert fit.inverted_elements(mesh, boosted.displacement) == 0
    assert boosted.info["far_power"] == 4.0 and uniform.info["far_power"] == 0.0
    assert uniform.info["line_of_sight"] and not planes.info["line_of_sight"]


def _folds_first(monkeypatch, calls: int):
    """Make ``fit.inverted_elements`` report a fold for its first ``calls`` calls (all of
    them for a negative count) and count truly afterwards: drives the softening branches of the
    fine steps, whose real folds need meshes too large for a unit test."""
    real = fit.inverted_elements
    seen = []

    def counting(mesh, displacement):
        seen.append(1)
        return 7 if calls < 0 or len(seen) <= calls else real(mesh, displacement)

    for module in (fit.springs, fit.pressure_field):  # where the fine steps look it up
        monkeypatch.setattr(module, "inverted_elements", counting)


def test_springs_softened_by_a_fold_report_the_stiffness_behind_their_result(fitted_case, monkeypatch):
    """Two folding tries halve the springs twice; the result is then the one of springs a quarter
    as stiff from the start, and the summary's stiffness says so. When every try folds, the coarse
    state comes back with the stiffness it was given."""
    mesh, facets, labelled, solver, patterns = fitted_case
    _, target, surf, coarse, load = bump_case(fitted_case)
    problem = problem_for(mesh, labelled, target, solver)
    plain = fit.fine_springs(problem, coarse, fit.SpringsOptions(stiffness_kpa_per_mm=1 / 12, iterations=2))
    _folds_first(monkeypatch, 2)
    softened = fit.fine_springs(problem, coarse, fit.SpringsOptions(stiffness_kpa_per_mm=1 / 3, iterations=2))
    assert softened.info["spring_kPa_per_mm"] == pytest.approx(1 / 12)
    np.testing.assert_allclose(softened.displacement, plain.displacement, atol=1e-9)
    _folds_first(monkeypatch, -1)
    stuck = fit.fine_springs(problem, coarse, fit.SpringsOptions(stiffness_kpa_per_mm=1 / 3, iterations=2))
    np.testing.assert_array_equal(stuck.displacement, coarse.displacement)
    assert stuck.info["spring_kPa_per_mm"] == pytest.approx(1 / 3) and len(stuck.history) == 1
    # one measure throughout: the forward plane RMS, from the start state on
    assert stuck.history[0] == softened.history[0] == fit.terms.surface_plane_rms(coarse.displacement, surf, target,
                                                                                target.tree)
    assert softened.rms_residual_mm == fit.terms.surface_plane_rms(softened.displacement, surf, target, target.tree)


def test_pressure_field_reports_the_regularisation_it_used_and_warns_of_folds_it_kept(fitted_case, monkeypatch,
                                                                                    caplog):
    """The Tikhonov weight grows tenfold per folding try, at most four times; the summary's weight is
    the one of the returned fit (the same fit as one started at that weight) and folds left over are
    a warning."""
    mesh, facets, labelled, solver, patterns = fitted_case
    _, target, surf, coarse, _ = bump_case(fitted_case)
    problem = problem_for(mesh, labelled, target, solver)
    direct = fit.fine_pressure_field(problem, coarse, fit.PressureFieldOptions(spacing_mm=12.0, regularisation=1e-1))
    _folds_first(monkeypatch, 2)
    raised = fit.fine_pressure_field(problem, coarse, fit.PressureFieldOptions(spacing_mm=12.0, regularisation=1e-3))
    assert raised.info["regularisation"] == pytest.approx(1e-1)
    np.testing.assert_allclose(raised.displacement, direct.displacement, atol=1e-9)
    _folds_first(monkeypatch, -1)
    with caplog.at_level("WARNING", logger="LungFERegLib.fit.pressure_field"):
        kept = fit.fine_pressure_field(problem, coarse, fit.PressureFieldOptions(spacing_mm=12.0, regularisation=1e-3))
    assert kept.info["regularisation"] == pytest.approx(1e1)
    assert "7 inverted elements remain at regularisation 1.0e+01" in caplog.text


def test_hyperelastic_fit_reusing_its_newton_matrix_reaches_the_same_surface(fitted_case):
    """``refresh``: the Newton matrix formed every k-th iteration (and when the backward springs
    join), the steps between solved with the last factor. On the bump case every k reaches the
    surface of the fit that forms it every time, with fewer matrices and no inverted element
    (measured: 9 Newton steps for k = 1, 2, 3 with 9 / 5 / 4 matrices, rms residual 0.13787 /
    0.13790 / 0.13789 mm, energy within 0.015 %); a refresh below 1 is refused."""
    mesh, facets, labelled, solver, patterns = fitted_case
    nodes, target, surf, coarse, load = bump_case(fitted_case)
    problem = problem_for(mesh, labelled, target, solver)

    def run(refresh: int):
        return fit.fine_hyperelastic(problem, coarse, fit.HyperelasticOptions(stiffness_kpa_per_mm=1 / 3,
                                                                              iterations=30, refresh=refresh))

    every, second, third = run(1), run(2), run(3)
    assert every.info["newton_matrices"] == len(every.info["line_search_steps"])
    for reused in (second, third):
        assert reused.info["newton_matrices"] < len(reused.info["line_search_steps"])
        assert reused.rms_residual_mm < 1.01 * every.rms_residual_mm, (reused.rms_residual_mm, every.rms_residual_mm)
        kept = reused.info["energy_uJ"][reused.info["returned_iteration"]]
        least = every.info["energy_uJ"][every.info["returned_iteration"]]
        assert kept < least + 1e-3 * abs(least), (kept, least)
        assert np.all(tet_signed_volumes(mesh.points + reused.displacement, mesh.tets) > 0)
    with pytest.raises(ValueError, match="refresh must be a whole number of iterations >= 1"):
        run(0)
