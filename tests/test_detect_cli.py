"""``oetdm detect``: JSON per frame, overlays, a clear error per bad file, exit 2."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile

sys.path.insert(0, str(Path(__file__).parent))
from detect_scenes import hard_scene  # noqa: E402
from oetdm.daemon.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    frame, truth, _ = hard_scene()
    path = d / "good.tif"
    tifffile.imwrite(path, frame)
    return path, truth


def test_good_frame_writes_schema(frame_file, tmp_path):
    path, truth = frame_file
    assert main(["detect", str(path), "--out", str(tmp_path), "--overlay"]) == 0
    data = json.loads((tmp_path / "det_good.json").read_text())
    assert set(data) >= {"robots", "targets", "debris", "seconds"}
    assert len(data["robots"]) == len(truth["robots"])
    assert {"x", "y", "radius", "theta"} <= set(data["robots"][0])
    assert {"x", "y", "radius"} <= set(data["targets"][0])
    assert {"x", "y", "area", "bbox"} <= set(data["debris"][0]) and len(data["debris"][0]["bbox"]) == 4
    assert data["seconds"] > 0
    assert (tmp_path / "det_good.png").stat().st_size > 1000


def test_bad_files_fail_alone(frame_file, tmp_path, capsys):
    path, _ = frame_file
    bad = tmp_path / "in"
    bad.mkdir()
    np.save(bad / "const.npy", np.full((128, 128), 9, np.uint16))
    np.save(bad / "rgb.npy", np.zeros((64, 64, 3), np.uint8))
    np.save(bad / "ints.npy", np.arange(128 * 128, dtype=np.int64).reshape(128, 128))
    (bad / "junk.tif").write_text("not a tiff")
    out = tmp_path / "out"
    files = [bad / "const.npy", bad / "rgb.npy", bad / "ints.npy", bad / "junk.tif", bad / "nope.png", path]
    assert main(["detect", *map(str, files), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "const.npy: frame is empty" in err
    assert "rgb.npy: frame must be 2-D" in err
    assert "ints.npy: frame dtype" in err
    assert "junk.tif: cannot read" in err
    assert "nope.png: no such file" in err
    assert "5 of 6 frames failed" in err
    assert (out / "det_good.json").exists()
    assert not (out / "det_const.json").exists()
