"""The harvest study's records and environments (seed paper III.B): settings, the
journey record, and the 1 cm device filled by the tissue model. Device frame, µm."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import numpy as np
from oetdm.sim.tissue.grow import grow_region
from oetdm.sim.tissue.model import TissueModel
from oetdm.sim.tissue.synth import SynthImage, free_space_fraction, place_region, synthesize
from scipy import ndimage as ndi

OUTCOMES = ("success", "invalid_start", "invalid_goal", "out_of_view", "planning_failure", "time_limit", "check_failed")
KINDS = ("target", "idle", "transit", "return")
FULL_DILUTIONS = (1.0, 0.6, 0.35, 0.2, 0.12, 0.07, 0.04, 0.02, 0.01)
QUICK_DILUTIONS = (1.0, 0.3, 0.1, 0.03, 0.01)


@dataclass(frozen=True)
class StudySettings:
    """The study's geometry and budgets (µm, s). Every budget but the planner's
    ``plan_time_limit_s`` is counted in work, so a row gives the same numbers on a busy
    or an idle machine as long as no leg reaches that limit (such legs are counted as
    ``time_limit``)."""

    device_um: float = 10_000.0
    resolution_um: float = 5.0
    start_square_um: float = 1_000.0
    robot_radius_um: float = 100.0
    speed_um_s: float = 65.0
    field_of_view_um: float = 3_300.0  # the group's working area A_w (4x objective), a square
    fov_edge_um: float = 10.0  # a robot is in view when its disk is this far inside the edge
    capacity: int = 8  # targets per robot per trip (the paper's Q)
    concentration: float = 1.0  # cells/µL of the undiluted suspension
    dilutions: tuple[float, ...] = FULL_DILUTIONS
    robots: tuple[int, ...] = (1, 2, 3, 4, 5)
    environments: int = 3  # per dilution
    min_targets: int = 40
    max_targets: int = 60
    plan_time_limit_s: float = 10.0  # the planner's only budget (wall clock): a guard
    plan_attempts: int | None = None  # AA-SIPP(m) re-planning rounds (default m²)
    cvrp_solutions: int = 200  # OR-Tools guided local search: solutions, not seconds
    cvrp_time_limit_s: float = 60.0  # guard only, with cvrp_solutions
    transit_search_um: float = 600.0  # a transit goal may sit this far from the group's formation
    max_hops: int = 12  # transit hops towards one round's goals
    check_plans: bool = True
    seed: int = 0

    @property
    def fov_inner_um(self) -> float:
        """Span of robot centres that fits in one field of view (µm; the view is placed
        on whole grid cells, so one cell each side is kept back)."""
        return self.field_of_view_um - 2 * (self.robot_radius_um + self.fov_edge_um + self.resolution_um)


QUICK: dict[str, Any]  # StudySettings fields for a quick study
QUICK = dict(
    dilutions=QUICK_DILUTIONS, environments=1, min_targets=30, max_targets=30, plan_time_limit_s=5.0, cvrp_solutions=100
)


@dataclass(frozen=True)
class Task:
    """One unit of work: an environment and a robot count."""

    dilution: float
    env: int
    n_robots: int


@dataclass
class Journey:
    """One robot's leg in one round (µm, s); ``outcome`` in :data:`OUTCOMES`, ``kind``
    in :data:`KINDS`. ``fov_x``/``fov_y``: centre of the round's field of view;
    ``expansions``: the planner's work on the round (all robots); ``plan_s``: its wall
    time (reported, never used)."""

    dilution: float
    env: int
    free_space: float
    n_robots: int
    trip: int
    round: int
    robot: int
    kind: str
    outcome: str
    detail: str
    start_x: float
    start_y: float
    goal_x: float
    goal_y: float
    distance_um: float  # straight-line start-goal
    path_um: float  # planned path length (0 unless success)
    load: int  # targets in the robot's chamber at the start of the leg
    fov_x: float
    fov_y: float
    expansions: int
    plan_s: float


@dataclass
class Environment:
    """A device's occupancy, its region labels and its targets."""

    labels: np.ndarray
    blocked: np.ndarray
    targets: np.ndarray  # (n, 2) µm
    target_ids: np.ndarray  # region id of each target
    free_space: float
    slices: list = field(default_factory=list)  # bounding slices of region ids 1..n


def start_square_px(s: StudySettings) -> tuple[int, int, int, int]:
    n = int(round(s.device_um / s.resolution_um))
    half = int(round(s.start_square_um / s.resolution_um / 2))
    return (n // 2 - half, n // 2 - half, n // 2 + half, n // 2 + half)


def start_slots(s: StudySettings, m: int) -> list[tuple[float, float]]:
    """Robot start positions inside the start square (µm)."""
    c = s.device_um / 2
    d = 3 * s.robot_radius_um
    offsets = [(0, 0), (d, 0), (-d, 0), (0, d), (0, -d), (d, d), (-d, -d), (d, -d), (-d, d)]
    if m > len(offsets):
        raise ValueError(f"at most {len(offsets)} robots fit the start square")
    return [(c + dx, c + dy) for dx, dy in offsets[:m]]


def _add_cells(img: SynthImage, model: TissueModel, n: int, keep_clear, rng: np.random.Generator) -> SynthImage:
    """Place ``n`` more cells (cell shape model) without overlap."""
    guard = ndi.binary_dilation(img.labels > 0, np.ones((3, 3), bool))
    y0, x0, y1, x1 = keep_clear
    guard[y0:y1, x0:x1] = True
    classes = list(img.classes)
    h, w = img.labels.shape
    for values in model.sample_shapes(0, n, rng):
        if place_region(
            img.labels, guard, grow_region(values, img.pixel_size_um, rng), (0, 0, h, w), rng, len(classes), 50
        ):
            classes.append(0)
    return replace(img, classes=np.asarray(classes, np.int64))


def build_environment(model: TissueModel, s: StudySettings, dilution: float, env: int) -> Environment:
    """The device at ``dilution`` × ``s.concentration`` cells/µL, seed from ``env``."""
    n = int(round(s.device_um / s.resolution_um))
    seed = s.seed * 100_003 + env * 1009 + int(round(dilution * 1e6))
    clear = start_square_px(s)
    img = synthesize(model, s.concentration, (n, n), s.resolution_um, seed=seed, dilution=dilution, keep_clear=clear)
    rng = np.random.default_rng(seed + 1)
    have = int(np.sum(img.classes[1:] == 0))
    if have < s.min_targets:
        img = _add_cells(img, model, s.min_targets - have, clear, rng)
    cell_ids = np.nonzero(img.classes == 0)[0]
    cell_ids = cell_ids[cell_ids > 0]
    if len(cell_ids) > s.max_targets:
        cell_ids = np.sort(rng.choice(cell_ids, s.max_targets, replace=False))
    cents = ndi.center_of_mass(np.ones_like(img.labels), img.labels, cell_ids) if len(cell_ids) else []
    targets = np.array([((x + 0.5) * s.resolution_um, (y + 0.5) * s.resolution_um) for y, x in cents]).reshape(-1, 2)
    blocked = img.labels > 0
    return Environment(
        img.labels,
        blocked,
        targets,
        cell_ids,
        free_space_fraction(blocked, s.resolution_um, s.robot_radius_um),
        ndi.find_objects(img.labels),
    )


@lru_cache(maxsize=2)
def cached_environment(model_json: str, s: StudySettings, dilution: float, env: int) -> Environment:
    """:func:`build_environment` from the model's JSON text, kept for the next task."""
    return build_environment(TissueModel.from_json(json.loads(model_json)), s, dilution, env)
