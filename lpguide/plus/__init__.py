"""PLUS toolkit interchange: sequence files (``.igs.mha``, ``.seq.nrrd``) and device-set XML.

PLUS names a transform ``<From>To<To>``; ``ProbeToTracker`` maps Probe coordinates into Tracker
coordinates, i.e. ``tracker_T_probe`` in this project's ``a_T_b`` notation. Lengths are mm.
"""

from lpguide.plus.device_set import PlusDeviceSet, image_to_probe, read_device_set
from lpguide.plus.sequence import (
    PlusSequence,
    read_metaimage_header,
    read_plus_sequence,
    reorient_to_mf,
    write_plus_sequence,
)

__all__ = [
    "PlusDeviceSet",
    "PlusSequence",
    "image_to_probe",
    "read_device_set",
    "read_metaimage_header",
    "read_plus_sequence",
    "reorient_to_mf",
    "write_plus_sequence",
]
