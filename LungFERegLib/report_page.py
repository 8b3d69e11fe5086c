"""The report page of one run, ``report.html``: the report picture and the key numbers of
summary.json in one self-contained HTML file.

Self-contained: the PNG is inlined as a base64 ``data:`` URI and the style sheet is inline; the
page has no scripts and refers to no other file and no network address, so it can be mailed or
archived alone (its size is about 4/3 of the PNG's). Every text taken from the summary is HTML
escaped.
"""

from __future__ import annotations

import base64
import html


_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 1.5em;
       color: #222; max-width: 2040px; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.15em; margin: 1.2em 0 0.4em; }
p.note { color: #555; margin-top: 0; }
img { width: 100%; height: auto; border: 1px solid #ccc; }
table { border-collapse: collapse; margin-bottom: 0.6em; font-size: 0.95em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.7em; text-align: left; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f0f0f0; }
ul.warnings li { color: #8a4b00; }
.tables { display: flex; flex-wrap: wrap; gap: 0 2.5em; align-items: flex-start; }
"""


def _number(value, digits: int = 3) -> str:
    """A number as text with ``digits`` significant digits; anything else as it is."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "–" if value is None else str(value)
    return f"{value:d}" if isinstance(value, int) else f"{value:#.{digits}g}".rstrip(".")


def _get(summary: dict, *keys, default=None):
    for key in keys:
        if not isinstance(summary, dict) or key not in summary:
            return default
        summary = summary[key]
    return summary


def warnings_of(summary: dict) -> list[str]:
    """What a reader should be warned about in a run's summary: the notes the Slicer module's
    status line shows (``slicer_adapter.run_notes``: little EE/EI overlap, an HU offset between
    the CTs, inverted elements kept)."""
    from .slicer_adapter import run_notes

    return run_notes(summary)


def notes_of(summary: dict) -> list[str]:
    """The boundary regions' notes of a run's summary (e.g. the hilum fixed automatically)."""
    return [str(note) for note in _get(summary, "regions", "notes", default=[]) or []]


def summary_tables(summary: dict, grid=None) -> list[tuple[str, list[str], list[list[str]]]]:
    """The tables of the page: (heading, column headers, rows of cell texts) from a run's
    summary (summary.json as a dict; missing entries are left out or shown as "–"). grid: the
    output grid (``ImageGeometry``), shown under *Case*."""
    tables = []
    case = [[name, str(path)] for name, path in (_get(summary, "inputs", default={}) or {}).items() if path]
    if grid is not None:
        case.append(["output grid", f"{' × '.join(str(n) for n in grid.size)} voxels of "
                                    f"{' × '.join(f'{s:.4g}' for s in grid.spacing)} mm (LPS)"])
    tables.append(("Case", ["", ""], case))

    masks = _get(summary, "masks", default={})
    scaled = {"ee_volume_mm3": 1e-3, "ei_volume_mm3": 1e-3, "volume_ratio": 1.0, "ee_inside_ei_fraction": 100.0}
    volumes = [[label, _number(masks[key] * scaled[key], 4), unit]
               for key, label, unit in (("ee_volume_mm3", "EE lung (mask)", "mL"), ("ei_volume_mm3", "EI lung (mask)", "mL"),
                                        ("volume_ratio", "EI / EE", ""),
                                        ("ee_inside_ei_fraction", "EE lung inside the EI lung", "%"))
               if masks.get(key) is not None]
    predicted = _get(summary, "mesh", "predicted_volume_mm3")
    if predicted is not None:
        volumes.append(["EI lung predicted by the model", _number(predicted / 1e3, 4), "mL"])
    tables.append(("Lung volumes", ["", "value", "unit"], volumes))

    strain = _get(summary, "strain", default={})
    rows = [[("J" if name == "J" else f"ε_{name}")] + [_number(strain[name].get(k), 4) for k in ("mean", "std", "min", "max")]
            for name in ("xx", "yy", "zz", "xy", "xz", "yz", "J") if name in strain]
    tables.append(("Strain and J over the lung voxels (world LPS axes, dimensionless)",
                   ["", "mean", "SD", "min", "max"], rows))

    error = _get(summary, "surface_error", default={})
    moved = _get(summary, "mask_surface_error", default={})  # the EE mask moved by the displacement volume
    tables.append(("Surface error (predicted EI surface to EI surface)",
                   ["", "mesh boundary", "EE mask moved by the displacement"],
                   [[label, _number(error[key], 4), _number(moved.get(key), 4)] for key, label in
                    (("hausdorff_mm", "Hausdorff (mm)"), ("hausdorff_percent", "Hausdorff (% of the characteristic length)"),
                     ("hd95_mm", "HD95 (mm)"), ("mean_mm", "mean (mm)"),
                     ("characteristic_length_mm", "characteristic length (mm)")) if key in error]))

    options, loads, mesh = (_get(summary, key, default={}) for key in ("options", "loads", "mesh"))
    fit = [[label, _number(value, 4)] for label, value in (
        ("fine step", options.get("fine")), ("load basis", options.get("load_basis")),
        ("material", options.get("material")), ("mesher", options.get("mesher")),
        ("mesh size (mm)", options.get("mesh_size_mm")), ("E (kPa)", options.get("E_kPa")), ("ν", options.get("nu")),
        ("hilum", options.get("hilum")), ("solver", options.get("solver")),
        ("mesh nodes / tets", f"{mesh.get('nodes', '–')} / {mesh.get('tets', '–')}"),
        ("smallest dihedral angle (°)", mesh.get("min_dihedral_deg")),
        ("inverted elements", mesh.get("inverted_elements")),
        ("coarse fit RMS residual (mm)", loads.get("coarse_rms_residual_mm")),
        ("fine fit RMS residual (mm)", loads.get("fine_rms_residual_mm"))) if value is not None]
    landmarks = _get(summary, "landmarks")
    if landmarks:
        fit += [["landmarks used / skipped", f"{landmarks.get('used')} / {landmarks.get('skipped')}"],
                ["landmark residual before → after, mean (mm)",
                 f"{_number(_get(landmarks, 'residual_before_mm', 'mean'))} → "
                 f"{_number(_get(landmarks, 'residual_after_mm', 'mean'))}"]]
    tables.append(("Fit", ["", ""], fit))

    timings = _get(summary, "timings_s", default={})
    tables.append(("Timings (s)", ["stage", "s"], [[stage, _number(seconds, 3)] for stage, seconds in timings.items()]))
    return tables


def _table(heading: str, header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header) if any(header) else ""
    body = "".join("<tr>" + "".join(f"<td{' class=n' if c and _is_number(cell) else ''}>{html.escape(cell)}</td>"
                                    for c, cell in enumerate(row)) + "</tr>" for row in rows)
    return (f"<section><h2>{html.escape(heading)}</h2><table>" + (f"<tr>{head}</tr>" if head else "") + body
            + "</table></section>")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def report_page(png: bytes, summary: dict, grid=None, title: str = "LungFEReg report") -> str:
    """The HTML text of the page: title, warnings and notes, ``summary_tables`` and the picture
    (``png`` inlined as a data URI)."""
    warnings, notes = warnings_of(summary), notes_of(summary)
    warning_html = ("<h2>Warnings</h2><ul class=warnings>" + "".join(f"<li>{html.escape(w)}</li>" for w in warnings)
                    + "</ul>") if warnings else "<p class=note>No warnings.</p>"
    if notes:
        warning_html += "<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"
    image = base64.b64encode(png).decode("ascii")
    tables = "".join(_table(*table) for table in summary_tables(summary, grid))
    return ("<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>"
            "<p class=note>Strain and J from the finite-element fit of the end-expiration (EE) lung to the "
            "end-inspiration (EI) lung; world LPS axes, millimetres. The full numbers are in summary.json.</p>"
            f"{warning_html}"
            f"<div class=tables>{tables}</div>"
            f"<h2>Pictures</h2><img alt=\"LungFEReg report picture\" src=\"data:image/png;base64,{image}\">"
            "</body></html>\n")
