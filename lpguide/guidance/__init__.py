"""Needle guidance: the safe insertion region per level, its overlay, and the trust gate."""

from lpguide.guidance.safe_region import (
    GateThresholds,
    GuidanceGate,
    ImagePath,
    ImageRegion,
    SafeRegion,
    WorldPath,
    banner_text,
    compute_safe_region,
    draw_overlay,
    entry_in_image,
    insertion_angles,
    path_in_world,
    precompute_safe_regions,
    project_region,
    project_regions,
    region_in_image,
)

__all__ = [
    "GateThresholds",
    "GuidanceGate",
    "ImagePath",
    "ImageRegion",
    "SafeRegion",
    "WorldPath",
    "banner_text",
    "compute_safe_region",
    "draw_overlay",
    "entry_in_image",
    "insertion_angles",
    "path_in_world",
    "precompute_safe_regions",
    "project_region",
    "project_regions",
    "region_in_image",
]
