"""The built-in MAVLink vehicle simulator: a multicopter that speaks as ArduPilot Copter does.

Run it as its own process and reach it over a real socket, as ArduPilot's SITL::

    python -m mav_ssl.sim.vehicle --listen tcp:127.0.0.1:5760 --scenario obstacle_field --speedup 5

(``mav-ssl sim --listen CONN`` is the same). The physics is :mod:`mav_ssl.sim.vehicle_model`, the
autopilot behaviour :mod:`mav_ssl.sim.autopilot_copter`; the downward rangefinder casts a ray into
the scenario (boxes, cylinders, sloped ground). Simulated time runs ``--speedup`` times faster than
the wall clock and is what every ``time_boot_ms`` carries.

Ground truth for evaluators (the true touchdown point, every contact with an obstacle) goes to
``--truth-file`` as JSON lines, written as it happens — never over MAVLink. World coordinates are
the scenario's NED, which is also the EKF origin of LOCAL_POSITION_NED.

A reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN on a disarmed vehicle) closes every connection and
listener, restarts the autopilot (its clock, streams, modes, EKF delay; parameters are kept and
read again, so PLND_TYPE takes effect) and listens again after ``--reboot-s`` wall seconds.
"""
from __future__ import annotations

import argparse
import json
import math
import select
import signal
import sys
import time
from pathlib import Path

import numpy as np

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilot_copter import CopterAutopilot, make_copter_params
from .autopilot_link import Channel, ServerEndpoint, parse_listen
from .vehicle_model import MulticopterModel, VehicleConfig, World, world_from_scenario

__all__ = ["main", "add_arguments", "run", "Simulator", "TruthLog"]

M = mavlink


class TruthLog:
    """JSON lines of ground-truth events (touchdown, contact, ...), flushed as they happen."""

    def __init__(self, path: str | None):
        self.path = Path(path) if path else None
        self._f = open(self.path, "a", buffering=1) if self.path else None
        self.events: list[dict] = []
        self.boot = 0

    def event(self, kind: str, data: dict, t_sim_s: float | None = None) -> None:
        rec = {"event": kind, "boot": self.boot, "wall_s": time.time(), **_jsonable(data)}
        if t_sim_s is not None:
            rec.setdefault("t_s", t_sim_s)
        self.events.append(rec)
        if self._f is not None:
            self._f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if hasattr(d, "tolist"):
        return d.tolist()
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def _load_world(name: str | None):
    """(scenario or None, World, rangefinder callable)."""
    if not name or name == "none":
        def ray_flat(origin, direction):
            # Flat ground at altitude 0 (NED down = 0).
            if direction[2] <= 1e-9:
                return math.inf
            return max(0.0, -origin[2]) / direction[2] * 1.0
        return None, World(), ray_flat
    from .scenario import load_scenario  # the world module; only needed with a scenario
    from .render import raycast

    scenario = load_scenario(name)
    return scenario, world_from_scenario(scenario), _rangefinder(scenario, raycast)


def _rangefinder(scenario, raycast, max_range_m: float = 50.0):
    """A one-ray caster for the downward rangefinder.

    ``render.raycast`` resolves every obstacle of the scenario on each call (~8 ms with 40 of
    them); a rangefinder ray only meets obstacles near its short footprint, so those are picked
    first (bounding circles against the ray's horizontal segment) and only they are cast against.
    """
    from dataclasses import replace

    obs = scenario.obstacles
    bound = []
    for ob in obs:
        r = getattr(ob, "radius_m", None)
        bound.append(r if r is not None else math.hypot(*ob.size_m) / 2)
    empty = replace(scenario, obstacles=())

    def ray(origin, direction):
        o = np.asarray(origin, dtype=np.float64)
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        g, _ = raycast(empty, o, d)
        reach = min(float(g[0]), max_range_m)
        a, b = o[:2], o[:2] + d[:2] * reach
        ab = b - a
        L2 = float(ab @ ab)
        near = []
        for i, ob in enumerate(obs):
            c = np.array([ob.north_m, ob.east_m])
            u = 0.0 if L2 < 1e-12 else min(1.0, max(0.0, float((c - a) @ ab) / L2))
            if np.hypot(*(a + u * ab - c)) <= bound[i] + 0.01:
                near.append(ob)
        if not near:
            return float(g[0])
        rng, _ = raycast(replace(scenario, obstacles=tuple(near)), o, d)
        return float(rng[0])

    return ray


class Simulator:
    """The simulator process: channels, the real-time loop, reboots. See :func:`add_arguments`."""

    def __init__(self, args):
        self.args = args
        if not args.speedup > 0:
            raise ValueError(f"--speedup must be > 0, got {args.speedup}")
        if not args.rate_hz >= 20:
            raise ValueError(f"--rate-hz must be >= 20 (the attitude loop), got {args.rate_hz}")
        self.dt = 1.0 / args.rate_hz
        self.scenario, world, self.ray = _load_world(args.scenario)
        self.truth = TruthLog(args.truth_file)
        try:
            start = [float(x) for x in args.start.split(",")] if args.start else [0.0, 0.0]
            self.home = tuple(float(x) for x in args.home.split(","))
        except ValueError:
            raise ValueError(f"--start {args.start!r} / --home {args.home!r}: expected numbers, comma-separated") \
                from None
        if len(start) not in (2, 3) or len(self.home) != 3:
            raise ValueError(
                f"--start needs N,E[,YAW_DEG] and --home LAT,LON,ALT; got {args.start!r}, {args.home!r}")
        yaw = math.radians(start[2]) if len(start) > 2 else 0.0
        self.model = MulticopterModel(VehicleConfig(), world, p0_ned=(start[0], start[1], None), yaw0_rad=yaw,
                                      gust_std_m_s=args.gust_std, rng=args.seed)
        overrides = dict(_parse_params(args.param))
        overrides.setdefault("SIM_SPEEDUP", args.speedup)
        if args.wind:
            try:
                spd, frm = (float(x) for x in args.wind.split(","))
            except ValueError:
                raise ValueError(f"--wind {args.wind!r}: expected SPEED_M_S,FROM_DEG") from None
            overrides["SIM_WIND_SPD"], overrides["SIM_WIND_DIR"] = spd, frm
        if args.firmware == "px4":
            from .autopilot_px4 import PX4Autopilot, make_px4_params

            self._ap_cls, self.params = PX4Autopilot, make_px4_params(overrides)
        else:
            self._ap_cls, self.params = CopterAutopilot, make_copter_params(overrides)
        self.endpoints = [ServerEndpoint(s) for s in args.listen]
        sys_id = int(self.params.raw("SYSID_THISMAV")) if "SYSID_THISMAV" in self.params else 1
        self.channels = [Channel(ep, sys_id, 1) for ep in self.endpoints]
        self.running = True
        self.n_boots = 0
        self.ap = None
        self._boot()

    def broadcast(self, msg) -> None:
        for ch in self.channels:
            ch.send(msg)

    def _boot(self) -> None:
        self.truth.boot = self.n_boots
        self.ap = self._ap_cls(
            self.model, self.params, send_all=self.broadcast, rangefinder=self.ray,
            ekf_delay_s=self.args.ekf_delay_s, home_lla=self.home,
            on_event=lambda k, d: self.truth.event(k, d),
            rng=None if self.args.seed is None else self.args.seed + self.n_boots)
        for ch in self.channels:
            ch.reset()
            self._default_streams(ch)
        for ep in self.endpoints:
            ep.open()
        self._next_hb = 0.0
        self.truth.event("boot", {"t_s": 0.0, "p_ned": self.model.p_ned.tolist(),
                                  "params": {k: v for k, v in self.params.snapshot().items() if k.startswith("PLND")}})
        self.n_boots += 1

    def _reboot(self) -> None:
        for ep in self.endpoints:
            ep.flush()
        time.sleep(0.1)  # let the ACK leave before the sockets close
        for ep in self.endpoints:
            ep.close()
        self.model.armed = False
        self.truth.event("reboot", {"t_s": self.ap.t})
        time.sleep(self.args.reboot_s)
        self._boot()

    def _service(self) -> None:
        ap = self.ap
        if ap.t + 1e-9 >= self._next_hb:
            self.broadcast(ap.heartbeat())
            self._next_hb += 1.0
        for ch in self.channels:
            for mid in ch.due(ap.t):
                msg = ap.message(mid)
                if msg is not None:
                    ch.send(msg)

    def _default_streams(self, ch: Channel) -> None:
        for mid, hz in self.ap.default_streams_hz.items():
            ch.set_interval(mid, 1.0 / hz, self.ap.t)

    def _on_new_client(self, ch: Channel) -> None:
        # The firmware's banner, as a GCS sees it on connecting.
        for text in self.ap.banner:
            ch.send(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, text.encode(), 0, 0))

    def run(self) -> int:
        a = self.args
        speed = float(a.speedup)
        wall_ref, sim_ref = time.monotonic(), self.ap.t
        names = ", ".join(a.listen)
        print(f"mav-ssl sim: {'ArduCopter' if a.firmware == 'copter' else 'PX4 test double'} on {names}, "
              f"speed-up {speed:g}, scenario {a.scenario or 'none'}", file=sys.stderr, flush=True)
        while self.running:
            now = time.monotonic()
            target = sim_ref + (now - wall_ref) * speed
            steps = 0
            while self.ap.t + self.dt <= target and steps < 200:
                self.ap.step(self.dt)
                self._service()
                steps += 1
            if steps == 200:  # cannot keep up: run as fast as we can, as SITL does
                wall_ref, sim_ref = time.monotonic(), self.ap.t
            if a.duration_s is not None and self.ap.t >= a.duration_s:
                break
            fds = [fd for ep in self.endpoints for fd in ep.fds()]
            wait = max(0.0, (self.ap.t + self.dt - (sim_ref + (time.monotonic() - wall_ref) * speed)) / speed)
            if fds:
                try:
                    select.select(fds, [], [], min(wait, 0.05))
                except (OSError, ValueError):
                    pass
            else:
                time.sleep(min(wait, 0.05))
            for ch in self.channels:
                if ch.endpoint.accept():
                    self._on_new_client(ch)
                for msg in ch.receive():
                    self.ap.handle(msg, ch)
                ch.endpoint.flush()
            if self.ap.reboot_requested:
                self._reboot()
                wall_ref, sim_ref = time.monotonic(), self.ap.t
        self.close()
        return 0

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
        self.truth.close()


def _parse_params(items) -> list[tuple[str, float]]:
    out = []
    for it in items or []:
        name, sep, val = it.partition("=")
        try:
            out.append((name.strip(), float(val)))
        except ValueError:
            raise ValueError(f"--param {it!r}: expected NAME=NUMBER") from None
        if not sep:
            raise ValueError(f"--param {it!r}: expected NAME=NUMBER")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The simulator's options (shared by ``python -m mav_ssl.sim.vehicle`` and ``mav-ssl sim``)."""
    p.add_argument("--listen", action="append", metavar="CONN",
                   help="where the autopilot listens: tcp:HOST:PORT (default tcp:127.0.0.1:5760, as "
                        "ArduPilot SITL), udpin:HOST:PORT, or udpout:HOST:PORT (send to a GCS/module). "
                        "Repeat for more channels.")
    p.add_argument("--scenario", default="none",
                   help="scenario name or TOML file whose ground and obstacles the vehicle and its "
                        "rangefinder meet ('none': flat ground, no obstacles)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--ekf-delay-s", type=float, default=30.0,
                   help="simulated seconds after boot before the EKF has an origin: until then arming "
                        "says 'PreArm: Need Position Estimate' and no LOCAL_POSITION_NED (default 30, "
                        "Copter 4.7 SITL takes ~40)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="parameter value at start, e.g. PLND_ENABLED=1 (as in a SITL defaults file); repeatable")
    p.add_argument("--wind", metavar="SPEED,FROM_DEG", help="steady wind in m/s, and the direction it blows from")
    p.add_argument("--gust-std", type=float, default=0.0, help="gust standard deviation (m/s), Ornstein-Uhlenbeck")
    p.add_argument("--start", metavar="N,E[,YAW_DEG]", help="start position in the scenario (m) and heading")
    p.add_argument("--home", default="-35.363261,149.165230,584.0", metavar="LAT,LON,ALT",
                   help="latitude, longitude (deg) and AMSL altitude (m) of the NED origin")
    p.add_argument("--truth-file", metavar="PATH", help="append ground-truth events here (JSON lines)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and gusts")
    p.add_argument("--reboot-s", type=float, default=2.0, help="wall seconds a reboot keeps the links down")
    p.add_argument("--rate-hz", type=float, default=100.0, help="physics and control rate (simulated Hz)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this much simulated time")
    p.add_argument("--firmware", choices=("copter", "px4"), default="copter",
                   help="copter: ArduPilot Copter behaviour (default); px4: a small test double that "
                        "speaks PX4's relevant behaviour (heartbeat, modes, precision land), for tests")


def run(args) -> int:
    """Run the simulator until interrupted (SIGINT/SIGTERM) or ``--duration-s``."""
    if not args.listen:
        args.listen = ["tcp:127.0.0.1:5760"]
    for spec in args.listen:
        parse_listen(spec)
    sim = Simulator(args)

    def stop(signum, frame):
        sim.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return sim.run()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m mav_ssl.sim.vehicle",
        description="MAVLink vehicle simulator that behaves as ArduPilot Copter on the wire "
                    "(modes, commands, ACKs, parameters, precision landing), with multicopter physics, "
                    "a downward rangefinder into the scenario, wind and a speed-up. Ground truth goes "
                    "to --truth-file, never over MAVLink.")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except ValueError as e:
        p.error(str(e))
        return 2


if __name__ == "__main__":
    sys.exit(main())
