"""The paper's path-following experiment, one module per part: `loop` (PathTracker.advance per live keyframe,
follow_path over a run), `teach` (the teach run's windows, the teach keyframe choice, relocalization), `fusion` (the
Fusion rules), `monitor` (the IntegrityMonitor: the error bound and its updates), `sources` (the network, the
classical baseline and the refinement behind one Localizer interface), `summary` (follow.json's figures, the
all-pairs table, figures, trajectories) and `run` (the offline `follow` and `follow_all` commands).

The names below are the package's API (deepmel_jax.follow and the demo call follow / follow_all; tests and notebooks
use the rest). It never trains anything.
"""

from ..integrity import LOST, STATUS_NAMES, TRACKING, UNCERTAIN
from .fusion import Covariance, Fixed, Fusion, Kalman, Variance, fuse, make_fusion, steady_state_gains, val_rmse
from .loop import SIGNALS, PathTracker, Step, follow_path
from .monitor import IntegrityMonitor
from .run import bound_settings, check_settings, detection_settings, follow, follow_all
from .sources import (
    Localizer,
    RefineCache,
    network_localizer,
    refine_stage,
    variance_scale,
    vo_steps_and_variance,
    with_sigma,
)
from .summary import INITIAL_ESTIMATE, all_pairs_markdown, fmt, pair_row, summarize
from .teach import Route, ground_truth_teach, relocalize, teach_in_first_frame

__all__ = [
    "INITIAL_ESTIMATE",
    "LOST",
    "SIGNALS",
    "STATUS_NAMES",
    "TRACKING",
    "UNCERTAIN",
    "Covariance",
    "Fixed",
    "Fusion",
    "IntegrityMonitor",
    "Kalman",
    "Localizer",
    "PathTracker",
    "RefineCache",
    "Route",
    "Step",
    "Variance",
    "all_pairs_markdown",
    "bound_settings",
    "check_settings",
    "detection_settings",
    "fmt",
    "follow",
    "follow_all",
    "follow_path",
    "fuse",
    "ground_truth_teach",
    "make_fusion",
    "network_localizer",
    "pair_row",
    "refine_stage",
    "relocalize",
    "steady_state_gains",
    "summarize",
    "teach_in_first_frame",
    "val_rmse",
    "variance_scale",
    "vo_steps_and_variance",
    "with_sigma",
]
