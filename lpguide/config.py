"""The pipeline's settings, in one place: :class:`PipelineConfig` and its sections.

Every number the pipeline decides with lives here or in a section declared with
:func:`lpguide.settings.setting` (its documentation and allowed range):

- ``edge_method``, ``registration``, ``local_optimisation``: the methods; ``landmark_capture``:
  what a landmark capture measures;
- ``icp`` (:class:`IcpSettings`): the registration's correspondence distance, fitness fallback,
  surface sampling;
- ``sweep`` (:class:`SweepChecks`): how much of the registration sweep must be usable;
- ``tracking`` (:class:`lpguide.integrity.TrackingLimits`): the tracking checks;
- ``tracker`` (:class:`lpguide.registration.Local6DofConfig`): the 6-DoF filter;
- ``integrity`` (:class:`IntegrityLimits`): the checks that do not trust the fit (anatomy,
  alternative hypotheses, each frame's edges against the MRI);
- ``gate`` (:class:`lpguide.guidance.GateThresholds`): when guidance is withheld.

:func:`pipeline_schema` lists every setting with its default, type, range and documentation;
the scenario schema (``sim/scenario.py``) builds its ``pipeline.*`` keys from it, so that
``lpguide scenario defaults`` documents them and a scenario (or ``lpguide process --config``) sets
any of them, while the settings stay the pipeline's own (the twin does not define them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from lpguide.errors import UsageError
from lpguide.settings import check_settings, setting

__all__ = ["ErrorModel", "GateThresholds", "IcpSettings", "IntegrityLimits", "LANDMARK_CAPTURES", "LOCAL_MODES", "Local6DofConfig", "PipelineConfig",
           "SweepChecks", "TrackingLimits", "load_pipeline_config", "pipeline_schema"]

LOCAL_MODES = ("off", "in-plane", "6dof")
EDGE_METHODS = ("dp", "dp-contrast", "thesis", "thesis_loop", "canny", "threshold")
REGISTRATION_VARIANTS = ("robust", "thesis", "landmark-free")
LANDMARK_CAPTURES = ("skin-contact", "bone-centroid")


@dataclass(frozen=True)
class GateThresholds:
    """When guidance is withheld (every limit inclusive of the good side).

    Attributes
    ----------
    min_fitness : registration fitness (inlier fraction) below this withholds.
    max_rmse_mm : inlier RMSE above this withholds, mm.
    max_frames_without_bone : more consecutive frames without bone edges withhold.
    max_seconds_without_bone : longer without a frame with bone edges withholds, s.
    max_jump_mm : a larger frame-to-frame move of the reference points under ``world_T_mri``, mm.
    max_jump_deg : a larger frame-to-frame rotation of ``world_T_mri``, deg.
    recover_frames : consecutive good frames (with bone edges) needed to show guidance again.
    """

    min_fitness: float = setting(0.5, "registration fitness (inlier fraction) below this withholds",
                                 lo=0, hi=1)
    max_rmse_mm: float = setting(2.0, "registration inlier RMSE above this withholds, mm", lo=0, hi=50)
    max_frames_without_bone: int = setting(10, "more consecutive frames without bone edges withhold",
                                           lo=0, hi=10000)
    max_seconds_without_bone: float = setting(1.0, "longer without a frame with bone edges withholds, s",
                                              lo=0, hi=3600)
    max_jump_mm: float = setting(5.0, "a larger frame-to-frame move of the targets under world_T_mri "
                                      "withholds, mm", lo=0, hi=1000)
    max_jump_deg: float = setting(5.0, "a larger frame-to-frame rotation of world_T_mri withholds, deg",
                                  lo=0, hi=180)
    recover_frames: int = setting(5, "consecutive good frames needed to show guidance again", lo=1, hi=1000)
    max_drift_mm: float = setting(15.0, "the targets moved farther from the registration withhold "
                                        "(re-register), mm", lo=0, hi=1000)
    max_drift_deg: float = setting(10.0, "world_T_mri turned farther from the registration withholds, deg",
                                   lo=0, hi=180)
    max_predicted_error_mm: float = setting(2.0, "a larger predicted 95 % bound on the nearest target's "
                                                 "error withholds, mm", lo=0.01, hi=1000)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.gate")


@dataclass(frozen=True)
class ErrorModel:
    """What the predicted error bound assumes (:mod:`lpguide.integrity.bound`)."""

    calibration_sigma_mm: float | None = setting(
        None, "probe calibration error, translation per axis, mm (null: as the session's calibration "
              "states it, else 0.5)", lo=0, hi=50)
    calibration_sigma_deg: float | None = setting(
        None, "probe calibration error, rotation per axis about the probe face, deg (null: as the "
              "session's calibration states it, else 0.5)", lo=0, hi=30)
    in_plane_sigma_mm: float = setting(0.3, "in-plane error per axis after a frame's in-plane refinement, mm",
                                       lo=0.01, hi=50)
    in_plane_step_share: float = setting(
        0.5, "share of a frame's in-plane refinement step at a target counted as that target's in-plane "
             "error, per axis (one standard deviation): the step is where the filter and the frame's edges "
             "disagree, and either may be the wrong one", lo=0, hi=10)
    sound_speed_sigma: float = setting(
        0.01, "relative error of the scanner's 1540 m/s against the tissue's mean speed of sound along "
              "the beam (one standard deviation): soft tissue runs from about 1450 m/s (fat) to 1580 m/s "
              "(muscle) (Duck 1990, Physical Properties of Tissue; ICRU Report 61, 1998), so the image is "
              "stretched or squeezed in depth by a few percent. A frame's in-plane refinement, a rigid fit "
              "to its edges, cannot take a stretch up: each target is off by about this share of its "
              "distance from the edges' centroid, per in-plane axis. On 15 mm of fat at 1450 m/s over "
              "muscle at 1580 m/s (the safety matrix's sound-speed case, real-shape vertebrae) the "
              "in-plane rms z-scores are 1.29-1.33 along the array and 0.99-1.09 in depth at 0.01 with "
              "this prior alone (stretch_frames 0), 0.89-0.91 and 0.71-0.82 at 0.02, which costs the "
              "default twin most of its availability; at 0.01 with the stretch the frames measure "
              "(stretch_frames 20) 0.84-0.91 and 0.66-0.84, and the default twin keeps its availability "
              "(README, 'Is the bound honest, axis by axis?'); 0: the speed is known, as on a phantom of "
              "known speed", lo=0, hi=0.2)
    stretch_frames: int = setting(
        20, "recent frames whose edges' measured stretch in depth against the MRI (a depth scale "
            "fitted beside the in-plane refinement's rigid motion) is pooled, as their median, into "
            "the speed-of-sound term: the stretch beyond the median's standard error joins "
            "sound_speed_sigma in quadrature, so a session whose tissue is measurably slower or faster "
            "than 1540 m/s is known less well than the prior says (the targets are not moved by it: a "
            "fat layer's offset in depth would then move them the wrong way); 0: the prior alone",
        lo=0, hi=1000)
    marker_sigma_mm: float | None = setting(
        None, "tracker noise per marker and axis, mm (null: from the data's marker distances, else 0.2)",
        lo=0.001, hi=50)
    jitter_frames: int = setting(8, "frames over which the drawn estimate's frame-to-frame jitter is "
                                    "measured and added to the bound: along the frame's normal as the "
                                    "frames that saw that direction measured it (else all of it), in its "
                                    "plane all of it unless the frame's in-plane refinement placed the "
                                    "targets (then its step counts instead; 0: not added)",
                                 lo=0, hi=1000)
    drift_settle_s: float = setting(
        10.0, "the patient's drift (carried on along a frame's normal while no frame sees that "
              "direction) is measured from where the estimate stood this long after the registration, "
              "over at least this long: the first frames' step corrects the registration and is not a "
              "drift (until then: the whole move since the registration), s", lo=0, hi=3600)
    unseen_move_share: float = setting(
        1.0, "share of the estimate's move along a frame's normal, since a frame (or the registration's "
             "sweep) last saw that direction, that counts as one standard deviation of the error out of "
             "the plane: sagittal frames place the spine laterally only through its shape, so a bias in "
             "what they see (the speed of sound, a calibration error) moves the estimate sideways unseen "
             "(0: not counted)", lo=0, hi=10)
    erode: bool = setting(True, "draw only the paths that stay clear of bone under the predicted error")
    split_sweep: bool = setting(True, "register the sweep's halves on their own: their difference joins the "
                                      "registration's prior and sets the least motion rate the filter allows for")
    deformation_sigma: bool = setting(True, "when the guidance draws with the MRI deformed per vertebra, each "
                                            "target's move from the rigid registration counts as one standard "
                                            "deviation of its error (from a one-way sweep, patient motion during "
                                            "it deforms a rigid spine just as a posture change does)")

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.error_model")


@dataclass(frozen=True)
class IntegrityLimits:
    """The integrity checks that do not trust the registration's fit (:mod:`lpguide.integrity`)."""

    max_probe_tilt_deg: float = setting(60.0, "largest angle between the probe's beam (reversed) and the "
                                              "registered spine's posterior, deg", lo=1, hi=180)
    max_skin_gap_mm: float = setting(10.0, "largest distance from the probe face to the registered MRI "
                                           "skin, mm", lo=0.5, hi=500)
    max_cranial_angle_deg: float = setting(45.0, "largest angle between the captured and the registered "
                                                 "cranial direction, deg", lo=1, hi=180)
    max_landmark_rms_mm: float = setting(15.0, "largest RMS distance of the landmark captures from their "
                                               "registered MRI points, mm: past it the registration and "
                                               "the captures name different places (measured on the twin, "
                                               "captures on the skin: up to 5.4 mm with every error source, "
                                               "7.5-9.7 mm with the spine flexed 8 deg per level, 42-57 mm "
                                               "for registrations a level off)", lo=1, hi=500)
    alternatives: bool = setting(True, "refine and score alternative hypotheses (rolls, flip, one-level "
                                       "shifts) of the registration")
    take_better_alternative: bool = setting(True, "a robust registration takes a distinct hypothesis the "
                                                  "landmarks do not rule out when it fits clearly better, "
                                                  "and is verified again")
    alternative_roll_deg: float = setting(20.0, "roll (each way) of the rolled hypotheses, deg", lo=1, hi=90)
    alternative_margin: float = setting(0.05, "a distinct hypothesis whose score is within this of the "
                                              "registration's makes it ambiguous (fraction of the sweep)",
                                        lo=0, hi=1)
    alternative_score_mm: float = setting(2.0, "a sweep point within this of the MRI surface counts to a "
                                               "hypothesis' score, mm", lo=0.1, hi=20)
    min_separation_mm: float = setting(2.0, "hypotheses whose targets differ less are the same answer, mm",
                                       lo=0, hi=100)
    consistency_tol_mm: float = setting(1.5, "a detected edge and the MRI's bone in the image plane agree "
                                             "within this depth, mm", lo=0.1, hi=20)
    min_explained_edges: float = setting(0.5, "smallest fraction of the frame's detected edge columns the "
                                              "MRI's bone explains", lo=0, hi=1)
    min_explained_bone: float = setting(0.4, "smallest fraction of the MRI's bone columns in the image the "
                                             "detected edges explain", lo=0, hi=1)
    min_consistency_columns: int = setting(20, "fewer edge (or MRI bone) columns leave a frame unverified",
                                           lo=1, hi=10000)
    max_surface_offset_mm: float = setting(0.06, "largest mean signed distance of the registered ultrasound "
                                                 "points to the MRI's bone surface, mm: past it the two "
                                                 "disagree on the bone's size (lpguide.integrity.surface; "
                                                 "measured on the twin: within 0.036 mm of zero when the "
                                                 "MRI's bone is right and guidance is shown, +0.084 to "
                                                 "+0.095 mm when the segmentation is 1.2 mm small)",
                                           lo=0.01, hi=10)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.integrity")


@dataclass(frozen=True)
class Local6DofConfig:
    """Settings of :class:`Local6DofTracker` (mm, deg, s).

    The defaults model a patient lying still on the table: the registration is trusted to about
    ``prior_sigma_mm`` / ``prior_sigma_deg``; the patient may creep by a random walk of
    ``process_mm_per_sqrt_s`` / ``process_deg_per_sqrt_s`` (about 0.8 mm and 0.15 deg a minute);
    each bone edge point is good to ``sigma_point_mm`` along the surface normal (edge error,
    segmentation, and the elevation slice's smear together); and every point of a frame shares
    that frame's tracking error, ``pose_sigma_mm`` / ``pose_sigma_deg`` (the marker noise
    levered out to the image), which bounds what a frame can tell however many points it has.
    """

    window_frames: int = setting(4, "frames whose edge points are fitted together", lo=1, hi=100)
    sigma_point_mm: float = setting(1.0, "error of one edge point along the surface normal, mm",
                                    lo=0.01, hi=50)
    pose_sigma_mm: float = setting(0.5, "tracking error a frame's points share, mm", lo=0.001, hi=50)
    pose_sigma_deg: float = setting(0.3, "tracking rotation error a frame's points share, deg",
                                    lo=0.001, hi=30)
    prior_sigma_mm: float = setting(0.5, "trust in the registration, mm (without the sweep's frame "
                                         "count)", lo=0.001, hi=100)
    prior_sigma_deg: float = setting(0.5, "trust in the registration, deg", lo=0.001, hi=90)
    process_mm_per_sqrt_s: float = setting(0.1, "random-walk patient motion, mm per sqrt(s)", lo=0, hi=100)
    process_deg_per_sqrt_s: float = setting(0.02, "random-walk patient rotation, deg per sqrt(s)",
                                            lo=0, hi=10)
    max_corr_mm: float = setting(5.0, "largest point-to-surface match, mm", lo=0.1, hi=100)
    huber_mm: float = setting(1.0, "Huber weight threshold of the residuals, mm", lo=0.01, hi=100)
    iterations: int = setting(8, "Gauss-Newton iterations per frame", lo=1, hi=100)
    column_step: int = setting(4, "use every k-th edge column", lo=1, hi=64)
    gate_chi2: float = setting(22.46, "reject an update whose Mahalanobis norm is above this (chi-square, "
                                      "6 dof; 22.46 = p 0.999)", lo=0.1, hi=1e6)
    lost_after_rejections: int = setting(3, "rejected updates in a row that withhold guidance", lo=1, hi=1000)
    surface_spacing_mm: float = setting(0.5, "spacing of the posterior-visible MRI surface points, mm",
                                        lo=0.05, hi=10)
    surface_tilt_deg: float = setting(25.0, "probe rocking (each way) the visible surface allows for, deg",
                                      lo=0, hi=80)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.tracker")


@dataclass(frozen=True)
class TrackingLimits:
    """Limits of the tracking checks (``None``: derived from the data, see the module docstring).

    Attributes
    ----------
    marker_tolerance_mm : fixed tolerance on each marker distance, mm; None: ``noise_factor`` x
        the distance noise measured in the data, clipped to [min, max].
    min_marker_tolerance_mm, max_marker_tolerance_mm : bounds of the derived tolerance, mm.
    noise_factor : tolerance / distance noise.
    max_pose_offset_ms : largest ``image_time - pose_time`` allowed, ms; None: one tracker
        period + the stated latency + ``clock_slack_ms``.
    clock_slack_ms : allowance for clock jitter on both sides, ms.
    max_scale_error : a cuff more than this fraction larger or smaller than the calibration's
        is a units (or calibration) error for the whole dataset.
    """

    marker_tolerance_mm: float | None = setting(
        None, "fixed tolerance on each cuff marker distance, mm (null: 5x the measured distance "
              "noise, within the min and max)", lo=0.01, hi=100)
    min_marker_tolerance_mm: float = setting(1.0, "lower bound of the derived tolerance, mm", lo=0.01, hi=100)
    max_marker_tolerance_mm: float = setting(5.0, "upper bound of the derived tolerance, mm", lo=0.01, hi=100)
    noise_factor: float = setting(5.0, "derived tolerance / distance noise", lo=0.5, hi=100)
    max_pose_offset_ms: float | None = setting(
        None, "largest image time minus pose time, ms (null: one tracker period + the stated "
              "latency + the slack)", lo=0.001, hi=1e6)
    clock_slack_ms: float = setting(2.0, "clock jitter allowed on both sides, ms", lo=0, hi=1e4)
    max_scale_error: float = setting(0.2, "a cuff this fraction larger or smaller than the calibration's "
                                          "is a units error", lo=0.001, hi=10)
    max_reference_step_mm: float = setting(
        3.0, "the patient reference moving farther between two frames (at the targets) withholds and "
             "counts the move as error: it was bumped, or the patient moved, mm", lo=0.01, hi=1000)
    max_reference_step_deg: float = setting(2.0, "the same for its rotation between two frames, deg",
                                            lo=0.01, hi=180)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.tracking")
        if self.min_marker_tolerance_mm > self.max_marker_tolerance_mm:
            raise UsageError("pipeline.tracking: min_marker_tolerance_mm > max_marker_tolerance_mm")


@dataclass(frozen=True)
class IcpSettings:
    """The registration's ICP (:func:`lpguide.registration.register`)."""

    max_corr_mm: float = setting(3.0, "final ICP correspondence distance, mm", lo=0.1, hi=100)
    min_fitness: float = setting(0.75, "robust variant: below this fitness the landmark-free "
                                       "initialisation is tried too", lo=0, hi=1)
    surface_spacing_mm: float = setting(1.0, "spacing of the MRI surface points matched, mm",
                                        lo=0.1, hi=20)
    per_vertebra: bool = setting(True, "after the rigid registration, refine each vertebra on its own "
                                       "(lpguide.registration.per_vertebra; in registration.json)")
    per_vertebra_apply_mm: float = setting(1.0, "when the per-vertebra registration moves a target farther "
                                                "than this from the rigid one, the guidance draws with the "
                                                "MRI deformed into the per-vertebra shape, mm", lo=0, hi=1000)
    per_vertebra_min_points: int = setting(150, "a vertebra with fewer sweep points takes its neighbours' "
                                                "motion", lo=3, hi=10**6)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.icp")


@dataclass(frozen=True)
class SweepChecks:
    """How much of the registration sweep must be usable before registering."""

    min_usable_frames: int = setting(3, "fewest registration frames with a usable pose", lo=1, hi=10000)
    min_usable_fraction: float = setting(0.1, "smallest fraction of the sweep's frames with a usable "
                                              "pose", lo=0, hi=1)
    min_points: int = setting(50, "fewest bone points in the ultrasound cloud", lo=3, hi=10**7)

    def __post_init__(self) -> None:
        check_settings(self, "pipeline.sweep")


@dataclass(frozen=True)
class PipelineConfig:
    """Every setting of the pipeline (the scenario's ``pipeline`` section maps onto these).

    Checked on construction (:class:`~lpguide.errors.UsageError` naming the setting), so that a
    bad option stops a command before any work. ``edge_method="auto"`` is the default method.
    """

    edge_method: str = setting("dp", "bone edge method (auto = dp)", choices=EDGE_METHODS + ("auto",))
    registration: str = setting("robust", "registration variant (thesis: landmarks + point-to-point "
                                          "ICP; robust: + roll search, point-to-plane Tukey ICP on the "
                                          "visible surface)", choices=REGISTRATION_VARIANTS)
    landmark_capture: str = setting(
        "skin-contact", "what a landmark capture measures (skin-contact: the centre of the probe's "
                        "face, matched to the MRI's skin straight posterior of the alignment centre; "
                        "bone-centroid: the centroid of the capture frames' bone edges, matched to "
                        "the alignment centre: the thesis' way, off by the bone the detector misses)",
        choices=LANDMARK_CAPTURES)
    local_optimisation: str = setting("6dof", "per-frame refinement (in-plane: the thesis' Algorithm 1, "
                                              "carried; 6dof: a filter over a window of frames in 6 DoF, "
                                              "plus each frame's in-plane view)", choices=LOCAL_MODES)
    mri_contrast: str = setting("auto", "where the MRI's bone surface is: auto (measured: "
                                        "lpguide.mri.segment.bone_contrast), bright (the iso-surface at the "
                                        "threshold: bone bright to its surface) or cortex (the outer boundary "
                                        "of the dark shell around bright marrow, a T1-weighted MRI)",
                                choices=("auto", "bright", "cortex"))
    icp: IcpSettings = field(default_factory=IcpSettings)
    sweep: SweepChecks = field(default_factory=SweepChecks)
    tracking: TrackingLimits = field(default_factory=TrackingLimits)
    tracker: Local6DofConfig = field(default_factory=Local6DofConfig)
    integrity: IntegrityLimits = field(default_factory=IntegrityLimits)
    error_model: ErrorModel = field(default_factory=ErrorModel)
    gate: GateThresholds = field(default_factory=GateThresholds)

    def __post_init__(self) -> None:
        if self.edge_method == "auto":
            object.__setattr__(self, "edge_method", "dp")
        check_settings(self, "pipeline")
        for f in dataclasses.fields(self):
            if f.metadata.get("doc") is None and not isinstance(getattr(self, f.name),
                                                                type(f.default_factory())):
                raise UsageError(f"pipeline.{f.name}: expected {type(f.default_factory()).__name__}")

    def to_dict(self) -> dict:
        """JSON-ready settings, nested like the scenario's ``pipeline`` section."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, where: str = "pipeline") -> PipelineConfig:
        """Settings from a nested mapping (the scenario's ``pipeline`` section); missing keys take
        the defaults, an unknown key is a :class:`UsageError` naming it."""
        return _build(cls, d or {}, where)


def _build(cls, d: Mapping[str, Any], where: str):
    if not isinstance(d, Mapping):
        raise UsageError(f"{where}: expected a mapping of settings, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in d if k not in fields]
    if unknown:
        raise UsageError(f"{where}.{unknown[0]}: unknown setting (known: {', '.join(fields)})")
    kw = {}
    for name, value in d.items():
        f = fields[name]
        if f.metadata.get("doc") is None:  # a section
            kw[name] = _build(type(f.default_factory()), value, f"{where}.{name}")
        else:
            kw[name] = value
    return cls(**kw)


def pipeline_schema() -> list[dict[str, Any]]:
    """Every setting: ``key`` (dotted, below ``pipeline``), ``default``, ``type``, ``lo``, ``hi``,
    ``choices``, ``nullable``, ``doc``; sections in declaration order."""
    out: list[dict[str, Any]] = []

    def walk(cls, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            if f.metadata.get("doc") is None:
                walk(type(f.default_factory()), f"{prefix}{f.name}.")
                continue
            m = f.metadata
            default = f.default
            kind = type(default) if default is not None else float
            out.append({"key": prefix + f.name, "default": "auto" if f.name == "edge_method" else default,
                        "type": kind, "lo": m["lo"], "hi": m["hi"], "choices": m["choices"],
                        "nullable": m["nullable"], "doc": m["doc"]})

    walk(PipelineConfig, "")
    return out


def load_pipeline_config(path, overrides: Mapping[str, Any] | None = None) -> PipelineConfig:
    """Settings from a YAML file, then ``overrides`` (dotted keys below ``pipeline``, e.g.
    ``{"tracking.max_pose_offset_ms": 40}``; None values are skipped).

    The file is either a scenario (its ``pipeline`` section is read, the rest ignored) or a bare
    mapping of pipeline settings (``registration: thesis``, ``gate: {recover_frames: 3}``). Keys
    may be dotted as ``lpguide scenario defaults`` prints them, in either form
    (``pipeline.gate.recover_frames: 3`` in a scenario, ``gate.recover_frames: 3`` in a bare
    mapping). A missing or unreadable file is an :class:`~lpguide.errors.InputError`, a bad
    setting a :class:`UsageError` naming the file and the key.
    """
    from pathlib import Path

    import yaml

    from lpguide.errors import InputError

    d: dict = {}
    where = "pipeline"
    if path is not None:
        path = Path(path)
        try:
            raw = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise InputError(path, "no such settings file") from None
        except (OSError, UnicodeDecodeError) as err:
            raise InputError(path, f"cannot read the settings file ({type(err).__name__})") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            raise InputError(path, "not valid YAML" + (f" at line {mark.line + 1}" if mark else "")) from None
        raw = raw or {}
        if not isinstance(raw, dict):
            raise InputError(path, f"expected a mapping of pipeline settings, got {type(raw).__name__}")
        dotted = {k[len("pipeline."):]: v for k, v in raw.items() if str(k).startswith("pipeline.")}
        if "pipeline" in raw or dotted:  # a scenario: its pipeline section, nested or dotted
            d = raw.get("pipeline", {})
            if not isinstance(d, dict):
                raise InputError(path, "pipeline: expected a mapping of settings")
        else:
            d = raw
        where = f"{path}: pipeline"
        d = {**d, **dotted}  # _undot below builds new mappings: the file's are not changed
    # the overrides last, so that they win
    d = _undot({**d, **{k: v for k, v in (overrides or {}).items() if v is not None}}, where)
    return PipelineConfig.from_dict(d, where)


def _undot(d: Mapping, where: str) -> dict:
    """``{"gate.recover_frames": 3}`` as ``{"gate": {"recover_frames": 3}}`` (merged with the nested
    keys); a dotted key below a setting that is not a section is a :class:`UsageError`."""
    out: dict = {}
    for key, value in d.items():
        *head, last = str(key).split(".")
        node = out
        for h in head:
            node = node.setdefault(h, {})
            if not isinstance(node, dict):
                raise UsageError(f"{where}.{h}: expected a mapping of settings")
        if isinstance(value, Mapping):
            value = _undot(value, f"{where}.{key}")
            if isinstance(node.get(last), dict):
                node[last].update(value)
                continue
        node[last] = value
    return out


