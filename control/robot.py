"""Rigid-body model of the arm (pinocchio): tool kinematics, Jacobian, M(q), gravity.

Loads any 7-DoF MJCF or URDF. The MJCF in ``config/robots/`` is the single source for
the controller and the MuJoCo emulator; pinocchio reads its armature, so M(q) matches
MuJoCo's joint-space inertia. MJCF has no velocity limits: ours sit in the custom
numeric ``velocity_limit`` and are read here.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from meshimp.control.messages import show
from meshimp.geometry.bvh import Fields
from meshimp.geometry.errors import shown

DOF = 7
# rad/s: no arm of this class moves a joint faster (iiwa, Panda: at most 3.1; UR wrists
# 6.3); degrees per second written for radians (90 to 400) lie above
MAX_JOINT_SPEED = 10.0


class RobotModelError(ValueError):
    """The robot description cannot be used (file, format, DoF, frame, limits).

    ``field``: the argument at fault, as the config's ``robot`` section names it
    ("model": the file; "tool_frame": a frame the file lacks or that no joint moves),
    for the caller's prefix (``meshimp.build.robot_of``: "robot.model: ...").
    """

    def __init__(self, message: str, field: str = "model") -> None:
        super().__init__(message)
        self.field = field


class Dynamics(NamedTuple):
    """Everything the controller needs at (q, dq). World frame, tool tip.

    p: (3,) tip position. R: (3, 3) tool rotation. J: (6, 7) maps dq to the tip twist
    [v; w]. M: (7, 7) joint-space inertia (armature included). h: (7,) Coriolis,
    centrifugal and gravity torques. g: (7,) gravity torques.
    """

    p: NDArray[np.float64]
    R: NDArray[np.float64]
    J: NDArray[np.float64]
    M: NDArray[np.float64]
    h: NDArray[np.float64]
    g: NDArray[np.float64]


class RigidBodyTerms(NamedTuple):
    """What the control law needs of the arm: views into pinocchio's data, refreshed in
    place by ``RobotModel.refresh_terms``, and the tool. Passed to kernels as the plain tuple
    of its fields (``geometry.bvh.Fields``).

    t_j (3,), R_j (3, 3): placement of the tool's parent joint. J_j (6, 7): world-frame
    joint Jacobians (``data.J``). M (7, 7): inertia, upper triangle only. g (7,):
    gravity torques. tool (4, 3): the tool in its parent joint's frame, rows 0-2 the
    rotation, row 3 the origin (constant).
    """

    t_j: NDArray[np.float64]
    R_j: NDArray[np.float64]
    J_j: NDArray[np.float64]
    M: NDArray[np.float64]
    g: NDArray[np.float64]
    tool: NDArray[np.float64]


@numba.njit(cache=True)
def tool_kinematics(  # pragma: no cover - compiled
    robot: Fields, pose: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Tool tip pose and Jacobian from ``robot`` (the fields of ``RigidBodyTerms``): the
    last joint's placement (t_j, R_j) and pinocchio's world-frame joint Jacobians J_j
    (6, n) (``data.J``: linear rows are the velocity of the point at the world origin).

    Writes ``pose`` (4, 3): rows 0-2 R, row 3 p. Returns the tip Jacobian (6, n),
    LOCAL_WORLD_ALIGNED: v_tip = v_0 + w x p.
    """
    terms = RigidBodyTerms(*robot)
    t_j, R_j, J_j, tool = terms.t_j, terms.R_j, terms.J_j, terms.tool
    for i in range(3):  # loops: R_j is a column-major view of pinocchio's SE3
        pose[3, i] = t_j[i]
        for j in range(3):
            pose[3, i] += R_j[i, j] * tool[3, j]
            pose[i, j] = R_j[i, 0] * tool[0, j] + R_j[i, 1] * tool[1, j] + R_j[i, 2] * tool[2, j]
    p = pose[3]
    n = J_j.shape[1]
    J = np.empty((6, n))
    for c in range(n):
        wx, wy, wz = J_j[3, c], J_j[4, c], J_j[5, c]
        J[0, c] = J_j[0, c] + wy * p[2] - wz * p[1]
        J[1, c] = J_j[1, c] + wz * p[0] - wx * p[2]
        J[2, c] = J_j[2, c] + wx * p[1] - wy * p[0]
        J[3, c], J[4, c], J[5, c] = wx, wy, wz
    return J


class RateTerms(NamedTuple):
    """What the tracking feed-forward needs of the arm's motion at (q, dq) (``control.law
    .tracking_force``), refreshed by ``RobotModel.refresh_rates``; views into pinocchio
    data of their own (the law's ``terms`` stay at q). Passed to kernels as the plain
    tuple of its fields, the two placements as ``RigidBodyTerms``' fields.

    C (7, 7): the Coriolis matrix C(q, dq) (Mdot - 2 C skew-symmetric). ahead, behind:
    the joint placements and Jacobians at q + h dq and q - h dq (their M and g are not
    refreshed), whose difference over 2 h is the Jacobian's rate along the motion.
    """

    C: NDArray[np.float64]
    ahead: Fields
    behind: Fields


class RobotModel:
    """A 7-DoF arm with a tool frame.

    Args:
        path: MJCF (.xml) or URDF (.urdf) file.
        tool_frame: frame (MJCF site or body, URDF link) whose origin is the tool tip
            and whose z axis is the probe axis, flange to tip.
        locked_joints: joints to freeze (name -> position), e.g. a gripper's fingers,
            so that exactly 7 remain.

    Raises:
        RobotModelError: unreadable file, wrong DoF count, unknown frame; a value given
            is quoted cut short (``control.messages.show``), a path as ``shown``.
    """

    def __init__(
        self,
        path: str | Path,
        tool_frame: str = "tool_tip",
        locked_joints: Mapping[str, float] | None = None,
    ) -> None:
        p = Path(path)
        where = shown(p)
        if not p.is_file():
            raise RobotModelError(f"{where}: robot description not found")
        root = _root_element(p)
        try:
            build = pin.buildModelFromMJCF if root.tag == "mujoco" else pin.buildModelFromUrdf
            full = build(str(p))
        except Exception as exc:  # pinocchio raises ValueError/RuntimeError on bad files
            # its message on one line, without the C++ source's place before it
            why = " ".join(str(exc).split("message:")[-1].split())
            raise RobotModelError(f"{where}: cannot parse: {why}") from exc
        model = full
        if locked_joints:
            unknown = sorted(set(locked_joints) - set(full.names))
            if unknown:
                raise RobotModelError(
                    f"{where}: no joints named {show(unknown)}; joints: {list(full.names)[1:]}"
                )
            q_ref = pin.neutral(full)
            ids = []
            for name, value in locked_joints.items():
                jid = full.getJointId(name)
                q_ref[full.joints[jid].idx_q] = value
                ids.append(jid)
            model = pin.buildReducedModel(full, ids, q_ref)
        if model.nq != DOF or model.nv != DOF or model.njoints != DOF + 1:
            raise RobotModelError(
                f"{where}: {model.nv} DoF ({list(model.names)[1:]}); meshimp needs {DOF} "
                "revolute joints (a model of the arm alone, a gripper's joints fixed or "
                "locked)"
            )
        if not model.existFrame(tool_frame):
            frames = [f.name for f in model.frames]
            raise RobotModelError(
                f"{where}: no frame {show(tool_frame)}; frames: {frames}", "tool_frame"
            )
        self.path, self.tool_frame = p, tool_frame
        self.model = model
        self.data = model.createData()
        self.tool_id = model.getFrameId(tool_frame)
        frame = model.frames[self.tool_id]
        if list(model.supports[frame.parentJoint]) != list(range(DOF + 1)):
            raise RobotModelError(
                f"{where}: tool frame {show(tool_frame)} is not moved by all {DOF} joints "
                f"(its parent joint is {model.names[frame.parentJoint]!r})",
                "tool_frame",
            )
        # the tool in its parent joint's frame (rows 0-2 rotation, row 3 origin)
        self.tool = np.vstack([frame.placement.rotation, frame.placement.translation])
        self.refresh_terms(pin.neutral(model))
        # views stay valid: pinocchio refreshes these buffers in place
        oMj = self.data.oMi[frame.parentJoint]
        d = self.data
        self.terms = RigidBodyTerms(oMj.translation, oMj.rotation, d.J, d.M, d.g, self.tool)
        self._terms = tuple(self.terms)  # the kernels' argument (geometry.bvh.Fields)
        self._pose = np.empty((4, 3))
        self._rate_data = [model.createData() for _ in range(3)]  # C, ahead, behind
        c, ahead, behind = self._rate_data
        joint = frame.parentJoint
        self.rates = RateTerms(c.C, self._placement(ahead, joint), self._placement(behind, joint))
        self.joint_names = tuple(model.names)[1:]
        self.q_min = np.array(model.lowerPositionLimit)
        self.q_max = np.array(model.upperPositionLimit)
        self.tau_max = _effort_limits(p, model)
        self.dq_max = _velocity_limits(p, root, model)
        self._J = np.zeros((6, DOF))

    def reach(self) -> tuple[NDArray[np.float64], float]:
        """(centre, radius) of a ball the tool frame never leaves, in the world frame:
        the first joint's origin, and the sum of the distances from each joint's origin
        to the next one's and to the tool (rigid links: the same at every q of revolute
        joints, so by the triangle inequality no pose reaches further), plus the
        furthest travel of a prismatic joint (a rail); a joint of another kind, or a
        rail without limits, bounds nothing (inf). An upper bound, not the arm's
        workspace: for refusing a target no pose of the arm comes near."""
        model = self.model
        links = sum(
            float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(2, DOF + 1)
        )
        travel = 0.0
        for j in range(1, DOF + 1):
            kind, q = model.joints[j].shortname(), model.joints[j].idx_q
            if kind.startswith("JointModelP"):  # (PX, PY, PZ, PrismaticUnaligned)
                travel += max(
                    abs(float(model.lowerPositionLimit[q])), abs(float(model.upperPositionLimit[q]))
                )
            elif not kind.startswith("JointModelR"):  # (RX..RZ, RevoluteUnaligned, RUB*)
                travel = float("inf")
        tool = float(np.linalg.norm(self.tool[3]))
        return np.array(model.jointPlacements[1].translation), links + travel + tool

    def refresh_terms(self, q: NDArray[np.float64]) -> None:
        """Refresh ``terms`` at q (the control loop's call). crba in the world convention
        also leaves the joint placements and Jacobians, so with the gravity torques it
        gives all the law needs, for less than computeAllTerms, which computes h too
        (docs/derivations.md, "Implementation notes")."""
        pin.crba(self.model, self.data, q, pin.Convention.WORLD)
        pin.computeGeneralizedGravity(self.model, self.data, q)

    def refresh_rates(self, q: NDArray[np.float64], dq: NDArray[np.float64], h: float) -> None:
        """Refresh ``rates`` at (q, dq) for the difference step h (s): the Coriolis matrix
        and the joint placements and Jacobians at q +- h dq (the control loop's call when
        the tracking feed-forward is on and the set-point moves)."""
        data_c, ahead, behind = self._rate_data
        pin.computeCoriolisMatrix(self.model, data_c, q, dq)
        pin.computeJointJacobians(self.model, ahead, q + h * dq)
        pin.computeJointJacobians(self.model, behind, q - h * dq)

    def _placement(self, data: pin.Data, joint: int) -> Fields:
        """``RigidBodyTerms``' fields as views into ``data`` (its M and g unused)."""
        oMj = data.oMi[joint]
        terms = RigidBodyTerms(oMj.translation, oMj.rotation, data.J, data.M, data.g, self.tool)
        return tuple(terms)

    def dynamics_views(self, q: NDArray[np.float64], dq: NDArray[np.float64]) -> Dynamics:
        """``dynamics`` without copies: p and R are views valid until the next call, and
        ``M`` holds only its upper triangle."""
        self.refresh_terms(q)
        h = pin.nonLinearEffects(self.model, self.data, q, dq)
        J = tool_kinematics(self._terms, self._pose)
        return Dynamics(self._pose[3], self._pose[0:3], J, self.terms.M, h, self.terms.g)

    def tool_pose(self, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The tool's position and orientation (fresh arrays) at q, kinematics only, a
        fraction of ``dynamics_views`` (telemetry poses every record; bridge.viewer). It
        moves the joint placements in ``terms`` to q."""
        pin.forwardKinematics(self.model, self.data, q)
        pose = pin.updateFramePlacement(self.model, self.data, self.tool_id)
        return pose.translation.copy(), pose.rotation.copy()

    def dynamics(self, q: NDArray[np.float64], dq: NDArray[np.float64]) -> Dynamics:
        """Kinematics and dynamics at (q, dq); fresh arrays, M symmetric."""
        k = self.dynamics_views(q, dq)
        M = np.triu(k.M) + np.triu(k.M, 1).T
        p, R, J, h, g = (np.array(a) for a in (k.p, k.R, k.J, k.h, k.g))
        return Dynamics(p, R, J, M, h, g)


# a robot file's suffix -> the format and its XML root element
FORMATS = {".xml": ("MJCF", "mujoco"), ".urdf": ("URDF", "robot")}


def _root_element(path: Path) -> ET.Element:
    """The file's XML root, which must be its suffix's format's (``FORMATS``): read
    before pinocchio, whose URDF parser prints its complaints about any other file to
    the terminal, apart from its exception."""
    where = shown(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise RobotModelError(
            f"{where}: unsupported robot format {show(path.suffix)}; use .xml (MJCF) or .urdf"
        )
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, UnicodeDecodeError) as exc:
        raise RobotModelError(f"{where}: cannot parse: not XML ({exc})") from None
    if root.tag != FORMATS[suffix][1]:
        tag = show(root.tag)[1:-1]
        other = next((s for s, (_, element) in FORMATS.items() if element == root.tag), None)
        if other is not None:
            raise RobotModelError(
                f"{where}: {FORMATS[other][0]} (root element <{tag}>) with the {suffix} of "
                f"{FORMATS[suffix][0]}; name it {other}"
            )
        raise RobotModelError(
            f"{where}: root element <{tag}>: neither MJCF (<mujoco>, .xml) nor URDF "
            "(<robot>, .urdf)"
        )
    return root


def _velocity_limits(path: Path, root: ET.Element, model: pin.Model) -> NDArray[np.float64]:
    """URDF limits from pinocchio; MJCF ones from the custom numeric ``velocity_limit``
    (``root``: the file's XML root)."""
    where = shown(path)
    v = np.array(model.velocityLimit, dtype=np.float64)
    if root.tag == "mujoco":
        node = root.find("./custom/numeric[@name='velocity_limit']")
        if node is None:
            raise RobotModelError(
                f'{where}: MJCF needs <custom><numeric name="velocity_limit" data="..."/> '
                f"with {DOF} joint velocity limits (rad/s)"
            )
        text = node.get("data", "")
        try:
            v = np.array([float(x) for x in text.split()])
        except ValueError:
            raise RobotModelError(
                f"{where}: velocity_limit data {show(text)} is not {DOF} numbers (rad/s)"
            ) from None
    if v.shape != (DOF,) or not np.all((v > 0) & (v <= MAX_JOINT_SPEED)):
        raise RobotModelError(
            f"{where}: joint velocity limits must be {DOF} positive numbers of at most "
            f"{MAX_JOINT_SPEED:g} rad/s (degrees per second are more), got {show(v.tolist())}"
        )
    return v


def _effort_limits(path: Path, model: pin.Model) -> NDArray[np.float64]:
    """The joints' torque limits, which the controller clamps at (``control.limits``):
    a joint without one (pinocchio: inf from MJCF, 0 from URDF) would be unclamped or
    held at nothing."""
    tau = np.array(model.effortLimit, dtype=np.float64)
    bad = [name for name, t in zip(model.names[1:], tau, strict=True) if not 0 < t < np.inf]
    if bad:
        raise RobotModelError(
            f"{shown(path)}: joints {show(bad)} have no torque limit (MJCF actuatorfrcrange, "
            f"URDF <limit effort>), got {show(tau.tolist())} Nm; the controller clamps at them"
        )
    return tau


def inverse_kinematics(
    robot: RobotModel,
    p: NDArray[np.float64],
    R: NDArray[np.float64],
    q0: NDArray[np.float64],
    iterations: int = 200,
    tolerance: float = 1e-8,
) -> NDArray[np.float64]:
    """Joint angles placing the tool at (p, R), by damped least squares from q0.

    For set-up (initial poses, tests, the emulator's home), not for the control loop.

    Raises:
        RobotModelError: not converged (target out of reach or at a singularity).
    """
    q = np.array(q0, dtype=np.float64)
    for _ in range(iterations):
        dyn = robot.dynamics(q, np.zeros(DOF))
        err = np.concatenate([p - dyn.p, pin.log3(R @ dyn.R.T)])
        if np.linalg.norm(err) < tolerance:
            return q
        J = dyn.J
        q += J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
        q = np.clip(q, robot.q_min, robot.q_max)
    raise RobotModelError(f"inverse kinematics did not converge for p={np.round(p, 4).tolist()}")
