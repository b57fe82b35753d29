"""Integrity checks: evidence, independent of the registration's own fit, that a frame may be used.

:mod:`lpguide.integrity.tracking` checks each frame's tracked pose (cuff geometry, units, the time
between the image and its pose) before the pipeline uses it. It imports only :mod:`lpguide`'s
geometry and calibration; the pipeline (and a live loop) call it, never the other way round.

:mod:`lpguide.integrity.reference` takes the probe's poses into a patient reference's frame when
the session has one, with its own checks; :mod:`~lpguide.integrity.anatomy` and
:mod:`~lpguide.integrity.consistency` judge the registration and each frame against the anatomy
and the images; :mod:`~lpguide.integrity.bound` predicts each drawn target's error.
"""

from lpguide.integrity.tracking import (
    TrackingGuard,
    TrackingLimits,
    TrackingReport,
    check_dataset_tracking,
)

__all__ = ["TrackingGuard", "TrackingLimits", "TrackingReport", "check_dataset_tracking"]
