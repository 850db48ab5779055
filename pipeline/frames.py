"""The camera <-> sample transform (DESIGN §2).

``sample_um = camera_px * pixel_size_um + stage_offset_um``: the stage offset is the
sample position of the centre of camera pixel (0, 0). The camera <-> DMD mapping is
not here: it is fitted by calibration (:mod:`pipeline.calibration`), never assumed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from oetdm.pipeline.scene import Debris, Robot, Scene, Target

#: 4x objective on a 2048 x 2048 sensor: 3.3 mm field of view (seed paper, DESIGN §2).
DEFAULT_PIXEL_SIZE_UM = 1.61
DEFAULT_SENSOR_SHAPE = (2048, 2048)


@dataclass(frozen=True)
class CameraModel:
    """Camera geometry: pixel size (µm/px), stage offset (µm), sensor (rows, cols)."""

    pixel_size_um: float = DEFAULT_PIXEL_SIZE_UM
    stage_offset_um: tuple[float, float] = (0.0, 0.0)
    sensor_shape: tuple[int, int] = DEFAULT_SENSOR_SHAPE

    def __post_init__(self) -> None:
        if not self.pixel_size_um > 0:
            raise ValueError(f"pixel_size_um must be > 0, got {self.pixel_size_um}")

    @property
    def field_of_view_um(self) -> tuple[float, float]:
        """Width and height of the imaged field, µm."""
        h, w = self.sensor_shape
        return (w * self.pixel_size_um, h * self.pixel_size_um)

    @property
    def field_rect_um(self) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` of the imaged field in the sample frame (pixel edges), µm."""
        ox, oy = self.stage_offset_um
        half = 0.5 * self.pixel_size_um
        w, h = self.field_of_view_um
        return (ox - half, oy - half, ox - half + w, oy - half + h)

    def moved_to(self, stage_offset_um: tuple[float, float]) -> CameraModel:
        return replace(self, stage_offset_um=(float(stage_offset_um[0]), float(stage_offset_um[1])))

    def camera_to_sample(self, xy_px: np.ndarray) -> np.ndarray:
        """Camera pixels (..., 2) -> sample µm (..., 2)."""
        return np.asarray(xy_px, float) * self.pixel_size_um + np.asarray(self.stage_offset_um)

    def sample_to_camera(self, xy_um: np.ndarray) -> np.ndarray:
        """Sample µm (..., 2) -> camera pixels (..., 2)."""
        return (np.asarray(xy_um, float) - np.asarray(self.stage_offset_um)) / self.pixel_size_um

    def scene_to_sample(self, scene: Scene) -> Scene:
        """A camera-frame scene in the sample frame (µm). Occupancy is left as it is."""
        if scene.frame == "sample":
            return scene
        return self._convert(scene, self.camera_to_sample, self.pixel_size_um, "sample")

    def scene_to_camera(self, scene: Scene) -> Scene:
        """A sample-frame scene in camera pixels."""
        if scene.frame == "camera":
            return scene
        return self._convert(scene, self.sample_to_camera, 1.0 / self.pixel_size_um, "camera")

    @staticmethod
    def _convert(scene: Scene, point, scale: float, frame) -> Scene:
        def xy(x: float, y: float) -> tuple[float, float]:
            p = point(np.array([x, y]))
            return float(p[0]), float(p[1])

        robots = tuple(replace(r, x=xy(r.x, r.y)[0], y=xy(r.x, r.y)[1], radius=r.radius * scale) for r in scene.robots)
        targets = tuple(
            replace(t, x=xy(t.x, t.y)[0], y=xy(t.x, t.y)[1], radius=t.radius * scale) for t in scene.targets
        )
        debris = []
        for d in scene.debris:
            c = xy(d.x, d.y)
            a = xy(d.bbox[0], d.bbox[1])
            b = xy(d.bbox[2], d.bbox[3])
            debris.append(replace(d, x=c[0], y=c[1], area=d.area * scale * scale, bbox=(a[0], a[1], b[0], b[1])))
        return replace(scene, robots=robots, targets=targets, debris=tuple(debris), frame=frame)


__all__ = ["CameraModel", "DEFAULT_PIXEL_SIZE_UM", "DEFAULT_SENSOR_SHAPE", "Robot", "Target", "Debris"]
