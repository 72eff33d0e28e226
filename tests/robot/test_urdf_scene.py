"""The generated URDF against the numpy model (to 1e-9), and the PyBullet replay checks."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from study.robot import ReproductionRun, chain_state, rcm_distance, reproduce, solve_rcm_ik
from study.robot.kinematics import JOINT_AXES, JOINT_OFFSETS_M, VELOCITY_LIMITS_RAD_S
from study.robot.urdf import JOINT_NAMES, joint_limits_from_urdf, lwr4_urdf
from study.sim.scene import ReplayScene, SceneGeometry, check_run, render_replay


@pytest.fixture(scope="module")
def geometry(proto):
    return SceneGeometry.from_protocol(proto)


@pytest.fixture(scope="module")
def scene(robot, geometry):
    with ReplayScene(robot.tool_length_m, geometry) as s:
        yield s


def _static_run(robot, qs, rcm_mm, qd=None, dt=0.01) -> ReproductionRun:
    """A run that visits the configurations ``qs`` (for the checks; no controller involved)."""
    qs = np.atleast_2d(np.asarray(qs, dtype=float))
    states = [chain_state(q, robot.tool_length_m) for q in qs]
    tip = np.array([s.tip_m for s in states]) * 1000.0
    axis = np.array([s.axis for s in states])
    n = len(qs)
    return ReproductionRun(
        t_s=np.arange(n) * dt,
        q=qs,
        qd=np.zeros((n, 7)) if qd is None else qd,
        tip_mm=tip,
        axis=axis,
        desired_mm=tip,
        e_tra_mm=np.zeros(n),
        e_rcm_mm=np.asarray(rcm_distance(rcm_mm, tip, axis)),
        rcm_mm=np.asarray(rcm_mm, float),
        start=None,
        saturated=np.zeros(n, dtype=bool),
        tool_length_m=robot.tool_length_m,
    )


def test_urdf_carries_the_model_numbers(robot):
    root = ET.fromstring(lwr4_urdf(robot.tool_length_m))
    for i, name in enumerate(JOINT_NAMES):
        j = root.find(f"./joint[@name='{name}']")
        assert j.get("type") == "revolute"
        np.testing.assert_array_equal(
            [float(v) for v in j.find("origin").get("xyz").split()], [0, 0, JOINT_OFFSETS_M[i]]
        )
        np.testing.assert_array_equal([float(v) for v in j.find("axis").get("xyz").split()], JOINT_AXES[i])
        assert float(j.find("limit").get("velocity")) == VELOCITY_LIMITS_RAD_S[i]
    lo, hi = joint_limits_from_urdf(lwr4_urdf(robot.tool_length_m))
    np.testing.assert_array_equal(hi, robot.position_limits_rad)
    np.testing.assert_array_equal(lo, -robot.position_limits_rad)
    tip = root.find("./joint[@name='tool_tip_joint']/origin").get("xyz").split()
    assert float(tip[2]) == robot.tool_length_m
    with pytest.raises(ValueError, match="tool_length_m"):
        lwr4_urdf(0.0)


def test_pybullet_and_numpy_agree_to_1e9(robot, scene):
    rng = np.random.default_rng(7)
    for q in rng.uniform(-1, 1, size=(30, 7)) * robot.position_limits_rad:
        scene.set_q(q)
        np.testing.assert_allclose(scene.tool_tip_m(), robot.tool_tip(q), atol=1e-9, rtol=0)
        lf = robot.link_frames(q)
        poses = scene.link_poses()
        for j in range(7):  # link j+1 frame is joint j+1's frame
            np.testing.assert_allclose(poses[j][0], lf.joint2base[j, :3, 3], atol=1e-9, rtol=0)
            np.testing.assert_allclose(poses[j][1], lf.joint2base[j, :3, :3], atol=1e-9, rtol=0)


def test_scene_limits_are_read_from_the_urdf(robot, scene):
    np.testing.assert_allclose(scene.upper, robot.position_limits_rad)
    np.testing.assert_allclose(scene.max_velocity, robot.velocity_limits_rad_s)


def test_contour_run_passes_the_replay_check(proto, robot, geometry, scene, trajectory):
    t, X = trajectory(proto, n=40)
    run = reproduce(t[:12], X[:12], proto.rcm.point_mm, np.radians(proto.robot.home_deg), robot=robot)
    rep = check_run(run, geometry, scene=scene)
    assert rep.ok, rep.summary()
    expected = int(np.floor((run.t_s[-1] - run.t_s[0]) / 0.01 + 1e-9)) + 1
    assert expected <= rep.n_checked <= expected + 1  # every 10 ms, and the last sample
    assert rep.fk_max_deviation_mm < 1e-6
    assert rep.summary()["self_collision"] is False


def test_self_collision_is_found(robot, proto, geometry, scene):
    folded = np.radians([0.0, -120.0, 0.0, 120.0, 0.0, 0.0, 0.0])  # forearm folded back onto the base
    run = _static_run(robot, [np.radians(proto.robot.home_deg), folded], proto.rcm.point_mm)
    rep = check_run(run, geometry, scene=scene)
    assert "self" in rep.kinds() and not rep.ok
    c = next(c for c in rep.contacts if c.kind == "self")
    assert c.t_s == pytest.approx(0.01) and "lwr_base" in (c.link_a, c.link_b)
    assert "self collision" in str(c)


def test_phantom_and_wall_collisions_are_found(robot, proto, geometry, scene):
    rcm = proto.rcm.point_mm / 1000.0
    target = proto.contour.points_mm[0] / 1000.0
    home = np.radians(proto.robot.home_deg)
    deep = solve_rcm_ik(target - [0.0, 0.0, 0.02], rcm, home, robot)  # 20 mm into the phantom
    beside = solve_rcm_ik(target, rcm + [0.012, 0.0, 0.0], home, robot)  # shaft 12 mm off the port
    assert deep.feasible and beside.feasible
    rep = check_run(_static_run(robot, [deep.q], proto.rcm.point_mm), geometry, scene=scene)
    assert rep.kinds() == {"phantom"}
    assert {rep.contacts[0].link_a, rep.contacts[0].link_b} == {"tool_shaft", "phantom"}
    rep = check_run(_static_run(robot, [beside.q], proto.rcm.point_mm), geometry, scene=scene)
    assert rep.kinds() == {"wall"}


def test_limit_violations_are_reported(robot, proto, geometry, scene):
    q = np.radians(proto.robot.home_deg)
    over = q.copy()
    over[1] = np.radians(125.0)
    qd = np.zeros((2, 7))
    qd[0, 4] = 1.5 * VELOCITY_LIMITS_RAD_S[4]
    rep = check_run(_static_run(robot, [q, over], proto.rcm.point_mm, qd=qd), geometry, scene=scene)
    assert rep.joint_limit_violations[0].startswith("A2 outside [-120.0, 120.0] deg at 1 samples")
    assert rep.velocity_limit_violations[0].startswith("A5 faster than 204 deg/s")
    assert "150 % of the limit" in rep.velocity_limit_violations[0]


def test_render_replay_writes_a_gif(tmp_path, robot, proto, geometry, scene):
    from PIL import Image

    qs = [np.radians(proto.robot.home_deg) + np.radians([d, 0, 0, 0, 0, 0, 0]) for d in (0.0, 10.0, 20.0)]
    run = _static_run(robot, qs, proto.rcm.point_mm, dt=0.5)
    path = render_replay(run, geometry, tmp_path / "replay-1.gif", fps=2.0, width=96, height=72, scene=scene)
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (96, 72)
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), dtype=float))
    assert frames[0].std() > 5.0  # a picture, not a blank frame
    assert np.abs(frames[0] - frames[2]).mean() > 0.1  # the arm moved


def test_the_check_scene_without_markers_finds_the_same(robot, proto, geometry, scene):
    """check_run's own scene has no contour markers (visual only): the same contacts and tips as the full scene."""
    rcm = proto.rcm.point_mm / 1000.0
    target = proto.contour.points_mm[0] / 1000.0
    home = np.radians(proto.robot.home_deg)
    folded = np.radians([0.0, -120.0, 0.0, 120.0, 0.0, 0.0, 0.0])
    deep = solve_rcm_ik(target - [0.0, 0.0, 0.02], rcm, home, robot)
    beside = solve_rcm_ik(target, rcm + [0.012, 0.0, 0.0], home, robot)
    run = _static_run(robot, [home, folded, deep.q, beside.q, home], proto.rcm.point_mm)
    full, own = check_run(run, geometry, scene=scene), check_run(run, geometry)
    assert own.kinds() == full.kinds() == {"self", "phantom", "wall"}
    assert [str(c) for c in own.contacts] == [str(c) for c in full.contacts]
    assert own.n_contact_samples == full.n_contact_samples == 3
    assert own.fk_max_deviation_mm == full.fk_max_deviation_mm
