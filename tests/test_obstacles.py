"""Obstacles (issue 13): signed distances and clearances against hand cases, and their scene geoms."""

import math

import mujoco
import numpy as np
import pytest

from needlesim.obstacles import Box, ClearanceTracker, Cylinder, polyline_distance_mm
from needlesim.scenario import Obstacle, load_scenario
from needlesim.testbed import Testbed as Bench  # (not "Test..." for pytest)

# a cylinder along x through (0, 0, 50), radius 2, length 10 (x from -5 to 5); a box 2 x 4 x 6 mm
CYLINDER = Cylinder((0.0, 0.0, 50.0), (3.0, 0.0, 0.0), 2.0, 10.0)
BOX = Box((10.0, 0.0, 50.0), (1.0, 2.0, 3.0))


@pytest.mark.parametrize("point, expected", [
    ((0.0, 5.0, 50.0), 3.0),                   # beside the mantle
    ((0.0, 3.0, 54.0), 5.0 - 2.0),             # radially: sqrt(9 + 16) = 5 from the axis
    ((8.0, 0.0, 50.0), 3.0),                   # beyond an end cap, on the axis
    ((8.0, 0.0, 56.0), 5.0),                   # beyond the cap and the mantle: the rim, a 3-4-5 triangle
    ((0.0, 0.0, 50.0), -2.0),                  # the centre: minus the radius (nearer than the caps)
    ((4.5, 0.0, 50.5), -0.5),                  # inside, nearest a cap
    ((0.0, 1.5, 50.0), -0.5),                  # inside, nearest the mantle
])
def test_point_to_cylinder(point, expected):
    assert float(CYLINDER.sdf(np.array(point))) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("point, expected", [
    ((13.0, 0.0, 50.0), 2.0),                  # a face
    ((13.0, 6.0, 50.0), math.hypot(2.0, 4.0)),  # an edge
    ((12.0, 4.0, 55.0), math.sqrt(1 + 4 + 4)),  # a corner
    ((10.0, 0.0, 50.0), -1.0),                 # the centre: minus the smallest half-size
    ((10.5, 1.9, 50.0), -0.1),                 # inside, nearest the +y face
])
def test_point_to_box(point, expected):
    assert float(BOX.sdf(np.array(point))) == pytest.approx(expected, abs=1e-12)


def test_segment_crossing_is_negative_and_a_passing_one_is_found_between_far_ends():
    through = np.array([[0.0, -10.0, 50.0], [0.0, 10.0, 50.0]])   # through the axis: minus the radius
    assert polyline_distance_mm(CYLINDER, through) == pytest.approx(-2.0, abs=1e-6)
    # a long segment whose ends are 60 mm away passes 1 mm above the mantle halfway
    passing = np.array([[0.0, 3.0, -10.0], [0.0, 3.0, 110.0]])
    assert polyline_distance_mm(CYLINDER, passing) == pytest.approx(1.0, abs=1e-6)
    # a polyline that grazes the box's edge between its vertices
    bent = np.array([[8.0, -5.0, 50.0], [8.0, 5.0, 50.0], [13.0, 5.0, 50.0]])
    assert polyline_distance_mm(BOX, bent) == pytest.approx(1.0, abs=1e-6)   # the x = 8 leg, 1 mm off the face
    assert polyline_distance_mm(BOX, bent[:1]) == pytest.approx(float(BOX.sdf(bent[0])))


def test_polyline_minimum_matches_dense_sampling():
    rng = np.random.default_rng(3)
    for shape in (CYLINDER, BOX, Cylinder((1.0, -2.0, 40.0), (1.0, 1.0, 0.5), 3.0, 20.0)):
        for _ in range(5):
            points = np.array([0.0, 0.0, 30.0]) + rng.normal(scale=8.0, size=(6, 3))
            dense = np.concatenate([a + np.linspace(0, 1, 20001)[:, None] * (b - a) for a, b in zip(points[:-1], points[1:])])
            assert polyline_distance_mm(shape, points) == pytest.approx(float(shape.sdf(dense).min()), abs=1e-5)


def test_tracker_subtracts_needle_radius_and_margin_and_keeps_the_minimum():
    obstacles = [Obstacle(name="bar", kind="cylinder", center_mm=(0.0, 0.0, 50.0), axis=(1.0, 0.0, 0.0),
                          radius_mm=2.0, length_mm=10.0, clearance_mm=0.5),
                 Obstacle(name="block", kind="box", center_mm=(10.0, 0.0, 50.0), half_size_mm=(1.0, 2.0, 3.0))]
    tracker = ClearanceTracker(obstacles, needle_radius_mm=0.635)
    tracker.update(np.array([[0.0, 4.0, 0.0], [0.0, 4.0, 100.0]]))       # 2 mm off the bar
    tracker.update(np.array([[0.0, 6.0, 0.0], [0.0, 6.0, 100.0]]))       # farther: the minimum stays
    clearance = tracker.clearance_mm
    assert clearance["bar"] == pytest.approx(2.0 - 0.635 - 0.5, abs=1e-6)
    assert clearance["block"] == pytest.approx(math.hypot(9.0, 2.0) - 0.635, abs=1e-6)
    tracker.update(np.array([[0.0, -10.0, 50.0], [0.0, 10.0, 50.0]]))   # a collision
    assert tracker.clearance_mm["bar"] == pytest.approx(-2.0 - 0.635 - 0.5, abs=1e-6)


def test_obstacle_geoms_sit_at_their_template_coordinates_collide_with_nothing_and_raise_no_warning():
    scenario = load_scenario("beyond/pubic-arch", {"obstacles": [
        {"name": "arch", "kind": "cylinder", "center_mm": [6.0, 6.0, 35.0], "axis": [1.0, -1.0, 0.0],
         "radius_mm": 6.0, "length_mm": 40.0},
        {"name": "block", "kind": "box", "center_mm": [0.0, -8.0, 60.0], "half_size_mm": [3.0, 2.0, 5.0]}]})
    testbed = Bench(scenario, ultrasound=False, seed=0)
    testbed.set_depth_command(10.0)
    testbed.step(50)
    assert testbed.warnings() == {}
    model, c = testbed.model, scenario.setup.template_to_tissue_mm
    arch = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "obstacle_arch")
    block = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "obstacle_block")
    assert model.geom_type[arch] == mujoco.mjtGeom.mjGEOM_CYLINDER and model.geom_type[block] == mujoco.mjtGeom.mjGEOM_BOX
    np.testing.assert_allclose(model.geom_pos[arch], np.array([6.0, 6.0, c + 35.0]) * 1e-3, atol=1e-12)
    np.testing.assert_allclose(model.geom_size[arch][:2], [6e-3, 20e-3], atol=1e-12)
    np.testing.assert_allclose(model.geom_pos[block], np.array([0.0, -8.0, c + 60.0]) * 1e-3, atol=1e-12)
    np.testing.assert_allclose(model.geom_size[block], [3e-3, 2e-3, 5e-3], atol=1e-12)
    axis = np.zeros(9)
    mujoco.mju_quat2Mat(axis, model.geom_quat[arch])
    np.testing.assert_allclose(abs(axis.reshape(3, 3)[:, 2] @ np.array([1.0, -1.0, 0.0]) / math.sqrt(2)), 1.0, atol=1e-9)
    assert model.geom_contype[arch] == model.geom_conaffinity[arch] == 0
    assert model.geom_contype[block] == model.geom_conaffinity[block] == 0
