"""Telemetry to a Rerun recording (a ``.rrd`` file) or a live Rerun viewer, from the
telemetry writer process (``bridge.telemetry_writer``), never from the loop.

What is logged, on the timeline ``time`` (the service's arm time):

- ``task/<name>``: each task coordinate and its set-point (``rho``, ``rho_d``; s1, s2 and
  d in m, the orientation coordinates in rad), two series per plot;
- ``joints/q`` (rad) and ``joints/tau`` (Nm, the commanded torques), one series a joint;
- ``wrench/force`` (N) and ``wrench/torque`` (Nm) at the flange, for the records where
  the arm reported a valid F/T reading;
- ``tracking/force`` (N) and ``tracking/torque`` (Nm): the wrench the tracking
  feed-forward puts on the tool (base frame), for a law that has one;
- ``world/probe``: the tool tip's pose in the base frame at each record's q (forward
  kinematics of the service's robot model) and ``world/tip``, its position, a point a
  record (the viewer's visible time range draws the probe's path);
- ``world/surface``: the patient surface in the base frame, once;
- ``world/arm``: the arm's own model (Rerun's MJCF or URDF loader), each joint's
  transform at every ``ARM_EVERY``-th record's q.

The viewer opens on a layout of its own (``_layout``): the 3D scene beside the plots of d,
s, the orientation, the F/T force and, in tabs, the joints. Checked by eye on a rendered
frame of the viewer (``rerun F.rrd --screenshot-to``, under Xvfb with Mesa's software
Vulkan): the arm, the probe's axes at its tip, the shaded surface under it, and the tip's
path up to the time cursor.

Records leave in batches of ``BATCH_S`` of arm time, one columnar send per entity: a send
costs about the same whatever its length, so the writer's 2 ms reads, sent as they came,
took most of a core at 3 kHz; batches, and the arm at a tenth of the records, make it a
small share (``meshimp bench telemetry``: docs/benchmarks.md, "Telemetry"; how it got
there: docs/benchmarks-log.md, 2026-12-15).
"""

from __future__ import annotations

import logging
import re
import time
from typing import IO, TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from meshimp.bridge import telemetry as T
from meshimp.geometry.io import create

if TYPE_CHECKING:
    from meshimp.control.robot import RobotModel
    from meshimp.control.task import SurfaceTask

# a viewer's address, as Rerun takes it: scheme, host, port and the path /proxy
LIVE_ADDRESS = re.compile(r"rerun(\+https?)?://(\[[0-9a-fA-F:]+\]|[^/:\[\]]+):[0-9]+/proxy")
BATCH_S = 0.1  # arm time a send covers (the live view lags by as much)
ARM_EVERY = 10  # the arm drawn at every 10th record: 300 Hz at 3 kHz, for a 60 Hz display
# A viewer that does not answer: Rerun's client buffers what it cannot deliver without
# bound (megabytes a second of these records: docs/benchmarks-log.md, 2026-12-15) and
# retries in the background. So the sink checks each send (FLUSH_S is far longer than a
# delivered batch takes to flush), drops and counts what comes while the viewer is away,
# and asks again every RETRY_S.
FLUSH_S = 0.05
RETRY_S = 2.0
SKIN = (0.85, 0.7, 0.6)  # the surface's colour (linear RGB)
log = logging.getLogger("meshimp.bridge")


class Scene(NamedTuple):
    """What a viewer draws besides the records (picklable: it goes to the writer)."""

    robot: str  # robot description (MJCF or URDF), as the service loaded it
    tool_frame: str
    vertices: NDArray[np.float64]  # (n, 3) surface vertices in the base frame, m
    normals: NDArray[np.float64]  # (n, 3) their unit normals, base frame
    faces: NDArray[np.int64]  # (m, 3)
    task_names: tuple[str, ...]
    joint_names: tuple[str, ...]


def scene_of(robot: RobotModel, task: SurfaceTask) -> Scene:
    """The scene of a controller's robot and task: the surface placed in the base frame."""
    surface = task.surface
    return Scene(
        str(robot.path),
        robot.tool_frame,
        surface.V @ task.R_bs.T + task.p_bs,
        surface.normals @ task.R_bs.T,
        surface.F,
        task.names,
        robot.joint_names,
    )


def is_live(dest: str) -> bool:
    """True for a live viewer's address (``rerun+http://HOST:PORT/proxy``)."""
    return LIVE_ADDRESS.fullmatch(dest) is not None


def is_rerun(dest: str) -> bool:
    """True for a destination this module writes: a viewer's address or a ``.rrd`` file."""
    return is_live(dest) or dest.endswith(".rrd")


def _layout(task_names: tuple[str, ...]) -> Any:
    """The viewer's opening layout: the arm, probe and surface in 3D beside the plots."""
    import rerun.blueprint as rrb

    orientation = [f"task/{n}" for n in task_names if n not in ("s1", "s2", "d")]
    path = rrb.VisibleTimeRange(  # the tip's path up to the time cursor
        "time", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    plot = rrb.TimeSeriesView
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="world",
                name="arm, probe and surface",
                overrides={"world/tip": rrb.VisibleTimeRanges(path)},
            ),
            rrb.Vertical(
                plot(name="distance d (m)", contents="task/d"),
                plot(name="surface coordinates s (m)", contents=["task/s1", "task/s2"]),
                plot(name="orientation (rad)", contents=orientation),
                plot(name="F/T force (N)", contents="wrench/force"),
                rrb.Tabs(
                    plot(name="joint torques (Nm)", contents="joints/tau"),
                    plot(name="joint positions (rad)", contents="joints/q"),
                    plot(name="F/T torque (Nm)", contents="wrench/torque"),
                ),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _arm(rr: Any, rec: Any, scene: Scene) -> list[Any]:
    """The arm's model (Rerun's MJCF or URDF loader: its links in frames named after its
    bodies), its base in the frame "world"; the joints that pose it, in ``joint_names``
    order."""
    if scene.robot.lower().endswith(".urdf"):
        tree = rr.urdf.UrdfTree.from_file_path(scene.robot, entity_path_prefix="world/arm")
        root = tree.root_link().name
    else:
        tree = rr.mjcf.MjcfTree.from_file_path(scene.robot, entity_path_prefix="world/arm")
        root = tree.root_body().name
    tree.log_to_recording(rec)
    if root != "world":
        rec.log("world/arm", rr.Transform3D(parent_frame="world", child_frame=root), static=True)
    joints = [tree.get_joint_by_name(name) for name in scene.joint_names]
    missing = [name for name, j in zip(scene.joint_names, joints, strict=True) if j is None]
    if missing:
        raise ValueError(f"{scene.robot}: Rerun's loader finds no joints {missing}")
    return joints


class RerunSink:
    """One recording, saved to ``dest`` (a file) or streamed to it (a viewer's URL)."""

    def __init__(self, dest: str, scene: Scene) -> None:
        import rerun as rr  # (a slow import; only the writer process needs it)

        from meshimp.control.robot import RobotModel

        self._rr = rr
        self._robot = RobotModel(scene.robot, scene.tool_frame)
        self._scene = scene
        rec = rr.RecordingStream("meshimp")
        self.dest, self.live = dest, is_live(dest)
        layout = _layout(scene.task_names)
        self._file: IO[bytes] | None = None
        if self.live:
            rec.connect_grpc(dest, default_blueprint=layout)
        else:  # Rerun opens a file by name only: given the one ``create`` opened (by the
            # name of its descriptor), it follows no symlink planted at ``dest``
            self._file = create(dest, "wb")
            rec.save(f"/proc/self/fd/{self._file.fileno()}", default_blueprint=layout)
        self._rec = rec
        self._pending: list[NDArray[np.float64]] = []
        self.dropped = 0  # records not sent while a live viewer did not answer
        self._away_until: float | None = None  # (monotonic) no sends before then
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # Everything drawn in 3D is placed by named frames, as Rerun's robot loader places
        # the arm: "world" is the robot's base frame, "tool" the tool frame.
        rec.log(
            "world/surface",
            rr.Mesh3D(
                vertex_positions=scene.vertices,
                vertex_normals=scene.normals,
                triangle_indices=scene.faces,
                albedo_factor=SKIN,
            ),
            rr.CoordinateFrame("world"),
            static=True,
        )
        rec.log("world/probe", rr.TransformAxes3D(0.05), rr.CoordinateFrame("tool"), static=True)
        rec.log("world/tip", rr.CoordinateFrame("world"), static=True)
        self._joints = _arm(rr, rec, scene)
        for name in scene.task_names:
            rec.log(f"task/{name}", rr.SeriesLines(names=[name, f"{name} set-point"]), static=True)
        for what in ("q", "tau"):
            rec.log(f"joints/{what}", rr.SeriesLines(names=list(scene.joint_names)), static=True)
        for what in ("wrench", "tracking"):
            rec.log(f"{what}/force", rr.SeriesLines(names=["fx", "fy", "fz"]), static=True)
            rec.log(f"{what}/torque", rr.SeriesLines(names=["mx", "my", "mz"]), static=True)

    def write(self, rows: NDArray[np.float64]) -> None:
        """Buffer ``rows``; send once they span ``BATCH_S``."""
        if len(rows):
            self._pending.append(rows)
        if self._pending and self._pending[-1][-1, 0] - self._pending[0][0, 0] >= BATCH_S:
            self._send()

    def _send(self) -> None:
        rows = np.concatenate(self._pending)
        self._pending.clear()
        if self._away_until is not None:
            if time.monotonic() < self._away_until or not self._delivered():
                self.dropped += len(rows)
                return
            log.warning(
                "telemetry: the Rerun viewer at %s answers again (%d records dropped so far)",
                self.dest,
                self.dropped,
            )
            self._away_until = None
        rr, send = self._rr, self._rec.send_columns
        now = [rr.TimeColumn("time", duration=rows[:, 0])]
        for i, name in enumerate(self._scene.task_names):
            pair = rows[:, [T.RHO + i, T.RHO_D + i]]
            send(f"task/{name}", now, rr.Scalars.columns(scalars=pair))
        send("joints/q", now, rr.Scalars.columns(scalars=rows[:, T.Q]))
        send("joints/tau", now, rr.Scalars.columns(scalars=rows[:, T.TAU]))
        for what, cols, flag in (
            ("wrench", T.WRENCH, T.WRENCH_VALID),
            ("tracking", T.TRACKING, T.TRACKING_VALID),
        ):
            valid = rows[:, flag] > 0
            if valid.any():
                w = rows[valid][:, cols]
                at = [rr.TimeColumn("time", duration=rows[valid, 0])]
                send(f"{what}/force", at, rr.Scalars.columns(scalars=w[:, :3]))
                send(f"{what}/torque", at, rr.Scalars.columns(scalars=w[:, 3:]))
        q = rows[:, T.Q]
        decimated = [rr.TimeColumn("time", duration=rows[::ARM_EVERY, 0])]
        for j, joint in enumerate(self._joints):  # (the recorded q, beyond the limits too)
            angles = joint.compute_transform_columns(q[::ARM_EVERY, j], clamp=False)
            send(f"world/arm/joints/{joint.name}", decimated, angles)
        p, R = self._poses(q)
        n = len(rows)
        frames = {"parent_frame": ["world"] * n, "child_frame": ["tool"] * n}
        send("world/probe", now, rr.Transform3D.columns(translation=p, mat3x3=R, **frames))
        send("world/tip", now, rr.Points3D.columns(positions=p))
        if self.live and not self._delivered():
            log.warning(
                "telemetry: the Rerun viewer at %s does not answer; records are dropped "
                "(and counted) until it does",
                self.dest,
            )

    def _delivered(self) -> bool:
        """Whether everything sent has reached the viewer; if not, ask again later."""
        try:
            self._rec.flush(timeout_sec=FLUSH_S)
        except RuntimeError:  # "Flush timed out - not all log messages were sent"
            self._away_until = time.monotonic() + RETRY_S
            return False
        return True

    def _poses(self, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p, R = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        for i, qi in enumerate(q):
            p[i], R[i] = self._robot.tool_pose(np.ascontiguousarray(qi))
        return p, R

    def close(self) -> None:
        if self._pending:
            self._send()
        if self.live and not self._delivered():
            log.warning("telemetry: the Rerun viewer at %s missed the last records", self.dest)
        else:
            self._rec.flush()
        if self.dropped:
            log.warning(
                "telemetry: %d records not sent to the Rerun viewer at %s (it did not answer)",
                self.dropped,
                self.dest,
            )
        self._rec.disconnect()  # (a viewer that accepts and never answers holds it: CLOSE_S)
        if self._file is not None:
            self._file.close()
