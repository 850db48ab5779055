"""``oetdm plan``: the DESIGN §5 contract, bad inputs refused with exit 2, nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from oetdm.daemon.cli import main
from oetdm.daemon.commands.plan import EXIT_PARTIAL
from oetdm.daemon.scenario_file import load_scenario
from oetdm.pipeline.scenario import check_answer

DATA = Path(__file__).parent / "data"


@pytest.fixture()
def scenario_dir(tmp_path: Path) -> Path:
    shutil.copy(DATA / "plan_example.json", tmp_path / "s.json")
    shutil.copy(DATA / "plan_example_occupancy.npy", tmp_path / "plan_example_occupancy.npy")
    return tmp_path


def _edit(path: Path, change) -> Path:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


def test_example_scenario_is_planned_and_checked(scenario_dir, capsys):
    out = scenario_dir / "plan.json"
    assert main(["plan", str(scenario_dir / "s.json"), "--out", str(out)]) == 0
    answer = json.loads(out.read_text())
    assert set(answer) == {"paths", "failed", "seconds", "sum_of_costs", "makespan"}
    assert answer["failed"] == {} and set(answer["paths"]) == {"r0", "r1", "r2"}
    scenario = load_scenario(scenario_dir / "s.json")
    assert check_answer(scenario, answer) == []
    for rid, rows in answer["paths"].items():
        task = next(r for r in scenario.robots if r.id == rid)
        assert rows[0][0] == 0.0 and rows[0][1:] == list(task.start) and rows[-1][1:] == list(task.goal)
    assert answer["makespan"] == pytest.approx(max(p[-1][0] for p in answer["paths"].values()))
    assert answer["sum_of_costs"] == pytest.approx(sum(p[-1][0] for p in answer["paths"].values()))


def test_answer_goes_to_stdout_without_out(scenario_dir, capsys):
    assert main(["plan", str(scenario_dir / "s.json")]) == 0
    assert "paths" in json.loads(capsys.readouterr().out)


def test_png_occupancy_is_read(scenario_dir):
    occ = np.load(scenario_dir / "plan_example_occupancy.npy")
    cv2.imwrite(str(scenario_dir / "occ.png"), (occ * 255).astype(np.uint8))
    s = _edit(scenario_dir / "s.json", lambda d: d["map"].update(occupancy="occ.png"))
    assert np.array_equal(load_scenario(s).blocked[:, :], load_scenario(DATA / "plan_example.json").blocked)


def _refused(capsys, scenario_dir, *needles) -> None:
    out = scenario_dir / "plan.json"
    assert main(["plan", str(scenario_dir / "s.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert not out.exists()
    for n in needles:
        assert n in err, err


def test_missing_file_is_refused(tmp_path, capsys):
    assert main(["plan", str(tmp_path / "nope.json"), "--out", str(tmp_path / "p.json")]) == 2
    assert "not found" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


def test_malformed_json_is_refused(scenario_dir, capsys):
    (scenario_dir / "s.json").write_text('{"map": ')
    _refused(capsys, scenario_dir, "not valid JSON")


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda d: d["map"].update(occupancy="missing.npy"), "occupancy file not found"),
        (lambda d: d["map"].update(resolution_um=-1), "resolution_um"),
        (lambda d: d.update(speed_um_s=0), "speed_um_s"),
        (lambda d: d["robots"][0].update(start=[1, 2, 3]), "start must be [x, y]"),
        (lambda d: d["robots"][1].update(id="r0"), "appears twice"),
        (lambda d: d["robots"][0].pop("radius"), "radius"),
        (lambda d: d.update(robots=[]), "non-empty"),
        (lambda d: d["map"].update(disks=[[1, 2]]), "disks[0]"),
        (lambda d: d.update(working_area=[10, 10, 5, 50]), "working_area"),
    ],
)
def test_malformed_fields_are_refused(scenario_dir, capsys, change, needle):
    _edit(scenario_dir / "s.json", change)
    _refused(capsys, scenario_dir, needle)


def test_colliding_start_and_goal_are_refused_per_robot(scenario_dir, capsys):
    def change(d):
        d["robots"][0]["start"] = [500.0, 100.0]  # inside the wall
        d["robots"][2]["goal"] = [250.0, 160.0]  # on the disk obstacle

    _edit(scenario_dir / "s.json", change)
    _refused(capsys, scenario_dir, "robot r0: start", "robot r2: goal", "blocked cell")


def test_overlapping_starts_are_refused(scenario_dir, capsys):
    _edit(scenario_dir / "s.json", lambda d: d["robots"][1].update(start=[130.0, 310.0]))
    _refused(capsys, scenario_dir, "robot r0", "robot r1", "overlaps robot")


def test_disk_leaving_working_area_is_refused(scenario_dir, capsys):
    _edit(scenario_dir / "s.json", lambda d: d["robots"][2].update(goal=[980.0, 520.0]))
    _refused(capsys, scenario_dir, "robot r2", "working area")


def test_unsolvable_scenario_ends_in_time_with_failed(scenario_dir, capsys):
    occ = np.load(scenario_dir / "plan_example_occupancy.npy")
    occ[50:70, 98:102] = 1  # close the door
    np.save(scenario_dir / "plan_example_occupancy.npy", occ)
    out = scenario_dir / "plan.json"
    assert main(["plan", str(scenario_dir / "s.json"), "--out", str(out), "--time-limit", "2"]) == EXIT_PARTIAL
    answer = json.loads(out.read_text())
    assert set(answer["failed"]) == {"r0", "r1", "r2"}
    assert answer["paths"] == {} and answer["seconds"] <= 2.0
    assert "unplanned" in capsys.readouterr().err
    out.unlink()
    assert main(["plan", str(scenario_dir / "s.json"), "--out", str(out), "--allow-partial"]) == 0
    assert set(json.loads(out.read_text())["failed"]) == {"r0", "r1", "r2"}


def test_one_unplanned_robot_gives_the_partial_exit_code(scenario_dir, capsys):
    """Two robots can be planned, the third's goal is walled off: exit 3, the answer
    still holds the two paths and the reason for the third."""
    occ = np.load(scenario_dir / "plan_example_occupancy.npy")
    data = json.loads((scenario_dir / "s.json").read_text())
    res = data["map"]["resolution_um"]
    gx, gy = data["robots"][2]["goal"]
    rad = data["robots"][2]["radius"]
    i0, i1 = int((gy - 3 * rad) / res), int((gy + 3 * rad) / res)
    j0, j1 = int((gx - 3 * rad) / res), int((gx + 3 * rad) / res)
    ring = np.zeros_like(occ)
    ring[max(i0, 0) : i1, max(j0, 0) : j1] = 1
    ring[max(i0, 0) + 2 : i1 - 2, max(j0, 0) + 2 : j1 - 2] = 0  # a closed box round r2's goal
    np.save(scenario_dir / "plan_example_occupancy.npy", np.maximum(occ, ring))
    out = scenario_dir / "plan.json"
    code = main(["plan", str(scenario_dir / "s.json"), "--out", str(out)])
    answer = json.loads(out.read_text())
    assert "r2" in answer["failed"] and code == EXIT_PARTIAL
    assert "r2" in capsys.readouterr().err
    assert check_answer(load_scenario(scenario_dir / "s.json"), answer) == []
