"""Telemetry to a Rerun recording (a ``.rrd`` file) or a live Rerun viewer, from the
telemetry writer process (``bridge.telemetry``), never from the loop.

What is logged, on the timeline ``time`` (the service's arm time):

- ``task/<name>``: each task coordinate and its set-point (``rho``, ``rho_d``; s1, s2 and
  d in m, the orientation coordinates in rad), two series per plot;
- ``joints/q`` (rad) and ``joints/tau`` (Nm, the commanded torques), one series a joint;
- ``wrench/force`` (N) and ``wrench/torque`` (Nm) at the flange, for the records where
  the arm reported a valid F/T reading;
- ``world/probe``: the tool tip's pose in the base frame at each record's q (forward
  kinematics of the service's robot model) and ``world/tip``, its position, a point a
  record (the viewer's visible time range draws the probe's path);
- ``world/surface``: the patient surface in the base frame, once.

Records leave in batches of ``BATCH_S`` of arm time, one columnar send per entity: a send
costs about 0.2 ms whatever its length, so the writer's 2 ms reads, sent as they came,
took a whole core at 3 kHz; batched, 8% (``meshimp bench telemetry``, docs/benchmarks.md).
"""

from __future__ import annotations

import logging
import re
import time
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from bridge import telemetry as T

if TYPE_CHECKING:
    from control.robot import RobotModel
    from control.task import SurfaceTask

# a viewer's address, as Rerun takes it: scheme, host, port and the path /proxy
LIVE_ADDRESS = re.compile(r"rerun(\+https?)?://(\[[0-9a-fA-F:]+\]|[^/:\[\]]+):[0-9]+/proxy")
BATCH_S = 0.05  # arm time a send covers (the live view lags by as much)
# A viewer that does not answer: Rerun's client buffers what it cannot deliver without
# bound (2.5 MiB a second of these records, measured) and retries in the background. So
# the sink checks each send (a delivered batch flushes in about 1 ms), drops and counts
# what comes while the viewer is away, and asks again every RETRY_S.
FLUSH_S = 0.05
RETRY_S = 2.0
log = logging.getLogger("meshimp.bridge")


class Scene(NamedTuple):
    """What a viewer draws besides the records (picklable: it goes to the writer)."""

    robot: str  # robot description (MJCF or URDF), as the service loaded it
    tool_frame: str
    vertices: NDArray[np.float64]  # (n, 3) surface vertices in the base frame, m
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


class RerunSink:
    """One recording, saved to ``dest`` (a file) or streamed to it (a viewer's URL)."""

    def __init__(self, dest: str, scene: Scene) -> None:
        import rerun as rr  # (0.5-0.9 s to import here; only the writer process needs it)

        from control.robot import RobotModel

        self._rr = rr
        self._robot = RobotModel(scene.robot, scene.tool_frame)
        self._scene = scene
        rec = rr.RecordingStream("meshimp")
        self.dest, self.live = dest, is_live(dest)
        if self.live:
            rec.connect_grpc(dest)
        else:
            rec.save(dest)
        self._rec = rec
        self._pending: list[NDArray[np.float64]] = []
        self.dropped = 0  # records not sent while a live viewer did not answer
        self._away_until: float | None = None  # (monotonic) no sends before then
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "world/surface",
            rr.Mesh3D(vertex_positions=scene.vertices, triangle_indices=scene.faces),
            static=True,
        )
        rec.log("world/probe", rr.TransformAxes3D(0.05), static=True)
        for name in scene.task_names:
            rec.log(f"task/{name}", rr.SeriesLines(names=[name, f"{name} set-point"]), static=True)
        for what in ("q", "tau"):
            rec.log(f"joints/{what}", rr.SeriesLines(names=list(scene.joint_names)), static=True)
        rec.log("wrench/force", rr.SeriesLines(names=["fx", "fy", "fz"]), static=True)
        rec.log("wrench/torque", rr.SeriesLines(names=["mx", "my", "mz"]), static=True)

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
            send(f"task/{name}", indexes=now, columns=rr.Scalars.columns(scalars=pair))
        send("joints/q", indexes=now, columns=rr.Scalars.columns(scalars=rows[:, T.Q]))
        send("joints/tau", indexes=now, columns=rr.Scalars.columns(scalars=rows[:, T.TAU]))
        valid = rows[:, T.WRENCH_VALID] > 0
        if valid.any():
            w = rows[valid][:, T.WRENCH]
            at = [rr.TimeColumn("time", duration=rows[valid, 0])]
            send("wrench/force", indexes=at, columns=rr.Scalars.columns(scalars=w[:, :3]))
            send("wrench/torque", indexes=at, columns=rr.Scalars.columns(scalars=w[:, 3:]))
        p, R = self._poses(rows[:, T.Q])
        send("world/probe", indexes=now, columns=rr.Transform3D.columns(translation=p, mat3x3=R))
        send("world/tip", indexes=now, columns=rr.Points3D.columns(positions=p))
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
        self._rec.disconnect()  # (waits up to 5 s for a viewer that is away)
