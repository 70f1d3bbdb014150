"""Registration (paper Sec. 4): every photo of a project into one reference image's pixel frame.

Modules, in the order the step runs them (``step.register`` wires them together):

``features``      SIFT extraction (OpenCV's or COLMAP's) and imported-pairs matching with two-view verification
                  (pycolmap)
``database``      the one reader of ``PROJECT/colmap.db``: images, keypoints, verified geometries, inliers
``pairs``         session-aware pair selection, linear in the number of photos (a pure function of the catalog)
``graph``         the alignment graph: homography edges, reference by closeness, shortest-path tree, chaining
``strategies``    the paper's baselines, all-to-one and sequential-session, on the same edges
``bundle``        joint refinement as rotations of one camera (the default model)
``refine``        joint refinement as free homographies (planar scenes from moving positions)
``step``          the ``register`` step: writes ``registration.parquet`` and ``graph/``
``graph_arrays``  the written graph read back as index arrays for drawing, with a cached layout

Examples
--------
>>> from ptl_core.registration import RegistrationOptions, register
>>> result = register("~/balcony.ptl", RegistrationOptions(strategy="graph"))   # doctest: +SKIP
>>> print(result.summary())                                                     # doctest: +SKIP
"""

from .bundle import RotationRefineOptions, RotationRefineReport, refine_rotations
from .features import EXTRACTORS, FeatureOptions, MatchOptions
from .graph import AlignmentGraph, GraphOptions, TreeResult
from .graph_arrays import ForceLayout, GraphArrays, cached_layout, graph_from_tables, load_graph
from .pairs import PairOptions, pairs_for_sessions
from .refine import REFINE_MODELS, RefineOptions, RefineReport, refine_homographies
from .step import RegistrationOptions, RegistrationResult, register
from .strategies import STRATEGIES

__all__ = [
    "EXTRACTORS", "REFINE_MODELS", "STRATEGIES", "AlignmentGraph", "FeatureOptions", "ForceLayout", "GraphArrays",
    "GraphOptions", "MatchOptions", "PairOptions", "RefineOptions", "RefineReport", "RegistrationOptions",
    "RegistrationResult",
    "RotationRefineOptions", "RotationRefineReport", "TreeResult", "cached_layout", "graph_from_tables",
    "load_graph", "pairs_for_sessions", "refine_homographies", "refine_rotations", "register",
]
