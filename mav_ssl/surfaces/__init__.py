"""Traversable-surface classification (Low & Manzanera 2010): superpixels, D-Fusion world model,
MRF on the region graph, ground-plane motion cue. See docs/surfaces.md."""
from .features import GaborBank, north_in_image_deg, pixel_features, region_gaussians, region_means
from .gaussians import GaussianSet, kelly_distance, mahalanobis, merge, pairwise_kelly, whitening
from .motion import (FOECheck, MotionCue, foe_check, ground_homography, homography_from_poses, homography_map,
                     motion_cue, patch_similarity, planar_fit_map, track_corners)
from .motion_model import MotionLikelihood, region_truth
from .mrf import MRFProblem, energy, gibbs_anneal, solve_graphcut
from .pipeline import (RegionFrame, SurfaceClassifier, SurfaceMap, SurfaceParams, describe, fit_world_model, labelled_gaussians,
                       mrf_problem)
from .selection import Selection, image_counts, select_annealing, select_parameters, summarise
from .superpixels import RegionGraph, Superpixels, region_graph, segment
from .world_model import GROUND, OBSTACLE, Classification, WorldModel

__all__ = [
    "GaborBank", "north_in_image_deg", "pixel_features", "region_gaussians", "region_means",
    "GaussianSet", "kelly_distance", "mahalanobis", "merge", "pairwise_kelly", "whitening",
    "FOECheck", "MotionCue", "foe_check", "ground_homography", "homography_from_poses", "homography_map",
    "motion_cue", "patch_similarity", "planar_fit_map", "track_corners",
    "MotionLikelihood", "region_truth",
    "MRFProblem", "energy", "gibbs_anneal", "solve_graphcut",
    "RegionFrame", "SurfaceClassifier", "SurfaceMap", "SurfaceParams", "describe", "fit_world_model", "labelled_gaussians",
    "mrf_problem", "Selection", "image_counts", "select_annealing", "select_parameters", "summarise",
    "RegionGraph", "Superpixels", "region_graph", "segment",
    "GROUND", "OBSTACLE", "Classification", "WorldModel",
]
