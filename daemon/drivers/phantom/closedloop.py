"""The phantom's closed-loop scene: servo-sim's probe, moved by the daemon's own servo command.

``[source.phantom] scene = "servo"``: the frames are ``daemon.servosim``'s rigid speckle scene
with one dark elliptic target, seen from a simulated probe that starts offset from the home
pose by (``start_dx_mm``, ``start_dy_mm``, ``start_dtheta_deg``) and moves by the velocity the
daemon commands. The velocity comes through the daemon's own path: the loop hands every
vector it publishes to the fan-out to ``actuate`` as well (the same vector the Modbus server
gets), and the simulated robot reads its ``servo`` command once a frame as valid at that
moment (``ServoCommand.live``): a command past its expiry, not valid, disabled, or absent is a
zero velocity, and the probe stops. The robot executes what it read ``robot_lag_frames``
frames later, with Gaussian velocity noise (servosim's motion model: ``step_pose``).

The robot turns the probe about the default tool point of ``[servo]`` (19.2 mm, 0 mm; x not
flipped): a ``[servo]`` section that says otherwise is a mis-calibrated robot, as it would be
on a real one. s* is the integrator's (SetDesired); the home pose shows the target at
``servosim.desired_features``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque

import numpy as np

from daemon.config import ServoConfig
from daemon.drivers.phantom.sequences import latest_due, wait_due
from daemon.errors import SourceError
from daemon.features import FeatureVector
from daemon.frames import Frame
from daemon.servo import ServoCommand
from daemon.servosim import Pose, desired_features, image_features, pose_for, render, step_pose

log = logging.getLogger(__name__)

#: the simulated robot's geometry: the default probe frame of ``[servo]``
ROBOT = ServoConfig()


class ClosedLoopSource:
    """FrameSource: the servo scene from a probe moved by the published servo command."""

    def __init__(self, start: tuple[float, float, float], lag_frames: int = 2,
                 noise_mm_s: float = 0.1, noise_deg_s: float = 0.1, seed: int = 1,
                 realtime: bool = True, fps: float = 25.0) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise SourceError(f"phantom: fps must be a positive number, got {fps!r}")
        self.start = start
        self.lag_frames = int(lag_frames)
        self.noise = (float(noise_mm_s), float(noise_deg_s))
        self.seed = int(seed)
        self.realtime = bool(realtime)
        self.fps = float(fps)
        self.name = "phantom:servo"
        self._lock = threading.Lock()
        self._command: ServoCommand | None = None  # the newest published one
        self._opened = False
        self.pose = self.home_offset()
        self._pending: deque[tuple[float, float, float]] = deque()
        self._rng = np.random.default_rng([self.seed, 29])
        self._t0_s = 0.0
        self._next = 0

    def home_offset(self) -> Pose:
        """The start pose: the target shows at s_home + (dx, dy, dtheta)."""
        home = desired_features(ROBOT)
        dx, dy, dth = self.start
        return pose_for(home["cx_mm"] + dx, home["cy_mm"] + dy, home["theta_mm_deg"] + dth,
                        ROBOT)

    # ------------------------------------------------------------------ the robot's input
    def actuate(self, fv: FeatureVector) -> None:
        """A vector the loop published: its servo command is the robot's newest set point."""
        with self._lock:
            self._command = fv.servo

    def velocity_now(self, now_s: float) -> tuple[float, float, float]:
        """What the robot's controller reads at ``now_s``: the newest command, live then."""
        with self._lock:
            cmd = self._command
        return (0.0, 0.0, 0.0) if cmd is None else cmd.live(now_s).velocity

    def _move(self, steps: int, now_s: float) -> None:
        """``steps`` frame periods of motion: each takes the command read now into the lag
        queue and executes the one read ``lag_frames`` reads ago."""
        period_s = 1.0 / self.fps
        for _ in range(steps):
            self._pending.append(self.velocity_now(now_s))
            v = self._pending.popleft() if len(self._pending) > self.lag_frames else (0, 0, 0)
            if any(v):
                v = (v[0] + self._rng.normal(0, self.noise[0]),
                     v[1] + self._rng.normal(0, self.noise[0]),
                     v[2] + self._rng.normal(0, self.noise[1]))
            self.pose = step_pose(self.pose, v, period_s, ROBOT.flip_x)

    # ------------------------------------------------------------------ FrameSource
    def open(self) -> None:
        self._opened = True
        self._t0_s = time.monotonic()
        self._next = 0
        log.info("phantom closed-loop servo scene open (start %g mm, %g mm, %g deg; robot lag "
                 "%d frames; seed %d)", *self.start, self.lag_frames, self.seed)

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame (paced like PhantomSource: a late reader gets the newest due one,
        and the probe has moved over every skipped period)."""
        if not self._opened:
            raise SourceError("phantom closed-loop scene is not open")
        seq = self._next
        if self.realtime:
            seq = latest_due(self._t0_s, self.fps, seq)
            if not wait_due(self._t0_s, self.fps, seq, timeout_s):
                return None
        if self._next > 0:  # the periods since the last frame (more than one if late)
            self._move(seq - self._next + 1, time.monotonic())
        image = render(self.pose, ROBOT, self.seed, seq)
        self._next = seq + 1
        truth = image_features(self.pose, ROBOT)
        return Frame(image=image, seq=seq, t_capture_s=time.monotonic(),
                     meta={"sequence": "servo", "index": seq, "seed": self.seed,
                           "pose": (self.pose.x_mm, self.pose.y_mm, self.pose.phi_deg),
                           "truth_cx_mm": truth[0], "truth_cy_mm": truth[1],
                           "truth_theta_deg": truth[2]})

    def close(self) -> None:
        self._opened = False
