"""Benchmark of the tissue model and the harvest study (not collected by pytest).

Prints a table with the machine: synthesis time per 2048² frame (uniform mode, 1.61
µm/px) at 1, 100 and 400 cells/µL, the rendering and segmentation of one frame, and the
whole quick study (``oetdm sim harvest --quick``, 2 local workers) with its time per
journey. Run: ``.venv/bin/python tests/bench/bench_tissue.py [--skip-study]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from dataclasses import replace

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from oetdm.sim.harvest import QUICK, StudySettings, run_sweep  # noqa: E402
from oetdm.sim.tissue.brightfield import render_brightfield  # noqa: E402
from oetdm.sim.tissue.model import load_default_model  # noqa: E402
from oetdm.sim.tissue.segment import segment_image  # noqa: E402
from oetdm.sim.tissue.synth import synthesize  # noqa: E402


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-study", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    m = load_default_model()
    rows = []
    for c in (1.0, 100.0, 400.0):
        t, img = timed(lambda c=c: synthesize(m, c, (2048, 2048), seed=1), a.repeat)
        rows.append((f"synthesis 2048² at {c:g} cells/µL ({len(img.classes) - 1} regions)", t))
    t, frame = timed(lambda: render_brightfield(img, seed=1), a.repeat)
    rows.append(("brightfield rendering 2048²", t))
    t, _ = timed(lambda: segment_image(frame), a.repeat)
    rows.append(("segmentation 2048² at 400 cells/µL", t))
    if not a.skip_study:
        s = replace(StudySettings(), **QUICK)
        t0 = time.perf_counter()
        journeys = run_sweep(m, s, workers=2, progress=False)
        wall = time.perf_counter() - t0
        rows.append((f"quick study, 2 workers ({len(journeys)} journeys)", wall))
        rows.append(("  per journey", wall / max(len(journeys), 1)))
    print(f"CPU: {cpu_name()}; cores: {os.cpu_count()}; Python {platform.python_version()}")
    print(f"{'what':<58} {'seconds':>9}")
    for name, t in rows:
        print(f"{name:<58} {t:9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
