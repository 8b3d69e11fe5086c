"""``pipeline.register`` end to end on the phantom (issue 4): frame invariance, mesh refinement,
the mesh-to-grid strain path, progress and cancel, and an accuracy regression guard.

The phantom's physical lungs do not depend on the grid, so the same case on an LPS, a RAS and an
oblique grid must give the same answer. Every expensive run happens once (module-scoped cache);
meshes are coarse (2 mm, 1.4-1.5 mm for the refinement and accuracy checks).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_around
from scipy.spatial.transform import Rotation

from LungFERegLib import accuracy, cli, fem, fit, meshing, phantom, pipeline, regions, resample, surfaces
from LungFERegLib import field_of_view as fov
from LungFERegLib.geometry import TENSOR_COMPONENTS, ImageGeometry, lps_to_ras_points
from LungFERegLib.io import InputError
from LungFERegLib.mesh import TetMesh, facet_normals, node_components
from LungFERegLib.pipeline import Cancelled, RegistrationOptions
from LungFERegLib.slicer_adapter import strain_to_ras
from LungFERegLib.strain import strain_measures

COARSE = 2.0


@pytest.fixture(scope="module")
def cases():
    """Phantoms (seed 0) by grid direction, built on first use."""
    cache: dict[str, phantom.Phantom] = {}

    def get(direction: str) -> phantom.Phantom:
        if direction not in cache:
            cache[direction] = phantom.make_phantom(seed=0, direction=direction)
        return cache[direction]

    return get


@pytest.fixture(scope="module")
def runs(cases):
    """register() results by (direction, mesh size, fine method), computed on first use. Each
    run's progress calls are kept in ``progress_log[key]``."""
    cache: dict[tuple, pipeline.RegistrationResult] = {}
    progress_log: dict[tuple, list[tuple[float, str]]] = {}

    def get(direction: str, mesh_size: float = COARSE, fine: str = "none") -> pipeline.RegistrationResult:
        key = (direction, mesh_size, fine)
        if key not in cache:
            case = cases(direction)
            calls = progress_log.setdefault(key, [])
            cache[key] = pipeline.register(
                case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                RegistrationOptions(mesh_size_mm=mesh_size, fine=fine),
                fixed_mask=case.fixed_mask, fixed_geometry=case.geometry,
                progress=lambda fraction, message: calls.append((fraction, message)))
        return cache[key]

    get.progress_log = progress_log
    return get


def strain_means(result: pipeline.RegistrationResult) -> dict[str, float]:
    return {name: result.summary["strain"][name]["mean"] for name in (*TENSOR_COMPONENTS, "J")}


# --------------------------------------------------------------------------- 4. frame invariance

def test_ras_grid_holds_the_same_physical_voxels(cases):
    """Premise of the LPS/RAS comparison: voxel (k, j, i) of the RAS grid is voxel
    (k, nj-1-j, ni-1-i) of the LPS grid, and the phantom's lungs are the same there."""
    lps, ras = cases("lps"), cases("ras")
    np.testing.assert_allclose(ras.geometry.voxel_centres_lps()[:, ::-1, ::-1], lps.geometry.voxel_centres_lps(),
                               atol=1e-9)
    assert np.array_equal(ras.ee_mask[:, ::-1, ::-1], lps.ee_mask)
    assert np.array_equal(ras.ei_mask[:, ::-1, ::-1], lps.ei_mask)


@pytest.mark.parametrize("fine", ["none", "pressure-field"])
def test_lps_and_ras_grids_give_the_same_strain(runs, fine):
    lps, ras = runs("lps", fine=fine), runs("ras", fine=fine)
    a, b = strain_means(lps), strain_means(ras)
    assert abs(a["zz"] - b["zz"]) <= 0.01, (a, b)
    for name in ("xx", "yy", "xy", "xz", "yz", "J"):  # the summary is LPS for both grids
        assert abs(a[name] - b[name]) <= 0.01, (name, a, b)
    # voxel by voxel, at the same physical voxel centres (flip i and j of the RAS arrays)
    both = lps.grid_lung_mask & ras.grid_lung_mask[:, ::-1, ::-1]
    assert both.sum() >= 0.999 * lps.grid_lung_mask.sum()
    for name in ("zz", "xz", "yz"):
        difference = np.abs(lps.grid_strain[name] - ras.grid_strain[name][:, ::-1, ::-1])[both]
        assert np.percentile(difference, 99) <= 0.005, name
        # a strain expressed in the wrong (RAS) axes would differ by 2|xz|, far above the bound
        assert lps.grid_strain[name][both].std() > 0.005, name
    u_difference = np.linalg.norm(lps.grid_displacement - ras.grid_displacement[:, ::-1, ::-1], axis=-1)[both]
    assert np.percentile(u_difference, 99) <= 0.05


@pytest.mark.parametrize("fine", ["none", "pressure-field"])
def test_strain_in_ras_axes_flips_xz_and_yz(runs, fine):
    """The strain recomputed from the RAS mesh and RAS displacement equals the LPS strain mapped
    with ``slicer_adapter.strain_to_ras``: xz and yz change sign, the rest does not."""
    result = runs("ras", fine=fine)
    mesh_ras = TetMesh(lps_to_ras_points(result.ee_mesh.points), result.ee_mesh.tets)
    strain_ras = strain_measures(fem.displacement_gradient(mesh_ras, lps_to_ras_points(result.displacement)))
    mapped = strain_to_ras({name: result.element_strain[name] for name in (*TENSOR_COMPONENTS, "J")})
    for name in (*TENSOR_COMPONENTS, "J"):
        np.testing.assert_allclose(strain_ras[name], mapped[name], atol=1e-12, err_msg=name)
    for name in ("xz", "yz"):
        assert np.abs(result.element_strain[name]).max() > 0.01
        np.testing.assert_allclose(strain_ras[name], -result.element_strain[name], atol=1e-12)
    summary_ras = strain_to_ras(strain_means(result))
    lps = strain_means(runs("lps", fine=fine))
    assert abs(summary_ras["zz"] - lps["zz"]) <= 0.01
    assert abs(summary_ras["xz"] + lps["xz"]) <= 0.01 and abs(summary_ras["yz"] + lps["yz"]) <= 0.01


def test_oblique_grid_gives_the_same_result(runs, cases):
    lps, oblique = runs("lps", fine="pressure-field"), runs("oblique", fine="pressure-field")
    a, b = strain_means(lps), strain_means(oblique)
    for name in (*TENSOR_COMPONENTS, "J"):
        assert abs(a[name] - b[name]) <= 0.01, (name, a, b)
    assert abs(lps.summary["surface_error"]["mean_mm"] - oblique.summary["surface_error"]["mean_mm"]) <= 0.05
    # the displacement field on the rotated grid, sampled at the LPS lung voxel centres (LPS vectors)
    lps_case = cases("lps")
    centres = lps_case.geometry.voxel_centres_lps()[lps.grid_lung_mask]
    sampled = resample.sample_field(oblique.grid_displacement, oblique.reference_geometry, centres)
    difference = np.linalg.norm(sampled - lps.grid_displacement[lps.grid_lung_mask], axis=1)
    # the oblique voxelisation of the same lungs gives a slightly different mesh and fixed region:
    # measured median 0.08 mm, against a median error of 0.7 mm from the true displacement
    error = np.linalg.norm(lps.grid_displacement - lps_case.truth_displacement, axis=-1)[lps.grid_lung_mask]
    message = f"median {np.median(difference):.3f}, p95 {np.percentile(difference, 95):.3f} mm"
    assert np.median(difference) <= 0.15 and np.median(difference) <= 0.25 * np.median(error), message
    assert np.percentile(difference, 95) <= 0.3, message


# --------------------------------------------------------------------------- 5. mesh refinement

def test_coarse_fit_converges_under_mesh_refinement(runs):
    coarse, fine = runs("lps", 2.0, "none"), runs("lps", 1.4, "none")
    assert fine.ee_mesh.n_tets > 2 * coarse.ee_mesh.n_tets
    assert abs(strain_means(coarse)["zz"] - strain_means(fine)["zz"]) <= 0.01
    assert abs(strain_means(coarse)["J"] - strain_means(fine)["J"]) <= 0.02
    mean_coarse = coarse.summary["surface_error"]["mean_mm"]
    mean_fine = fine.summary["surface_error"]["mean_mm"]
    assert abs(mean_coarse - mean_fine) <= 0.15 and mean_fine <= mean_coarse + 0.02
    loads_coarse, loads_fine = coarse.summary["loads"]["coarse"], fine.summary["loads"]["coarse"]
    assert loads_coarse.keys() == loads_fine.keys()
    a = np.array([loads_coarse[k] for k in loads_coarse])
    b = np.array([loads_fine[k] for k in loads_coarse])
    assert np.linalg.norm(a - b) <= 0.1 * np.linalg.norm(a), (loads_coarse, loads_fine)


@pytest.mark.parametrize("fine", ["displacement", "springs", "hyperelastic", "pressure-field"])
def test_every_fine_step_closes_the_gap_left_by_the_coarse_fit(runs, fine):
    """Each fine step starts from the coarse solution and must bring the surface closer to the EI
    surface without inverting elements (measured mean distance: coarse 0.67 mm; displacement 0.32,
    springs 0.24, hyperelastic 0.09, pressure-field 0.22 mm)."""
    coarse, refined = runs("lps", fine="none"), runs("lps", fine=fine)
    assert refined.summary["mesh"]["inverted_elements"] == 0
    assert refined.summary["loads"]["coarse"] == coarse.summary["loads"]["coarse"]  # same coarse step
    assert refined.summary["loads"]["fine_rms_residual_mm"] < 0.5 * coarse.summary["loads"]["coarse_rms_residual_mm"]
    assert refined.summary["surface_error"]["mean_mm"] < 0.6 * coarse.summary["surface_error"]["mean_mm"]
    # predicted EI volume / EI mask volume, measured: coarse 0.99, displacement 0.93, springs 0.97,
    # pressure-field 0.98 (the displacement step's smoothed vector corrections shrink convex parts)
    ratio = refined.summary["mesh"]["predicted_volume_mm3"] / refined.summary["masks"]["ei_volume_mm3"]
    assert 0.9 <= ratio <= 1.1


def _region_area_fractions(result: pipeline.RegistrationResult) -> dict[str, float]:
    _, areas = facet_normals(result.ee_mesh.points, result.facets)
    return {name: float(areas[result.facet_regions == code].sum() / areas.sum())
            for code, name in regions.REGION_NAMES.items()}


def test_automatic_regions_do_not_depend_on_the_mesh_size(runs):
    """The automatic boundary regions describe the anatomy: the area share of each region must
    not change much between a 2 mm and a 3 mm mesh of the same lungs."""
    reference = _region_area_fractions(runs("lps", 2.0, "none"))
    coarse = _region_area_fractions(runs("lps", 3.0, "none"))
    for name in ("diaphragm", "rib_cage", "mediastinal"):
        assert abs(coarse[name] - reference[name]) <= 0.2 * reference[name], (name, reference, coarse)


def test_a_coarse_mesh_never_silently_fuses_the_lungs(cases):
    case = cases("lps")
    try:
        result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                                   RegistrationOptions(mesh_size_mm=4.0, fine="none"),
                                   fixed_mask=case.fixed_mask, fixed_geometry=case.geometry)
    except InputError as exc:  # acceptable: a clear error that names the mesh size and the components
        assert "mesh" in str(exc) and "component" in str(exc), str(exc)
        return
    assert result.summary["masks"]["ee_components"] == 2
    assert result.summary["mesh"]["n_components"] == 2


# --------------------------------------------------------------------------- 7. affine map through the mesh path

def test_affine_map_strain_is_exact_on_an_oblique_anisotropic_grid(cases):
    case = cases("oblique")
    mesh = meshing.mesh_mask(case.ee_mask, case.geometry, size_mm=COARSE)
    g = case.geometry
    spacing = (0.7, 0.9, 1.1)
    grid = ImageGeometry(tuple(int(np.ceil(n * s / t)) for n, s, t in zip(g.size, g.spacing, spacing)),
                         spacing, g.origin, g.direction)
    a = np.array([[0.10, 0.03, -0.05], [0.02, 0.08, 0.04], [-0.06, 0.01, 0.15]])
    b = np.array([0.5, -1.0, -2.0])
    u = mesh.points @ a.T + b
    gradient = fem.displacement_gradient(mesh, u)
    np.testing.assert_allclose(gradient, np.broadcast_to(a, gradient.shape), atol=1e-12)
    element = strain_measures(gradient, green_lagrange=True)
    expected = strain_measures(a, green_lagrange=True)
    inside, points, cells = resample.mesh_to_grid(mesh, grid, {"displacement": u}, element)
    voxel_volume = grid.voxel_volume_mm3
    assert inside.sum() * voxel_volume == pytest.approx(meshing.mesh_quality(mesh).volume_mm3, rel=0.03)
    for name, value in expected.items():
        np.testing.assert_allclose(cells[name][inside], float(value), atol=1e-12, err_msg=name)
        assert np.all(cells[name][~inside] == 0), name
    centres = grid.voxel_centres_lps()[inside]
    np.testing.assert_allclose(points["displacement"][inside], centres @ a.T + b, atol=1e-9)


def test_a_much_finer_input_grid_gives_the_same_result(runs, cases):
    """The phantom's masks split into 3 x 3 x 3 sub-voxels (0.2 mm, 27 times the voxels) are the
    same lungs: register coarsens them for the geometry stages (to 0.4 mm, since the 2 mm mesh
    needs no finer) and must give the answer of the 0.6 mm grid, on the same output grid."""
    case = cases("lps")
    g = case.geometry

    def split(mask):
        return np.repeat(np.repeat(np.repeat(mask, 3, axis=0), 3, axis=1), 3, axis=2)

    fine = ImageGeometry(tuple(3 * n for n in g.size), tuple(s / 3 for s in g.spacing),
                         tuple(g.index_to_lps(np.full((1, 3), -1.0 / 3.0))[0]), g.direction)
    # the hilum mask on the fine grid too, without its geometry: it defaults to the EE input grid
    result = pipeline.register(split(case.ee_mask), fine, split(case.ei_mask), fine,
                               RegistrationOptions(mesh_size_mm=COARSE, fine="none"),
                               fixed_mask=split(case.fixed_mask), reference_geometry=g)
    reference = runs("lps", COARSE, "none")
    working = result.summary["masks"]["working_spacing_mm"]
    np.testing.assert_allclose(working["ee"], 0.4)
    np.testing.assert_allclose(working["ei"], 0.4)
    np.testing.assert_allclose(reference.summary["masks"]["working_spacing_mm"]["ee"], g.spacing)  # kept
    assert result.grid_strain["zz"].shape == reference.grid_strain["zz"].shape
    assert result.ee_mesh.n_tets == pytest.approx(reference.ee_mesh.n_tets, rel=0.05)
    for name in ("J", "zz"):
        assert result.summary["strain"][name]["mean"] == pytest.approx(reference.summary["strain"][name]["mean"],
                                                                       abs=0.01), name
    assert result.summary["masks"]["volume_ratio"] == pytest.approx(reference.summary["masks"]["volume_ratio"],
                                                                    rel=0.01)
    assert result.summary["surface_error"]["mean_mm"] < 1.5 * reference.summary["surface_error"]["mean_mm"] + 0.05


def test_hilum_translate_follows_scans_that_differ_by_a_translation(cases):
    """The EI scan is the EE scan moved by t (the same mask, origin shifted, on the oblique grid):
    with ``hilum="translate"`` each lung shifts by t and stays unstrained; with the hilum fixed
    the fit can only deform the lung toward the moved surface."""
    case = cases("oblique")
    t = np.array([2.0, -3.0, 4.0])
    g = case.geometry
    moved = ImageGeometry(g.size, g.spacing, tuple(np.asarray(g.origin) + t), g.direction)
    results = {hilum: pipeline.register(case.ee_mask, g, case.ee_mask, moved,
                                        RegistrationOptions(mesh_size_mm=COARSE, fine="none", hilum=hilum),
                                        fixed_mask=case.fixed_mask)
               for hilum in ("fixed", "translate")}
    shifted = results["translate"].summary
    assert shifted["options"]["hilum"] == "translate"
    assert set(shifted["loads"]["hilum_shift_mm"]) == {"lung0", "lung1"}
    for value in shifted["loads"]["hilum_shift_mm"].values():
        np.testing.assert_allclose(value, t, atol=0.25)
    # the 2 mm mesh is a little smaller than the marching-cubes EI surface, hence not exactly 1
    swelling = {hilum: r.summary["strain_elements"]["J"]["mean"] - 1.0 for hilum, r in results.items()}
    assert abs(swelling["translate"]) < 0.02 and swelling["fixed"] > 5 * abs(swelling["translate"])
    assert results["fixed"].summary["loads"]["hilum_shift_mm"] == {}
    assert results["fixed"].summary["surface_error"]["mean_mm"] > 3 * shifted["surface_error"]["mean_mm"]
    with pytest.raises(InputError, match="hilum"):
        RegistrationOptions(hilum="free").validated()


# --------------------------------------------------------------------------- 8. progress and cancel

def test_progress_is_monotone_and_names_the_stages(runs):
    runs("lps", fine="pressure-field")
    calls = runs.progress_log[("lps", COARSE, "pressure-field")]
    fractions = np.array([f for f, _ in calls])
    assert len(calls) > len(pipeline.STAGES)
    assert np.all((fractions >= 0) & (fractions <= 1))
    assert np.all(np.diff(fractions) >= 0), fractions
    assert calls[-1] == (1.0, "done")
    messages = " | ".join(m for _, m in calls)
    for stage in pipeline.STAGES:
        assert stage.replace("_", " ") in messages, stage


@pytest.mark.parametrize("stage", ["meshing", "coarse fit", "fine fit"])
def test_cancel_from_the_callback_stops_register(cases, stage):
    case = cases("lps")
    seen: list[str] = []

    def cancel(fraction: float, message: str) -> None:
        seen.append(message)
        if message.startswith(stage):
            raise Cancelled(f"cancelled at {message}")

    with pytest.raises(Cancelled, match=f"cancelled at {stage}"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=COARSE, fine="pressure-field"),
                          fixed_mask=case.fixed_mask, progress=cancel)
    assert seen[-1].startswith(stage)  # nothing ran after the cancel
    later = pipeline.STAGES[pipeline.STAGES.index(stage.replace(" ", "_")) + 1:]
    assert not any(m.startswith(s.replace("_", " ")) for m in seen for s in later)


def test_openblas_runs_on_one_thread_inside_register_and_is_restored(cases):
    """Idle OpenBLAS threads spin and take cores from PARDISO: register() limits them to one
    for its duration (also when it stops with an exception) and gives the caller's setting back."""
    from threadpoolctl import ThreadpoolController, threadpool_info

    def openblas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["internal_api"] == "openblas"}

    if not openblas_threads():
        pytest.skip("this numpy does not use OpenBLAS")
    case = cases("lps")
    seen: list[set[int]] = []

    def probe(fraction: float, message: str) -> None:
        seen.append(openblas_threads())
        if message.startswith("coarse fit"):
            raise Cancelled("enough")

    with ThreadpoolController().select(internal_api="openblas").limit(limits=2):
        with pytest.raises(Cancelled):
            pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                              RegistrationOptions(mesh_size_mm=COARSE, fine="none"),
                              fixed_mask=case.fixed_mask, progress=probe)
        assert openblas_threads() == {2}
    assert seen and all(threads == {1} for threads in seen), seen


@pytest.mark.parametrize("caller_limit", [None, 2])
def test_register_calls_overlapping_in_threads_share_one_openblas_limit(caller_limit):
    """OpenBLAS has one process-wide pool. Two register calls in worker threads that end in the
    order they did not start in (A enters, B enters, A ends, B ends): both run on one OpenBLAS
    thread to their end, and the setting from before is back afterwards, whether or not the
    caller holds a threadpoolctl limit of its own (independent limits left B on the caller's
    threads once A ended, and the process on one thread after B)."""
    import contextlib
    import threading

    from threadpoolctl import ThreadpoolController, threadpool_info

    def openblas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["internal_api"] == "openblas"}

    if not openblas_threads():
        pytest.skip("this numpy does not use OpenBLAS")
    a_inside, b_inside, a_ended, seen = threading.Event(), threading.Event(), threading.Event(), {}

    @pipeline._openblas_on_one_thread
    def call_a() -> None:
        a_inside.set()
        assert b_inside.wait(30)
        seen["A"] = openblas_threads()

    @pipeline._openblas_on_one_thread
    def call_b() -> None:
        b_inside.set()
        assert a_ended.wait(30)
        seen["B after A ended"] = openblas_threads()

    outer = (ThreadpoolController().select(internal_api="openblas").limit(limits=caller_limit)
             if caller_limit else contextlib.nullcontext())
    with outer:
        before = openblas_threads()
        first = threading.Thread(target=call_a)
        first.start()
        assert a_inside.wait(30)
        second = threading.Thread(target=call_b)
        second.start()
        first.join(30)
        a_ended.set()
        second.join(30)
        assert seen == {"A": {1}, "B after A ended": {1}}
        assert openblas_threads() == before


def test_a_stiffer_region_from_a_label_map_on_another_grid_strains_less(runs, cases):
    """Regional stiffness: the superior half of the lungs 10x stiffer, given as a label map on the
    oblique grid while the masks are on the LPS grid. The summary counts the tets that reach
    above the cut (to within a voxel), tets the cut runs through get a modulus in between, and
    the stiff tets expand far less than the same tets with uniform stiffness while the rest
    expands more (the lungs still fill the EI masks)."""
    case, oblique = cases("lps"), cases("oblique").geometry
    z_cut = float(np.median(case.geometry.voxel_centres_lps()[case.ee_mask][:, 2]))
    labels = np.where(oblique.voxel_centres_lps()[..., 2] > z_cut, 2, 1)
    uniform = runs("lps")
    stiff = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                              RegistrationOptions(mesh_size_mm=COARSE, fine="none", regional_moduli_kpa=((2, 10.0),)),
                              fixed_mask=case.fixed_mask, stiffness_labels=labels, stiffness_geometry=oblique)
    z = stiff.ee_mesh.points[stiff.ee_mesh.tets].mean(axis=1)[:, 2]
    record = stiff.summary["options"]["regional_E_kPa"]["2"]
    half_diagonal = 0.5 * float(np.linalg.norm(oblique.spacing))
    corner_z = stiff.ee_mesh.points[stiff.ee_mesh.tets][..., 2]
    assert np.sum(corner_z.min(axis=1) > z_cut + half_diagonal) <= record["tets"]  # the tets reaching in
    assert record["tets"] <= np.sum(corner_z.max(axis=1) > z_cut - half_diagonal)
    assert record["E_kPa"] == 10.0 and 0.4 < record["volume_fraction"] < 0.6
    assert uniform.summary["options"]["regional_E_kPa"] == {}
    upper = z > z_cut
    # stress follows each tet's own modulus: mean stress = bulk modulus x volume strain
    fields, E = stiff.element_strain, stiff.element_youngs_modulus_kpa
    volume_strain = fields["xx"] + fields["yy"] + fields["zz"]
    np.testing.assert_allclose(fields["stress_mean"], E / (3 * (1 - 2 * 0.3)) * volume_strain, rtol=1e-9, atol=1e-12)
    assert np.all(E[corner_z.min(axis=1) > z_cut + half_diagonal] == 10.0)
    assert np.all(E[corner_z.max(axis=1) < z_cut - half_diagonal] == 1.0)
    assert np.all((E >= 1.0) & (E <= 10.0))  # tets the cut runs through: their volume mean
    J_stiff, J_uniform = stiff.element_strain["J"], uniform.element_strain["J"]
    assert np.mean(J_stiff[upper] - 1) < 0.5 * np.mean(J_uniform[upper] - 1)
    assert np.mean(J_stiff[~upper] - 1) > np.mean(J_uniform[~upper] - 1)


@pytest.mark.parametrize("fine", ["springs", "image"])
def test_only_the_stiffness_matters_not_how_it_is_given(cases, fine):
    """E = 5 kPa everywhere given as --E 5, or as --E 1 with a label map that gives every tet
    5 kPa: the same K, so the same fit, also for the steps that weigh their data terms against K
    (springs, image)."""
    case = cases("lps")
    images = dict(ee_ct=case.ee_ct, ei_ct=case.ei_ct) if fine == "image" else {}
    results = [pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                                 RegistrationOptions(mesh_size_mm=COARSE, fine=fine, **options),
                                 fixed_mask=case.fixed_mask, **images, **maps)
               for options, maps in [(dict(youngs_modulus_kpa=5.0), {}),
                                     (dict(youngs_modulus_kpa=1.0, regional_moduli_kpa=((1, 5.0),)),
                                      dict(stiffness_labels=np.ones(case.geometry.array_shape, np.int16)))]]
    assert results[1].summary["options"]["regional_E_kPa"]["1"]["volume_fraction"] == pytest.approx(1.0)
    np.testing.assert_allclose(results[1].displacement, results[0].displacement, rtol=0, atol=1e-6)


@pytest.mark.parametrize("options, labels, message", [
    (dict(regional_moduli_kpa=((2, 10.0),)), None, "needs both a label map"),
    (dict(), "map", "needs both a label map"),
    (dict(regional_moduli_kpa=((9, 10.0),)), "map", r"no tet of the EE lung lies in a voxel labelled \[9\]"),
    (dict(regional_moduli_kpa=((2, 10.0),)), "half", "not a label map"),
    (dict(regional_moduli_kpa=((2, 10.0),)), "short", "stiffness label map has shape"),
    (dict(regional_moduli_kpa=((2, 10.0), (2, 3.0))), "map", "given two regional moduli"),
    (dict(regional_moduli_kpa=((2, 0.0),)), "map", "Young's modulus"),
    (dict(regional_moduli_kpa=((-1, 5.0),)), "map", "non-negative integers"),
])
def test_regional_stiffness_input_errors(cases, options, labels, message):
    case = cases("lps")
    maps = {None: None, "map": np.full(case.geometry.array_shape, 2), "half": np.full(case.geometry.array_shape, 1.5),
            "short": np.full((3, 3, 3), 2)}
    with pytest.raises(InputError, match=message):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=COARSE, fine="none", **options),
                          fixed_mask=case.fixed_mask, stiffness_labels=maps[labels])


def test_a_finer_pressure_field_fits_the_surface_closer(runs, cases):
    """--field-spacing sets the spacing of the pressure field's traction basis: more patterns at
    a finer spacing, a closer surface fit; the default (2.5 mesh sizes here) is recorded too, and
    a spacing that is not a positive length is refused."""
    case = cases("lps")
    default = runs("lps", fine="pressure-field").summary["loads"]
    fine = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                             RegistrationOptions(mesh_size_mm=COARSE, fine="pressure-field", field_spacing_mm=3.0),
                             fixed_mask=case.fixed_mask).summary["loads"]
    assert default["fine_info"]["basis_spacing_mm"] == pytest.approx(2.5 * COARSE)
    assert fine["fine_info"]["basis_spacing_mm"] == 3.0
    assert fine["fine_info"]["n_basis"] > 1.5 * default["fine_info"]["n_basis"]
    assert fine["fine_rms_residual_mm"] < 0.9 * default["fine_rms_residual_mm"]
    for bad in (0.0, -2.0, float("nan")):
        with pytest.raises(InputError, match="pressure-field spacing must be a positive length"):
            RegistrationOptions(field_spacing_mm=bad).validated()


def test_neo_hookean_material_keeps_the_fitted_surface_and_relaxes_the_interior(runs, cases):
    """--material neo-hookean: the boundary displacement of the linear fit is kept exactly, the
    interior moves a little (recorded), and the stress is the neo-Hookean Cauchy stress of the
    relaxed state, not the linear one; an unknown material is refused."""
    case = cases("lps")
    linear = runs("lps", fine="pressure-field")
    messages = []
    nh = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                           RegistrationOptions(mesh_size_mm=COARSE, fine="pressure-field", material="neo-hookean"),
                           fixed_mask=case.fixed_mask, progress=lambda f, m: messages.append(m))
    assert any(m.startswith("stress: neo-Hookean load step") for m in messages)  # timed as its own stage
    assert "stress" in nh.timings_s and "stress" in linear.timings_s
    boundary = linear.boundary_nodes
    assert np.array_equal(nh.displacement[boundary], linear.displacement[boundary])
    change = np.linalg.norm(nh.displacement - linear.displacement, axis=1)
    info = nh.summary["options"]["material_info"]
    assert 0 < change.max() < 0.25 * COARSE and info["max_interior_change_mm"] == pytest.approx(change.max())
    assert nh.summary["options"]["material"] == "neo-hookean" and linear.summary["options"]["material_info"] == {}
    expected = fem.neo_hookean_stress(fem.displacement_gradient(nh.ee_mesh, nh.displacement), 1.0, 0.3)
    np.testing.assert_allclose(nh.element_strain["von_mises"], expected["von_mises"], rtol=1e-12)
    assert abs(nh.summary["stress_elements"]["stress_mean"]["mean"]
               - linear.summary["stress_elements"]["stress_mean"]["mean"]) > 0.05
    with pytest.raises(InputError, match="unknown material"):
        RegistrationOptions(material="mooney").validated()


def test_the_hyperelastic_step_reports_the_stress_of_the_model_it_fits(runs, capsys):
    """--fine hyperelastic: the displacement is the neo-Hookean fit's own equilibrium (no interior
    re-solve), the stress is that model's Cauchy stress of it, and the summary says so."""
    result = runs("lps", fine="hyperelastic")
    options = result.summary["options"]
    assert options["material"] == "neo-hookean" and "neo-Hookean equilibrium" in options["material_info"]["interior"]
    gradient = fem.displacement_gradient(result.ee_mesh, result.displacement)
    expected = fem.neo_hookean_stress(gradient, 1.0, 0.3)
    np.testing.assert_allclose(result.element_strain["von_mises"], expected["von_mises"], rtol=1e-12)
    info = result.summary["loads"]["fine_info"]
    steps = info["line_search_steps"]
    assert all(0 < s <= 1 for s in steps)  # no Newton step rejected
    assert info["stopped"] == "energy settled" and len(steps) < fit.hyperelastic.HYPERELASTIC_ITERATIONS  # measured: 10
    assert len(info["energy_uJ"]) == len(steps) + 1 and info["returned_iteration"] <= len(steps)
    cli.print_summary(result.summary)
    assert (f"hyperelastic fit: {len(steps)} Newton steps (energy settled), the state after "
            f"{info['returned_iteration']} kept" in capsys.readouterr().out)


def test_hyperelastic_iterations_are_checked_and_reach_the_step(cases):
    """--hyperelastic-iterations caps the Newton steps (recorded), must leave at least
    one two-way step after the forward ones (four in the hyperelastic step, one after the distance
    step; auto, which may run either, is checked again once resolved), and is refused with another
    fine step."""
    case = cases("lps")
    for bad in (4, 2.5, -1):
        with pytest.raises(InputError, match="must be a whole number above 4 .the forward-only iterations the "
                                             "hyperelastic step starts with."):
            RegistrationOptions(fine="hyperelastic", hyperelastic_iterations=bad).validated()
    with pytest.raises(InputError, match="above 1 .the forward-only iterations the distance-hyperelastic step"):
        RegistrationOptions(fine="distance-hyperelastic", hyperelastic_iterations=1).validated()
    assert RegistrationOptions(fine="distance-hyperelastic", hyperelastic_iterations=2).validated()
    assert RegistrationOptions(hyperelastic_iterations=3).validated()  # auto: masks only runs distance-hyperelastic
    with pytest.raises(InputError, match="above 4 .the forward-only iterations the hyperelastic step"):
        pipeline._resolved_options(RegistrationOptions(hyperelastic_iterations=3), None, None, None, None, landmarks=True)
    with pytest.raises(InputError, match="but the fine step is 'springs'; drop it or use --fine hyperelastic"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=3.0, fine="springs", hyperelastic_iterations=6))
    result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                               RegistrationOptions(mesh_size_mm=3.0, fine="hyperelastic", hyperelastic_iterations=5),
                               fixed_mask=case.fixed_mask)
    assert len(result.summary["loads"]["fine_info"]["line_search_steps"]) == 5
    assert result.summary["options"]["hyperelastic_iterations"] == 5


def test_hyperelastic_far_power_is_checked_and_reaches_the_step(cases):
    """--hyperelastic-far-power: a number from 0 to 8, refused with another fine step, recorded,
    and handed to the step (its info says the power it used)."""
    case = cases("lps")
    for bad in (-1.0, 9.0, float("nan")):
        with pytest.raises(InputError, match="--hyperelastic-far-power must be a number from 0"):
            RegistrationOptions(fine="hyperelastic", hyperelastic_far_power=bad).validated()
    with pytest.raises(InputError, match="far-power .* fine step is 'springs'; drop it or use --fine hyperelastic"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=3.0, fine="springs", hyperelastic_far_power=4.0))
    result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                               RegistrationOptions(mesh_size_mm=3.0, fine="hyperelastic", hyperelastic_iterations=5,
                                                   hyperelastic_far_power=4.0), fixed_mask=case.fixed_mask)
    assert result.summary["options"]["hyperelastic_far_power"] == 4.0
    assert result.summary["loads"]["fine_info"]["far_power"] == 4.0
    assert not result.summary["loads"]["fine_info"]["far_forward"]  # the plain step: backward springs only
    assert result.summary["mesh"]["inverted_elements"] == 0


def test_masks_only_default_is_distance_hyperelastic_with_a_deformed_hilum(cases):
    """From masks alone (no landmarks) "auto" runs the distance step and then the hyperelastic step
    with the hilum released, far power 4 (backward springs only), one forward-only iteration and
    its Newton matrix formed every second iteration (all recorded); an explicit hilum and far power
    are kept, and with another fine step the far power stays off."""
    case = cases("lps")
    result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                               RegistrationOptions(mesh_size_mm=3.0, hyperelastic_iterations=5),
                               fixed_mask=case.fixed_mask)
    options, info = result.summary["options"], result.summary["loads"]["fine_info"]
    assert (options["fine"], options["hilum"], options["hyperelastic_far_power"]) == (
        "distance-hyperelastic", "deform", pipeline.HYPERELASTIC_FAR_POWER)
    assert info["hilum_released"] and info["far_power"] == 4.0 and "image_rms_HU" in info["distance"]
    assert info["forward_iterations"] == 1 and len(info["line_search_steps"]) <= 5 and not info["far_forward"]
    assert info["newton_matrices"] < len(info["line_search_steps"])  # formed every second iteration
    assert result.summary["mesh"]["inverted_elements"] == 0
    held = pipeline._resolved_options(RegistrationOptions(hilum="fixed", hyperelastic_far_power=0.0), None, None,
                                      None, case.geometry)
    assert (held.fine, held.hilum, held.hyperelastic_far_power) == ("distance-hyperelastic", "fixed", 0.0)
    surface_only = pipeline._resolved_options(RegistrationOptions(fine="pressure-field"), None, None, None,
                                              case.geometry)
    assert (surface_only.hilum, surface_only.hyperelastic_far_power) == ("fixed", 0.0)


def test_hilum_deform_releases_the_hilum_in_the_hyperelastic_step_only(cases):
    """--hilum deform: the coarse fit shifts each lung (as translate), the hyperelastic step then
    moves the hilum nodes too, and the summary says how far; with any other fine step it is
    refused, naming the fix."""
    case = cases("lps")
    with pytest.raises(InputError, match="--hilum deform .* fine step is 'springs': use --fine hyperelastic"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=3.0, fine="springs", hilum="deform"))
    with pytest.raises(InputError, match="unknown hilum mode 'loose'; choose auto, fixed, translate, deform"):
        RegistrationOptions(hilum="loose").validated()
    result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                               RegistrationOptions(mesh_size_mm=3.0, fine="hyperelastic", hilum="deform",
                                                   hyperelastic_iterations=5), fixed_mask=case.fixed_mask)
    info = result.summary["loads"]["fine_info"]
    assert result.summary["options"]["hilum"] == "deform" and info["hilum_released"]
    shifts = result.summary["loads"]["hilum_shift_mm"]  # the coarse fit's translation of each lung
    assert set(shifts) == {"lung0", "lung1"}
    hilum_nodes = np.unique(result.facets[result.facet_regions == regions.FIXED])
    _, lung = node_components(result.ee_mesh.n_nodes, result.ee_mesh.tets)
    shift = np.array([shifts[f"lung{c}"] for c in lung[hilum_nodes]])
    moved = np.linalg.norm(result.displacement[hilum_nodes] - shift, axis=1)
    assert moved.max() > 0.05  # not the translation alone
    np.testing.assert_allclose(info["hilum_motion_mm"]["max"], moved.max(), rtol=1e-9)
    assert result.summary["mesh"]["inverted_elements"] == 0


def test_neo_hookean_material_after_the_image_step_and_with_regional_stiffness(cases):
    """After the image step the fitted displacement is kept bit for bit (its interior comes from
    the CTs) and only the stress is the neo-Hookean one; with a stiffness map the neo-Hookean
    stress uses each tet's own modulus."""
    case = cases("lps")
    kwargs = dict(fixed_mask=case.fixed_mask, ee_ct=case.ee_ct, ei_ct=case.ei_ct)
    linear, nh = (pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                                    RegistrationOptions(mesh_size_mm=COARSE, fine="image", material=m), **kwargs)
                  for m in ("linear", "neo-hookean"))
    assert np.array_equal(nh.displacement, linear.displacement)
    assert "kept" in nh.summary["options"]["material_info"]["interior"]
    gradient = fem.displacement_gradient(nh.ee_mesh, nh.displacement)
    np.testing.assert_allclose(nh.element_strain["stress_mean"],
                               fem.neo_hookean_stress(gradient, 1.0, 0.3)["stress_mean"], rtol=1e-12)
    z = case.geometry.voxel_centres_lps()[..., 2]
    labels = np.where(z > np.median(z[case.ee_mask]), 2, 1)
    regional = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                                 RegistrationOptions(mesh_size_mm=COARSE, fine="pressure-field", material="neo-hookean",
                                                     regional_moduli_kpa=((2, 4.0),)),
                                 fixed_mask=case.fixed_mask, stiffness_labels=labels)
    E = regional.element_youngs_modulus_kpa
    assert E.min() == 1.0 and E.max() == 4.0 and 0 < np.mean((E > 1.0) & (E < 4.0)) < 0.2  # cut tets mixed
    gradient = fem.displacement_gradient(regional.ee_mesh, regional.displacement)
    np.testing.assert_allclose(regional.element_strain["von_mises"],
                               fem.neo_hookean_stress(gradient, E, 0.3)["von_mises"], rtol=1e-12)


def test_neo_hookean_material_refuses_inverted_elements_and_field_spacing_is_checked(cases, monkeypatch):
    """A folded result is refused, naming the fine steps that do not fold. --allow-inverted keeps
    it, but the neo-Hookean model is undefined there:
    refused with a message naming both options. --field-spacing finer than the mesh, or with a
    fine step that has no pressure field, is refused before any work."""
    case = cases("lps")
    real_fine_step = pipeline._fine_step

    def folding(*args, **kwargs):  # the fit, then one interior node pushed through its neighbours
        result = real_fine_step(*args, **kwargs)
        problem = args[0]
        mesh = problem.mesh
        interior = np.setdiff1d(np.arange(mesh.n_nodes), np.unique(problem.regions.facets))
        result.displacement[interior[0]] += 5.0 * COARSE
        return result

    monkeypatch.setattr(pipeline, "_fine_step", folding)
    options = dict(mesh_size_mm=COARSE, fine="none", allow_inverted=True)
    folded = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                               RegistrationOptions(**options), fixed_mask=case.fixed_mask)
    assert folded.summary["mesh"]["inverted_elements"] > 0
    with pytest.raises(InputError, match=r"inverted \(J <= 0\) after the 'none' fit: .* use --fine hyperelastic "
                                         r"\(it cannot invert an element\), --fine pressure-field, a larger"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=COARSE, fine="none"), fixed_mask=case.fixed_mask)
    with pytest.raises(InputError, match="--allow-inverted cannot be combined with --material neo-hookean"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(material="neo-hookean", **options), fixed_mask=case.fixed_mask)
    monkeypatch.setattr(pipeline, "_fine_step", real_fine_step)
    for fine, spacing, message in (("pressure-field", 0.5 * COARSE, "finer than the mesh"),
                                   ("springs", 10.0, "but the fine step is 'springs'")):
        calls = []
        with pytest.raises(InputError, match=message):
            pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                              RegistrationOptions(mesh_size_mm=COARSE, fine=fine, field_spacing_mm=spacing),
                              fixed_mask=case.fixed_mask, progress=lambda f, m: calls.append(m))
        assert not any(m.startswith(("meshing:", "regions")) for m in calls), calls  # before the meshing


# --------------------------------------------------------------------------- 10. accuracy guard

def test_accuracy_regression_guard(runs, cases):
    """Gross-regression guard on the default phantom (the issue-4 bars are measured in benchmarks/)."""
    result = runs("lps", 1.5, "pressure-field")
    case = cases("lps")
    assert result.summary["mesh"]["inverted_elements"] == 0
    assert result.summary["surface_error"]["hd95_mm"] <= 1.0
    lung = result.grid_lung_mask & case.ee_mask
    acc = accuracy.strain_accuracy(result.grid_strain, case.truth_strain, lung)
    assert abs(acc["zz"]["mean_error"]) <= 0.05, acc["zz"]
    assert acc["zz"]["pearson_r"] >= 0.3, acc["zz"]
    assert acc["J"]["mean_error"] == pytest.approx(0.0, abs=0.1)


def test_the_nodal_strain_volumes_are_the_default_and_closer_to_the_truth_than_the_element_ones(runs, cases):
    """The default grid strain is the element strain averaged at the nodes and interpolated
    (``resample.nodal_average``): on the phantom it correlates better with the smooth true strain
    than each voxel's own tet value (``strain_volumes="element"``), with the same lung-mean J;
    an unknown choice is refused."""
    result = runs("lps", 1.5, "pressure-field")
    case = cases("lps")
    assert result.summary["options"]["strain_volumes"] == "nodal"
    assert isinstance(result.grid_strain, resample.GriddedNodeFields)
    fields = {c: result.element_strain[c] for c in (*TENSOR_COMPONENTS, "J")}
    _, _, element = resample.mesh_to_grid(result.ee_mesh, case.geometry, cell_fields=fields)
    lung = result.grid_lung_mask & case.ee_mask
    nodal_acc = accuracy.strain_accuracy(result.grid_strain, case.truth_strain, lung)
    element_acc = accuracy.strain_accuracy(element, case.truth_strain, lung)
    for c in ("xx", "yy", "zz", "J"):
        assert nodal_acc[c]["pearson_r"] > element_acc[c]["pearson_r"], c
    assert nodal_acc["J"]["mean_error"] == pytest.approx(element_acc["J"]["mean_error"], abs=0.01)
    with pytest.raises(InputError, match="strain volumes 'smooth'; choose nodal or element"):
        RegistrationOptions(strain_volumes="smooth").validated()


def test_the_image_step_meshes_finer_by_default_and_a_given_size_wins(cases):
    """Without --mesh-size the image step aims at IMAGE_MESH_TARGET_TETS, the others at
    MESH_TARGET_TETS (the lattice spacing scales as the cube root of the volume per tet); a given
    size is used as it is."""
    case = cases("lps")
    size = {fine: pipeline.mesh_size(case.ee_mask, case.geometry, RegistrationOptions(fine=fine))
            for fine in ("image", "distance-hyperelastic", "pressure-field")}
    ratio = (pipeline.MESH_TARGET_TETS / pipeline.IMAGE_MESH_TARGET_TETS) ** (1 / 3)
    assert size["image"] == pytest.approx(ratio * size["distance-hyperelastic"], rel=1e-9)
    assert size["pressure-field"] == size["distance-hyperelastic"]
    assert size["distance-hyperelastic"] == pytest.approx(
        meshing.default_mesh_size(case.ee_mask, case.geometry, pipeline.MESH_TARGET_TETS))
    assert pipeline.mesh_size(case.ee_mask, case.geometry, RegistrationOptions(fine="image", mesh_size_mm=4.0)) == 4.0
    with pytest.raises(ValueError, match="resolved options"):
        pipeline.mesh_size(case.ee_mask, case.geometry, RegistrationOptions())


def test_the_moved_mask_surface_keeps_a_slit_that_the_mesh_smooths_over(cases):
    """``summary["mask_surface_error"]``: the EE mask's own surface moved by the displacement volume.
    A slit one voxel (0.6 mm) wide and 4-5 mm deep into a lung, in both masks, is narrower than the
    2 mm mesh, which closes it: the mesh's surface error grows by about the slit's depth, while the
    moved mask's stays under a voxel (the fit barely moves an unchanged lung)."""
    case = cases("lps")
    slit = case.ee_mask.copy()
    slit[40:62, 24, 12:22] = False  # j = 24 plane, from beyond the lateral wall (i = 14) 8 voxels in
    errors = {}
    for name, mask in (("plain", case.ee_mask), ("slit", slit)):
        result = pipeline.register(mask, case.geometry, mask, case.geometry,
                                   RegistrationOptions(mesh_size_mm=COARSE, fine="none"),
                                   fixed_mask=case.fixed_mask, fixed_geometry=case.geometry)
        errors[name] = (result.summary["surface_error"], result.summary["mask_surface_error"])
    (mesh_plain, mask_plain), (mesh_slit, mask_slit) = errors["plain"], errors["slit"]
    assert mesh_slit["hausdorff_mm"] > mesh_plain["hausdorff_mm"] + 1.5
    assert mask_slit["hausdorff_mm"] < 0.6 and mask_plain["hausdorff_mm"] < 0.6
    assert mask_slit["hausdorff_percent"] == pytest.approx(
        100 * mask_slit["hausdorff_mm"] / mask_slit["characteristic_length_mm"])


def test_the_moved_mask_surface_error_follows_an_affine_displacement_on_an_oblique_grid():
    """``pipeline.moved_mask_surface_error`` samples the displacement volume in its frame and axis
    order: an EE ellipsoid on an oblique grid of anisotropic voxels, the EI mask its image under
    x -> A x + b and the volume u(x) = A x + b - x (k, j, i, 3) LPS: the moved surface lies on the
    EI surface within about a voxel (1.1 mm; two masks rasterised apart); the same volume with its x and z components swapped, or reversed,
    lies millimetres off."""
    direction = tuple(Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix().ravel())
    centre, semi = np.array([3.3, -5.2, 7.7]), np.array([14.0, 10.0, 8.0])
    geometry = grid_around(centre, 24.0, (0.8, 1.1, 1.4), direction)
    a = np.array([[1.06, 0.03, 0.0], [0.0, 0.97, 0.04], [0.02, 0.0, 1.12]])
    b = np.array([1.5, -2.0, 3.0])
    x = geometry.voxel_centres_lps()
    ee = np.sum(((x - centre) / semi) ** 2, axis=-1) < 1
    ei = np.sum((((x - b) @ np.linalg.inv(a).T - centre) / semi) ** 2, axis=-1) < 1
    u = (x @ a.T + b - x).astype(np.float32)
    size = min(geometry.spacing)
    ei_points, ei_triangles = surfaces.mask_surface(ei, geometry, size_mm=size)

    def error(volume):
        return pipeline.moved_mask_surface_error(ee, geometry, volume, geometry, ei_points, ei_triangles, fov.UNCUT,
                                                 fov.UNCUT, 2 * semi[2], size)

    right = error(u)
    assert np.abs(u).max() > 3.0
    assert right["hausdorff_mm"] < 1.4 and right["mean_mm"] < 0.2, right  # about a voxel: two rasterised masks
    assert right["hausdorff_percent"] == pytest.approx(100 * right["hausdorff_mm"] / (2 * semi[2]))
    assert error(np.ascontiguousarray(u[..., ::-1]))["hausdorff_mm"] > 3.0
    assert error(-u)["hausdorff_mm"] > 4.0


def test_a_bad_thread_variable_is_refused_before_any_work(cases, monkeypatch):
    case = cases("lps")
    monkeypatch.setenv("LUNGFEREG_THREADS", "many")
    calls = []
    with pytest.raises(InputError, match="LUNGFEREG_THREADS='many' is not a positive integer"):
        pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                          RegistrationOptions(mesh_size_mm=COARSE, fine="none"), fixed_mask=case.fixed_mask,
                          progress=lambda f, m: calls.append(m))
    assert calls == []
