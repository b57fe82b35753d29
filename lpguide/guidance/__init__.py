"""Needle guidance: the safe insertion region per level (:mod:`.regions`, once per MRI), its cut
by each image plane (:mod:`.projection`), the overlay drawn for the user (:mod:`.overlay`) and the
trust gate that withholds it (:mod:`.gate`). Imports lpguide's geometry only."""

from lpguide.guidance.gate import GateThresholds, GuidanceGate
from lpguide.guidance.overlay import banner_text, draw_overlay
from lpguide.guidance.projection import (
    ImagePath,
    ImageRegion,
    WorldPath,
    distance_to_view,
    entry_in_image,
    nearest_target,
    path_in_world,
    project_region,
    project_regions,
    region_in_image,
)
from lpguide.guidance.regions import (
    POSTERIOR,
    SafeRegion,
    compute_safe_region,
    insertion_angles,
    load_regions,
    precompute_safe_regions,
    safe_regions_cached,
    save_regions,
)

__all__ = [
    "POSTERIOR",
    "GateThresholds",
    "GuidanceGate",
    "ImagePath",
    "ImageRegion",
    "SafeRegion",
    "WorldPath",
    "banner_text",
    "compute_safe_region",
    "distance_to_view",
    "draw_overlay",
    "entry_in_image",
    "insertion_angles",
    "load_regions",
    "nearest_target",
    "path_in_world",
    "precompute_safe_regions",
    "safe_regions_cached",
    "project_region",
    "project_regions",
    "region_in_image",
    "save_regions",
]
