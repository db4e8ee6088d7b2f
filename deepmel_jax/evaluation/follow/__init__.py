"""The paper's path-following experiment, one module per part: `loop` (PathTracker.advance per live keyframe,
follow_path over a run), `teach` (the teach run's windows, the teach keyframe choice, relocalization), `fusion` (the
Fusion rules), `monitor` (the IntegrityMonitor: the error bound and its updates), `localizers` (the Localizer
interface, the networks and the classical localizer it runs), `sources` (network, baseline and refinement behind one
Source interface), `refined` (the refinement in follow), `follower` (the streaming Follower), `teachmap` (the
TeachMap it follows), `summary` (follow.json's figures, the all-pairs table, figures, trajectories) and `run` (the
offline `follow` and `follow_all`: loops over Follower.step).

The names below are the package's API (deepmel_jax.follow and the demo call follow / follow_all; tests and notebooks
use the rest). It never trains anything.
"""

from ..integrity import LOST, STATUS_NAMES, TRACKING, UNCERTAIN
from .follower import Estimate, Follower
from .fusion import Covariance, Fixed, Fusion, Kalman, Variance, fuse, make_fusion, steady_state_gains, val_rmse
from .localizers import Localizer, network_localizer, variance_scale, vo_steps_and_variance, with_sigma
from .loop import SIGNALS, PathTracker, Step, check_settings, follow_path
from .monitor import IntegrityMonitor
from .run import bound_settings, detection_settings, follow, follow_all
from .sources import RefineCache, refine_stage
from .summary import INITIAL_ESTIMATE, all_pairs_markdown, fmt, pair_row, summarize
from .teach import Route, ground_truth_teach, relocalize, teach_in_first_frame
from .teachmap import TeachMap

__all__ = [
    "INITIAL_ESTIMATE",
    "LOST",
    "SIGNALS",
    "STATUS_NAMES",
    "TRACKING",
    "UNCERTAIN",
    "Covariance",
    "Estimate",
    "Fixed",
    "Follower",
    "Fusion",
    "IntegrityMonitor",
    "Kalman",
    "Localizer",
    "PathTracker",
    "RefineCache",
    "Route",
    "Step",
    "TeachMap",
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
