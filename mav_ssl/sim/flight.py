"""Flight generator: camera-frame times, poses and gyro samples of a multicopter-like flight.

This is for evaluations, tests and benchmarks (render a flight, run the loop on it); it is not the
MAVLink vehicle simulator. The motion is what a multicopter does:

* the position is a smooth analytic trajectory (a nominal path plus small oscillations, the
  "wobble" of a position controller);
* the attitude follows from it as it does on a real vehicle: the thrust must supply the
  acceleration and cancel gravity and rotor drag, so the body z axis points along
  ``-(a - g + c_d·v)``; a tilt θ gives a horizontal acceleration ``g·tan θ``. Yaw is slow;
* the gyro is exactly consistent with the attitude: ``ω_body = vee(Rᵀ Ṙ)`` by a central difference
  ``so3_log(R(t-δ)ᵀ R(t+δ)) / 2δ`` of the analytic ``R(t)`` at δ = 1e-4 s, sampled at IMU times
  that never coincide with frame times (another rate and an offset), so consumers must interpolate.

``hover_rotation`` is the exception: position fixed and pure roll/pitch/yaw oscillations, which no
real vehicle flies but which isolates the derotation from the gyro (the camera sits at the body
origin by default, so the image motion is a pure rotation).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Plane
from ..geometry import euler_to_R, so3_log

__all__ = ["Flight", "make_flight", "add_gyro_noise", "FLIGHT_KINDS", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.80665
FLIGHT_KINDS = ("lateral", "descent", "hover", "hover_rotation")
_DELTA_S = 1e-4  # central-difference step of the gyro; truncation error ~ (ω δ)² / 6, negligible


@dataclass(frozen=True, eq=False)
class Flight:
    """A sampled flight.

    Attributes
    ----------
    t_s : (N,) float64 frame times, s.
    p_ned : (N, 3) float64 body-origin position, NED, m.
    v_ned : (N, 3) float64 velocity, NED, m/s.
    R_ned_body : (N, 3, 3) float64 attitude (body FRD → NED).
    imu_t_s : (M,) float64 IMU sample times, s (cover the frame times, never equal to them).
    gyro_rad_s : (M, 3) float64 body rates FRD, rad/s (true rates unless noise was added).
    height_above_ground_m : (N,) float64 body-origin height above the ground plane, vertically.
    name : the flight kind.
    params : the arguments it was made with (and, after :func:`add_gyro_noise`, the gyro bias).
    """

    t_s: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray
    R_ned_body: np.ndarray
    imu_t_s: np.ndarray
    gyro_rad_s: np.ndarray
    height_above_ground_m: np.ndarray
    name: str = ""
    params: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.t_s)


class _Sines:
    """Sum of sinusoids ``Σ A_k sin(ω_k t + φ_k)`` per axis, with analytic derivatives."""

    def __init__(self, amp: np.ndarray, omega: np.ndarray, phase: np.ndarray):
        self.amp, self.omega, self.phase = (np.asarray(a, np.float64) for a in (amp, omega, phase))  # (axes, k)

    def __call__(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """(len(t), axes) value of the ``order``-th time derivative."""
        arg = np.asarray(t, np.float64)[:, None, None] * self.omega + self.phase  # (n, axes, k)
        w = self.omega**order
        # d^n/dt^n sin = sin(x + nπ/2)·ω^n
        return np.sum(self.amp * w * np.sin(arg + order * np.pi / 2.0), axis=-1)


class _Trajectory:
    """Analytic position/attitude of one flight."""

    def __init__(self, p0, v_nominal, wobble: _Sines, yaw0_rad, yaw_sines: _Sines, drag_1_s, rot_sines=None):
        self.p0 = np.asarray(p0, np.float64)
        self.v = np.asarray(v_nominal, np.float64)
        self.wobble = wobble  # position perturbation (3 axes)
        self.yaw0 = yaw0_rad
        self.yaw_sines = yaw_sines  # 1 axis
        self.drag = drag_1_s
        self.rot_sines = rot_sines  # hover_rotation: direct roll/pitch/yaw oscillations

    def position(self, t):
        return self.p0 + np.asarray(t)[:, None] * self.v + self.wobble(t)

    def velocity(self, t):
        return self.v + self.wobble(t, 1)

    def attitude(self, t) -> np.ndarray:
        t = np.asarray(t, np.float64)
        if self.rot_sines is not None:
            rpy = self.rot_sines(t)
            return euler_to_R(rpy[:, 0], rpy[:, 1], self.yaw0 + rpy[:, 2])
        acc = self.wobble(t, 2)
        vel = self.velocity(t)
        # Specific thrust: a = f + g - c_d v  =>  f = a - g + c_d v  (NED, g = (0, 0, +g)).
        f = acc + self.drag * vel
        f[:, 2] -= GRAVITY_M_S2
        z_b = -f / np.linalg.norm(f, axis=1, keepdims=True)  # body z (down) opposes the thrust
        yaw = self.yaw0 + self.yaw_sines(t)[:, 0]
        x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1)
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
        x_b = np.cross(y_b, z_b)
        return np.stack([x_b, y_b, z_b], axis=2)  # columns are the body axes in NED

    def body_rates(self, t) -> np.ndarray:
        """ω_body = vee(Rᵀ Ṙ) by a central difference of the analytic attitude."""
        t = np.asarray(t, np.float64)
        Ra = self.attitude(t - _DELTA_S)
        Rb = self.attitude(t + _DELTA_S)
        return so3_log(np.swapaxes(Ra, 1, 2) @ Rb) / (2.0 * _DELTA_S)


def _wobble_sines(rng, n_axes, amp_rad, f_lo, f_hi, k=3, as_position=True):
    """Random sinusoids whose tilt (or angle) amplitudes add up to ``amp_rad`` per axis.

    With ``as_position`` the sinusoids are position offsets whose acceleration produces that tilt:
    a tilt of amplitude α at ω needs ``g·α/ω²`` metres (``a = g·tan θ``, small angles).
    """
    omega = 2 * np.pi * rng.uniform(f_lo, f_hi, size=(n_axes, k))
    share = rng.uniform(0.5, 1.0, size=(n_axes, k))
    tilt = amp_rad * share / share.sum(axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, size=(n_axes, k))
    amp = tilt * GRAVITY_M_S2 / omega**2 if as_position else tilt
    return _Sines(amp, omega, phase)


def make_flight(
    kind: str,
    *,
    height_m: float,
    speed_m_s: float = 0.0,
    heading_deg: float = 0.0,
    descent_m_s: float = 0.0,
    duration_s: float,
    fps: float = 30.0,
    imu_hz: float = 200.0,
    wobble_deg: float = 2.0,
    start_ne_m=(0.0, 0.0),
    scenario_plane: Plane | None = None,
    yaw_deg: float | None = None,
    drag_1_s: float = 0.3,
    rotation_deg: float = 8.0,
    rng=None,
) -> Flight:
    """Make a multicopter-like flight.

    Parameters
    ----------
    kind : ``"lateral"`` (constant speed ``speed_m_s`` along ``heading_deg``, already at speed at
        t = 0), ``"descent"`` (down at ``descent_m_s`` with a lateral drift of ``speed_m_s``, default
        0.1 m/s if zero, along ``heading_deg``), ``"hover"`` (fixed position, wobble only) or
        ``"hover_rotation"`` (fixed position, pure roll/pitch/yaw oscillations of ±``rotation_deg``
        (plus a quarter of that at a second frequency) at 0.3–1.5 Hz; no wobble, no tilt from
        acceleration).
    height_m : height of the body origin at t = 0 above the ground under ``start_ne_m``; the flight
        then keeps its altitude (lateral) or descends from it.
    duration_s, fps : frames at ``t = k / fps`` for ``k = 0 .. round(duration_s·fps)``.
    imu_hz : gyro rate; IMU samples start 0.1 s before the first frame at an offset of 0.37 samples
        so that no IMU time equals a frame time.
    wobble_deg : amplitude of the low-frequency attitude wobble (sum of three sinusoids per axis
        at 0.3–3 Hz), produced physically by small position oscillations.
    scenario_plane : the ground (default flat at altitude 0).
    yaw_deg : vehicle heading; default nose along ``heading_deg``. It varies slowly by ±2°.
    drag_1_s : linear rotor-drag coefficient: at speed v the vehicle tilts by atan(c_d v / g).
    rng : seed or Generator (phases and frequencies of wobble and yaw).
    """
    if kind not in FLIGHT_KINDS:
        raise ValueError(f"kind={kind!r} should be one of {FLIGHT_KINDS}")
    for nm, val in (("height_m", height_m), ("duration_s", duration_s), ("fps", fps), ("imu_hz", imu_hz)):
        if not np.isfinite(val) or val <= 0:
            raise ValueError(f"{nm}={val} should be finite and > 0")
    for nm, val in (("speed_m_s", speed_m_s), ("descent_m_s", descent_m_s), ("wobble_deg", wobble_deg),
                    ("drag_1_s", drag_1_s), ("rotation_deg", rotation_deg)):
        if not np.isfinite(val) or val < 0:
            raise ValueError(f"{nm}={val} should be finite and >= 0")
    if abs(imu_hz - fps) < 1e-9:
        raise ValueError(f"imu_hz={imu_hz} must differ from fps={fps} (IMU and frames are not synchronised)")
    rng = np.random.default_rng(rng)
    plane = scenario_plane or Plane.flat()
    n0, e0 = (float(x) for x in start_ne_m)
    ground0 = float(plane.altitude_at(n0, e0))
    p0 = np.array([n0, e0, -(ground0 + height_m)])
    hdg = np.radians(heading_deg)
    along = np.array([np.cos(hdg), np.sin(hdg), 0.0])
    yaw0 = np.radians(heading_deg if yaw_deg is None else yaw_deg)

    if kind == "lateral":
        v = speed_m_s * along
    elif kind == "descent":
        if descent_m_s <= 0:
            raise ValueError(f"descent needs descent_m_s > 0, got {descent_m_s}")
        drift = speed_m_s if speed_m_s > 0 else 0.1
        v = drift * along + np.array([0.0, 0.0, descent_m_s])
        end_h = height_m - descent_m_s * duration_s
        if end_h < 0.3:
            raise ValueError(
                f"descent from height_m={height_m} at {descent_m_s} m/s for {duration_s} s ends at "
                f"{end_h:.2f} m; keep it above 0.3 m"
            )
    else:
        v = np.zeros(3)

    wob_rad = np.radians(wobble_deg)
    rot_sines = None
    if kind == "hover_rotation":
        wobble = _Sines(np.zeros((3, 1)), np.ones((3, 1)), np.zeros((3, 1)))
        yaw_s = _Sines(np.zeros((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
        # Roll, pitch, yaw: one sinusoid of ±rotation_deg each plus one of a quarter of that, at
        # independent frequencies in 0.3-1.5 Hz and random phases.
        amp = np.radians(rotation_deg) * np.array([[1.0, 0.25]] * 3)
        rot_sines = _Sines(amp, 2 * np.pi * rng.uniform(0.3, 1.5, (3, 2)), rng.uniform(0, 2 * np.pi, (3, 2)))
    else:
        # Horizontal wobble in N and E, and a little altitude wobble (two ±1 cm sinusoids at 0.2-0.5 Hz).
        wh = _wobble_sines(rng, 2, wob_rad, 0.3, 3.0)
        k = wh.amp.shape[1]
        amp_d = np.zeros((1, k))
        amp_d[0, :2] = 0.01 if wobble_deg > 0 else 0.0
        wobble = _Sines(
            np.concatenate([wh.amp, amp_d]),
            np.concatenate([wh.omega, 2 * np.pi * rng.uniform(0.2, 0.5, (1, k))]),
            np.concatenate([wh.phase, rng.uniform(0, 2 * np.pi, (1, k))]),
        )
        # Slow yaw: ±2° at 0.05-0.2 Hz.
        yaw_s = _Sines(np.full((1, 2), np.radians(1.0)), 2 * np.pi * rng.uniform(0.05, 0.2, (1, 2)),
                       rng.uniform(0, 2 * np.pi, (1, 2)))
    # The wobble is an offset around the nominal path that starts at p0 exactly (height as asked).
    traj = _Trajectory(p0 - wobble(np.zeros(1))[0], v, wobble, yaw0, yaw_s, drag_1_s, rot_sines)

    n_frames = int(round(duration_s * fps)) + 1
    t = np.arange(n_frames) / fps
    imu_t = -0.1 + (np.arange(int(np.ceil((duration_s + 0.2) * imu_hz)) + 0.37) / imu_hz)
    # Guard the "never coincide" promise for odd rate combinations.
    gap = np.min(np.abs(imu_t[:, None] - t[None, :])) if len(t) * len(imu_t) < 5e7 else 1.0
    if gap < 1e-6:
        imu_t = imu_t + 0.5 / imu_hz
    p = traj.position(t)
    heights = -p[:, 2] - plane.altitude_at(p[:, 0], p[:, 1])
    params = dict(kind=kind, height_m=height_m, speed_m_s=speed_m_s, heading_deg=heading_deg,
                  descent_m_s=descent_m_s, duration_s=duration_s, fps=fps, imu_hz=imu_hz,
                  wobble_deg=wobble_deg, start_ne_m=(n0, e0), yaw_deg=yaw_deg, drag_1_s=drag_1_s,
                  rotation_deg=rotation_deg if kind == "hover_rotation" else 0.0)
    return Flight(
        t_s=t,
        p_ned=p,
        v_ned=traj.velocity(t),
        R_ned_body=traj.attitude(t),
        imu_t_s=imu_t,
        gyro_rad_s=traj.body_rates(imu_t),
        height_above_ground_m=np.asarray(heights, np.float64),
        name=kind,
        params=params,
    )


def add_gyro_noise(flight: Flight, noise_rad_s: float = 0.003, bias_rad_s: float = 0.005, rng=None) -> Flight:
    """A copy of ``flight`` whose gyro has MEMS-like errors.

    Each axis gets a constant bias drawn from N(0, bias_rad_s²) and white noise N(0, noise_rad_s²)
    per sample. The bias drawn is recorded in ``params["gyro_bias_rad_s"]``.
    """
    if not (np.isfinite(noise_rad_s) and noise_rad_s >= 0 and np.isfinite(bias_rad_s) and bias_rad_s >= 0):
        raise ValueError(f"noise_rad_s={noise_rad_s} and bias_rad_s={bias_rad_s} should be finite and >= 0")
    rng = np.random.default_rng(rng)
    bias = rng.normal(0.0, bias_rad_s, 3) if bias_rad_s > 0 else np.zeros(3)
    noise = rng.normal(0.0, noise_rad_s, flight.gyro_rad_s.shape) if noise_rad_s > 0 else 0.0
    params = dict(flight.params, gyro_bias_rad_s=tuple(float(b) for b in bias), gyro_noise_rad_s=noise_rad_s)
    return replace(flight, gyro_rad_s=flight.gyro_rad_s + bias + noise, params=params)
