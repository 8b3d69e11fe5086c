"""The picture report of one run (report.png): strain slices, histograms, surface error, regions.

matplotlib with the Agg backend, no display needed. Slices are taken through the lung centre along
the array axes of the reference grid closest to the world (LPS) axes, and labelled with those axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .regions import REGION_NAMES


def _axis_closest_to(direction: np.ndarray, world_axis: int) -> int:
    """numpy array axis (0 = k, 1 = j, 2 = i) whose grid direction is closest to a world axis."""
    index_axis = int(np.argmax(np.abs(direction[world_axis, :])))  # 0 = i, 1 = j, 2 = k
    return 2 - index_axis


def _slice(volume: np.ndarray, axis: int, index: int) -> np.ndarray:
    return np.take(volume, index, axis=axis)


def write_report(result, path: Path, extras: dict | None = None) -> Path:
    """Write a PNG report of a ``RegistrationResult``. extras: optional {"truth_strain": dict of
    (k, j, i) arrays, "mask": (k, j, i) voxels where the truth is defined, "accuracy": dict} from a
    phantom, shown as a recovered-vs-true panel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # no pyplot: no global figure state, no GUI backend

    geometry = result.reference_geometry
    inside = result.grid_lung_mask
    direction = geometry.direction_matrix
    coronal_axis = _axis_closest_to(direction, 1)  # normal along y (anterior-posterior)
    centre = np.round(np.argwhere(inside).mean(axis=0)).astype(int)
    extras = extras or {}

    fig = Figure(figsize=(18, 13))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 4)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.05, top=0.93, wspace=0.35, hspace=0.3)
    fig.suptitle("LungFEReg report (strain in world LPS axes; slices through the lung centre)")
    for ax, name, cmap in zip(axes[0], ("zz", "xx", "yy", "J"), ("RdBu_r", "RdBu_r", "RdBu_r", "viridis")):
        index = centre[coronal_axis]
        image = np.where(_slice(inside, coronal_axis, index), _slice(result.grid_strain[name], coronal_axis, index),
                         np.nan)
        finite = image[np.isfinite(image)]
        if name == "J":
            vmin, vmax = (np.percentile(finite, [2, 98]) if finite.size else (0.5, 1.5))
        else:
            limit = np.percentile(np.abs(finite), 98) if finite.size else 0.1
            vmin, vmax = -limit, limit
        shown = ax.imshow(image, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax)
        ax.set_title(("J = det F" if name == "J" else f"ε_{name}") + " (coronal-like slice)")
        fig.colorbar(shown, ax=ax, shrink=0.8)
        ax.set_xticks([]); ax.set_yticks([])

    for name in ("xx", "yy", "zz", "xy", "xz", "yz"):
        axes[1, 0].hist(result.grid_strain.inside_values(name), bins=60, histtype="step", label=f"ε_{name}")
    axes[1, 0].set_title("linear strain, lung voxels"); axes[1, 0].legend(fontsize=8, loc="upper right")
    axes[1, 1].hist(result.grid_strain.inside_values("J"), bins=60, histtype="stepfilled", color="tab:green")
    axes[1, 1].set_title("Jacobian J")
    real = (np.ones(len(result.surface_distance_mm), bool) if result.surface_node_real is None
            else result.surface_node_real)
    axes[1, 2].hist(result.surface_distance_mm[real], bins=60, histtype="stepfilled", color="tab:red")
    err = result.summary["surface_error"]
    views = result.summary.get("field_of_view", {})
    cut = " (real surface)" if any(views.get(name, {}).get("cut") for name in ("ee", "ei")) else ""
    axes[1, 2].set_title(f"surface distance to EI (mm): HD {err['hausdorff_mm']:.2f} "
                         f"({err['hausdorff_percent']:.2f} %), HD95 {err['hd95_mm']:.2f}{cut}")

    points = result.ee_mesh.points
    centroids = points[result.facets].mean(axis=1)
    for code, name in REGION_NAMES.items():
        sel = result.facet_regions == code
        if sel.any():
            axes[1, 3].scatter(centroids[sel, 0], centroids[sel, 2], s=2, label=name)
    axes[1, 3].set_xlabel("x (LPS, + = patient left) mm"); axes[1, 3].set_ylabel("z (superior) mm")
    axes[1, 3].set_title("boundary regions (EE, frontal projection)")
    axes[1, 3].legend(fontsize=8, markerscale=4, loc="upper left")  # loc="best" is slow on large meshes, and warns
    axes[1, 3].set_aspect("equal")

    loads = result.summary["loads"]["coarse"]
    names = list(loads)
    axes[2, 0].barh(range(len(names)), [loads[n] for n in names], color="tab:purple")
    axes[2, 0].set_yticks(range(len(names)), names, fontsize=7)
    axes[2, 0].set_title("coarse loads (kPa, outward traction)")

    boundary = result.boundary_nodes
    predicted = points[boundary] + result.displacement[boundary]
    coloured = axes[2, 1].scatter(predicted[:, 0], predicted[:, 2], c=result.surface_distance_mm, s=2, cmap="magma")
    fig.colorbar(coloured, ax=axes[2, 1], shrink=0.8, label="mm")
    axes[2, 1].set_title("predicted EI surface coloured by distance to EI (mm)")
    if result.landmarks is not None:  # matched landmarks: EI target (x), predicted (o), joined
        used = result.landmarks.used
        target, predicted_points = result.landmarks.pairs.ei.points[used], result.landmark_residuals["predicted"][used]
        axes[2, 1].plot(np.stack([target[:, 0], predicted_points[:, 0]]), np.stack([target[:, 2], predicted_points[:, 2]]),
                        color="tab:cyan", lw=0.8)
        axes[2, 1].scatter(target[:, 0], target[:, 2], marker="x", color="tab:cyan", s=20, label="landmark (EI)")
        axes[2, 1].scatter(predicted_points[:, 0], predicted_points[:, 2], facecolors="none", edgecolors="tab:blue",
                           s=20, label="predicted")
        after = result.summary["landmarks"]["residual_after_mm"].get("mean", float("nan"))
        axes[2, 1].set_title(f"predicted EI surface (distance to EI, mm); landmarks: mean residual {after:.2f} mm",
                             fontsize=9)
        axes[2, 1].legend(fontsize=7, loc="upper left")
    axes[2, 1].set_aspect("equal")

    truth = extras.get("truth_strain")
    if truth is not None:
        compared = extras.get("mask", inside)
        for ax, name in zip(axes[2, 2:], ("zz", "J")):
            t, r = truth[name][compared], result.grid_strain[name][compared]
            step = max(1, t.size // 20000)
            ax.scatter(t[::step], r[::step], s=1, alpha=0.3)
            lo, hi = np.percentile(np.concatenate([t, r]), [1, 99])
            ax.plot([lo, hi], [lo, hi], "k--", lw=1)
            stats = extras.get("accuracy", {}).get(name, {})
            ax.set_title(f"{'ε_' + name if name != 'J' else 'J'}: recovered vs true "
                         f"(r = {stats.get('pearson_r', float('nan')):.2f})")
            ax.set_xlabel("true"); ax.set_ylabel("recovered")
    else:
        for ax in axes[2, 2:]:
            ax.axis("off")
        timings = result.summary["timings_s"]
        axes[2, 2].text(0, 1, "timings (s)\n" + "\n".join(f"{k}: {v:.2f}" for k, v in timings.items()),
                        va="top", family="monospace", fontsize=9)
    path = Path(path)
    tmp = path.with_name(f".tmp_{path.name}")
    fig.savefig(tmp, dpi=80, format="png")  # fixed margins: tight_layout would draw the figure twice
    tmp.replace(path)
    return path
