"""``oetdm detect FRAME... --out DIR``: robots, targets and debris per frame (DESIGN §5).

Writes ``DIR/det_<stem>.json`` (camera pixels, with the per-frame ``seconds``) and, with
``--overlay``, ``DIR/det_<stem>.png`` with the detections drawn. A frame that cannot be
read or analysed gets an error line; the others are still processed; the exit code is
2 if any failed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="detect robots, microspheres and debris in frames")
    p.add_argument("frames", nargs="+", type=Path, metavar="FRAME", help="TIFF, PNG or .npy frames")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--overlay", action="store_true", help="also write a PNG with detections drawn")
    p.set_defaults(func=run)


def read_frame(path: Path) -> np.ndarray:
    """A frame from a TIFF, PNG/JPEG (any bit depth) or ``.npy`` file; ``ValueError``
    when it cannot be read."""
    from devices.frame_files import check_frame_file

    if not path.is_file():
        raise ValueError("no such file")
    check_frame_file(path)  # from the header: a huge frame is refused before it is decoded
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            import tifffile

            return np.asarray(tifffile.imread(path))
        if suffix == ".npy":
            return np.load(path, allow_pickle=False)
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file
        raise ValueError(f"cannot read: {exc}") from None
    if img is None:
        raise ValueError("cannot read: not an image file OpenCV understands")
    return img


def draw_overlay(frame: np.ndarray, scene) -> np.ndarray:
    """An 8-bit BGR image: robots and spheres red (heading line), debris green boxes."""
    import cv2

    f = frame.astype(np.float32)
    lo, hi = np.percentile(f, [0.5, 99.8])
    g = np.clip((f - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    for d in scene.debris:
        x0, y0, x1, y1 = (int(round(v)) for v in d.bbox)
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (0, 200, 0), 1)
    for t in scene.targets:
        cv2.circle(img, (int(round(t.x)), int(round(t.y))), int(round(t.radius + 2)), (0, 0, 255), 1)
    for r in scene.robots:
        c = (int(round(r.x)), int(round(r.y)))
        cv2.circle(img, c, int(round(r.radius)), (0, 0, 255), 2)
        tip = (int(round(r.x + r.radius * math.cos(r.theta))), int(round(r.y + r.radius * math.sin(r.theta))))
        cv2.line(img, c, tip, (0, 0, 255), 2)
    return img


def detect_file(path: Path, out: Path, overlay: bool) -> Path:
    """Detect in one file and write its JSON (and overlay); returns the JSON path."""
    from pipeline.detect import detect

    frame = read_frame(path)
    scene = detect(frame)
    data = scene.to_json()
    data["seconds"] = float(scene.extras["seconds"])
    target = out / f"det_{path.stem}.json"
    target.write_text(json.dumps(data, indent=1))
    if overlay:
        import cv2

        cv2.imwrite(str(out / f"det_{path.stem}.png"), draw_overlay(frame, scene))
    return target


def run(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError
    from pipeline.detect_prep import FrameError

    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"cannot create {args.out}: {exc}") from None
    failed = 0
    for path in args.frames:
        try:
            target = detect_file(path, args.out, args.overlay)
        except (ValueError, FrameError) as exc:
            failed += 1
            print(f"oetdm detect: error: {path}: {exc}", file=sys.stderr)
            continue
        data = json.loads(target.read_text())
        print(f"{path}: {len(data['robots'])} robots, {len(data['targets'])} targets, "
              f"{len(data['debris'])} debris in {data['seconds']:.3f} s -> {target}")
    if failed:
        raise CommandError(f"{failed} of {len(args.frames)} frames failed")
    return 0
