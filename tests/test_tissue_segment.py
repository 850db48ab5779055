"""Segmentation of brightfield-like renderings (sim/tissue/segment.py) and annotations."""

import json

import cv2
import numpy as np
import pytest
from oetdm.sim.tissue.brightfield import render_brightfield
from oetdm.sim.tissue.model import load_default_model
from oetdm.sim.tissue.segment import Annotation, AnnotationError, gamma_to_mean, read_annotation, segment_image
from oetdm.sim.tissue.synth import synthesize


@pytest.fixture(scope="module")
def scene():
    m = load_default_model()
    img = synthesize(m, 200.0, (768, 768), seed=5)
    return img, render_brightfield(img, seed=5)


def test_gamma_correction_reaches_common_mean():
    rng = np.random.default_rng(0)
    for scale in (0.5, 0.95):
        x = np.clip(rng.uniform(0.2, 1.0, (200, 200)) * scale, 0, 1)
        y, g = gamma_to_mean(x, 0.6)
        assert float(y.mean()) == pytest.approx(0.6, abs=0.01)


def test_automatic_segmentation_finds_cells_and_debris(scene):
    img, frame = scene
    seg = segment_image(frame)
    n_cells = int(np.sum(img.classes[1:] == 0))
    # the paper's automatic cell segmentation reached F1 0.59; ours finds about 60 % here
    assert 0.45 * n_cells <= seg.cell_labels.max() <= 1.1 * n_cells
    found = (seg.cell_labels > 0) | (seg.debris_labels > 0)
    iou = (found & img.occupancy).sum() / (found | img.occupancy).sum()
    assert iou > 0.65


def test_annotated_points_give_one_cell_each(scene):
    img, frame = scene
    pts = img.cell_points()
    seg = segment_image(frame, annotation=Annotation(points=pts))
    assert seg.cell_labels.max() == len(pts)
    # every annotated cell lies on its label
    ij = np.rint(pts[:, ::-1]).astype(int)
    assert (seg.cell_labels[ij[:, 0], ij[:, 1]] > 0).mean() > 0.95


def test_annotation_files(tmp_path, scene):
    img, _ = scene
    (tmp_path / "a.csv").write_text("x,y\n10,20\n30.5,40\n")
    assert read_annotation(tmp_path / "a.csv").points.tolist() == [[10, 20], [30.5, 40]]
    (tmp_path / "a.json").write_text(json.dumps({"cells": [[1, 2]]}))
    assert read_annotation(tmp_path / "a.json").points.tolist() == [[1, 2]]
    cv2.imwrite(str(tmp_path / "m.png"), (img.class_labels(True) > 0).astype(np.uint8) * 255)
    assert read_annotation(tmp_path / "m.png").mask.shape == img.labels.shape
    (tmp_path / "bad.csv").write_text("col,row\n1,2\n")
    with pytest.raises(AnnotationError, match="columns 'x' and 'y'"):
        read_annotation(tmp_path / "bad.csv")
    with pytest.raises(AnnotationError, match="not found"):
        read_annotation(tmp_path / "none.csv")


def test_annotation_outside_image_is_refused(scene):
    _, frame = scene
    with pytest.raises(AnnotationError, match="outside"):
        segment_image(frame, annotation=Annotation(points=np.array([[5000.0, 3.0]])))
