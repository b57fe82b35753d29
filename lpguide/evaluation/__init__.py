"""Scoring a run against the twin's truth sidecar (``DATASET/truth/``): the only room, with the
report's true-edge drawing, that reads the truth, and only to score.

- :mod:`.truth`: the one reader of the sidecar;
- :mod:`.score`: ``metrics.json`` (:func:`score`, :func:`score_run` with the per-frame arrays);
- :mod:`.iou`: the thesis' bone-mask IoU per dynamic frame;
- :mod:`.guidance`: the drawn regions and recommended paths against the true anatomy.

Scoring reuses what the run saved (``estimates.npz``, ``safe_regions.npz``, the MRI surfaces)
and computes each per-frame quantity once. Imports lpguide's pipeline modules; never sim.

Bone masks (the thesis' IoU) are *bone-and-shadow* masks: in each image column, the pixels at and
below the first bone surface. ``iou_before_mean`` / ``iou_after_mean`` compare the mask under the
detected ultrasound edges with the MRI slice's mask (the virtual probe through the segmented MRI at
the estimated ``world_T_mri``), before and after the local optimisation, as the thesis did;
``iou_truth_*`` compare the MRI slice's mask with the true bone mask instead. "Before" is the
global registration alone; "after" is the estimate carried through the local optimisation up to
and including that frame.
"""

from lpguide.evaluation.iou import iou_arrays, iou_per_frame
from lpguide.evaluation.score import Scores, score, score_run
from lpguide.evaluation.truth import Truth, find_truth, read_truth, truth_rows_on_image_grid

__all__ = ["Scores", "Truth", "find_truth", "iou_arrays", "iou_per_frame", "read_truth", "score",
           "score_run", "truth_rows_on_image_grid"]
