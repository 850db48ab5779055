"""The tissue model: fit -> generate -> refit, free space, the JSON file, ranges."""

import json

import numpy as np
import pytest
from oetdm.sim.tissue.model import (
    FORMAT_VERSION,
    LabelledImage,
    TissueModel,
    TissueModelError,
    fit_tissue_model,
    load_default_model,
)
from oetdm.sim.tissue.seed import seed_model
from oetdm.sim.tissue.synth import class_counts, free_space_fraction, synthesize

SHAPE = (512, 512)
CONC = (1.0, 10.0, 50.0, 100.0, 200.0, 400.0)


def _images(model: TissueModel, seed: int, per: int = 2) -> list[LabelledImage]:
    out = []
    for c in CONC:
        for k in range(per):
            img = synthesize(model, c, SHAPE, mode="variable", seed=seed + int(c) * 7 + k)
            out.append(LabelledImage(img.class_labels(True), img.class_labels(False), c, model.pixel_size_um))
    return out


@pytest.fixture(scope="module")
def fitted_pair():
    """Model A fitted on labels drawn from the seed model; model B refitted on labels drawn from A."""
    a = fit_tissue_model(_images(seed_model(), 0))
    b = fit_tissue_model(_images(a, 500))
    return a, b


def test_refit_recovers_shape_models(fitted_pair):
    a, b = fitted_pair
    # cell normal (log area, log thickness) and the debris mixture's mean log area
    assert b.cell_mean[0] == pytest.approx(a.cell_mean[0], abs=0.08)
    assert b.cell_mean[4] == pytest.approx(a.cell_mean[4], abs=0.1)
    mix = lambda m: float(np.dot(m.debris_weights, np.asarray(m.debris_means)[:, 0]))
    assert mix(b) == pytest.approx(mix(a), abs=0.12)
    assert np.sqrt(b.cell_cov[0][0]) == pytest.approx(np.sqrt(a.cell_cov[0][0]), rel=0.3)


def test_refit_recovers_counts_and_cubic(fitted_pair):
    a, b = fitted_pair
    assert b.concentrations == a.concentrations
    for k, c in enumerate(a.concentrations):
        ta, tb = sum(a.count_mean[k]), sum(b.count_mean[k])
        assert tb == pytest.approx(ta, rel=0.15, abs=6), c
        assert b.count_mean[k][0] == pytest.approx(a.count_mean[k][0], rel=0.25, abs=1.5)  # cells
        assert b.labels_per_image(c) == pytest.approx(a.labels_per_image(c), rel=0.15, abs=6)
    assert len(a.label_poly) == 4  # cubic


def test_uniform_counts_follow_density_factor():
    m = seed_model()
    rng = np.random.default_rng(0)
    n = class_counts(m, 150.0, m.image_area_um2, rng)[0]
    assert n.sum() == pytest.approx(m.labels_per_image(150.0), rel=0.02, abs=2)
    half = class_counts(m, 150.0, m.image_area_um2 / 4, rng, dilution=0.5)[0]
    assert half.sum() == pytest.approx(m.labels_per_image(150.0) / 8, rel=0.05, abs=2)


def test_higher_concentration_has_less_free_space():
    m = load_default_model()
    free = [
        free_space_fraction(synthesize(m, c, (1024, 1024), seed=3).occupancy, m.pixel_size_um, 30.0)
        for c in (1.0, 50.0, 400.0)
    ]
    assert free[0] > free[1] > free[2]


def test_default_model_meets_paper_free_space():
    m = load_default_model()
    assert m.extras["free_space_at_1"] == pytest.approx(0.011, abs=0.004)
    assert "NOT fitted on real tissue" in m.description
    assert m.concentration_range == (1.0, 400.0)


def test_json_round_trip_and_version(tmp_path):
    m = seed_model()
    p = tmp_path / "m.json"
    m.save(p)
    back = TissueModel.load(p)
    assert back.to_json() == m.to_json()
    d = json.loads(p.read_text())
    d["format_version"] = FORMAT_VERSION + 1
    p.write_text(json.dumps(d))
    with pytest.raises(TissueModelError, match="format_version"):
        TissueModel.load(p)
    with pytest.raises(TissueModelError, match="not found"):
        TissueModel.load(tmp_path / "missing.json")


def test_concentration_outside_range_and_no_images():
    m = seed_model()
    with pytest.raises(TissueModelError, match="outside the fitted range"):
        synthesize(m, 1000.0, (128, 128))
    with pytest.raises(TissueModelError, match="no images"):
        fit_tissue_model([])
    with pytest.raises(TissueModelError, match="differ in shape"):
        LabelledImage(np.zeros((4, 4), int), np.zeros((5, 4), int), 1.0, 1.0)
