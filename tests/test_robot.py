"""Robot model: pinocchio against MuJoCo on the same MJCF, a second robot, bad inputs."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshimp.control.robot import RobotModel, RobotModelError, tool_kinematics

MIRO = Path(__file__).resolve().parent.parent / "config" / "robots" / "miro.xml"


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def test_pinocchio_matches_mujoco() -> None:
    robot = RobotModel(MIRO)
    m = mujoco.MjModel.from_xml_path(str(MIRO))
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    rng = np.random.default_rng(0)
    M_mj = np.zeros((7, 7))
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    for _ in range(50):
        q = rng.uniform(robot.q_min, robot.q_max)
        dq = rng.uniform(-robot.dq_max, robot.dq_max)
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M_mj)  # mujoco 4: (m, d, dst); includes armature
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        # the control loop's call alone refreshes the views the law reads
        robot.refresh_terms(q)
        t = robot.terms
        pose = np.empty((4, 3))
        J = tool_kinematics(tuple(t), pose)
        assert _rel(np.triu(t.M), np.triu(M_mj)) < 1e-6 and _rel(t.g, d.qfrc_bias) < 1e-6
        assert _rel(pose[3], d.site_xpos[site]) < 1e-6
        assert _rel(J, np.vstack([jacp, jacr])) < 1e-6
        dyn = robot.dynamics(q, np.zeros(7))
        assert _rel(dyn.M, M_mj) < 1e-6
        assert _rel(dyn.g, d.qfrc_bias) < 1e-6  # qvel = 0: bias is gravity alone
        assert _rel(dyn.p, d.site_xpos[site]) < 1e-6
        assert _rel(dyn.R, d.site_xmat[site].reshape(3, 3)) < 1e-6
        assert _rel(dyn.J, np.vstack([jacp, jacr])) < 1e-6
        p, R = robot.tool_pose(q)  # (telemetry's kinematics-only pose)
        assert _rel(p, d.site_xpos[site]) < 1e-6
        assert _rel(R, d.site_xmat[site].reshape(3, 3)) < 1e-6
        # with velocity: Coriolis + gravity against MuJoCo's bias (no passive forces there)
        d.qvel[:] = dq
        mujoco.mj_forward(m, d)
        assert _rel(robot.dynamics(q, dq).h, d.qfrc_bias) < 1e-6


def test_limits_from_the_mjcf() -> None:
    robot = RobotModel(MIRO)
    assert np.allclose(robot.dq_max, [2.0, 2.0, 2.2, 2.2, 2.6, 2.6, 3.0])
    assert np.allclose(robot.tau_max, [80, 80, 60, 60, 30, 30, 20])
    assert np.all(robot.q_min < 0) and np.all(robot.q_max > 0)


def _panda_urdf() -> Path:
    files = metadata.files("example-robot-data") or []
    hit = [f for f in files if str(f).endswith("panda_description/urdf/panda.urdf")]
    assert hit, "example-robot-data has no panda.urdf"
    return Path(str(hit[0].locate()))


def test_a_second_robot_panda() -> None:
    robot = RobotModel(
        _panda_urdf(), "panda_hand_tcp", {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    )
    assert robot.joint_names[0] == "panda_joint1" and len(robot.joint_names) == 7
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.q_min, robot.q_max)
    dyn = robot.dynamics(q, np.zeros(7))
    assert np.all(np.linalg.eigvalsh(dyn.M) > 0)
    # Jacobian against finite differences of the forward kinematics
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        a, b = robot.dynamics(q + dq, np.zeros(7)), robot.dynamics(q - dq, np.zeros(7))
        v = (a.p - b.p) / (2 * h)
        w = Rotation.from_matrix(a.R @ b.R.T).as_rotvec() / (2 * h)
        assert np.allclose(dyn.J[:, i], np.concatenate([v, w]), atol=1e-6)


def _rail_urdf(path: Path) -> Path:
    """A rail 2 m long (prismatic joint 1) under six revolute joints 0.1 m apart."""
    inertial = (
        '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" '
        'ixz="0" iyz="0"/></inertial>'
    )
    links = "".join(f'<link name="l{i}">{inertial}</link>' for i in range(9))
    joints = []
    for i in range(1, 8):
        kind, axis = ("prismatic", "1 0 0") if i == 1 else ("revolute", ("0 1 0", "0 0 1")[i % 2])
        lower, upper = ("0", "2") if i == 1 else ("-2.9", "2.9")
        joints.append(
            f'<joint name="j{i}" type="{kind}"><parent link="l{i - 1}"/><child link="l{i}"/>'
            f'<origin xyz="0 0 0.1"/><axis xyz="{axis}"/><limit lower="{lower}" '
            f'upper="{upper}" effort="100" velocity="1"/></joint>'
        )
    joints.append(
        '<joint name="tj" type="fixed"><parent link="l7"/><child link="l8"/>'
        '<origin xyz="0 0 0.1"/></joint>'
    )
    path.write_text(f'<robot name="rail">{links}{"".join(joints)}</robot>')
    return path


@pytest.mark.parametrize("arm", ["miro", "panda", "rail"])
def test_the_reach_bounds_every_pose_and_is_reached(arm: str, tmp_path: Path) -> None:
    """``reach`` (build's check of a surface no pose comes near) holds the tool's origin
    at uniformly drawn poses in the joint ranges and is near the furthest drawn (a bound
    far too large lets a surface out of reach through; one too small refuses a reachable
    one): within 2% on MIRO, whose joints lie on one line when stretched; within 15% on
    the Panda, whose offsets at joints 4-7 never line up (a sum of link lengths is
    loose there: it cannot refuse a reachable surface, and lets through one at most
    0.15 m beyond); a rail's travel counted (red team helper-68: it was not, and a
    surface 2 m along the rail was refused), the bound within 15% there too."""
    tight = 0.98
    if arm == "miro":
        robot = RobotModel(MIRO)
    elif arm == "rail":
        tight = 0.85
        robot = RobotModel(_rail_urdf(tmp_path / "rail.urdf"), "l8")
    else:
        tight = 0.85
        fingers = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
        robot = RobotModel(_panda_urdf(), "panda_hand_tcp", fingers)
    centre, radius = robot.reach()
    q = np.random.default_rng(3).uniform(robot.q_min, robot.q_max, (3000, 7))
    furthest = max(float(np.linalg.norm(robot.tool_pose(x)[0] - centre)) for x in q)
    assert furthest <= radius and furthest > tight * radius, (furthest, radius)


def test_bad_robot_descriptions(tmp_path: Path) -> None:
    with pytest.raises(RobotModelError, match="not found"):
        RobotModel(tmp_path / "none.xml")
    bad = tmp_path / "robot.sdf"
    bad.write_text("<sdf/>")
    with pytest.raises(RobotModelError, match="unsupported robot format"):
        RobotModel(bad)
    with pytest.raises(RobotModelError, match="no frame 'nope'.*tool_tip"):
        RobotModel(MIRO, "nope")
    with pytest.raises(RobotModelError, match="9 DoF"):
        RobotModel(_panda_urdf(), "panda_hand_tcp")
    fingers = {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    with pytest.raises(RobotModelError, match="'panda_link3' is not moved by all 7 joints"):
        RobotModel(_panda_urdf(), "panda_link3", fingers)
    text = MIRO.read_text().replace('data="2.0 2.0 2.2 2.2 2.6 2.6 3.0"', 'data="2.0 -1"')
    broken = tmp_path / "miro.xml"
    broken.write_text(text)
    with pytest.raises(RobotModelError, match="velocity limits must be 7 positive"):
        RobotModel(broken)
