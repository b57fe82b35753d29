"""Do detected bone edges land on bright voxels of PLUS's own reconstruction of the same sweep?

Real data, no twin: the PLUS toolkit's ``SpinePhantomFreehand`` tracked sequence (21 frames of a
spine phantom, 820 x 616 px, ``MF`` orientation) and ``SpinePhantomFreehandReconstructed.mha``,
the volume PLUS reconstructed from those frames (0.5 mm voxels, in the ``Reference`` frame). For
every frame, each edge method of :mod:`lpguide.imaging.edges` (except the slow ``thesis_loop``) is
run on the frame as stored (full 820 x 616 px, as the ``edges`` benchmark draws them; PLUS
calibrated and reconstructed the full frame too), and its bone pixels ``(u, v)`` are mapped into
the volume with PLUS's own chain

    reference_T_imagepx = inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe

(``ImageToProbe`` is the device-set XML's affine matrix, mm/px scaling and 2.7 deg of shear
included, applied to pixel indices = pixel centres, exactly as PLUS applied it to build the volume;
``tests/test_plus.py`` checks that the image corners land on the volume's bounds). The volume is
sampled there (trilinear, in voxel index space from the MetaImage ``Offset``, ``ElementSpacing``
and ``TransformMatrix``) and scored against two definitions of "bright", both taken from the
volume itself over its non-zero voxels (zero = not reached by any frame, or black):

- ``otsu``: above the Otsu threshold of the non-zero voxels' intensities;
- ``p90``: above their 90th percentile.

Per method: points, points excluded (outside the volume grid, or for the baselines outside the
frame's B-mode region), fraction on bright voxels (sampled value > threshold), fraction within
1 mm of a bright voxel (the nearest voxel's centre is within 1 mm of a bright voxel's centre:
the edge is placed at the echo's top, and the compounded echo is blurred by the calibration error),
median sampled intensity. Baselines measured the same way on the same frames:

- ``random``: uniform random pixels of the B-mode region below the skin line (the top of the
  B-mode region, where the transducer touches the phantom, plus 1 mm);
- ``same_depth``: for each detected point a random pixel of the same row in the B-mode region
  (as deep as the edge, at a random lateral position);
- ``deeper_3mm`` / ``shallower_3mm``: each detected point moved 3 mm along the image's depth
  axis (+v: into the acoustic shadow; -v: into the tissue above the bone).

Caveat: the volume is compounded from these very frames, so this checks that the edges sit on
echoes and that the transform chain is PLUS's; it is not an independent ground truth. The
agreement of each frame's own pixels with the volume sampled at them is reported beside it
(``frame_volume_agreement``) and so is the fraction of edge points whose own frame pixel is
above the same threshold.

With ``--pictures``: ``docs/plus_reconstruction.jpg`` (slices of the volume with the ``dp``
points of a 2 mm slab around each slice drawn over it).

    lpguide bench --only plus [--quick] [--pictures]
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu

from experiments.bench.core import Context, Row
from lpguide.geometry.transforms import apply, compose, invert
from lpguide.imaging.edges import METHODS
from lpguide.paths import REPO_ROOT, shared_data_dir
from lpguide.plus.device_set import image_to_probe, read_device_set
from lpguide.plus.sequence import read_metaimage_header, read_plus_sequence, reorient_to_mf

ROOT = REPO_ROOT
PLUS_DIR = shared_data_dir() / "plus-spine-us"
SEQ_FILE = "SpinePhantomFreehand.igs.mha"
XML_FILE = "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
RECON_FILE = "SpinePhantomFreehandReconstructed.mha"

SKIN_MARGIN_MM = 1.0
SHIFT_MM = 3.0
NEAR_MM = 1.0
RANDOM_PER_FRAME = 1000
SLAB_MM = 1.0
COLORS = {"thesis": (0, 0, 255), "dp": (0, 255, 255), "canny": (255, 0, 255),
          "threshold": (255, 160, 0)}


def edge_methods() -> list[str]:
    """Every registered edge method except the per-pixel-loop reference ``thesis_loop``."""
    return [m for m in METHODS if m != "thesis_loop"]


# --------------------------------------------------------------------------------------------------
# Data


@dataclass
class Volume:
    """A scalar volume on a regular grid (MetaImage conventions).

    Attributes
    ----------
    array : (Z, Y, X) float32
        Voxel values; ``array[k, j, i]`` is voxel index ``(i, j, k)``.
    origin_mm : (3,)
        Position of voxel ``(0, 0, 0)``'s centre (``Offset``), mm.
    spacing_mm : (3,)
        ``ElementSpacing`` along i, j, k, mm.
    direction : (3, 3)
        ``TransformMatrix`` as ITK reads it: column c is the direction of index axis c.
    """

    array: np.ndarray
    origin_mm: np.ndarray
    spacing_mm: np.ndarray
    direction: np.ndarray

    def index_of(self, points_mm: np.ndarray) -> np.ndarray:
        """Continuous voxel index ``(i, j, k)`` of points given in the volume's frame, mm."""
        p = np.asarray(points_mm, float) - self.origin_mm
        return (p @ self.direction) / self.spacing_mm  # D^-1 = D^T (orthonormal)

    def point_of(self, index: np.ndarray) -> np.ndarray:
        """Position, mm, of continuous voxel index ``(i, j, k)``."""
        return (np.asarray(index, float) * self.spacing_mm) @ self.direction.T + self.origin_mm

    def inside(self, index: np.ndarray) -> np.ndarray:
        """True where the index lies within the grid of voxel centres (trilinear is defined)."""
        hi = np.array(self.array.shape[::-1]) - 1
        return np.all((index >= 0) & (index <= hi), axis=-1)

    def sample(self, index: np.ndarray, order: int = 1, array: np.ndarray | None = None):
        """Values at continuous indices ``(N, 3)`` (``order`` 1 trilinear, 0 nearest)."""
        a = self.array if array is None else array
        idx = np.asarray(index, float)
        if idx.size == 0:
            return np.zeros(0)
        return ndimage.map_coordinates(a, idx[:, ::-1].T, order=order, mode="nearest")


def read_volume(path: Path) -> Volume:
    """Read a MetaImage volume with SimpleITK (the repo's reader checks its header agrees)."""
    import SimpleITK as sitk

    img = sitk.ReadImage(str(path))
    vol = Volume(sitk.GetArrayFromImage(img).astype(np.float32), np.array(img.GetOrigin()),
                 np.array(img.GetSpacing()), np.array(img.GetDirection()).reshape(3, 3))
    hdr = read_metaimage_header(path)
    assert np.allclose(vol.origin_mm, np.array(hdr["Offset"].split(), float), atol=1e-4)
    assert np.allclose(vol.spacing_mm, np.array(hdr["ElementSpacing"].split(), float))
    assert vol.array.shape[::-1] == tuple(int(x) for x in hdr["DimSize"].split())
    return vol


@dataclass
class SpineData:
    """Frames, their transforms into the reconstruction and the reconstruction itself."""

    images: np.ndarray  # (N, H, W) uint8, MF orientation
    ref_T_imagepx: np.ndarray  # (N, 4, 4), pixel index (u, v, 0) -> Reference mm (affine)
    spacing_mm: tuple[float, float]  # (su, sv) mm/px
    volume: Volume
    region: np.ndarray  # (H, W) bool: the B-mode region (non-zero in some frame)
    skin_row: np.ndarray  # (W,) first row below the skin line per column (H where no region)
    files: dict[str, str]


def ref_T_imagepx_chain(seq, xml: Path) -> np.ndarray:
    """``inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe`` per frame (N, 4, 4)."""
    probe_T_imagepx = read_device_set(xml).transforms[("Image", "Probe")]
    ref_T_tracker = invert(seq.transforms["ReferenceToTracker"])
    return compose(ref_T_tracker, seq.transforms["ProbeToTracker"], probe_T_imagepx)


def load(data_dir: Path = PLUS_DIR) -> SpineData:
    """Read the sequence, its calibration and PLUS's reconstruction."""
    seq = read_plus_sequence(data_dir / SEQ_FILE)
    images = np.asarray(reorient_to_mf(seq.images, seq.orientation))
    if images.ndim == 4:
        images = images[..., 0]
    _, spacing = image_to_probe(data_dir / XML_FILE)
    region = images.max(axis=0) > 0
    H = images.shape[1]
    top = np.where(region.any(0), np.argmax(region, axis=0), H)
    skin = np.minimum(top + int(np.ceil(SKIN_MARGIN_MM / spacing[1])), H)
    return SpineData(images=np.ascontiguousarray(images, np.uint8),
                     ref_T_imagepx=ref_T_imagepx_chain(seq, data_dir / XML_FILE),
                     spacing_mm=(float(spacing[0]), float(spacing[1])),
                     volume=read_volume(data_dir / RECON_FILE), region=region, skin_row=skin,
                     files={"sequence": SEQ_FILE, "device_set": XML_FILE,
                            "reconstruction": RECON_FILE, "folder": str(data_dir)})


# --------------------------------------------------------------------------------------------------
# Bright voxels


@dataclass
class Bright:
    """One definition of "bright": its threshold and the distance of each voxel to a bright one."""

    name: str
    threshold: float
    definition: str
    distance_mm: np.ndarray  # (Z, Y, X): distance from each voxel centre to a bright voxel's


def bright_definitions(vol: Volume) -> list[Bright]:
    """``otsu`` and ``p90`` of the volume's non-zero voxels."""
    nz = vol.array[vol.array > 0]
    defs = [("otsu", float(threshold_otsu(nz)),
             "value > Otsu threshold (skimage.filters.threshold_otsu) of the non-zero voxels"),
            ("p90", float(np.percentile(nz, 90)), "value > 90th percentile of the non-zero voxels")]
    out = []
    for name, t, text in defs:
        mask = vol.array > t
        dist = ndimage.distance_transform_edt(~mask, sampling=vol.spacing_mm[::-1])
        out.append(Bright(name, float(t), text, dist.astype(np.float32)))
    return out


# --------------------------------------------------------------------------------------------------
# Measurement


@dataclass
class PointSet:
    """Pixels ``(u, v)`` of frames, with the frame index of each."""

    uv: np.ndarray  # (N, 2) px
    frame: np.ndarray  # (N,) int

    @staticmethod
    def empty() -> PointSet:
        return PointSet(np.zeros((0, 2)), np.zeros(0, int))

    def __add__(self, other: PointSet) -> PointSet:
        return PointSet(np.vstack([self.uv, other.uv]), np.concatenate([self.frame, other.frame]))


def to_reference(data: SpineData, pts: PointSet, ref_T_imagepx: np.ndarray | None = None):
    """Reference-frame mm of image pixels (each mapped with its own frame's transform)."""
    T = data.ref_T_imagepx if ref_T_imagepx is None else ref_T_imagepx
    p = np.column_stack([pts.uv, np.zeros(len(pts.uv))])
    out = np.zeros((len(p), 3))
    for f in np.unique(pts.frame):
        sel = pts.frame == f
        out[sel] = apply(T[f], p[sel])
    return out


def in_region(data: SpineData, pts: PointSet) -> np.ndarray:
    """True where the nearest pixel lies in the B-mode region, below the skin line."""
    H, W = data.region.shape
    u = np.round(pts.uv[:, 0]).astype(int)
    v = np.round(pts.uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ok[ok] &= data.region[v[ok], u[ok]] & (v[ok] >= data.skin_row[u[ok]])
    return ok


def frame_pixel_values(data: SpineData, pts: PointSet) -> np.ndarray:
    """Each point's own frame pixel value (bilinear)."""
    out = np.zeros(len(pts.uv))
    for f in np.unique(pts.frame):
        sel = pts.frame == f
        out[sel] = ndimage.map_coordinates(data.images[f].astype(np.float32),
                                           pts.uv[sel][:, ::-1].T, order=1, mode="nearest")
    return out


def measure(data: SpineData, pts: PointSet, brights: list[Bright], *, check_region: bool,
            ref_T_imagepx: np.ndarray | None = None) -> dict:
    """Sample the volume at the points and score them against each bright definition."""
    n_in = len(pts.uv)
    keep = in_region(data, pts) if check_region else np.ones(n_in, bool)
    n_out_frame = int((~keep).sum())
    pts = PointSet(pts.uv[keep], pts.frame[keep])
    idx = data.volume.index_of(to_reference(data, pts, ref_T_imagepx))
    inside = data.volume.inside(idx)
    idx = idx[inside]
    pts = PointSet(pts.uv[inside], pts.frame[inside])
    vals = data.volume.sample(idx, order=1)
    nearest = np.round(idx)
    own = frame_pixel_values(data, pts)
    res = {"n_points": n_in, "n_outside_frame_region": n_out_frame,
           "n_outside_volume": int((~inside).sum()), "n_used": len(vals),
           "n_zero_voxel": int(np.sum(vals == 0)),
           "median_intensity": float(np.median(vals)) if len(vals) else None,
           "mean_intensity": float(np.mean(vals)) if len(vals) else None}
    for b in brights:
        d = data.volume.sample(nearest, order=0, array=b.distance_mm)
        res[f"bright_fraction_{b.name}"] = float(np.mean(vals > b.threshold)) if len(vals) else None
        res[f"near_bright_fraction_{b.name}"] = (float(np.mean(d <= NEAR_MM + 1e-6))
                                                 if len(vals) else None)
        res[f"frame_pixel_bright_fraction_{b.name}"] = (float(np.mean(own > b.threshold))
                                                        if len(vals) else None)
    return res


def detect(data: SpineData, method: str, frames: list[int]) -> tuple[PointSet, float]:
    """Run one edge method on the frames; returns its points and the mean ms per frame."""
    pts = PointSet.empty()
    t0 = time.perf_counter()
    for f in frames:
        r = METHODS[method](data.images[f], data.spacing_mm)
        pts = pts + PointSet(np.asarray(r.points_uv, float), np.full(len(r.points_uv), f))
    return pts, 1e3 * (time.perf_counter() - t0) / max(1, len(frames))


def shifted(pts: PointSet, data: SpineData, mm: float) -> PointSet:
    """The points moved ``mm`` along the image's depth axis (+v deeper)."""
    return PointSet(pts.uv + [0.0, mm / data.spacing_mm[1]], pts.frame.copy())


def random_below_skin(data: SpineData, frames: list[int], per_frame: int,
                      rng: np.random.Generator) -> PointSet:
    """Uniform random pixel centres of the B-mode region below the skin line, per frame."""
    H, W = data.region.shape
    ok = data.region & (np.arange(H)[:, None] >= data.skin_row[None, :])
    vv, uu = np.nonzero(ok)
    out = PointSet.empty()
    for f in frames:
        k = rng.integers(0, len(uu), per_frame)
        out = out + PointSet(np.column_stack([uu[k], vv[k]]).astype(float), np.full(per_frame, f))
    return out


def random_same_depth(pts: PointSet, data: SpineData, rng: np.random.Generator) -> PointSet:
    """For each point a random pixel of the B-mode region on the same (nearest) row."""
    H = data.region.shape[0]
    v = np.clip(np.round(pts.uv[:, 1]).astype(int), 0, H - 1)
    u = np.empty(len(v))
    for row in np.unique(v):
        cols = np.flatnonzero(data.region[row])
        sel = v == row
        u[sel] = rng.choice(cols, sel.sum()) if cols.size else np.nan
    ok = np.isfinite(u)
    return PointSet(np.column_stack([u[ok], pts.uv[ok, 1]]), pts.frame[ok])


def frame_volume_agreement(data: SpineData, frames: list[int], rng: np.random.Generator,
                           per_frame: int = 2000, ref_T_imagepx: np.ndarray | None = None) -> dict:
    """Correlation between frame pixels and the volume sampled at them (chain check)."""
    pts = random_below_skin(data, frames, per_frame, rng)
    idx = data.volume.index_of(to_reference(data, pts, ref_T_imagepx))
    inside = data.volume.inside(idx)
    vol = data.volume.sample(idx[inside])
    own = frame_pixel_values(data, PointSet(pts.uv[inside], pts.frame[inside]))
    return {"pixels": int(inside.sum()), "pearson_r": float(np.corrcoef(own, vol)[0, 1]),
            "median_abs_difference": float(np.median(np.abs(own - vol)))}


def evaluate(data: SpineData, frames: list[int], methods: list[str], *, seed: int = 0,
             ref_T_imagepx: np.ndarray | None = None, brights: list[Bright] | None = None) -> dict:
    """All measurements of the benchmark on ``frames`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    brights = bright_definitions(data.volume) if brights is None else brights
    kw = {"ref_T_imagepx": ref_T_imagepx}
    out: dict = {"methods": {}, "timing_ms_per_frame": {}}
    for m in methods:
        pts, ms = detect(data, m, frames)
        out["timing_ms_per_frame"][m] = ms
        out["methods"][m] = {
            "edge": measure(data, pts, brights, check_region=False, **kw),
            "deeper_3mm": measure(data, shifted(pts, data, SHIFT_MM), brights, check_region=True,
                                  **kw),
            "shallower_3mm": measure(data, shifted(pts, data, -SHIFT_MM), brights,
                                     check_region=True, **kw),
            "same_depth": measure(data, random_same_depth(pts, data, rng), brights,
                                  check_region=True, **kw),
        }
    out["random"] = measure(data, random_below_skin(data, frames, RANDOM_PER_FRAME, rng), brights,
                            check_region=True, **kw)
    out["frame_volume_agreement"] = frame_volume_agreement(data, frames, rng, **kw)
    out["bright"] = {b.name: {"threshold": b.threshold, "definition": b.definition,
                              "volume_fraction_of_nonzero": float(
                                  np.mean(data.volume.array[data.volume.array > 0] > b.threshold))}
                     for b in brights}
    return out


# --------------------------------------------------------------------------------------------------
# Report


def _gray(slice2d: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.clip(slice2d, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def _label(pic: np.ndarray, text: str) -> None:
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    w = cv2.getTextSize(text, font, scale, 1)[0][0]
    cv2.rectangle(pic, (0, 0), (w + 6, 16), (0, 0, 0), -1)
    cv2.putText(pic, text, (3, 12), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def picture(data: SpineData, pts: PointSet, method: str = "dp", zoom: int = 3) -> np.ndarray:
    """Three slices across the sweep (x-z) and three along it (y-z) with the method's points.

    Depth (the volume's z axis, about the images' +v) runs down in every panel; across the
    sweep x runs right (the images' u runs along -x, so these are mirrored B-mode frames),
    along it y runs right. Points within ``SLAB_MM`` of a slice are drawn on it.
    """
    vol = data.volume
    idx = vol.index_of(to_reference(data, pts))
    idx = idx[vol.inside(idx)]
    Z, Y, X = vol.array.shape
    slab = SLAB_MM / vol.spacing_mm
    color = COLORS.get(method, (0, 255, 255))
    rows = []
    for axis, n in ((1, Y), (0, X)):  # 1: slice at fixed j (y); 0: fixed i (x)
        panels = []
        for frac in (0.3, 0.5, 0.7):
            c = int(round(frac * (n - 1)))
            if axis == 1:
                img, sel, cols = vol.array[:, c, :], np.abs(idx[:, 1] - c) <= slab[1], idx[:, 0]
            else:
                img, sel, cols = vol.array[:, :, c], np.abs(idx[:, 0] - c) <= slab[0], idx[:, 1]
            pic = cv2.resize(_gray(img), None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
            for x, z in zip(cols[sel], idx[sel, 2]):
                cv2.circle(pic, (int(round((x + 0.5) * zoom)), int(round((z + 0.5) * zoom))), 1,
                           color, -1)
            pos = vol.point_of(np.array([c if axis == 0 else 0, c if axis == 1 else 0, 0]))
            coord = pos[0] if axis == 0 else pos[1]
            _label(pic, f"{'x' if axis == 0 else 'y'} = {coord:.1f} mm: {sel.sum()} {method} pts")
            panels.append(pic)
        rows.append(np.hstack([p for p in panels]))
    wmax = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, wmax - r.shape[1]), (0, 0))) for r in rows]
    return np.vstack(rows)


def bench_plus(ctx: Context) -> tuple[list[Row], dict]:
    """Each detector's bone points through PLUS's chain onto PLUS's reconstruction, beside the
    random, same-depth and shifted baselines."""
    every = ctx.size("plus_every")
    t0 = time.perf_counter()
    data = load(PLUS_DIR)
    t_load = time.perf_counter() - t0
    frames = list(range(0, len(data.images), max(1, every)))
    methods = edge_methods()
    t1 = time.perf_counter()
    res = evaluate(data, frames, methods, seed=ctx.seed)
    t_eval = time.perf_counter() - t1
    vol = data.volume
    rand = res["random"]["bright_fraction_otsu"]
    rows = []
    for m, rs in res["methods"].items():
        rows.append(Row("plus", f"{m}: points on bright voxels (Otsu)", rs["edge"]["bright_fraction_otsu"],
                        "", "random pixels below the skin", rand, higher_is_better=True,
                        n=rs["edge"]["n_used"]))
        if "deeper_3mm" in rs:
            rows.append(Row("plus", f"{m}: the same points 3 mm deeper",
                            rs["deeper_3mm"]["bright_fraction_otsu"], "", n=rs["deeper_3mm"]["n_used"]))
    out = {
        "data": data.files, "frames": frames, "frames_every": every, "seed": ctx.seed,
        "image_shape_px": list(data.images.shape[1:]), "pixel_spacing_mm": list(data.spacing_mm),
        "volume": {"size_voxels": list(vol.array.shape[::-1]), "spacing_mm": vol.spacing_mm.tolist(),
                   "origin_mm": vol.origin_mm.tolist(), "direction": vol.direction.tolist(),
                   "nonzero_fraction": float(np.mean(vol.array > 0))},
        "chain": "reference_T_imagepx = inv(ReferenceToTracker) @ ProbeToTracker @ ImageToProbe "
                 "(PLUS's affine calibration, pixel index = pixel centre)",
        "sampling": "trilinear in voxel index space; points outside the grid of voxel centres "
                    "excluded (n_outside_volume)",
        "definitions": DEFINITIONS,
        "edge_input": "each frame as stored (820 x 616, MF), no crop, as the edges benchmark",
        **res,
        "timing_s": {"load": t_load, "evaluate": t_eval},
    }
    if ctx.pictures:
        pts, _ = detect(data, "dp", frames)
        path = ROOT / "docs" / "plus_reconstruction.jpg"
        cv2.imwrite(str(path), picture(data, pts, "dp"), [cv2.IMWRITE_JPEG_QUALITY, 88])
        out["picture"] = {"file": "docs/plus_reconstruction.jpg", "slab_mm": SLAB_MM, "method": "dp"}
    out["timing_s"]["total"] = time.perf_counter() - t0
    return rows, out


DEFINITIONS = {
    "bright_fraction_<def>": "fraction of used points whose sampled value is > the "
                             "definition's threshold",
    "near_bright_fraction_<def>": f"fraction whose nearest voxel is within {NEAR_MM} mm "
                                  "(centre to centre) of a bright voxel",
    "frame_pixel_bright_fraction_<def>": "fraction whose own frame pixel (bilinear) is > "
                                         "the threshold (the volume is made of these frames)",
    "skin_line": f"top row of the B-mode region (pixels non-zero in some frame) + "
                 f"{SKIN_MARGIN_MM} mm, per column",
    "random": f"{RANDOM_PER_FRAME} uniform random pixels per frame of the B-mode region "
              "below the skin line",
    "same_depth": "per detected point a random B-mode-region pixel on the same row",
    "deeper_3mm / shallower_3mm": f"detected points moved {SHIFT_MM} mm along +v / -v; "
                                  "those leaving the region below the skin line excluded "
                                  "(n_outside_frame_region)",
    "n_zero_voxel": "used points whose sampled value is 0 (not reached, or black)",
}
