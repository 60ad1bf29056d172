"""Tests of the simulated campaigns (furnace_wall.tasks.simulate.epochs): each epoch's truth
describes its own scans, and the change truth's transform takes one epoch onto another."""

from __future__ import annotations

import numpy as np
import pytest

from furnace_wall.tasks.align import apply
from furnace_wall.tasks.frame import AxisFrame
from furnace_wall.tasks.simulate import HIT_NAMES, WallModel, wall_radius
from furnace_wall.tasks.simulate.epochs import simulate_epochs

WALL = HIT_NAMES.index("wall")


@pytest.fixture(scope="module")
def series():
    return simulate_epochs("furnace", epochs=3, seed=4, scale=0.3, points=24_000)


def world_wall_points(sim, index):
    scan = sim.scan(index)
    pts = scan.xyz[scan.hit == WALL]
    return pts @ scan.matrix[:3, :3] + scan.matrix[3, :3]


def wall_residual(xyz, truth_axis, model):
    theta, z, r = AxisFrame.from_dict(truth_axis).to_cylindrical(xyz)
    return r - wall_radius(theta, z, model)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_each_epoch_truth_describes_its_own_registered_scans(series, k):
    """Registered with the epoch's (erroneous) matrices, the wall points lie on the wall the
    epoch's truth.json describes in its own frame, to the range noise."""
    sim = series.epochs[k]
    model = WallModel.from_truth(sim.truth)
    res = np.concatenate([wall_residual(world_wall_points(sim, i), sim.truth["axis"], model)
                          for i in (0, 5, 10)])
    assert np.median(np.abs(res)) < 0.003
    assert abs(np.median(res)) < 0.0005


def test_change_truth_transform_takes_a_campaign_onto_the_baseline(series):
    """Epoch 1's wall points moved by the pair's transform lie on the current wall as the
    change truth gives it in the baseline's frame; unmoved, they are centimetres off."""
    pair = series.change_truth["pairs"][0]
    xyz = world_wall_points(series.epochs[1], 3)
    axis0 = series.epochs[0].truth["axis"]
    wall = WallModel.from_truth(pair["current_wall"])
    moved = wall_residual(apply(np.asarray(pair["transform"]), xyz), axis0, wall)
    assert np.median(np.abs(moved)) < 0.003
    assert np.percentile(np.abs(wall_residual(xyz, axis0, wall)), 90) > 0.005


def test_epochs_change_as_the_truth_says(series):
    truths = [s.truth for s in series.epochs]
    ids = [{p["id"] for p in t["patches"]} for t in truths]
    pair = series.change_truth["pairs"][0]
    status = {p["id"]: p["status"] for p in pair["patches"]}
    repaired = [i for i, s in status.items() if s == "repaired"]
    assert len(repaired) == 1 and repaired[0] in ids[0] and repaired[0] not in ids[1]
    assert sorted(i for i, s in status.items() if s == "new") == sorted(ids[1] - ids[0])
    assert sum(s == "grown" for s in status.values()) >= 3
    assert series.dates == ("2022-05-01", "2024-05-01", "2026-05-01")
    assert [t["epoch"]["date"] for t in truths] == list(series.dates)
    # new scanner positions, the same furnace
    p0 = np.array([s["frame_position_m"] for s in truths[0]["scanners"]])
    p1 = np.array([s["frame_position_m"] for s in truths[1]["scanners"]])
    assert np.min(np.linalg.norm(p0 - p1, axis=1)) > 0.01
    assert truths[0]["distortion"]["terms"][0]["amplitude_m"] == \
        truths[1]["distortion"]["terms"][0]["amplitude_m"]
    # a survey error of hundredths of a degree and centimetres
    reg = np.asarray(truths[1]["epoch"]["registration_error"]["matrix"])
    angle = np.degrees(np.arccos((np.trace(reg[:3, :3]) - 1) / 2))
    assert 0.02 < angle < 0.1


@pytest.mark.slow
def test_epochs_are_deterministic(series):
    again = simulate_epochs("furnace", epochs=3, seed=4, scale=0.3, points=24_000)
    assert again.change_truth == series.change_truth
    np.testing.assert_array_equal(again.epochs[1].scan(2).xyz, series.epochs[1].scan(2).xyz)


def test_epochs_are_validated():
    with pytest.raises(ValueError, match="furnace preset only"):
        simulate_epochs("paper-none", epochs=2)
    with pytest.raises(ValueError, match="epochs"):
        simulate_epochs("furnace", epochs=1)
