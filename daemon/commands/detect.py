"""``oetdm detect FRAME... --out DIR``: robots, targets and debris per frame (DESIGN §5).

Writes ``DIR/det_<stem>.json`` (camera pixels, with the per-frame ``seconds``, each
robot's ``score`` and the frame's ``warnings``) and, with ``--overlay``,
``DIR/det_<stem>.png`` with the detections drawn. ``--config FILE`` reads the
``[detection]`` section of a rig config (or of a tuning output); ``--robots N`` (or that
section's ``expected_robots``) makes a frame with fewer robots a warning. A frame that
cannot be read or analysed gets an error line; the others are still processed; the
exit code is 2 if any failed.

``oetdm detect tune FRAME... --labels LABELS.csv --out detection.toml``: fits the
detector to a few labelled frames (:mod:`pipeline.detect_tune`), prints F1 before and
after per class, and writes a ``[detection]`` section.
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
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML with a [detection] section (a rig config or `detect tune` output)",
    )
    p.add_argument("--robots", type=int, default=None, help="how many robots the rig has (warn when fewer)")
    p.add_argument(
        "--labels",
        type=Path,
        nargs="+",
        default=None,
        help="tune only: CSV of class,x,y[,theta][,frame]; one per frame, or one with a frame column",
    )
    p.set_defaults(func=run)


def read_frame(path: Path) -> np.ndarray:
    """A frame from a TIFF, PNG/JPEG (any bit depth) or ``.npy`` file; ``ValueError``
    when it cannot be read."""
    from oetdm.devices.frame_files import check_frame_file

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


def detect_file(path: Path, out: Path, overlay: bool, params=None, expected_robots: int | None = None) -> Path:
    """Detect in one file and write its JSON (and overlay); returns the JSON path."""
    from oetdm.pipeline.detect import DetectionParams, detect
    from oetdm.pipeline.detect_checks import frame_warnings

    frame = read_frame(path)
    scene = detect(frame, params or DetectionParams())
    data = scene.to_json()
    data["seconds"] = float(scene.extras["seconds"])
    data["warnings"] = frame_warnings(frame, scene, expected_robots)
    target = out / f"det_{path.stem}.json"
    target.write_text(json.dumps(data, indent=1))
    if overlay:
        import cv2

        cv2.imwrite(str(out / f"det_{path.stem}.png"), draw_overlay(frame, scene))
    return target


def _section(args: argparse.Namespace):
    from oetdm.daemon.cli import CommandError
    from oetdm.pipeline.detect_config import DetectionConfigError, DetectionSection, load_detection

    if args.config is None:
        from oetdm.pipeline.detect import DetectionParams

        return DetectionSection(DetectionParams(), 0)
    try:
        return load_detection(args.config)
    except DetectionConfigError as exc:
        raise CommandError(f"{args.config}: {exc}") from None


def run_tune(args: argparse.Namespace) -> int:
    """``detect tune``: fit on labelled frames, write the [detection] section."""
    from oetdm.daemon.cli import CommandError
    from oetdm.pipeline.detect_config import to_toml
    from oetdm.pipeline.detect_prep import FrameError
    from oetdm.pipeline.detect_tune import CLASSES, read_labels, tune

    paths = args.frames[1:]
    if not paths:
        raise CommandError("detect tune needs at least one FRAME")
    if not args.labels:
        raise CommandError("detect tune needs --labels LABELS.csv")
    if args.out.suffix != ".toml":
        raise CommandError(f"detect tune writes a TOML file: --out must end in .toml, got {args.out}")
    try:
        tables = [read_labels(p) for p in args.labels]
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    labels = []
    if len(tables) == len(paths) and all(set(t) == {""} for t in tables):
        labels = [t[""] for t in tables]
    else:
        merged: dict = {}
        for t in tables:
            for k, v in t.items():
                merged.setdefault(k, []).extend(v)
        for p in paths:
            if p.stem not in merged:
                raise CommandError(
                    f"no labels for frame {p} (label files: {len(tables)}, frames: {len(paths)};"
                    f" a single label file needs a 'frame' column with the frame's stem)"
                )
            labels.append(merged[p.stem])
    try:
        frames = [read_frame(p) for p in paths]
        section = _section(args)
        result = tune(frames, labels, section.params, args.robots or section.expected_robots)
    except (ValueError, FrameError) as exc:
        raise CommandError(str(exc)) from None
    for n in result.notes:
        print(n)
    print("| class | F1 before | F1 after | tp/fp/fn after |")
    print("|---|---|---|---|")
    for c in CLASSES:
        b, a = result.before[c], result.after[c]
        print(f"| {c} | {b.f1:.3f} | {a.f1:.3f} | {a.tp}/{a.fp}/{a.fn} |")
    comment = (
        f"fitted by `oetdm detect tune` on {len(paths)} frame(s): "
        + ", ".join(p.name for p in paths)
        + "\n"
        + "; ".join(f"{c} F1 {result.before[c].f1:.3f} -> {result.after[c].f1:.3f}" for c in CLASSES)
    )
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(to_toml(result.section, comment))
    except OSError as exc:
        raise CommandError(f"cannot write {args.out}: {exc}") from None
    print(f"wrote {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    from oetdm.daemon.cli import CommandError
    from oetdm.pipeline.detect_prep import FrameError

    if args.frames and str(args.frames[0]) == "tune" and not args.frames[0].is_file():
        return run_tune(args)
    if args.labels:
        raise CommandError("--labels is for `oetdm detect tune`")
    section = _section(args)
    expected = args.robots if args.robots is not None else (section.expected_robots or None)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"cannot create {args.out}: {exc}") from None
    failed = 0
    for path in args.frames:
        try:
            target = detect_file(path, args.out, args.overlay, section.params, expected)
        except (ValueError, FrameError) as exc:
            failed += 1
            print(f"oetdm detect: error: {path}: {exc}", file=sys.stderr)
            continue
        data = json.loads(target.read_text())
        print(
            f"{path}: {len(data['robots'])} robots, {len(data['targets'])} targets, "
            f"{len(data['debris'])} debris in {data['seconds']:.3f} s -> {target}"
        )
        for w in data["warnings"]:
            print(f"oetdm detect: warning: {path}: {w}", file=sys.stderr)
    if failed:
        raise CommandError(f"{failed} of {len(args.frames)} frames failed")
    return 0
