"""Self-supervised obstacle appearance (Ho et al. 2015 §II-B, III-E, IV): flow teaches, a still image answers.

``TextonDictionary`` (online Kohonen SOM / mini-batch k-means textons, texton distributions),
``LinearRoughnessRegressor`` / ``KNNRoughnessRegressor`` (f(q) ≈ ε*), ``TextonNaiveBayes`` and
``entropy_bits`` (uncertainty), ``roughness_map`` / ``sliding_window_map`` (dense ε̂ maps), and
``AppearanceSSL``, which runs them per frame.  Pure math on numpy arrays: no capture, MAVLink or clocks.
See docs/appearance.md.
"""
from .dense_map import RoughnessMap, roughness_map, sliding_window_map, window_regression
from .online import AppearanceEstimate, AppearanceSSL, TrainingGate, default_dictionary, training_gate
from .regression import KNNRoughnessRegressor, LinearRoughnessRegressor, make_regressor
from .textons import TextonDictionary, TextonGrid, texton_histogram
from .uncertainty import TextonNaiveBayes, binary_entropy_bits, discounted_posterior, entropy_bits, otsu_threshold

__all__ = [
    "AppearanceSSL",
    "AppearanceEstimate",
    "TrainingGate",
    "training_gate",
    "default_dictionary",
    "TextonDictionary",
    "TextonGrid",
    "texton_histogram",
    "LinearRoughnessRegressor",
    "KNNRoughnessRegressor",
    "make_regressor",
    "TextonNaiveBayes",
    "entropy_bits",
    "binary_entropy_bits",
    "discounted_posterior",
    "otsu_threshold",
    "RoughnessMap",
    "roughness_map",
    "sliding_window_map",
    "window_regression",
]
