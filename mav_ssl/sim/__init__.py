"""The simulated world: scenarios (TOML), a ray-cast renderer with ground truth, and flights.

The vision loop never reads the renderer's ground truth; only tests and evaluations do.
"""
from .flight import Flight, add_gyro_noise, make_flight
from .render import RenderResult, Renderer, raycast
from .scenario import Box, Cylinder, GroundSpec, Lighting, Patch, Scenario, list_scenarios, load_scenario

__all__ = [
    "Box",
    "Cylinder",
    "Flight",
    "GroundSpec",
    "Lighting",
    "Patch",
    "RenderResult",
    "Renderer",
    "Scenario",
    "add_gyro_noise",
    "list_scenarios",
    "load_scenario",
    "make_flight",
    "raycast",
]
