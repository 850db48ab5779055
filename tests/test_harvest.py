"""The harvest study (sim/harvest.py): journeys, CSV, summary and plot agree; CLI errors."""

import csv
from collections import Counter, defaultdict
from dataclasses import asdict, replace

import numpy as np
import pytest
from oetdm.daemon.cli import main
from oetdm.sim.harvest import (
    FAILURE_GROUPS,
    OUTCOMES,
    StudySettings,
    build_environment,
    plot_study,
    read_journeys,
    run_sweep,
    start_slots,
    summarize,
    write_journeys,
)
from oetdm.sim.tissue.model import load_default_model

TINY = StudySettings(
    device_um=4000.0,
    resolution_um=10.0,
    dilutions=(1.0, 0.02),
    robots=(1, 3),
    environments=1,
    min_targets=6,
    max_targets=6,
    # guards only (the work budgets bound both): generous, so a busy machine cannot fire
    # them (at 1 s and 0.1 s the pooled run's journeys differed at load 20)
    plan_time_limit_s=60.0,
    cvrp_time_limit_s=30.0,
)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    journeys = run_sweep(load_default_model(), TINY, workers=0, progress=False)
    path = tmp_path_factory.mktemp("harvest") / "journeys.csv"
    write_journeys(path, journeys)
    return journeys, path


def test_environment_has_clear_start_square_and_targets():
    env = build_environment(load_default_model(), TINY, 1.0, 0)
    n = env.blocked.shape[0]
    half = int(TINY.start_square_um / TINY.resolution_um / 2)
    assert not env.blocked[n // 2 - half : n // 2 + half, n // 2 - half : n // 2 + half].any()
    assert len(env.targets) == 6
    dense, sparse = env.free_space, build_environment(load_default_model(), TINY, 0.02, 0).free_space
    assert dense < 0.1 < 0.8 < sparse
    assert len(start_slots(TINY, 5)) == 5


def test_journeys_have_known_outcomes_and_success_falls_with_density(study):
    journeys, _ = study
    assert {j.outcome for j in journeys} <= set(OUTCOMES)
    rate = defaultdict(list)
    for j in journeys:
        rate[j.dilution].append(j.outcome == "success")
    assert np.mean(rate[0.02]) > np.mean(rate[1.0])
    assert all(j.path_um > 0 for j in journeys if j.outcome == "success")


def test_plot_shows_the_rates_of_the_csv(study):
    _, path = study
    with path.open() as fh:  # recompute independently from the CSV
        rows = list(csv.DictReader(fh))
    n, ok, free = Counter(), Counter(), {}
    fails = defaultdict(Counter)
    for r in rows:
        key = (float(r["dilution"]), int(r["n_robots"]))
        n[key] += 1
        ok[key] += r["outcome"] == "success"
        free[key[0]] = float(r["free_space"])
        if r["outcome"] != "success":
            fails[int(r["n_robots"])][r["outcome"]] += 1
    fig = plot_study(summarize(read_journeys(path)))
    ax, bx = fig.axes
    for line in ax.lines:
        m = int(line.get_gid().split("-")[1])
        expected = sorted((100 * free[d], 100 * ok[(d, mm)] / n[(d, mm)]) for (d, mm) in n if mm == m)
        assert np.allclose(np.c_[line.get_xdata(), line.get_ydata()], expected)
    assert len(ax.lines) == len(TINY.robots)
    for container in bx.containers:
        group = container.get_label()
        for m, bar in zip(TINY.robots, container.patches):
            total = sum(fails[m].values())
            share = sum(fails[m][o] for o in FAILURE_GROUPS[group]) / total if total else 0.0
            assert bar.get_height() == pytest.approx(100 * share)


def test_process_pool_gives_the_same_journeys(study):
    journeys, _ = study
    small = replace(TINY, dilutions=(0.02,))
    pooled = run_sweep(load_default_model(), small, workers=2, progress=False)

    def numbers(js):  # everything but the wall time
        return [{k: v for k, v in asdict(j).items() if k != "plan_s"} for j in js]

    assert numbers(pooled) == numbers([j for j in journeys if j.dilution == 0.02])


def test_dask_local_cluster_runs_the_sweep():
    distributed = pytest.importorskip("dask.distributed")
    small = replace(TINY, dilutions=(0.02,), robots=(1,))
    with distributed.LocalCluster(n_workers=1, processes=False, threads_per_worker=1, dashboard_address=None) as c:
        on_dask = run_sweep(load_default_model(), small, dask_address=c.scheduler_address, progress=False)
    local = run_sweep(load_default_model(), small, workers=0, progress=False)
    assert [(j.robot, j.outcome) for j in on_dask] == [(j.robot, j.outcome) for j in local]


def test_cli_bad_inputs_exit_2(tmp_path, capsys):
    assert main(["sim", "harvest", "--out", str(tmp_path), "--dilutions", "2"]) == 2
    assert "dilution" in capsys.readouterr().err
    assert main(["sim", "harvest", "--out", str(tmp_path), "--model", str(tmp_path / "nope.json")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["sim", "harvest", "--out", str(tmp_path), "--robots", "0"]) == 2
    assert main(["sim", "harvest", "--out", str(tmp_path), "--capacity", "0"]) == 2
    assert "--capacity must be at least 1" in capsys.readouterr().err
    assert main(["sim", "harvest", "--out", str(tmp_path), "--cvrp-solutions", "0"]) == 2
    assert "--cvrp-solutions" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # bad input writes nothing
