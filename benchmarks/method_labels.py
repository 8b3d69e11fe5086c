"""The benchmarks' method labels: a fine method of ``pipeline.FINE_METHODS`` with optional
suffixes, e.g. ``springs+shift`` or ``hyperelastic+deform+far4``: ``+shift`` / ``+deform`` run
with ``--hilum translate`` / ``deform``; ``+farP`` (hyperelastic only, where allowed) with
``--hyperelastic-far-power P``. Shared by fine_methods.py and validate_real.py."""
from __future__ import annotations

from LungFERegLib.pipeline import FINE_METHODS, HYPERELASTIC_STEPS

HILUM_SUFFIXES = {"": "fixed", "shift": "translate", "deform": "deform"}  # "": a bare trailing "+"


def parse_method(label: str, far_power: bool = True) -> tuple[str, str, float]:
    """(fine method, hilum mode, far power) of a method label; raises ValueError naming what is
    wrong. far_power=False: a ``+farP`` suffix is refused (the caller sets the power otherwise)."""
    fine, *suffixes = label.split("+")
    far = [s for s in suffixes if s.startswith("far")]
    hilum = [s for s in suffixes if not s.startswith("far")]
    if fine not in FINE_METHODS:
        raise ValueError(f"{label!r}: unknown fine method {fine!r}")
    if len(hilum) > 1 or any(s not in HILUM_SUFFIXES for s in hilum):
        raise ValueError(f"{label!r}: at most one of +shift, +deform")
    if far and (not far_power or len(far) > 1 or fine not in HYPERELASTIC_STEPS):
        raise ValueError(f"{label!r}: one +farP, after hyperelastic only" if far_power else
                         f"{label!r}: no +farP here (use --hyperelastic-far-power)")
    try:
        power = float(far[0][3:]) if far else 0.0
    except ValueError:
        raise ValueError(f"{label!r}: +farP takes a number") from None
    return fine, HILUM_SUFFIXES[hilum[0]] if hilum else "fixed", power
