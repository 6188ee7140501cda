"""Landing: fusion of the ground maps (maps.py), site choice and the decision state machine."""
from .maps import LandingMaps, footprint_safe, fuse_landing_maps, roughness_belief

__all__ = ["LandingMaps", "footprint_safe", "fuse_landing_maps", "roughness_belief"]
