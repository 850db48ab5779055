"""``oetdm sim tissue fit`` and ``oetdm sim tissue generate``.

fit: brightfield frames (TIFF/PNG) -> segmentation (with optional ground-truth cell
annotations, one per frame) -> :class:`TissueModel` JSON. Each frame's concentration
(cells/µL) comes from ``--concentration`` (one value for all, or one per frame) or from
a ``c<number>`` token in its file name (``tissue_c50_000.tif``).

generate: synthetic frames at one concentration: per image ``tissue_c<C>_<k>.tif``
(16-bit brightfield-like), ``labels_c<C>_<k>.tif`` (int32 region ids),
``occupancy_c<C>_<k>.png`` (255 = blocked), ``cells_c<C>_<k>.csv`` (true cell centres,
px: the annotation ``fit --labels`` reads) and ``regions_c<C>_<k>.json`` (class per
region, counts, free space).
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
from oetdm.sim.tissue.model import LabelledImage, TissueModel, TissueModelError, default_model_path, fit_tissue_model
from oetdm.sim.tissue.segment import read_annotation, segment_image
from oetdm.sim.tissue.synth import free_space_fraction, synthesize

_CONC = re.compile(r"(?:^|[_\-.])c(\d+(?:\.\d+)?)(?=[_\-.]|$)")


def _fail(msg: str) -> int:
    print(f"oetdm sim tissue: error: {msg}", file=sys.stderr)
    return 2


def concentration_from_name(path: Path) -> float | None:
    """The ``c<number>`` token of a file name (cells/µL), or None."""
    m = _CONC.search(path.stem)
    return float(m.group(1)) if m else None


def read_frame(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        return tifffile.imread(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="*", type=Path, help="brightfield frames (TIFF/PNG)")
    p.add_argument(
        "--labels",
        nargs="+",
        type=Path,
        default=None,
        help="ground-truth cells per frame, same order: points CSV (x,y)/JSON or a mask image",
    )
    p.add_argument(
        "--concentration",
        nargs="+",
        type=float,
        default=None,
        help="cells/µL: one for all frames or one per frame (default: c<N> in the file name)",
    )
    p.add_argument("--pixel-size-um", type=float, default=1.61)
    p.add_argument("--debris-classes", type=int, default=6)
    p.add_argument(
        "--free-space-at-min",
        type=float,
        default=None,
        help="set density_scale so the lowest concentration leaves this free-space fraction",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="model JSON to write")


def _concentrations(args: argparse.Namespace) -> list[float]:
    n = len(args.images)
    if args.concentration is not None:
        if len(args.concentration) not in (1, n):
            raise ValueError(f"--concentration needs 1 or {n} values, got {len(args.concentration)}")
        vals = args.concentration * n if len(args.concentration) == 1 else list(args.concentration)
    else:
        vals = [concentration_from_name(p) for p in args.images]
        missing = [str(p) for p, c in zip(args.images, vals) if c is None]
        if missing:
            raise ValueError(
                "no concentration for "
                + ", ".join(missing[:3])
                + " (name it c<N>, e.g. tissue_c50_000.tif, or pass --concentration)"
            )
    if any(not (c > 0) for c in vals):
        raise ValueError("concentrations must be positive (cells/µL)")
    return vals


def run_fit(args: argparse.Namespace) -> int:
    """Segment the frames and fit a model; 0 on success, 2 on bad input."""
    if not args.images:
        return _fail("no images given to fit")
    if args.labels is not None and len(args.labels) != len(args.images):
        return _fail(f"{len(args.labels)} label files for {len(args.images)} images: give one per image")
    try:
        conc = _concentrations(args)
        samples = []
        for k, path in enumerate(args.images):
            ann = read_annotation(args.labels[k]) if args.labels else None
            seg = segment_image(read_frame(path), annotation=ann)
            samples.append(LabelledImage(seg.cell_labels, seg.debris_labels, conc[k], args.pixel_size_um))
        model = fit_tissue_model(
            samples,
            args.debris_classes,
            args.seed,
            description=f"fitted by oetdm sim tissue fit on {len(samples)} images",
        )
        if args.free_space_at_min is not None:
            from oetdm.sim.tissue.default import calibrate_density_scale

            model = calibrate_density_scale(model, args.free_space_at_min)
    except (OSError, ValueError) as exc:  # TissueModelError, AnnotationError, FrameError are ValueErrors
        return _fail(str(exc))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    print(f"fitted {model.n_images} images at {model.concentrations} cells/µL -> {args.out}")
    return 0


def add_generate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None, help="model JSON (default: the shipped model)")
    p.add_argument("--concentration", type=float, required=True, help="cells/µL, inside the fitted range")
    p.add_argument("--count", type=int, default=1, help="images to write")
    p.add_argument("--size", type=int, nargs="+", default=[2048], help="image side (or rows cols), px")
    p.add_argument("--mode", choices=("uniform", "variable"), default="uniform")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-render", action="store_true", help="skip the brightfield-like rendering")
    p.add_argument("--out", type=Path, required=True, help="output directory")


def write_synthetic(out: Path, stem: str, img, render: bool, seed: int) -> dict:
    """Write one synthetic image's files; returns its summary."""
    import tifffile

    tifffile.imwrite(out / f"labels_{stem}.tif", img.labels)
    cv2.imwrite(str(out / f"occupancy_{stem}.png"), img.occupancy.astype(np.uint8) * 255)
    with (out / f"cells_{stem}.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x", "y"])
        w.writerows(np.round(img.cell_points(), 2).tolist())
    if render:
        from oetdm.sim.tissue.brightfield import render_brightfield

        tifffile.imwrite(out / f"tissue_{stem}.tif", render_brightfield(img, seed=seed))
    info = {
        "concentration": img.concentration,
        "pixel_size_um": img.pixel_size_um,
        "classes": img.classes[1:].tolist(),
        "class_counts": img.class_counts().tolist(),
        "dropped": img.dropped,
        "free_space_200um_robot": free_space_fraction(img.occupancy, img.pixel_size_um, 100.0),
    }
    (out / f"regions_{stem}.json").write_text(json.dumps(info))
    return info


def run_generate(args: argparse.Namespace) -> int:
    """Write synthetic images; 0 on success, 2 on bad input."""
    if len(args.size) not in (1, 2) or min(args.size) < 64:
        return _fail("--size takes one or two sides of at least 64 px")
    if args.count < 1:
        return _fail("--count must be at least 1")
    shape = (args.size[0], args.size[-1])
    try:
        model = TissueModel.load(args.model or default_model_path())
        model.check_concentration(args.concentration)
    except TissueModelError as exc:
        return _fail(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    for k in range(args.count):
        img = synthesize(model, args.concentration, shape, mode=args.mode, seed=args.seed + k)
        stem = f"c{args.concentration:g}_{k:03d}"
        info = write_synthetic(args.out, stem, img, not args.no_render, args.seed + k)
        print(f"{stem}: {len(info['classes'])} regions, free space {100 * info['free_space_200um_robot']:.2f} %")
    return 0
