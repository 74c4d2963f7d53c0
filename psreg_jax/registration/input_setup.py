"""What a registration runs on when the caller gives no flags: model, unit and voxel from the clouds.

    setup = choose_input_setup(source, target)          # InputSetup: model, unit, voxel, counts
    src_m, tgt_m = setup.to_model(source), setup.to_model(target)
    transform = setup.transform_to_input(model_transform)

The rule, from the pair's radius r (farthest point from its centroid, the larger of the two clouds)
and median spacing s, in the input's units:
- a pair that looks normalised -> the `objects` model, as given: one cloud inside the unit ball
  (every point within UNIT_BALL of the origin, as ModelNet's target; the source may be moved) and
  r <= OBJECT_MAX_RADIUS.
- otherwise a scan -> the `scans` model (metres). Its unit is the one of m / cm / mm that puts the
  radius nearest a typical scan's (TYPICAL_SCAN_RADIUS_M) with a plausible spacing; it is
  reported as assumed, with a warning when no unit gives a plausible scan.
- a scan denser than the model's voxel (s < DENSER_THAN * voxel) is voxelised at the model's voxel; one
  with more than MAX_MODEL_POINTS points after that is voxelised coarser until it fits.
`model=`, `unit=`, `voxel_size=` (model units) and `normalize=True` (an object in any unit, moved
into the unit sphere) override the rule.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.io import PointCloudError
from psreg_jax.registration.shipped import cloud_statistics
from psreg_jax.transforms import normalized_frame_transform, to_normalized_frame

OBJECT_MODEL = "objects"
SCAN_MODEL = "scans"
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
OBJECT_MAX_RADIUS = 1.5  # the object models' inputs: radius 0.56-1.22 around their centroid
UNIT_BALL = 1.1  # unit-sphere shapes with the ModelNet protocol's noise (clipped at 0.05)
TYPICAL_SCAN_RADIUS_M = 2.0  # 3DMatch fragments: 2-3 m; tabletop views and rooms either side
PLAUSIBLE_SCAN_RADIUS_M = (0.2, 30.0)
PLAUSIBLE_SPACING_M = (0.0003, 0.3)
MAX_MODEL_POINTS = 50_000  # per cloud, after voxelising (a full 3DMatch fragment: 15k-40k at 2.5 cm)
MIN_MODEL_POINTS = 16
# a cloud voxelised at v has a median nearest-neighbour spacing of 0.4-0.7 v: below 0.35 v it is
# denser than the model's voxel
DENSER_THAN = 0.35


@dataclasses.dataclass(frozen=True)
class CloudStats:
    radius: float
    spacing: float
    points: int

    @classmethod
    def of(cls, points: np.ndarray) -> "CloudStats":
        r, s = cloud_statistics(points)
        return cls(r, s, len(points))


@dataclasses.dataclass(frozen=True)
class InputSetup:
    """How the inputs are turned into the model's: model coordinates = (x - centre) * scale,
    then a voxel grid of `voxel_size` (model units; None: as given)."""

    model: str
    unit: str  # "m" | "cm" | "mm" (scans), "unit sphere" (objects as given), "normalised", "as given"
    unit_assumed: bool  # the unit was inferred from the extent, not given
    scale: float
    centre: tuple[float, float, float]
    voxel_size: float | None
    input_points: tuple[int, int]  # (source, target) as given
    model_points: tuple[int, int]  # after voxelising
    notes: tuple[str, ...] = ()  # warnings: an implausible unit, a cloud sparser than the model's

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] input -> [M, 3] model coordinates (voxelised when the setup says so)."""
        pts = (np.asarray(points, np.float64) - np.asarray(self.centre)) * self.scale
        if self.voxel_size:
            pts = np.asarray(grid_subsample(pts.astype(np.float32), self.voxel_size), np.float64)
        return pts

    def points_to_input(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, np.float64) / self.scale + np.asarray(self.centre)

    def transform_to_input(self, transform: np.ndarray) -> np.ndarray:
        """A transform between model coordinates -> the same motion in input units."""
        return normalized_frame_transform(transform, np.asarray(self.centre), self.scale)

    def transform_to_model(self, transform: np.ndarray) -> np.ndarray:
        return to_normalized_frame(transform, np.asarray(self.centre), self.scale)

    def summary(self) -> str:
        """One line: what was chosen and why."""
        unit = self.unit + (" (assumed from the extent)" if self.unit_assumed else "")
        parts = [f"model {self.model}", f"unit {unit}"]
        if self.voxel_size:
            parts.append(f"voxel {_length(self.voxel_size, self.model)}")
        (si, ti), (sm, tm) = self.input_points, self.model_points
        parts.append(f"points {si:,} / {ti:,}" + (f" -> {sm:,} / {tm:,}" if (si, ti) != (sm, tm) else ""))
        return "setup: " + "; ".join(parts)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["summary"] = self.summary()
        return d


def _length(v: float, model: str) -> str:
    if model == OBJECT_MODEL:
        return f"{v:.3g}"
    return f"{v * 100:.3g} cm" if v < 1 else f"{v:.3g} m"


def guess_unit(radius: float, spacing: float) -> tuple[str, bool]:
    """(unit, plausible) of a scan of this radius / median spacing in unknown units: the unit that
    puts the radius nearest TYPICAL_SCAN_RADIUS_M, spacing outside its plausible range penalised."""

    def cost(factor):
        r, s = radius * factor, max(spacing * factor, 1e-12)
        c = abs(math.log10(r / TYPICAL_SCAN_RADIUS_M))
        c += 0.5 * max(0.0, math.log10(PLAUSIBLE_SPACING_M[0] / s)) + 0.5 * max(0.0, math.log10(s / PLAUSIBLE_SPACING_M[1]))
        return c

    unit = min(UNITS, key=lambda u: cost(UNITS[u]))
    f = UNITS[unit]
    plausible = (PLAUSIBLE_SCAN_RADIUS_M[0] <= radius * f <= PLAUSIBLE_SCAN_RADIUS_M[1]
                 and PLAUSIBLE_SPACING_M[0] <= spacing * f <= PLAUSIBLE_SPACING_M[1])
    return unit, plausible


def _pair_centre_scale(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    centre = np.concatenate([source, target]).mean(0)
    radius = max(np.linalg.norm(source - centre, axis=1).max(), np.linalg.norm(target - centre, axis=1).max())
    return centre, 1.0 / max(float(radius), 1e-12)


def _fit_voxel(clouds, voxel: float, max_points: int | None) -> tuple[float, tuple[int, ...]]:
    """The smallest voxel >= `voxel` (steps of 1.25x) at which every cloud has <= max_points
    (None: `voxel` itself)."""
    while True:
        counts = tuple(len(grid_subsample(c.astype(np.float32), voxel)) for c in clouds)
        if max_points is None or max(counts) <= max_points:
            return voxel, counts
        voxel *= 1.25


def pair_radius(source: np.ndarray, target: np.ndarray) -> float:
    """The larger of the two clouds' radii (farthest point from the centroid)."""
    return float(max(np.linalg.norm(c - c.mean(0), axis=1).max() for c in (source, target)))


def choose_model(source: np.ndarray, target: np.ndarray, *, unit: str | None = None, normalize: bool = False) -> str:
    """The shipped model for a pair given without `model=`: `objects` for a pair in the unit
    sphere (or with normalize), `scans` otherwise (or when a length unit is given)."""
    if normalize:
        return OBJECT_MODEL
    in_ball = min(np.linalg.norm(c, axis=1).max() for c in (source, target)) <= UNIT_BALL
    if unit is None and in_ball and pair_radius(source, target) <= OBJECT_MAX_RADIUS:
        return OBJECT_MODEL
    return SCAN_MODEL


def choose_input_setup(source: np.ndarray, target: np.ndarray, *, model: str, model_voxel: float | None,
                       unit: str | None = None, voxel_size: float | None = None, normalize: bool = False,
                       infer: bool = True, max_points: int = MAX_MODEL_POINTS) -> InputSetup:
    """The setup for registering `source` onto `target` ([N, 3] arrays, already checked) with
    `model` (a shipped model name) whose inputs were voxelised at `model_voxel` (its units; None:
    not voxelised).

    unit / voxel_size (model units) / normalize: the caller's choices, each overriding the rule.
    infer: infer a scan's unit and voxel (False for a checkpoint of unknown units: only what is given).
    """
    if unit is not None and unit not in UNITS:
        raise ValueError(f"unit {unit!r}: give one of {', '.join(UNITS)}")
    if normalize and unit is not None:
        raise ValueError("normalize and unit: give one of them (normalize moves an object into the unit sphere)")
    if voxel_size is not None and not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    src_s, tgt_s = CloudStats.of(source), CloudStats.of(target)
    radius, spacing = max(src_s.radius, tgt_s.radius), min(src_s.spacing, tgt_s.spacing)
    counts_in = (len(source), len(target))
    notes: list[str] = []
    scan_units = infer and model != OBJECT_MODEL and not normalize
    centre, scale, assumed = (0.0, 0.0, 0.0), 1.0, False
    if normalize:
        c, scale = _pair_centre_scale(source, target)
        centre, unit = tuple(float(x) for x in c), "normalised"
    elif unit is not None:
        scale = UNITS[unit]
    elif scan_units:
        if unit is None:
            unit, plausible = guess_unit(radius, spacing)
            assumed = True
            if not plausible:
                notes.append(f"the unit is unclear (radius {radius:.4g}, spacing {spacing:.3g} in the input's units "
                             f"fit no m / cm / mm scan): assumed {unit}; give the unit to override")
        scale = UNITS[unit]
    else:
        unit = "unit sphere" if model == OBJECT_MODEL else "as given"
    scaled = [(np.asarray(p, np.float64) - np.asarray(centre)) * scale for p in (source, target)]
    counts = counts_in
    if voxel_size is None and scan_units and model_voxel:
        if spacing * scale < DENSER_THAN * model_voxel:
            voxel_size = model_voxel
        elif spacing * scale > 3 * model_voxel:
            notes.append(f"the clouds are sparser than the {model!r} model's {_length(model_voxel, model)} voxels "
                         f"(median spacing {_length(spacing * scale, model)}): expect a weaker result")
        if voxel_size is None and max(counts_in) > max_points:
            voxel_size = model_voxel
    if voxel_size is not None:
        fitted, counts = _fit_voxel(scaled, voxel_size, max_points if scan_units else None)
        if fitted > voxel_size:
            notes.append(f"more than {max_points:,} points at {_length(voxel_size, model)}: voxelised at "
                         f"{_length(fitted, model)} instead")
        voxel_size = fitted
    for what, n in zip(("source", "target"), counts):
        if n < MIN_MODEL_POINTS:
            at = f" after voxelising at {_length(voxel_size, model)}" if voxel_size else ""
            raise PointCloudError(f"{what}: {n} points{at}; the model needs at least {MIN_MODEL_POINTS} "
                                  f"(a smaller voxel size, or check the unit)")
    return InputSetup(model, unit, assumed, float(scale), tuple(float(x) for x in centre), voxel_size, counts_in,
                      tuple(int(n) for n in counts), tuple(notes))
