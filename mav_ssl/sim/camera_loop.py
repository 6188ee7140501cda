"""Camera in the loop: the downward camera rendered from the autopilot's own pose telemetry.

Whichever autopilot the bridge is connected to (the built-in simulator or an external SITL), this
frame source renders what the vehicle's camera would see in the scenario's world, at a set frame
rate, from the pose the autopilot reports (LOCAL_POSITION_NED + ATTITUDE) *interpolated at the
capture time*. It first waits (polling the link, so telemetry and the heartbeat keep flowing) until
telemetry newer than the capture time has arrived, so the pose is interpolated, not extrapolated,
as a real camera frame is timestamped at exposure and delivered a little later.

The scenario's NED frame is taken to be the autopilot's local NED frame (the built-in simulator
puts its EKF origin at the scenario origin; with an external SITL the scenario is laid out around
its home).
"""
from __future__ import annotations

import math

from ..camera import CameraModel
from ..sources import Frame
from .render import Renderer

__all__ = ["CameraInTheLoop"]


class CameraInTheLoop:
    """Frame source rendering the scenario from the vehicle's telemetry pose.

    Parameters
    ----------
    bridge : a :class:`firmware_bridge.Bridge` (or anything with ``telemetry``, ``poll`` and
        ``link.now()``): where the pose comes from.
    scenario : the world to render (a :class:`mav_ssl.sim.scenario.Scenario`).
    camera : intrinsics and mounting (default :meth:`CameraModel.default`).
    fps : frame rate in local (wall) seconds. Under a SITL speed-up the vehicle moves faster per
        frame; that is the caller's choice.
    noise : render with the scenario's sensor noise.
    max_wait_s : how long (local s) a frame waits for telemetry covering its capture time before it
        is rendered from the pose carried forward (up to the telemetry's extrapolation limit).
    stall_timeout_s : with no usable pose for this long, :meth:`read` returns None (source ended).
    rng : seed or Generator for the renderer's noise.
    """

    def __init__(self, bridge, scenario, camera: CameraModel | None = None, *, fps: float = 15.0,
                 noise: bool = True, max_wait_s: float = 0.25, stall_timeout_s: float = 5.0, rng=None):
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        self.bridge = bridge
        self.camera = camera or CameraModel.default()
        self.renderer = Renderer(scenario, self.camera, rng=rng)
        self.period_s = 1.0 / fps
        self.noise = noise
        self.max_wait_s = float(max_wait_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self.index = 0
        self.n_dropped = 0
        self._next_s: float | None = None
        self._closed = False

    def _now(self) -> float:
        return self.bridge.link.now()

    def _covered(self, t_s: float) -> bool:
        st = self.bridge.state
        return (st.attitude_t_s is not None and st.position_t_s is not None
                and st.attitude_t_s >= t_s and st.position_t_s >= t_s)

    def read(self) -> Frame | None:
        """Wait for the next capture time, then return the frame rendered at that time's pose."""
        if self._closed:
            return None
        b = self.bridge
        if self._next_s is None:
            self._next_s = self._now()
        b.wait_until(lambda: self._now() >= self._next_s, max(0.0, self._next_s - self._now()) + 1.0)
        t_cap = self._next_s
        late = int((self._now() - t_cap) // self.period_s)
        if late > 0:  # the loop was slower than the frame rate: frames were not taken
            self.n_dropped += late
            t_cap += late * self.period_s
        self._next_s = t_cap + self.period_s
        b.wait_until(lambda: self._covered(t_cap), self.max_wait_s)
        pose = b.telemetry.pose_at(t_cap)
        stall_end = self._now() + self.stall_timeout_s
        while not pose.valid:
            if self._now() > stall_end:
                return None
            b.poll(timeout_s=0.05)
            t_cap = self._now()
            b.wait_until(lambda: self._covered(t_cap), self.max_wait_s)
            pose = b.telemetry.pose_at(t_cap)
            self._next_s = t_cap + self.period_s
        result = self.renderer.render_pose(pose.p_ned_m, pose.R_ned_body, noise=self.noise)
        frame = Frame(t_s=float(t_cap), image=result.image, index=self.index, pose=pose, truth=result)
        self.index += 1
        return frame

    def close(self) -> None:
        self._closed = True
