"""Occupancy grids for the planner: detected obstacles rasterised in the sample frame."""

from __future__ import annotations

import math
from collections.abc import Iterable

import cv2
import numpy as np
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.scene import OccupancyGrid, Target


def occupancy_from_mask(
    mask_px: np.ndarray,
    camera: CameraModel,
    resolution_um: float,
    extra_disks_px: Iterable[tuple[float, float, float]] = (),
) -> OccupancyGrid:
    """Cells of ``resolution_um`` over the camera field that hold any masked pixel.

    ``mask_px``: obstacle mask in camera px (non-zero = blocked), e.g. the debris mask of
    :func:`pipeline.detect.detect` (``keep_masks=True``); ``extra_disks_px``: further
    obstacles ``(x, y, r)`` in camera px (e.g. non-target spheres). The grid's origin is
    the field's top-left pixel edge in the sample frame.
    """
    if not resolution_um > 0:
        raise ValueError(f"resolution_um must be > 0, got {resolution_um}")
    m = (np.asarray(mask_px) > 0).astype(np.uint8)
    for x, y, r in extra_disks_px:
        cv2.circle(m, (int(round(x)), int(round(y))), int(math.ceil(r)), 1, -1)
    h, w = m.shape
    x0, y0, x1, y1 = camera.field_rect_um
    rows = int(math.ceil((y1 - y0) / resolution_um))
    cols = int(math.ceil((x1 - x0) / resolution_um))
    step = resolution_um / camera.pixel_size_um  # camera px per cell
    # a cell is blocked when any pixel inside it is: max-pool by integrating the mask
    ii = cv2.integral(m)
    edges_c = np.clip(np.round(np.arange(cols + 1) * step).astype(int), 0, w)
    edges_r = np.clip(np.round(np.arange(rows + 1) * step).astype(int), 0, h)
    s = (
        ii[edges_r[1:, None], edges_c[None, 1:]]
        - ii[edges_r[:-1, None], edges_c[None, 1:]]
        - ii[edges_r[1:, None], edges_c[None, :-1]]
        + ii[edges_r[:-1, None], edges_c[None, :-1]]
    )
    return OccupancyGrid(s > 0, float(resolution_um), (float(x0), float(y0)))


def non_target_disks(
    targets: Iterable[Target], keep_ids: set[int], margin_px: float = 1.0
) -> list[tuple[float, float, float]]:
    """Disks ``(x, y, r)`` px of the spheres that are not targets of the current task."""
    return [(t.x, t.y, t.radius + margin_px) for t in targets if t.id not in keep_ids]
