"""Planning from a patient's own data: read any planning source (:mod:`.sources`), compute or import
the landmarks (:mod:`.markups` for 3D Slicer's point lists), and write the plan folder that Slicer
and the pipeline read (:mod:`.plan`)."""

from lpguide.planning.markups import apply_markups, read_markups, write_markups
from lpguide.planning.plan import (
           Plan,
           TargetPlan,
           format_plan,
           is_plan,
           load_plan,
           make_plan,
           write_plan,
)
from lpguide.planning.sources import PlanningInput, read_planning_source

__all__ = ["Plan", "PlanningInput", "TargetPlan", "apply_markups", "format_plan", "is_plan", "load_plan",
           "make_plan", "read_markups", "read_planning_source", "write_markups", "write_plan"]
