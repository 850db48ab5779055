"""Detection accuracy against the simulator's ground truth (not collected by pytest).

    .venv/bin/python tests/bench/eval_detect.py [--set heldout|tuning] [--n N]
    .venv/bin/python tests/bench/eval_detect.py --families [--n N]   # per appearance family
    .venv/bin/python tests/bench/eval_detect.py --families --set tuning   # the tuning draws

Appearance families (``sim.appearance``): the detector's parameters were tuned on the
families of ``TUNING_FAMILIES`` (and the default look) only; the table reports the
held-out families (``HELDOUT_FAMILIES``) and ``random`` — a fresh random draw of every
appearance axis per frame (``random_appearance`` seeded by the frame seed) — separately.

Frames come from ``sim.render`` with layouts from ``sim.layout.random_layout``: 1–6
robots, 5–60 spheres, debris from low to high, hard cases mixed in (touching sphere
pairs, spheres in a chamber, a fibre across a robot, debris on rims, a robot cut by the
border), with and without projected trap light. Tuning used seeds 1000–1019 only; the
held-out set is seeds 5000–5029 (never looked at while tuning).

Family runs: held out are frame seeds 6000– (``--first-seed``; ``random``: 2 N frames from
6000, each its own random look). ``--set tuning`` runs the tuning draws instead: frame
seeds 8000– per family and ``random`` looks 8000–8029 (``RANDOM_TUNING_SEEDS``), the ones
the population sphere search was tuned on; never tune on 6000–. Seeds 7000– were the
fresh held-out frames of one round (and so are seen now); the robots' border and
clipped-energy changes were tuned on 8100–8111 and reported once on 9000–
(``--first-seed 9000``); the spheres' light, sector-median and peaked-mode changes were
tuned on the random looks 8000–8029 and seeds 8000–8005 of every family, and reported once
on 7300–7303 (random 7300–7307).

Seed ledger since then (``--first-seed``; ``random`` takes 2 N looks from it):
tuned on (seen many times): random looks 8030–8069 (``--families random --set tuning
--first-seed 8030 --n 20``) and family frames 8200– (``--first-seed 8200``), both by the
whole-frame population round and the frame-scale round; reported on once: random
7500–7507, families 7500–7503 and ``paper`` 7600–7603 (the population round), random
7700–7711, ``bright_outline usb_8bit small_pixels large_pixels_faint`` 7700–7703 and
``paper`` 7800–7803 (the frame-scale round; random 7500–7507 were run a second time there,
for comparison); random 9500–9511, the four held-out families 9500–9503 and ``paper``
9600–9603 (the ring test's seed-level round, tuned on random 8030–8069 and families
8200–8202). The detection-speed round (issue 13's CPU target; same detections, nothing
tuned) profiled on families 8300–8302 and random looks 8070–8085 and reported once on
random 9700–9707, the four held-out families 9700–9703 and ``paper`` 9800–9803. A next
round should tune on fresh draws (e.g. random 8090–, families 8310–) and report on 9900–
or later.

Matching is one-to-one (Hungarian on centre distance with a gate):
robots: gate 0.5 robot radius; spheres: gate 1 sphere radius (3.1 px);
debris: a detection may match a truth object when the detection's centroid lies inside
the truth's bounding box grown by 3 px, or the truth's centroid inside the detection's
box (cost: centroid distance). Truth debris smaller than ``--min-debris-area`` px² (the
camera cannot resolve them) and truth debris mostly hidden under a robot are not
counted as misses; detections inside a truth robot disk are not counted as false.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import describe as machine_line  # noqa: E402
from oetdm.pipeline.detect import DetectionParams, detect  # noqa: E402
from oetdm.sim.appearance import FAMILIES, HELDOUT_FAMILIES, TUNING_FAMILIES, Appearance, random_appearance  # noqa: E402
from oetdm.sim.layout import random_layout  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.snapshot import trap_pattern  # noqa: E402
from oetdm.sim.world import World  # noqa: E402

TUNING_SEEDS = list(range(1000, 1020))
HELDOUT_SEEDS = list(range(5000, 5030))
FAMILY_HELDOUT_FIRST_SEED = 6000
FAMILY_TUNING_FIRST_SEED = 8000
RANDOM_TUNING_SEEDS = list(range(8000, 8030))
DEBRIS_LEVELS = ["low", "medium", "high"]


@dataclass
class Counts:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, other: Counts) -> None:
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn

    @property
    def precision(self) -> float:
        return self.tp / max(self.tp + self.fp, 1)

    @property
    def recall(self) -> float:
        return self.tp / max(self.tp + self.fn, 1)

    @property
    def f1(self) -> float:
        return 2 * self.tp / max(2 * self.tp + self.fp + self.fn, 1)


def make_frame(seed: int, look: Appearance | None = None) -> tuple[np.ndarray, dict, dict]:
    """A rendered frame, its truth and the scenario description for one seed, in the
    renderer's default look or in appearance ``look`` (its pixel size included)."""
    rng = np.random.default_rng(seed)
    n_rob = int(rng.integers(1, 7))
    n_sph = int(rng.integers(5, 61))
    level = DEBRIS_LEVELS[int(rng.integers(0, 3))]
    opts = dict(
        sphere_pairs=int(rng.integers(0, 3)),
        chamber_spheres=int(rng.integers(0, 3)),
        fibre_across_robot=bool(rng.random() < 0.3),
        robot_cut_by_border=bool(rng.random() < 0.3),
        debris_touching_robots=int(rng.integers(0, 3)),
    )
    opts["chamber_spheres"] = min(opts["chamber_spheres"], max(n_sph - 2 * opts["sphere_pairs"], 0))
    wp = look.world_params() if look is not None else None
    layout = random_layout(seed, n_rob, n_sph, level, params=wp, **opts)
    world = World(layout, wp, seed=seed)
    light = bool(rng.random() < 0.5)
    if light:
        world.show(trap_pattern(world))
    rp = look.render_params() if look is not None else None
    frame, truth = Renderer(world, seed, rp).render_with_truth(world)
    desc = dict(robots=n_rob, spheres=n_sph, debris=level, light=light, **opts)
    return frame, truth, desc


def match(det: np.ndarray, tru: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """One-to-one pairs ``(i_det, j_truth)`` within ``gate`` (Hungarian on distance)."""
    if len(det) == 0 or len(tru) == 0:
        return []
    d = np.hypot(det[:, None, 0] - tru[None, :, 0], det[:, None, 1] - tru[None, :, 1])
    cost = np.where(d <= gate, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols) if cost[i, j] < 1e6]


def eval_robots(
    scene, truth, centre_inside: bool = False, cut: list | None = None
) -> tuple[Counts, list[float], list[float]]:
    """Counts, centre and heading errors of robots not cut by the border; the centre
    errors of cut robots are appended to ``cut``."""
    h, w = truth["sensor_shape"]
    robots = [r for r in scene.robots if not centre_inside or (0 <= r.x <= w - 1 and 0 <= r.y <= h - 1)]
    det = np.array([[r.x, r.y] for r in robots]).reshape(-1, 2)
    tr = truth["robots"]
    if centre_inside:
        tr = [r for r in tr if 0 <= r["x"] <= w - 1 and 0 <= r["y"] <= h - 1]
    tru = np.array([[r["x"], r["y"]] for r in tr]).reshape(-1, 2)
    rad = tr[0]["radius"] if tr else 62.0
    pairs = match(det, tru, 0.5 * rad)
    c = Counts(len(pairs), len(det) - len(pairs), len(tru) - len(pairs))
    err, herr = [], []
    for i, j in pairs:
        if tr[j].get("cut_by_border"):
            if cut is not None:
                cut.append(float(np.hypot(*(det[i] - tru[j]))))
            continue
        err.append(float(np.hypot(*(det[i] - tru[j]))))
        dth = robots[i].theta - tr[j]["theta"]
        herr.append(abs(math.degrees(math.atan2(math.sin(dth), math.cos(dth)))))
    return c, err, herr


def eval_spheres(scene, truth) -> tuple[Counts, list[float]]:
    det = np.array([[t.x, t.y] for t in scene.targets]).reshape(-1, 2)
    tru = np.array([[t["x"], t["y"]] for t in truth["targets"]]).reshape(-1, 2)
    gate = truth["targets"][0]["radius"] if truth["targets"] else 3.1
    pairs = match(det, tru, gate)
    err = [float(np.hypot(*(det[i] - tru[j]))) for i, j in pairs]
    return Counts(len(pairs), len(det) - len(pairs), len(tru) - len(pairs)), err


def eval_debris(scene, truth, min_area: float) -> Counts:
    h, w = truth["sensor_shape"]
    robots = [(r["x"], r["y"], r["radius"]) for r in truth["robots"]]

    def in_robot(x, y, margin=0.0):
        return any(math.hypot(x - rx, y - ry) < rr + margin for rx, ry, rr in robots)

    tr = [d for d in truth["debris"] if not in_robot(d["x"], d["y"], 6.0)]
    det = [d for d in scene.debris if not in_robot(d.x, d.y, 6.0)]
    if not det or not tr:
        small = sum(1 for d in tr if d["area"] < min_area)
        return Counts(0, len(det), len(tr) - small)
    cost = np.full((len(det), len(tr)), 1e6)
    for i, d in enumerate(det):
        for j, t in enumerate(tr):
            x0, y0, x1, y1 = t["bbox"]
            a0, b0, a1, b1 = d.bbox
            inside = (x0 - 3 <= d.x <= x1 + 3 and y0 - 3 <= d.y <= y1 + 3) or (
                a0 - 3 <= t["x"] <= a1 + 3 and b0 - 3 <= t["y"] <= b1 + 3
            )
            if inside:
                cost[i, j] = math.hypot(d.x - t["x"], d.y - t["y"])
    rows, cols = linear_sum_assignment(cost)
    matched_t = {j for i, j in zip(rows, cols) if cost[i, j] < 1e6}
    matched_d = {i for i, j in zip(rows, cols) if cost[i, j] < 1e6}
    # a detection inside some truth box, but whose truth was taken (a fibre in pieces),
    # is neither a hit nor a false alarm
    fragments = sum(1 for i in range(len(det)) if i not in matched_d and (cost[i] < 1e6).any())
    fn = sum(1 for j, t in enumerate(tr) if j not in matched_t and t["area"] >= min_area)
    fp = len(det) - len(matched_d) - fragments
    return Counts(len(matched_t), fp, fn)


def look_for(fam: str, seed: int) -> Appearance:
    """The appearance of one frame: a named family, or a random draw seeded by the frame."""
    if fam == "random":
        return random_appearance(np.random.default_rng([seed, 77]), name="random")
    return FAMILIES[fam]


def family_row(fam: str, seeds: list[int], params: DetectionParams, min_area: float) -> dict:
    """Metrics of one family over ``seeds``."""
    rob, sph, deb = Counts(), Counts(), Counts()
    cerr, herr, secs = [], [], []
    for seed in seeds:
        frame, truth, _ = make_frame(seed, look_for(fam, seed))
        scene = detect(frame, params)
        secs.append(scene.extras["seconds"])
        rc, e, he = eval_robots(scene, truth)
        rob.add(rc)
        cerr += e
        herr += he
        sph.add(eval_spheres(scene, truth)[0])
        deb.add(eval_debris(scene, truth, min_area))
    return dict(fam=fam, rob=rob, sph=sph, deb=deb, cerr=cerr, herr=herr, secs=secs)


def print_family_table(rows: list[dict], tuning: bool = False) -> None:
    """The per-family markdown table; with ``tuning`` every row is a tuning draw and no
    held-out total is printed."""
    print(
        "| family | set | frames | robots F1 (tp/fp/fn) | centre err median px | heading err median ° "
        "| spheres F1 (tp/fp/fn) | debris F1 | s/frame median |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        tag = "tuning draw" if tuning else "tuned on" if r["fam"] in TUNING_FAMILIES else "held out"
        med = lambda v: f"{np.median(v):.2f}" if v else "–"
        rb = r["rob"]
        print(
            f"| {r['fam']} | {tag} | {len(r['secs'])} | {rb.f1:.3f} ({rb.tp}/{rb.fp}/{rb.fn}) | {med(r['cerr'])} | "
            f"{med(r['herr'])} | {r['sph'].f1:.3f} ({r['sph'].tp}/{r['sph'].fp}/{r['sph'].fn}) | {r['deb'].f1:.3f} | "
            f"{np.median(r['secs']):.2f} |"
        )
    held = [r for r in rows if r["fam"] not in TUNING_FAMILIES]
    if held and not tuning:
        rob, sph, deb = Counts(), Counts(), Counts()
        cerr, herr, secs = [], [], []
        for r in held:
            rob.add(r["rob"]), sph.add(r["sph"]), deb.add(r["deb"])
            cerr += r["cerr"]
            herr += r["herr"]
            secs += r["secs"]
        print(
            f"| **all held out** | | {len(secs)} | **{rob.f1:.3f}** ({rob.tp}/{rob.fp}/{rob.fn}) | "
            f"{np.median(cerr):.2f} | {np.median(herr):.2f} | **{sph.f1:.3f}** ({sph.tp}/{sph.fp}/{sph.fn}) | "
            f"**{deb.f1:.3f}** | "
            f"{np.median(secs):.2f} |"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--families", nargs="*", default=None, help="per appearance family (no names: every family and 'random')"
    )
    ap.add_argument(
        "--first-seed",
        type=int,
        default=None,
        help="first frame seed of the family runs (default 6000, held out; 8000 with --set tuning)",
    )
    ap.add_argument("--config", type=Path, default=None, help="a TOML with a [detection] section (detect tune)")
    ap.add_argument("--set", choices=["heldout", "tuning"], default="heldout")
    ap.add_argument("--n", type=int, default=None, help="number of seeds (default: all)")
    ap.add_argument("--min-debris-area", type=float, default=6.0, help="px²")
    ap.add_argument("--real", action="store_true", help="also run the sphere detector on skimage's cell image")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.families is not None:
        fams = args.families or [*TUNING_FAMILIES, *HELDOUT_FAMILIES, "random"]
        n = args.n or 6
        tuning = args.set == "tuning"
        first = (
            args.first_seed
            if args.first_seed is not None
            else (FAMILY_TUNING_FIRST_SEED if tuning else FAMILY_HELDOUT_FIRST_SEED)
        )
        seeds = list(range(first, first + n))
        random_seeds = (
            RANDOM_TUNING_SEEDS[: args.n]
            if tuning and args.first_seed is None and args.n
            else (RANDOM_TUNING_SEEDS if tuning and args.first_seed is None else list(range(first, first + 2 * n)))
        )
        params = DetectionParams()
        if args.config is not None:
            from oetdm.pipeline.detect_config import load_detection

            params = load_detection(args.config).params
            print(f"parameters: [detection] of {args.config.name}")
        rows = []
        for fam in fams:
            rows.append(family_row(fam, seeds if fam != "random" else random_seeds, params, args.min_debris_area))
            print(f"{fam}: done", file=sys.stderr, flush=True)
        print(
            f"{'TUNING draws' if tuning else 'held-out frames'}: seeds {seeds[0]}–{seeds[-1]} per family "
            f"(random: {random_seeds[0]}–{random_seeds[-1]}); {machine_line()}"
        )
        print_family_table(rows, tuning)
        return 0
    seeds = HELDOUT_SEEDS if args.set == "heldout" else TUNING_SEEDS
    if args.n:
        seeds = seeds[: args.n]
    params = DetectionParams()
    rob, rob_in, sph, deb = Counts(), Counts(), Counts(), Counts()
    cerr, herr, serr, secs, cuterr = [], [], [], [], []
    print(
        f"{'seed':>5} {'rob':>4} {'sph':>4} {'debris':>6} {'light':>5} | robots tp/fp/fn | spheres tp/fp/fn | debris tp/fp/fn | s"
    )
    for seed in seeds:
        frame, truth, desc = make_frame(seed)
        scene = detect(frame, params)
        secs.append(scene.extras["seconds"])
        rc, e, he = eval_robots(scene, truth, cut=cuterr)
        sc, se = eval_spheres(scene, truth)
        dc = eval_debris(scene, truth, args.min_debris_area)
        rob.add(rc), sph.add(sc), deb.add(dc)
        rob_in.add(eval_robots(scene, truth, centre_inside=True)[0])
        cerr += e
        herr += he
        serr += se
        print(
            f"{seed:>5} {desc['robots']:>4} {desc['spheres']:>4} {desc['debris']:>6} {str(desc['light']):>5} | "
            f"{rc.tp:>3}/{rc.fp}/{rc.fn:<6}   | {sc.tp:>4}/{sc.fp}/{sc.fn:<6}   | {dc.tp:>4}/{dc.fp}/{dc.fn:<6}  | {secs[-1]:.3f}"
        )
    print()
    print(f"set: {args.set} ({len(seeds)} frames, seeds {seeds[0]}–{seeds[-1]})")
    print("| object | precision | recall | F1 | target | other |")
    print("|---|---|---|---|---|---|")
    print(
        f"| robots | {rob.precision:.3f} | {rob.recall:.3f} | {rob.f1:.3f} | F1 ≥ 0.98 | centre error median "
        f"{np.median(cerr):.2f} px, max {np.max(cerr):.2f} px (≤ 1.5); heading error median {np.median(herr):.2f}°, "
        f"p95 {np.percentile(herr, 95):.2f}°, max {np.max(herr):.2f}° (≤ 3° median) |"
    )
    print(
        f"| robots, centre inside the image | {rob_in.precision:.3f} | {rob_in.recall:.3f} | {rob_in.f1:.3f} | "
        f"F1 ≥ 0.98 | |"
    )
    if cuterr:
        print(
            f"| robots cut by the border ({len(cuterr)} found) | | | | | centre error median "
            f"{np.median(cuterr):.2f} px, max {np.max(cuterr):.2f} px |"
        )
    print(
        f"| spheres | {sph.precision:.3f} | {sph.recall:.3f} | {sph.f1:.3f} | F1 ≥ 0.95 | centre error median "
        f"{np.median(serr):.2f} px |"
    )
    print(f"| debris | {deb.precision:.3f} | {deb.recall:.3f} | {deb.f1:.3f} | F1 ≥ 0.85 | |")
    print(f"detect() wall time per frame: median {np.median(secs):.3f} s (single process, includes validation)")
    if args.real:
        real_image_report()
    return 0


def real_image_report() -> None:
    """Run the sphere detector on scikit-image's ``cell`` image (ships offline)."""
    from oetdm.pipeline.detect_prep import prepare_frame
    from oetdm.pipeline.detect_spheres import detect_spheres
    from skimage import data

    img = data.cell()
    prep = prepare_frame(img, 4)
    t0 = time.perf_counter()
    targets, _ = detect_spheres(prep)
    print(
        f"real image skimage.data.cell() {img.shape} {img.dtype}: {len(targets)} sphere-like rings "
        f"in {time.perf_counter() - t0:.3f} s; first: " + ", ".join(f"({t.x:.0f}, {t.y:.0f})" for t in targets[:8])
    )


if __name__ == "__main__":
    sys.exit(main())
