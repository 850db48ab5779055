"""Detection on real microscopy images that ship inside installed packages (not collected
by pytest): scikit-image's ``cell`` (a micrograph of one cell on a noisy, textured
substrate; the only brightfield-like microscope image the installed packages carry —
no bead or colloid images are installed, stardist is not).

    .venv/bin/python tests/bench/real_images.py [--out docs/img]

Prints what each detector finds and writes an overlay per image (robots red circles,
spheres red rings, debris green boxes). There is no ground truth: the point is what a
detector built for our rig does on frames from rigs we have never seen (robots found
on a frame with none are false; spheres and debris are judged by eye on the overlay).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import describe  # noqa: E402
from oetdm.daemon.commands.detect import draw_overlay  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.pipeline.detect_checks import frame_warnings  # noqa: E402


def cases():
    from skimage import data

    base = DetectionParams()
    yield "cell", data.cell(), base, "as is (pixel size unknown; detector at its nominal 1.61 µm/px)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(describe())
    print("| image | size | setting | robots | spheres | debris | warnings | s |")
    print("|---|---|---|---|---|---|---|---|")
    for name, img, params, note in cases():
        t0 = time.perf_counter()
        scene = detect(img, params)
        dt = time.perf_counter() - t0
        warns = frame_warnings(img, scene)
        print(
            f"| {name} | {img.shape[1]}x{img.shape[0]} {img.dtype} | {note} | {len(scene.robots)} | "
            f"{len(scene.targets)} | {len(scene.debris)} | {'; '.join(warns) or '–'} | {dt:.2f} |"
        )
        over = draw_overlay(img, scene)
        cv2.imwrite(str(args.out / f"real_{name}_overlay.png"), over)
    return 0


if __name__ == "__main__":
    sys.exit(main())
