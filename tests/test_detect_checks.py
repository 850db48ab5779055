"""Saying when unsure: scene_problems (the planner's go/no-go), frame warnings, the
[detection] section, point labels and ``oetdm detect tune``."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tifffile

sys.path.insert(0, str(Path(__file__).parent))

from oetdm.daemon.cli import main  # noqa: E402
from oetdm.pipeline.detect_checks import frame_warnings, scene_problems  # noqa: E402
from oetdm.pipeline.detect_config import DetectionConfigError, load_detection, parse_detection, to_toml  # noqa: E402
from oetdm.pipeline.detect_tune import read_labels  # noqa: E402
from oetdm.pipeline.scene import Robot, Scene  # noqa: E402
from oetdm.sim.appearance import FAMILIES  # noqa: E402
from oetdm.sim.layout import random_layout  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.world import World  # noqa: E402


def _scene(*scores):
    return Scene(robots=tuple(Robot(100.0 * (i + 1), 100.0, 62.0, 0.0, id=i, score=s) for i, s in enumerate(scores)))


def test_scene_problems_go_and_no_go():
    assert scene_problems(_scene(0.8, 0.7), expected_robots=2) == []
    few = scene_problems(_scene(0.8), expected_robots=2)
    assert len(few) == 1 and "found 1 robot(s) but the rig has 2" in few[0]
    low = scene_problems(_scene(0.8, 0.3), expected_robots=2, min_score=0.45)
    assert len(low) == 1 and "robot 1" in low[0] and "0.30" in low[0]
    # no score (ground truth, tracked poses): not a guess
    assert scene_problems(_scene(None, None), expected_robots=2) == []
    with pytest.raises(ValueError, match="expected_robots"):
        scene_problems(_scene(), -1)
    with pytest.raises(ValueError, match="min_score"):
        scene_problems(_scene(), 1, min_score=2.0)


def test_frame_warnings_name_what_is_odd():
    rng = np.random.default_rng(0)
    ok = (20000 + 300 * rng.standard_normal((256, 256))).astype(np.uint16)
    assert frame_warnings(ok, _scene(0.8), expected_robots=1) == []
    sat = ok.copy()
    sat[:64] = 65535
    assert any("saturated" in w for w in frame_warnings(sat, _scene(0.8)))
    dark = (40 + 3 * rng.standard_normal((256, 256))).clip(0).astype(np.uint16)
    assert any("dark" in w for w in frame_warnings(dark, _scene(0.8)))
    flat8 = np.full((256, 256), 120, np.uint8)
    flat8[::2] = 121
    assert any("grey levels" in w for w in frame_warnings(flat8, _scene()))
    w = frame_warnings(ok, _scene(0.3), expected_robots=3)
    assert any("found 1 robot(s) where the rig has 3" in x for x in w)
    assert any("low score" in x for x in w)


def test_detection_section_applied_and_validated(tmp_path):
    sec = parse_detection(
        {
            "pixel_size_um": 1.8,
            "robot_min_score": 0.5,
            "sphere_contrast_scale": 0.4,
            "apparent_size_range": [0.95, 1.05],
            "expected_robots": 3,
            "robot_sources": "edges",
        }
    )
    p = sec.params
    assert p.robots.pixel_size_um == 1.8 and p.spheres.pixel_size_um == 1.8
    assert p.edges.min_score == 0.5 and p.edges.size_range == (0.95, 1.05)
    assert p.spheres.contrast_scale == 0.4 and p.robot_sources == "edges" and sec.expected_robots == 3
    with pytest.raises(DetectionConfigError) as e:
        parse_detection({"pixel_size_um": -1, "robot_sources": "magic", "colour": 1})
    msg = str(e.value)
    assert "pixel_size_um" in msg and "robot_sources" in msg and "unknown key detection.colour" in msg
    f = tmp_path / "d.toml"
    f.write_text("[rig]\nname = 'x'\n" + to_toml({"pixel_size_um": 1.7, "apparent_size_range": [0.97, 1.03]}))
    assert load_detection(f).params.robots.pixel_size_um == 1.7
    with pytest.raises(DetectionConfigError, match="file not found"):
        load_detection(tmp_path / "nope.toml")


def test_labels_parsed_with_clear_errors(tmp_path):
    good = tmp_path / "a.csv"
    good.write_text("class,x,y,theta\nrobot,10,20,0.5\nsphere,3,4,\ndebris,7,8,\n")
    lab = read_labels(good)[""]
    assert [l.cls for l in lab] == ["robot", "sphere", "debris"] and lab[0].theta == 0.5 and lab[1].theta is None
    bad = tmp_path / "b.csv"
    bad.write_text("class,x,y\nrobot,10,20\ncar,1,2\n")
    with pytest.raises(ValueError, match=r"b.csv:3: class must be one of"):
        read_labels(bad)
    bad.write_text("class,x\nrobot,10\n")
    with pytest.raises(ValueError, match="missing column 'y'"):
        read_labels(bad)


def _small_frame(seed: int, look, tmp_path: Path) -> tuple[Path, Path, dict]:
    wp = replace(look.world_params(), sensor_shape=(1024, 1024))
    world = World(random_layout(seed, 2, 25, "medium", params=wp), wp, seed=seed)
    frame, truth = Renderer(world, seed, look.render_params()).render_with_truth(world)
    f = tmp_path / f"f{seed}.tif"
    tifffile.imwrite(f, frame)
    rows = ["class,x,y,theta"] + [f"robot,{r['x']},{r['y']},{r['theta']}" for r in truth["robots"]]
    rows += [f"sphere,{t['x']},{t['y']}," for t in truth["targets"]]
    rows += [f"debris,{d['x']},{d['y']}," for d in truth["debris"] if d["area"] >= 6]
    c = tmp_path / f"f{seed}.csv"
    c.write_text("\n".join(rows) + "\n")
    return f, c, truth


def test_detect_tune_writes_a_section_the_detector_reads(tmp_path, capsys):
    """A held-out family (8-bit camera): tuning raises the mean F1 and makes no class
    worse, measures the pixel size within 3 %, and ``detect --config`` uses the written
    section."""
    look = FAMILIES["usb_8bit"]
    f1, c1, _ = _small_frame(31, look, tmp_path)
    f2, c2, truth = _small_frame(32, look, tmp_path)
    out = tmp_path / "detection.toml"
    assert (
        main(["detect", "tune", str(f1), str(f2), "--labels", str(c1), str(c2), "--out", str(out), "--robots", "2"])
        == 0
    )
    text = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    f1s = {c: tuple(float(v) for v in rows[c].split("|")[2:4]) for c in ("robot", "sphere", "debris")}
    assert sum(a for _, a in f1s.values()) > sum(b for b, _ in f1s.values()), text
    for cls, (before, after) in f1s.items():
        assert after >= before - 1e-9, rows[cls]
    px = float(text.split("pixel size ")[1].split()[0])
    true_px = 1.61 * look.pixel_scale
    assert abs(px - true_px) < 0.03 * true_px, text
    sec = load_detection(out)
    assert sec.expected_robots == 2
    res = tmp_path / "res"
    assert main(["detect", str(f2), "--out", str(res), "--config", str(out)]) == 0
    data = json.loads((res / "det_f32.json").read_text())
    assert len(data["robots"]) == len(truth["robots"]) and all("score" in r for r in data["robots"])
    assert not any("robot" in w for w in data["warnings"])


def test_detect_tune_bad_input_is_named(tmp_path, capsys):
    f = tmp_path / "x.tif"
    tifffile.imwrite(f, np.zeros((8, 8), np.uint16))
    assert main(["detect", "tune", str(f), "--out", str(tmp_path / "d.toml")]) == 2
    assert "needs --labels" in capsys.readouterr().err
    assert main(["detect", "tune", str(f), "--labels", str(f), "--out", str(tmp_path / "d.txt")]) == 2
    assert "must end in .toml" in capsys.readouterr().err


def test_detect_warns_when_robots_are_missing(tmp_path, capsys):
    look = FAMILIES["paper"]
    f, _, truth = _small_frame(33, look, tmp_path)
    assert main(["detect", str(f), "--out", str(tmp_path / "o"), "--robots", str(len(truth["robots"]) + 1)]) == 0
    err = capsys.readouterr().err
    assert f"where the rig has {len(truth['robots']) + 1}" in err


def test_detections_carry_scores_in_json(tmp_path):
    """Robots and spheres get a score in [0, 1]; a faint-ring look scores its spheres
    lower than the paper's strong rings."""
    from oetdm.pipeline.detect import detect

    scores = {}
    for name in ("paper", "large_pixels_faint"):
        look = replace(FAMILIES[name], pixel_scale=1.0)
        wp = replace(look.world_params(), sensor_shape=(768, 768))
        world = World(random_layout(41, 1, 20, "low", params=wp), wp, seed=41)
        scene = detect(Renderer(world, 41, look.render_params()).render(world))
        assert scene.robots and all(0 < r.score <= 1 for r in scene.robots)
        assert scene.targets and all(0 < t.score <= 1 for t in scene.targets)
        js = scene.to_json()
        assert all("score" in r for r in js["robots"]) and all("score" in t for t in js["targets"])
        assert Scene.from_json(js).targets[0].score == scene.targets[0].score
        scores[name] = float(np.median([t.score for t in scene.targets]))
    assert scores["large_pixels_faint"] < scores["paper"]
