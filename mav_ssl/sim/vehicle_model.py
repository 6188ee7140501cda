"""Multicopter physics for the built-in MAVLink vehicle simulator (no I/O, no MAVLink).

Translational dynamics of a point mass with linear drag and wind, a thrust vector along the body's
-z axis, and attitude dynamics, so that accelerating tilts the vehicle (and its camera) and the
gyros see the rotation:

    a = g + R_ned_body @ (0, 0, -T) - drag * (v - wind)          (specific force model)

A cascaded controller like ArduPilot's position controller turns a :class:`Setpoint` into that
thrust: position error → velocity set point through the square-root controller (constant
deceleration near the target, ``AC_AttitudeControl::sqrt_controller``), velocity error → desired
acceleration (PI, the integrator takes up wind and drag), acceleration → desired specific force
``f = a - g``, whose direction is the desired body -z axis (tilt = atan(a_h / g), limited to
``tilt_max_rad`` keeping the vertical component first) and whose size is the thrust. The attitude
follows the desired one with a P loop on the rotation error feeding a first-order rate response
(time constant ``rate_tau_s``): a second-order attitude response.

Ground contact: the landing gear (``leg_m`` below the body origin) rests on the ground plane or on
the top of an obstacle whose footprint contains the vehicle's centre. Touchdowns and any contact of
the vehicle's footprint disc with an obstacle's volume are reported as events for the evaluators.

Frames: NED world (the scenario's), body FRD, rates rad/s, SI units.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["VehicleConfig", "Setpoint", "MulticopterModel", "sqrt_controller", "World", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.80665


def sqrt_controller(error: float, p: float, accel_max: float) -> float:
    """ArduPilot's square-root controller: velocity demand for a position error.

    Linear (``p * error``) close to the target, ``sqrt(2 a (|e| - a / (2 p^2)))`` beyond it, so
    the vehicle decelerates at ``accel_max`` into the target.
    """
    if accel_max <= 0 or p <= 0:
        return p * error
    linear_dist = accel_max / (p * p)
    if abs(error) <= linear_dist:
        return p * error
    return math.copysign(math.sqrt(2.0 * accel_max * (abs(error) - linear_dist / 2.0)), error)


@dataclass
class VehicleConfig:
    """Physical and controller constants (defaults: a 1.5 kg quad with ArduPilot-like tuning)."""

    drag_1_s: float = 0.3
    leg_m: float = 0.12
    radius_m: float = 0.3
    tilt_max_rad: float = math.radians(30.0)  # ANGLE_MAX 3000 cdeg
    att_p_1_s: float = 8.0
    rate_tau_s: float = 0.04
    rate_max_rad_s: float = 3.0
    yaw_rate_max_rad_s: float = math.radians(90.0)
    pos_xy_p: float = 1.0  # PSC_POSXY_P
    vel_xy_p: float = 2.0  # PSC_VELXY_P
    vel_xy_i: float = 1.0
    pos_z_p: float = 1.0  # PSC_POSZ_P
    vel_z_p: float = 5.0  # PSC_VELZ_P
    vel_z_i: float = 2.0
    accel_z_max: float = 2.5  # PSC_ACCZ limits, m/s^2
    idle_thrust_frac: float = 0.1  # motors spinning at ground idle (fraction of g)
    gyro_noise_rad_s: float = 0.002
    gyro_bias_rad_s: tuple = (0.0015, -0.001, 0.0008)
    accel_noise_m_s2: float = 0.05


@dataclass
class Setpoint:
    """What the flight mode asks of the position controller.

    For each of horizontal (xy) and vertical (z) give a position (NED, m) or a velocity (m/s);
    ``yaw_rad`` None holds the current heading. Speeds/accelerations bound the square-root shaping.
    """

    xy_pos: np.ndarray | None = None
    xy_vel: np.ndarray | None = None
    z_pos: float | None = None
    z_vel: float | None = None
    yaw_rad: float | None = None
    speed_xy: float = 5.0
    accel_xy: float = 2.5
    speed_up: float = 2.5
    speed_down: float = 1.5
    level: bool = False  # no horizontal control at all (zero tilt), e.g. ALT_HOLD without a pilot


@dataclass
class World:
    """The ground and obstacles the vehicle can touch.

    ``ground_alt(n, e)`` → ground altitude (m, up); ``obstacles``: list of dicts with ``kind``
    ("box"/"cylinder"), ``n``, ``e``, ``half`` (box half sizes), ``yaw`` (rad), ``radius``,
    ``bottom``/``top`` (altitudes, m up). Built from a scenario by :func:`world_from_scenario`.
    """

    ground_alt: object = field(default=lambda n, e: 0.0)
    obstacles: list = field(default_factory=list)

    def _local(self, ob, n, e):
        dn, de = n - ob["n"], e - ob["e"]
        c, s = math.cos(ob["yaw"]), math.sin(ob["yaw"])
        return c * dn + s * de, -s * dn + c * de

    def footprint_distance(self, ob, n: float, e: float) -> float:
        """Horizontal distance (m) from (n, e) to the obstacle's footprint (0 inside)."""
        if ob["kind"] == "cylinder":
            return max(0.0, math.hypot(n - ob["n"], e - ob["e"]) - ob["radius"])
        x, y = self._local(ob, n, e)
        dx = max(abs(x) - ob["half"][0], 0.0)
        dy = max(abs(y) - ob["half"][1], 0.0)
        return math.hypot(dx, dy)

    def support_alt(self, n: float, e: float, bottom_alt: float) -> tuple[float, int]:
        """Altitude of the surface the vehicle would rest on at (n, e) when its gear is at
        ``bottom_alt``: the ground, or an obstacle top under the centre that is not above the gear
        (by more than 5 cm). Returns (altitude, surface id: -1 ground, i obstacle)."""
        alt, sid = float(self.ground_alt(n, e)), -1
        for i, ob in enumerate(self.obstacles):
            if ob["top"] > alt and ob["top"] <= bottom_alt + 0.05 and self.footprint_distance(ob, n, e) == 0.0:
                alt, sid = ob["top"], i
        return alt, sid

    def contacts(self, n: float, e: float, radius: float, bottom_alt: float, top_alt: float) -> set[int]:
        """Obstacles whose volume the vehicle's disc (radius, altitude span) touches."""
        out = set()
        for i, ob in enumerate(self.obstacles):
            # Resting on (or touching down onto) the top is support, not contact: 1 cm inside counts.
            if (bottom_alt < ob["top"] - 0.01 and top_alt >= ob["bottom"]
                    and self.footprint_distance(ob, n, e) <= radius):
                out.add(i)
        return out


def world_from_scenario(scenario) -> World:
    """A :class:`World` from a :class:`mav_ssl.sim.scenario.Scenario` (boxes and cylinders)."""
    plane = scenario.ground_plane

    def ground_alt(n, e):
        return float(plane.altitude_at(n, e))

    obs = []
    for ob in scenario.obstacles:
        g = ground_alt(ob.north_m, ob.east_m)
        d = {"n": ob.north_m, "e": ob.east_m, "bottom": g + ob.base_m, "top": g + ob.height_m}
        if hasattr(ob, "radius_m"):
            d.update(kind="cylinder", radius=ob.radius_m, yaw=0.0, half=(0.0, 0.0))
        else:
            d.update(kind="box", half=(ob.size_m[0] / 2, ob.size_m[1] / 2), yaw=math.radians(ob.yaw_deg), radius=0.0)
        obs.append(d)
    return World(ground_alt, obs)


def _mm(A, B):
    return [[A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j] for j in range(3)] for i in range(3)]


def _mtv(R, v):  # R^T v
    return [R[0][k] * v[0] + R[1][k] * v[1] + R[2][k] * v[2] for k in range(3)]


def _rod(w, dt):
    """exp([w dt]x) as nested lists (Rodrigues)."""
    x, y, z = w[0] * dt, w[1] * dt, w[2] * dt
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return [[1 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1 - b * (x * x + y * y)]]


def _logm(R):
    c = max(-1.0, min(1.0, (R[0][0] + R[1][1] + R[2][2] - 1.0) / 2.0))
    th = math.acos(c)
    v = [R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]]
    k = 0.5 if th < 1e-6 else th / (2.0 * math.sin(th))
    return [v[0] * k, v[1] * k, v[2] * k]


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _clamp(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


class MulticopterModel:
    """State and one integration step of the multicopter.

    Attributes (world NED, SI): ``p_ned``, ``v_ned``, ``a_ned`` (last acceleration), ``R_ned_body``,
    ``w_body`` (true body rates), ``thrust`` (specific, m/s^2), ``on_ground``, ``surface``
    (-1 ground, i obstacle), ``armed``. ``events`` collects (kind, dict) for touchdowns/contacts.

    The step is written on plain floats: numpy's per-call overhead on 3-vectors would make it ~5x
    slower, and the simulator runs it 100 times per simulated second, times the speed-up.
    """

    def __init__(self, config: VehicleConfig | None = None, world: World | None = None, *,
                 p0_ned=(0.0, 0.0, None), yaw0_rad: float = 0.0, wind_ned=(0.0, 0.0, 0.0),
                 gust_std_m_s: float = 0.0, gust_tau_s: float = 2.0, rng=None):
        self.cfg = config or VehicleConfig()
        self.world = world or World()
        self.rng = np.random.default_rng(rng)
        n, e, d = p0_ned
        if d is None:
            d = -self.world.ground_alt(n, e) - self.cfg.leg_m
        self._p = [float(n), float(e), float(d)]
        self._v = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]
        self._R = _rz(yaw0_rad)
        self._w = [0.0, 0.0, 0.0]
        self.thrust = 0.0
        self.armed = False
        self.t_s = 0.0
        self.wind_mean = [float(x) for x in wind_ned]
        self.gust_std = float(gust_std_m_s)
        self.gust_tau = float(gust_tau_s)
        self._gust = [0.0, 0.0, 0.0]
        self._int = [0.0, 0.0, 0.0]
        self._v_sp = [0.0, 0.0, 0.0]  # velocity set point, slewed at the accel limits
        alt, sid = self.world.support_alt(n, e, -d - self.cfg.leg_m)
        self.on_ground = (-d - self.cfg.leg_m) <= alt + 1e-6
        self.surface = sid if self.on_ground else None
        self._contacts: set[int] = set()
        self.events: list[tuple[str, dict]] = []
        self.bias = [float(x) for x in self.cfg.gyro_bias_rad_s]

    # -- state as arrays ------------------------------------------------------------------------
    @property
    def p_ned(self) -> np.ndarray:
        return np.array(self._p)

    @property
    def v_ned(self) -> np.ndarray:
        return np.array(self._v)

    @property
    def a_ned(self) -> np.ndarray:
        return np.array(self._a)

    @property
    def R_ned_body(self) -> np.ndarray:
        return np.array(self._R)

    @property
    def w_body(self) -> np.ndarray:
        return np.array(self._w)

    @property
    def wind_ned(self) -> np.ndarray:
        return np.array([self.wind_mean[k] + self._gust[k] for k in range(3)])

    # -- sensors ------------------------------------------------------------------------------
    def gyro(self) -> np.ndarray:
        """Measured body rates (rad/s): truth + bias + white noise."""
        return np.array(self._w) + np.array(self.bias) + self.rng.normal(0.0, self.cfg.gyro_noise_rad_s, 3)

    def accel_body(self) -> np.ndarray:
        """Measured specific force in the body frame (m/s^2), what an accelerometer reads."""
        f = _mtv(self._R, [self._a[0], self._a[1], self._a[2] - GRAVITY_M_S2])
        return np.array(f) + self.rng.normal(0.0, self.cfg.accel_noise_m_s2, 3)

    def euler(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad, ZYX, of ``R_ned_body``."""
        R = self._R
        return (math.atan2(R[2][1], R[2][2]), -math.asin(_clamp(R[2][0], -1.0, 1.0)), math.atan2(R[1][0], R[0][0]))

    # -- control --------------------------------------------------------------------------------
    def reset_integrators(self) -> None:
        self._int = [0.0, 0.0, 0.0]
        self._v_sp = list(self._v)

    def _desired_accel(self, sp: Setpoint, dt: float) -> list[float]:
        c = self.cfg
        p, v, vs = self._p, self._v, self._v_sp
        if sp.level:
            ax = ay = 0.0
            self._int[0] = self._int[1] = 0.0
            vs[0], vs[1] = v[0], v[1]
        else:
            if sp.xy_pos is not None:
                en, ee = float(sp.xy_pos[0]) - p[0], float(sp.xy_pos[1]) - p[1]
                dist = math.hypot(en, ee)
                spd = min(sqrt_controller(dist, c.pos_xy_p, sp.accel_xy), sp.speed_xy)
                vn, ve = (en / dist * spd, ee / dist * spd) if dist > 1e-9 else (0.0, 0.0)
                if sp.xy_vel is not None:
                    vn, ve = vn + float(sp.xy_vel[0]), ve + float(sp.xy_vel[1])
            else:
                vn, ve = (0.0, 0.0) if sp.xy_vel is None else (float(sp.xy_vel[0]), float(sp.xy_vel[1]))
                sn = math.hypot(vn, ve)
                if sn > sp.speed_xy:
                    vn, ve = vn * sp.speed_xy / sn, ve * sp.speed_xy / sn
            # Slew the velocity demand at accel_xy, as ArduPilot's shaped kinematic path does.
            dn, de = vn - vs[0], ve - vs[1]
            dvn = math.hypot(dn, de)
            lim = sp.accel_xy * dt
            if dvn > lim:
                dn, de = dn * lim / dvn, de * lim / dvn
            vs[0] += dn
            vs[1] += de
            ilim = 3.0 / max(c.vel_xy_i, 1e-6)
            exn, exe = vs[0] - v[0], vs[1] - v[1]
            self._int[0] = _clamp(self._int[0] + exn * dt, -ilim, ilim)
            self._int[1] = _clamp(self._int[1] + exe * dt, -ilim, ilim)
            ax = c.vel_xy_p * exn + c.vel_xy_i * self._int[0]
            ay = c.vel_xy_p * exe + c.vel_xy_i * self._int[1]
        # Vertical (NED: negative is up).
        if sp.z_pos is not None:
            vz = sqrt_controller(float(sp.z_pos) - p[2], c.pos_z_p, c.accel_z_max)
        else:
            vz = 0.0 if sp.z_vel is None else float(sp.z_vel)
        vz = _clamp(vz, -sp.speed_up, sp.speed_down)
        vs[2] += _clamp(vz - vs[2], -c.accel_z_max * dt, c.accel_z_max * dt)
        ez = vs[2] - v[2]
        self._int[2] = _clamp(self._int[2] + ez * dt, -4.0, 4.0)
        az = _clamp(c.vel_z_p * ez + c.vel_z_i * self._int[2], -2.0 * c.accel_z_max, 2.0 * c.accel_z_max)
        return [ax, ay, az]

    def step(self, dt: float, sp: Setpoint | None) -> None:
        """Advance ``dt`` seconds. ``sp`` None (or disarmed): motors off/idle, no control."""
        c = self.cfg
        self.t_s += dt
        R = self._R
        if self.gust_std > 0:
            # Ornstein-Uhlenbeck gusts around the mean wind.
            k = dt / self.gust_tau
            noise = self.rng.normal(0, 1, 3)
            s = self.gust_std * math.sqrt(2 * k)
            self._gust = [self._gust[i] * (1 - k) + s * noise[i] for i in range(3)]
        w_cmd = [0.0, 0.0, 0.0]
        if self.armed and sp is not None:
            a = self._desired_accel(sp, dt)
            fx, fy, fz = a[0], a[1], min(a[2] - GRAVITY_M_S2, -0.1)  # specific force; thrust points up
            fh = math.hypot(fx, fy)
            fh_max = -fz * math.tan(c.tilt_max_rad)
            if fh > fh_max:  # keep the vertical component, limit the tilt
                fx, fy = fx * fh_max / fh, fy * fh_max / fh
            fn = math.sqrt(fx * fx + fy * fy + fz * fz)
            zb = (-fx / fn, -fy / fn, -fz / fn)
            yaw = self.euler()[2] if sp.yaw_rad is None else float(sp.yaw_rad)
            xc = (math.cos(yaw), math.sin(yaw), 0.0)
            yb = [zb[1] * xc[2] - zb[2] * xc[1], zb[2] * xc[0] - zb[0] * xc[2], zb[0] * xc[1] - zb[1] * xc[0]]
            yn = math.sqrt(yb[0] ** 2 + yb[1] ** 2 + yb[2] ** 2)
            yb = [yb[0] / yn, yb[1] / yn, yb[2] / yn]
            xb = [yb[1] * zb[2] - yb[2] * zb[1], yb[2] * zb[0] - yb[0] * zb[2], yb[0] * zb[1] - yb[1] * zb[0]]
            R_des = [[xb[0], yb[0], zb[0]], [xb[1], yb[1], zb[1]], [xb[2], yb[2], zb[2]]]
            Rt = [[R[0][0], R[1][0], R[2][0]], [R[0][1], R[1][1], R[2][1]], [R[0][2], R[1][2], R[2][2]]]
            e = _logm(_mm(Rt, R_des))
            rm, ym = c.rate_max_rad_s, c.yaw_rate_max_rad_s
            w_cmd = [_clamp(c.att_p_1_s * e[0], -rm, rm), _clamp(c.att_p_1_s * e[1], -rm, rm),
                     _clamp(c.att_p_1_s * e[2], -ym, ym)]
            # Thrust: the desired specific force projected on the actual thrust axis (-z body).
            thrust = max(0.0, -(fx * R[0][2] + fy * R[1][2] + fz * R[2][2]))
            if self.on_ground:
                thrust = max(thrust, c.idle_thrust_frac * GRAVITY_M_S2)
        elif self.armed:
            thrust = c.idle_thrust_frac * GRAVITY_M_S2
        else:
            thrust = 0.0
        self.thrust = thrust
        if self.on_ground:
            w_cmd = [0.0, 0.0, 0.0]
        g = min(1.0, dt / c.rate_tau_s)
        w = self._w
        for i in range(3):
            w[i] += (w_cmd[i] - w[i]) * g
        R = _mm(R, _rod(w, dt))
        # Re-orthonormalise (Gram-Schmidt on x and z) against numerical drift.
        x = [R[0][0], R[1][0], R[2][0]]
        xn = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
        x = [x[0] / xn, x[1] / xn, x[2] / xn]
        z = [R[0][2], R[1][2], R[2][2]]
        d = z[0] * x[0] + z[1] * x[1] + z[2] * x[2]
        z = [z[0] - d * x[0], z[1] - d * x[1], z[2] - d * x[2]]
        zn = math.sqrt(z[0] ** 2 + z[1] ** 2 + z[2] ** 2)
        z = [z[0] / zn, z[1] / zn, z[2] / zn]
        y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]]
        R = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
        self._R = R
        wind = [self.wind_mean[i] + self._gust[i] for i in range(3)]
        acc = [R[i][2] * (-thrust) - c.drag_1_s * (self._v[i] - wind[i]) for i in range(3)]
        acc[2] += GRAVITY_M_S2
        self._a = acc
        for i in range(3):
            self._v[i] += acc[i] * dt
            self._p[i] += self._v[i] * dt
        self._ground_contact()

    def _ground_contact(self) -> None:
        c = self.cfg
        n, e, d = self._p
        bottom = -d - c.leg_m
        alt, sid = self.world.support_alt(n, e, bottom)
        if bottom <= alt and self._v[2] >= -1e-9:
            if not self.on_ground:
                self.events.append(("touchdown", {
                    "p_ned": [n, e, -alt - c.leg_m], "surface": "ground" if sid < 0 else sid,
                    "v_ned": list(self._v), "t_s": self.t_s}))
            self.on_ground, self.surface = True, sid
            self._p[2] = -alt - c.leg_m
            self._v = [0.0, 0.0, 0.0]
            self._a = [0.0, 0.0, 0.0]
            self._w = [0.0, 0.0, 0.0]
            self._R = _rz(self.euler()[2])  # the gear levels the vehicle
            if not self.armed:
                self.reset_integrators()
            else:
                self._v_sp[0] = self._v_sp[1] = 0.0
                self._int[0] = self._int[1] = 0.0
        elif self.on_ground and bottom > alt + 1e-4:
            self.on_ground, self.surface = False, None
            self.events.append(("liftoff", {"p_ned": list(self._p), "t_s": self.t_s}))
        if not self.world.obstacles:
            return
        touching = self.world.contacts(n, e, c.radius_m, -self._p[2] - c.leg_m, -self._p[2] + 0.1)
        if self.on_ground and self.surface is not None and self.surface >= 0:
            touching.discard(self.surface)  # standing on its top is a landing, reported as one
        for i in touching - self._contacts:
            self.events.append(("contact", {"obstacle": i, "p_ned": list(self._p),
                                            "v_ned": list(self._v), "t_s": self.t_s}))
        for i in self._contacts - touching:
            self.events.append(("contact_end", {"obstacle": i, "p_ned": list(self._p), "t_s": self.t_s}))
        self._contacts = touching
