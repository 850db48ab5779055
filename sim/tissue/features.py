"""Shape features of labelled regions (seed paper III.A.2), in µm.

Seven features per region, in this order (:data:`FEATURES`): area (µm²), major and minor
axis lengths of the ellipse with the same normalised second central moments (µm),
solidity (area / convex-hull area), thickness (2 × the maximum of the distance transform,
µm), fibre length (skeleton length, µm; diagonal steps count √2) and the number of
skeleton branches (segments between end points and junctions, at least 1).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage as ndi
from skimage.measure import regionprops
from skimage.morphology import skeletonize

FEATURES = ("area", "major_axis", "minor_axis", "solidity", "thickness", "fibre_length", "branches")
N_FEATURES = len(FEATURES)

_K8 = np.ones((3, 3), np.uint8)


def skeleton_length_px(skel: np.ndarray) -> float:
    """Length of a 1-px skeleton (px): orthogonal neighbour links count 1, diagonal √2,
    each link once; a lone pixel counts 1."""
    s = skel.astype(bool)
    n = int(s.sum())
    if n == 0:
        return 0.0
    ortho = np.count_nonzero(s[:, 1:] & s[:, :-1]) + np.count_nonzero(s[1:, :] & s[:-1, :])
    diag = np.count_nonzero(s[1:, 1:] & s[:-1, :-1]) + np.count_nonzero(s[1:, :-1] & s[:-1, 1:])
    return float(max(ortho + math.sqrt(2.0) * diag, 1.0)) if n > 1 else 1.0


def skeleton_branches(skel: np.ndarray) -> int:
    """Number of branches of a skeleton: 8-connected pieces left after removing its
    junction pixels (≥ 3 neighbours); at least 1 for a non-empty skeleton."""
    s = skel.astype(np.uint8)
    if not s.any():
        return 0
    nb = cv2.filter2D(s, -1, _K8, borderType=cv2.BORDER_CONSTANT) - s
    rest = (s > 0) & ~((nb >= 3) & (s > 0))
    n, _ = cv2.connectedComponents(rest.astype(np.uint8), connectivity=8)
    return max(1, n - 1)


def region_features(mask: np.ndarray, pixel_size_um: float) -> np.ndarray:
    """The seven :data:`FEATURES` of one binary region (any crop holding it), µm units."""
    m = np.pad(np.asarray(mask, bool), 1)
    props = regionprops(m.astype(np.uint8))[0]
    dist = ndi.distance_transform_edt(m)
    skel = skeletonize(m)
    px = pixel_size_um
    return np.array(
        [
            props.area * px * px,
            props.axis_major_length * px,
            props.axis_minor_length * px,
            props.solidity,
            2.0 * float(dist.max()) * px,
            skeleton_length_px(skel) * px,
            float(skeleton_branches(skel)),
        ]
    )


def label_features(labels: np.ndarray, pixel_size_um: float) -> tuple[np.ndarray, np.ndarray]:
    """Features of every region of a label image (0 = background): ``(ids, X)`` with
    ``X`` of shape ``(n, 7)`` in µm units, rows in the order of ``ids``."""
    labels = np.asarray(labels)
    slices = ndi.find_objects(labels.astype(np.int32, copy=False))
    ids, rows = [], []
    for k, sl in enumerate(slices, start=1):
        if sl is None:
            continue
        ids.append(k)
        rows.append(region_features(labels[sl] == k, pixel_size_um))
    x = np.array(rows, float).reshape(-1, N_FEATURES)
    return np.array(ids, np.int64), x
