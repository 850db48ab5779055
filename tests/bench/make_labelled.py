"""Write simulated frames and their point labels for ``oetdm detect tune`` (not collected
by pytest).

    .venv/bin/python tests/bench/make_labelled.py OUT_DIR --family usb_8bit --seeds 7000 7001 7002

Each seed gives ``OUT_DIR/<family>_<seed>.tif`` and ``OUT_DIR/<family>_<seed>.csv``
(``class,x,y,theta``: every robot with its heading, every sphere, every debris object of
at least 6 px² by its centroid).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import tifffile

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_detect import make_frame  # noqa: E402
from oetdm.sim.appearance import FAMILIES, family  # noqa: E402


def write(out: Path, fam: str, seed: int) -> tuple[Path, Path]:
    frame, truth, _ = make_frame(seed, family(fam))
    stem = out / f"{fam}_{seed}"
    tifffile.imwrite(stem.with_suffix(".tif"), frame)
    lines = ["class,x,y,theta"]
    lines += [f"robot,{r['x']:.2f},{r['y']:.2f},{r['theta']:.4f}" for r in truth["robots"]]
    lines += [f"sphere,{t['x']:.2f},{t['y']:.2f}," for t in truth["targets"]]
    lines += [f"debris,{d['x']:.2f},{d['y']:.2f}," for d in truth["debris"] if d["area"] >= 6.0]
    stem.with_suffix(".csv").write_text("\n".join(lines) + "\n")
    return stem.with_suffix(".tif"), stem.with_suffix(".csv")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--family", default="usb_8bit", choices=list(FAMILIES))
    ap.add_argument("--seeds", type=int, nargs="+", default=[7000, 7001, 7002])
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for s in args.seeds:
        print(*write(args.out, args.family, s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
