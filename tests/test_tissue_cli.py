"""``oetdm sim tissue generate`` and ``fit`` end to end, and their errors (exit 2)."""

import json

import pytest
from oetdm.daemon.cli import main
from oetdm.sim.tissue.model import TissueModel


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen")
    for c in ("10", "100"):
        assert (
            main(
                [
                    "sim",
                    "tissue",
                    "generate",
                    "--concentration",
                    c,
                    "--count",
                    "2",
                    "--size",
                    "512",
                    "--mode",
                    "variable",
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
    return out


def test_generate_writes_all_files(generated):
    for kind, ext in (
        ("tissue", "tif"),
        ("labels", "tif"),
        ("occupancy", "png"),
        ("cells", "csv"),
        ("regions", "json"),
    ):
        assert (generated / f"{kind}_c100_001.{ext}").is_file()
    info = json.loads((generated / "regions_c100_000.json").read_text())
    assert info["class_counts"][0] > 5 and 0 <= info["free_space_200um_robot"] <= 1


def test_fit_from_generated_images(generated, tmp_path):
    images = sorted(generated.glob("tissue_*.tif"))
    labels = [generated / p.name.replace("tissue_", "cells_").replace(".tif", ".csv") for p in images]
    out = tmp_path / "m.json"
    assert main(["sim", "tissue", "fit", *map(str, images), "--labels", *map(str, labels), "--out", str(out)]) == 0
    m = TissueModel.load(out)
    assert m.concentrations == [10.0, 100.0] and m.n_images == 4 and len(m.debris_weights) == 6
    assert m.count_mean[1][0] > m.count_mean[0][0]  # more cells at 100 cells/µL


def test_errors_exit_2(generated, tmp_path, capsys):
    out = str(tmp_path / "m.json")
    assert main(["sim", "tissue", "fit", "--out", out]) == 2
    assert "no images" in capsys.readouterr().err
    images = [str(p) for p in sorted(generated.glob("tissue_*.tif"))]
    assert main(["sim", "tissue", "fit", *images, "--labels", str(generated / "cells_c10_000.csv"), "--out", out]) == 2
    assert "label files for" in capsys.readouterr().err
    assert main(["sim", "tissue", "generate", "--concentration", "1000", "--out", str(tmp_path)]) == 2
    assert "outside the fitted range" in capsys.readouterr().err
    assert (
        main(
            [
                "sim",
                "tissue",
                "generate",
                "--concentration",
                "10",
                "--model",
                str(tmp_path / "x.json"),
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "not found" in capsys.readouterr().err
    other = tmp_path / "img.tif"
    other.write_bytes((generated / "tissue_c10_000.tif").read_bytes())
    assert main(["sim", "tissue", "fit", str(other), "--out", out]) == 2
    assert "no concentration" in capsys.readouterr().err
