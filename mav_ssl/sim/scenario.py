"""Scenarios: the simulated world as a TOML file (ground, patches, obstacles, lighting).

The format is fixed by the team brief (see ``docs/`` or the module's tests for an example). Texture
paths resolve relative to the TOML file; the named scenarios ship as package data in
``mav_ssl/sim/data/scenarios/`` and are loaded by name. Unknown keys are errors, not silently
ignored: a misspelt ``heigth_m`` must not quietly give a zero-height obstacle.

Heights are relative to the local ground: an obstacle's ``height_m`` (top) and ``base_m`` (bottom)
are metres above the ground altitude under its footprint centre, so obstacles stand on sloped ground.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Union

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from ..camera import Plane

__all__ = [
    "GroundSpec",
    "Patch",
    "Box",
    "Cylinder",
    "Lighting",
    "Scenario",
    "load_scenario",
    "list_scenarios",
    "parse_scenario",
]

_PACKAGE = "mav_ssl.sim"
_SCENARIO_DIR = ("data", "scenarios")


@dataclass(frozen=True)
class GroundSpec:
    """The ground: an (optionally sloped) plane covered by a mirror-tiled texture.

    ``scale_m_px`` is metres per texture pixel; texture column = east / scale, row = -north / scale
    (the texture lies as a map: image up is north). Altitude (m, up) at (N, E) is
    ``altitude_m + slope_north * N + slope_east * E``.
    """

    texture: Path
    scale_m_px: float
    tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    slope_north: float = 0.0
    slope_east: float = 0.0
    altitude_m: float = 0.0

    @property
    def plane(self) -> Plane:
        return Plane.sloped(self.slope_north, self.slope_east, self.altitude_m)


@dataclass(frozen=True)
class Patch:
    """A flat rectangle of another texture lying on the ground (no height), N/E extents in metres."""

    texture: Path
    scale_m_px: float
    north_m: tuple[float, float]
    east_m: tuple[float, float]
    tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Box:
    """A solid box standing on the local ground (or floating when ``base_m > 0``).

    ``size_m`` is the footprint along the box's own x (north at ``yaw_deg`` = 0) and y (east);
    ``height_m``/``base_m`` are its top/bottom above the ground altitude under ``(north_m, east_m)``.
    """

    north_m: float
    east_m: float
    size_m: tuple[float, float]
    height_m: float
    texture: Path
    scale_m_px: float
    yaw_deg: float = 0.0
    base_m: float = 0.0
    tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Cylinder:
    """A solid vertical cylinder standing on the local ground (or floating when ``base_m > 0``)."""

    north_m: float
    east_m: float
    radius_m: float
    height_m: float
    texture: Path
    scale_m_px: float
    base_m: float = 0.0
    tint_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Lighting:
    """Shading and sensor options.

    Faces (ground included) are Lambert-shaded: ``ambient + (1 - ambient) * max(0, n · sun)``, then
    multiplied by ``gain``. ``noise_std`` is the standard deviation (grey levels) of Gaussian sensor
    noise; ``background_bgr`` is the colour of rays that hit nothing.
    """

    gain: float = 1.0
    ambient: float = 0.4
    sun_elevation_deg: float = 55.0
    sun_azimuth_deg: float = 135.0
    noise_std: float = 1.5
    background_bgr: tuple[int, int, int] = (200, 180, 160)

    @property
    def sun_ned(self) -> tuple[float, float, float]:
        """Unit vector toward the sun in NED (azimuth clockwise from north, elevation above horizon)."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el))


Obstacle = Union[Box, Cylinder]


@dataclass(frozen=True)
class Scenario:
    """One simulated world. ``obstacles[i]`` is the obstacle the renderer labels with id ``i``."""

    name: str
    description: str
    ground: GroundSpec
    patches: tuple[Patch, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    lighting: Lighting = Lighting()
    source_path: Path | None = None

    @property
    def ground_plane(self) -> Plane:
        """The ground as a :class:`mav_ssl.camera.Plane`."""
        return self.ground.plane


# -- parsing ----------------------------------------------------------------------------------------
class _Fields:
    """Typed access to one TOML table that remembers which keys were used, for clear errors."""

    def __init__(self, table: Any, where: str, base_dir: Path, allowed: tuple[str, ...]):
        if not isinstance(table, dict):
            raise ValueError(f"{where}: expected a table, got {type(table).__name__} {table!r}")
        self.table, self.where, self.base_dir = table, where, base_dir
        self.used: set[str] = set()
        # Unknown keys first: a misspelt key would otherwise surface as a "missing" one.
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {', '.join(repr(k) for k in unknown)}; allowed: {', '.join(allowed)}"
            )

    def _get(self, key: str, default: Any, required: bool) -> Any:
        self.used.add(key)
        if key not in self.table:
            if required:
                raise ValueError(f"{self.where}: missing required key '{key}'")
            return default
        return self.table[key]

    def number(self, key, default=None, *, required=False, lo=None, hi=None, lo_open=False) -> float:
        v = self._get(key, default, required)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{self.where}.{key}: expected a finite number, got {v!r}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise ValueError(f"{self.where}.{key}: must be {'>' if lo_open else '>='} {lo}, got {v}")
        if hi is not None and v > hi:
            raise ValueError(f"{self.where}.{key}: must be <= {hi}, got {v}")
        return v

    def numbers(self, key, n, default=None, *, required=False, lo=None, lo_open=False) -> tuple:
        v = self._get(key, default, required)
        if (
            not isinstance(v, (list, tuple))
            or len(v) != n
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)
        ):
            raise ValueError(f"{self.where}.{key}: expected a list of {n} finite numbers, got {v!r}")
        if lo is not None and any(x < lo or (lo_open and x == lo) for x in v):
            raise ValueError(f"{self.where}.{key}: every value must be {'>' if lo_open else '>='} {lo}, got {v!r}")
        return tuple(float(x) for x in v)

    def range(self, key) -> tuple[float, float]:
        lo, hi = self.numbers(key, 2, required=True)
        if not lo < hi:
            raise ValueError(f"{self.where}.{key}: expected [min, max] with min < max, got {[lo, hi]}")
        return lo, hi

    def string(self, key, default=None, *, required=False) -> str:
        v = self._get(key, default, required)
        if not isinstance(v, str):
            raise ValueError(f"{self.where}.{key}: expected a string, got {v!r}")
        return v

    def texture(self, key="texture") -> Path:
        rel = self.string(key, required=True)
        path = (self.base_dir / rel).resolve()
        if not path.is_file():
            raise FileNotFoundError(f"{self.where}.{key}: texture file not found: {rel!r} (resolved to {path})")
        return path

    def check_unknown(self) -> None:
        """Programming check: every allowed key was read by the parser."""
        assert set(self.table) <= self.used, (self.where, set(self.table) - self.used)


_GROUND_KEYS = ("texture", "scale_m_px", "tint_bgr", "slope_north", "slope_east", "altitude_m")
_PATCH_KEYS = ("texture", "scale_m_px", "north_m", "east_m", "tint_bgr")
_COMMON_OBSTACLE_KEYS = ("type", "north_m", "east_m", "height_m", "base_m", "texture", "scale_m_px", "tint_bgr")
_OBSTACLE_KEYS = {
    "box": _COMMON_OBSTACLE_KEYS + ("size_m", "yaw_deg"),
    "cylinder": _COMMON_OBSTACLE_KEYS + ("radius_m",),
}
_LIGHTING_KEYS = ("gain", "ambient", "sun_elevation_deg", "sun_azimuth_deg", "noise_std", "background_bgr")
_TOP_KEYS = ("name", "description", "ground", "patches", "obstacles", "lighting")


def _ground(t: _Fields) -> GroundSpec:
    g = GroundSpec(
        texture=t.texture(),
        scale_m_px=t.number("scale_m_px", required=True, lo=0.0, lo_open=True),
        tint_bgr=t.numbers("tint_bgr", 3, (1.0, 1.0, 1.0), lo=0.0),
        slope_north=t.number("slope_north", 0.0, lo=-2.0, hi=2.0),
        slope_east=t.number("slope_east", 0.0, lo=-2.0, hi=2.0),
        altitude_m=t.number("altitude_m", 0.0),
    )
    t.check_unknown()
    return g


def _patch(t: _Fields) -> Patch:
    p = Patch(
        texture=t.texture(),
        scale_m_px=t.number("scale_m_px", required=True, lo=0.0, lo_open=True),
        north_m=t.range("north_m"),
        east_m=t.range("east_m"),
        tint_bgr=t.numbers("tint_bgr", 3, (1.0, 1.0, 1.0), lo=0.0),
    )
    t.check_unknown()
    return p


def _obstacle(table: Any, where: str, base_dir: Path) -> Obstacle:
    kind = table.get("type") if isinstance(table, dict) else None
    if not isinstance(kind, str) or kind not in _OBSTACLE_KEYS:
        raise ValueError(f"{where}.type: expected 'box' or 'cylinder', got {kind!r}")
    t = _Fields(table, where, base_dir, _OBSTACLE_KEYS[kind])
    t.string("type", required=True)
    common = dict(
        north_m=t.number("north_m", required=True),
        east_m=t.number("east_m", required=True),
        height_m=t.number("height_m", required=True, lo=0.0, lo_open=True),
        base_m=t.number("base_m", 0.0, lo=0.0),
        texture=t.texture(),
        scale_m_px=t.number("scale_m_px", required=True, lo=0.0, lo_open=True),
        tint_bgr=t.numbers("tint_bgr", 3, (1.0, 1.0, 1.0), lo=0.0),
    )
    if common["base_m"] >= common["height_m"]:
        raise ValueError(f"{t.where}: base_m={common['base_m']} must be < height_m={common['height_m']}")
    if kind == "box":
        ob: Obstacle = Box(
            size_m=t.numbers("size_m", 2, required=True, lo=0.0, lo_open=True),
            yaw_deg=t.number("yaw_deg", 0.0),
            **common,
        )
    else:
        ob = Cylinder(radius_m=t.number("radius_m", required=True, lo=0.0, lo_open=True), **common)
    t.check_unknown()
    return ob


def _lighting(t: _Fields) -> Lighting:
    bg = t.numbers("background_bgr", 3, (200, 180, 160), lo=0.0)
    if any(x > 255 for x in bg):
        raise ValueError(f"{t.where}.background_bgr: values must be in [0, 255], got {list(bg)}")
    li = Lighting(
        gain=t.number("gain", 1.0, lo=0.0, lo_open=True),
        ambient=t.number("ambient", 0.4, lo=0.0, hi=1.0),
        sun_elevation_deg=t.number("sun_elevation_deg", 55.0, lo=0.0, hi=90.0),
        sun_azimuth_deg=t.number("sun_azimuth_deg", 135.0),
        noise_std=t.number("noise_std", 1.5, lo=0.0),
        background_bgr=tuple(int(round(x)) for x in bg),
    )
    t.check_unknown()
    return li


def _table_list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise ValueError(f"{where}: expected an array of tables ([[{where}]]), got {type(value).__name__}")
    return value


def parse_scenario(data: dict, base_dir: Path | str, *, source_path: Path | None = None, where: str = "scenario") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML mapping; textures resolve against ``base_dir``.

    Raises ``ValueError`` naming the offending key on malformed input, ``FileNotFoundError`` for a
    missing texture.
    """
    top = _Fields(data, where, Path(base_dir), _TOP_KEYS)
    name = top.string("name", required=True)
    description = top.string("description", "")
    ground = _ground(_Fields(top._get("ground", None, True), f"{where}: ground", top.base_dir, _GROUND_KEYS))
    patches = tuple(
        _patch(_Fields(p, f"{where}: patches[{i}]", top.base_dir, _PATCH_KEYS))
        for i, p in enumerate(_table_list(top._get("patches", [], False), f"{where}: patches"))
    )
    obstacles = tuple(
        _obstacle(o, f"{where}: obstacles[{i}]", top.base_dir)
        for i, o in enumerate(_table_list(top._get("obstacles", [], False), f"{where}: obstacles"))
    )
    lighting = _lighting(_Fields(top._get("lighting", {}, False), f"{where}: lighting", top.base_dir, _LIGHTING_KEYS))
    top.check_unknown()
    return Scenario(name, description, ground, patches, obstacles, lighting, source_path)


def _scenario_dir():
    return resources.files(_PACKAGE).joinpath(*_SCENARIO_DIR)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped as package data, sorted."""
    d = _scenario_dir()
    return sorted(p.name[: -len(".toml")] for p in d.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (e.g. ``"flat_grass"``) or a TOML file by path.

    A string without a path separator or ``.toml`` suffix is a name; anything else is a path.
    """
    s = str(name_or_path)
    is_path = isinstance(name_or_path, Path) or s.endswith(".toml") or "/" in s or "\\" in s
    if is_path:
        path = Path(s).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"scenario file not found: {s}")
    else:
        names = list_scenarios()
        if s not in names:
            raise ValueError(f"unknown scenario {s!r}; available: {', '.join(names)} (or give a path to a .toml file)")
        # Package data may live in a zip; as_file gives a real path while we read it and its textures.
        ref = _scenario_dir().joinpath(s + ".toml")
        with resources.as_file(ref) as p:
            return _load_file(Path(p))
    return _load_file(path.resolve())


def _load_file(path: Path) -> Scenario:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML: {e}") from e
    return parse_scenario(data, path.parent, source_path=path, where=str(path))
