"""Fitting the detector to a rig from a few frames with point labels (``oetdm detect tune``).

Labels are points: ``class, x, y`` (camera px) per object, and for a robot also its
heading ``theta`` (rad, optional). The fit, in order, each step on the result of the last:

1. the true pixel size: the apparent size of the contour matches at the labelled robots
   (median), and the apparent-size search narrowed round it;
2. the robot score threshold: between the best match that is no labelled robot and the
   worst that is one (the largest gap);
3. the sphere contrast scale: the best sphere F1 over a ladder of scales;
4. the debris darkness level: the best debris F1 over a few levels.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from oetdm.pipeline.detect import DetectionParams, detect, merge_edge_fits
from oetdm.pipeline.detect_prep import prepare_frame, validate_frame
from oetdm.pipeline.detect_robots_edges import find_robots_by_edges
from oetdm.pipeline.detect_spheres import detect_spheres
from oetdm.pipeline.scene import Scene

CLASSES = ("robot", "sphere", "debris")


@dataclass(frozen=True)
class Label:
    """One labelled object (camera px; heading rad or None)."""

    cls: str
    x: float
    y: float
    theta: float | None = None


def read_labels(path: str | Path) -> dict[str, list[Label]]:
    """Labels from a CSV with columns ``class, x, y`` and optionally ``theta`` and
    ``frame`` (the frame's file stem; without it every row belongs to one frame, key
    ``""``). ``ValueError`` naming the line for anything malformed."""
    p = Path(path)
    out: dict[str, list[Label]] = {}
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read: {exc}") from None
    rows = list(csv.DictReader(line for line in text.splitlines() if line.strip() and not line.startswith("#")))
    if not rows:
        raise ValueError(f"{p}: no labels (need a header line 'class,x,y[,theta][,frame]')")
    for k in ("class", "x", "y"):
        if k not in rows[0]:
            raise ValueError(f"{p}: missing column {k!r} (have {', '.join(rows[0])})")
    for i, r in enumerate(rows, start=2):
        cls = (r["class"] or "").strip().lower()
        if cls not in CLASSES:
            raise ValueError(f"{p}:{i}: class must be one of {', '.join(CLASSES)}, got {r['class']!r}")
        try:
            x, y = float(r["x"]), float(r["y"])
            th = r.get("theta")
            theta = float(th) if th not in (None, "") else None
        except ValueError:
            raise ValueError(f"{p}:{i}: x, y and theta must be numbers") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"{p}:{i}: x and y must be finite")
        out.setdefault((r.get("frame") or "").strip(), []).append(Label(cls, x, y, theta))
    return out


@dataclass
class Score:
    """Hits, false detections, misses of one class."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    @property
    def f1(self) -> float:
        return 2 * self.tp / max(2 * self.tp + self.fp + self.fn, 1)

    def add(self, o: Score) -> None:
        self.tp, self.fp, self.fn = self.tp + o.tp, self.fp + o.fp, self.fn + o.fn


def _greedy(det: list[tuple[float, float]], lab: list[tuple[float, float]], gate: float) -> Score:
    pairs = sorted((math.hypot(a[0] - b[0], a[1] - b[1]), i, j) for i, a in enumerate(det) for j, b in enumerate(lab))
    used_d, used_l = set(), set()
    for d, i, j in pairs:
        if d > gate:
            break
        if i in used_d or j in used_l:
            continue
        used_d.add(i)
        used_l.add(j)
    return Score(len(used_d), len(det) - len(used_d), len(lab) - len(used_l))


def score_scene(scene: Scene, labels: list[Label], robot_radius_px: float, sphere_radius_px: float) -> dict[str, Score]:
    """Per-class counts of a scene against point labels. A debris label is hit by a
    detection whose box (grown 3 px) holds it."""
    out = {}
    out["robot"] = _greedy(
        [(r.x, r.y) for r in scene.robots], [(l.x, l.y) for l in labels if l.cls == "robot"], 0.5 * robot_radius_px
    )
    out["sphere"] = _greedy(
        [(t.x, t.y) for t in scene.targets],
        [(l.x, l.y) for l in labels if l.cls == "sphere"],
        max(sphere_radius_px, 2.0),
    )
    deb = [l for l in labels if l.cls == "debris"]
    hit_l, hit_d = set(), set()
    for j, l in enumerate(deb):
        for i, d in enumerate(scene.debris):
            x0, y0, x1, y1 = d.bbox
            if i not in hit_d and x0 - 3 <= l.x <= x1 + 3 and y0 - 3 <= l.y <= y1 + 3:
                hit_l.add(j)
                hit_d.add(i)
                break
    # detections on a robot label are the robot's own (not counted as false debris)
    free = [
        i
        for i, d in enumerate(scene.debris)
        if i not in hit_d
        and not any(l.cls == "robot" and math.hypot(d.x - l.x, d.y - l.y) < robot_radius_px + 6 for l in labels)
    ]
    out["debris"] = Score(len(hit_l), len(free), len(deb) - len(hit_l))
    return out


@dataclass
class TuneResult:
    """Fitted parameters, the ``[detection]`` table and F1 before/after per class."""

    params: DetectionParams
    section: dict
    before: dict[str, Score] = field(default_factory=dict)
    after: dict[str, Score] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _total(frames, labels, params: DetectionParams) -> dict[str, Score]:
    tot = {c: Score() for c in CLASSES}
    for f, lab in zip(frames, labels):
        s = score_scene(detect(f, params), lab, params.robots.radius_px, params.spheres.radius_px)
        for c in CLASSES:
            tot[c].add(s[c])
    return tot


def tune(
    frames: list[np.ndarray],
    labels: list[list[Label]],
    base: DetectionParams = DetectionParams(),
    expected_robots: int = 0,
) -> TuneResult:
    """Fit the detector to labelled frames (see the module docstring)."""
    if len(frames) != len(labels) or not frames:
        raise ValueError(f"need one label list per frame, got {len(frames)} frames and {len(labels)} label lists")
    frames = [validate_frame(f) for f in frames]
    notes: list[str] = []
    before = _total(frames, labels, base)
    p = replace(base, robot_sources="both")
    rp = p.robots
    preps = [prepare_frame(f, p.scale, p.flat_field) for f in frames]
    # 1-2: pixel size and robot score threshold from the contour matches
    sizes, true_s, false_s = [], [], []
    wide = replace(p.edges, size_range=(0.8, 1.25), sizes=(0.86, 1.0, 1.16), min_score=0.0)
    for prep, lab in zip(preps, labels):
        fits = find_robots_by_edges(prep.norm, prep.small, prep.scale, rp.shape, rp.pixel_size_um, wide)
        rl = [l for l in lab if l.cls == "robot"]
        best_match: dict[int, float] = {}
        for f in fits:
            d = [math.hypot(f.x - l.x, f.y - l.y) for l in rl]
            j = int(np.argmin(d)) if d else -1
            if j >= 0 and d[j] < 0.25 * rp.radius_px:
                best_match[j] = max(best_match.get(j, -1.0), f.score)
                if f.score > 0.3:
                    sizes.append(f.size)
            elif j < 0 or d[j] > 0.6 * rp.radius_px:  # a match on no robot at all
                false_s.append(f.score)
        true_s += list(best_match.values())  # each labelled robot's best match
    section: dict = {"robot_sources": "both"}
    if sizes:
        s = float(np.median(sizes))
        px = rp.pixel_size_um / s
        section["pixel_size_um"] = round(px, 4)
        section["apparent_size_range"] = [0.97, 1.03]
        notes.append(f"apparent robot size {s:.3f} x nominal from {len(sizes)} labelled robots: pixel size {px:.4f} µm")
    else:
        notes.append("no labelled robot matched: pixel size left at the nominal value")
    if true_s:
        lo_true = min(true_s)
        hi_false = max([v for v in false_s if v < lo_true], default=0.0)
        thr = float(np.clip(0.5 * (lo_true + hi_false), 0.25, 0.7))
        section["robot_min_score"] = round(thr, 3)
        section["robot_border_score"] = round(min(thr + 0.05, 0.75), 3)
        notes.append(f"robot scores: labelled >= {lo_true:.2f}, others <= {hi_false:.2f}: threshold {thr:.2f}")
    from oetdm.pipeline.detect_config import parse_detection

    p = parse_detection(section, p).params
    # 3: sphere contrast scale on the robots this fit finds
    robots = []
    for prep in preps:
        rb = merge_edge_fits(
            [],
            find_robots_by_edges(prep.norm, prep.small, prep.scale, p.robots.shape, p.robots.pixel_size_um, p.edges),
            p.robots,
            p.edges,
            prep.norm.shape,
        )
        robots.append(rb)
    chamber = p.robots.shape.chamber_radius / p.robots.pixel_size_um
    best = None
    # the current scale first: a tie keeps it
    for k in dict.fromkeys((p.spheres.contrast_scale, 1.0, 0.8, 0.6, 0.45, 0.35)):
        sp = replace(p.spheres, contrast_scale=k)
        tot = Score()
        for prep, lab, rb in zip(preps, labels, robots):
            t, _ = detect_spheres(prep, sp, rb, chamber)
            tot.add(score_scene(Scene(targets=tuple(t)), lab, p.robots.radius_px, sp.radius_px)["sphere"])
        if best is None or tot.f1 > best[0] + 1e-9:
            best = (tot.f1, k)
    assert best is not None  # the ladder has rungs
    section["sphere_contrast_scale"] = best[1]
    p = parse_detection(section, p).params
    # 4: debris darkness level, on the whole detection (robots and spheres as fitted)
    best = None
    for lvl in sorted({0.9, 0.94, 0.97, base.debris.dark_level}):
        trial = parse_detection({**section, "debris_dark_level": lvl}, p).params
        f1 = _total(frames, labels, trial)["debris"].f1
        if best is None or f1 > best[0] + 1e-9:
            best = (f1, lvl)
    assert best is not None  # the levels are not empty
    section["debris_dark_level"] = best[1]
    if expected_robots:
        section["expected_robots"] = int(expected_robots)
    p = parse_detection(section, p).params
    after = _total(frames, labels, p)
    # when the fit made a class worse, try each class's keys at their defaults and keep
    # whichever variant scores the best mean F1 (classes interact: robot radii and the
    # sphere size feed the debris mask)
    keys = {
        "robot": ("pixel_size_um", "apparent_size_range", "robot_min_score", "robot_border_score"),
        "sphere": ("sphere_contrast_scale",),
        "debris": ("debris_dark_level",),
    }

    def mean_f1(sc):
        return sum(sc[c].f1 for c in CLASSES) / len(CLASSES)

    worse = any(after[c].f1 < before[c].f1 - 1e-9 for c in CLASSES)
    for c in CLASSES if worse else ():
        trial_sec = {k: v for k, v in section.items() if k not in keys[c]}
        trial = parse_detection(trial_sec, replace(base, robot_sources="both")).params
        t_after = _total(frames, labels, trial)
        if mean_f1(t_after) > mean_f1(after) + 1e-9:
            section, p, after = trial_sec, trial, t_after
            notes.append(f"{c}: its fitted values lowered the mean F1 on these frames; its defaults are kept")
    return TuneResult(p, section, before, after, notes)


__all__ = ["CLASSES", "Label", "Score", "TuneResult", "read_labels", "score_scene", "tune"]
