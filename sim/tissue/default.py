"""Build the shipped default model (``sim/tissue/data/default_model.json``).

No real tissue images ship with the project, so the default model is fitted on images
the project makes itself: suspensions drawn from the hand-set seed model
(:mod:`sim.tissue.seed`) at the seven concentrations, rendered brightfield-like
(:mod:`sim.tissue.brightfield`), segmented by :mod:`sim.tissue.segment` with the
ground-truth cell points as the annotation, and fitted (:func:`fit_tissue_model`).
Its manual ``density_scale`` is then set (bisection) so that a 1 cell/µL suspension
leaves the paper's 1.1 % free space for a 200 µm robot.

Run: ``python -m oetdm.sim.tissue.default [--images-per-concentration N] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from oetdm.sim.tissue.brightfield import render_brightfield
from oetdm.sim.tissue.model import (
    DEFAULT_CONCENTRATIONS,
    LabelledImage,
    TissueModel,
    default_model_path,
    fit_tissue_model,
)
from oetdm.sim.tissue.seed import seed_model
from oetdm.sim.tissue.segment import Annotation, segment_image
from oetdm.sim.tissue.synth import free_space_fraction, synthesize

PAPER_FREE_SPACE_AT_1 = 0.011  # seed paper III.B: 1 cell/µL leaves 1.1 % free space
ROBOT_RADIUS_UM = 100.0


def training_images(
    model: TissueModel, per_concentration: int, seed: int = 0, concentrations=DEFAULT_CONCENTRATIONS
) -> list[LabelledImage]:
    """Synthetic, rendered and re-segmented training images (variable-density mode)."""
    out = []
    for c in concentrations:
        for k in range(per_concentration):
            s = seed * 1000 + int(c) * 10 + k
            img = synthesize(model, c, model.image_shape, mode="variable", seed=s)
            seg = segment_image(render_brightfield(img, seed=s), annotation=Annotation(points=img.cell_points()))
            out.append(LabelledImage(seg.cell_labels, seg.debris_labels, c, model.pixel_size_um))
    return out


def mean_free_space(
    model: TissueModel,
    concentration: float,
    shape: tuple[int, int],
    seeds: int = 2,
    robot_radius_um: float = ROBOT_RADIUS_UM,
    pixel_size_um: float | None = None,
) -> float:
    """Mean free-space fraction of uniform-mode images at ``concentration``."""
    px = pixel_size_um or model.pixel_size_um
    vals = [
        free_space_fraction(synthesize(model, concentration, shape, px, seed=10_000 + s).occupancy, px, robot_radius_um)
        for s in range(seeds)
    ]
    return float(np.mean(vals))


def calibrate_density_scale(
    model: TissueModel,
    free_space: float = PAPER_FREE_SPACE_AT_1,
    concentration: float | None = None,
    iterations: int = 9,
    robot_radius_um: float = ROBOT_RADIUS_UM,
) -> TissueModel:
    """The model with ``density_scale`` set so that uniform images at ``concentration``
    (default: the lowest fitted) leave ``free_space`` for a robot of that radius."""
    c = model.concentration_range[0] if concentration is None else concentration
    lo, hi = math.log(0.05), math.log(50.0)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        f = mean_free_space(
            replace(model, density_scale=math.exp(mid)), c, model.image_shape, robot_radius_um=robot_radius_um
        )
        lo, hi = (mid, hi) if f > free_space else (lo, mid)
    return replace(model, density_scale=round(math.exp(0.5 * (lo + hi)), 4))


def build_default_model(per_concentration: int = 3, seed: int = 0) -> TissueModel:
    seed_m = seed_model()
    model = fit_tissue_model(training_images(seed_m, per_concentration, seed), seed=seed)
    model = calibrate_density_scale(model)
    free = mean_free_space(model, 1.0, model.image_shape, seeds=4)
    model.description = (
        f"Fitted on {model.n_images} synthetic 2048x2048 frames (1.61 um/px), {per_concentration} per "
        f"concentration at {', '.join(f'{c:g}' for c in model.concentrations)} cells/uL, drawn from the "
        "hand-set seed model sim/tissue/seed.py, rendered by sim/tissue/brightfield.py and segmented by "
        "sim/tissue/segment.py with the true cell centres as annotation. NOT fitted on real tissue images. "
        f"density_scale {model.density_scale:g} set so that 1 cell/uL leaves {100 * free:.2f} % free space "
        f"for a 200 um robot (paper: 1.1 %)."
    )
    model.extras = {"free_space_at_1": free, "robot_radius_um": ROBOT_RADIUS_UM, "seed": seed}
    return model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images-per-concentration", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=default_model_path())
    a = ap.parse_args(argv)
    m = build_default_model(a.images_per_concentration, a.seed)
    m.save(a.out)
    print(m.description)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
