"""The models shipped with the package, chosen by name: `register(..., model="objects")`.

    objects  the default: the demo architecture trained on real CAD shapes (Sweet Home 3D furniture
             and pybullet robot links), objects scaled into the unit sphere, ~717-point crops; its
             prior is the estimate of objects_geotransformer (the paper's two stages)
    scans    scan fragments in metres, 2.5 cm voxels: PSReg trained the paper's way (configs/rooms.py)
             on the rendered rooms and the packaged real scans; its prior is the estimate of
             scans_geotransformer
    scans_geotransformer  its first model: GeoTransformer on the rendered rooms
    objects_geotransformer  the first model: GeoTransformer (no prior) on the same shapes
    demo     `make demo`'s model: 15 minutes on pybullet's procedural blobs; not in the package (the
             weights budget), `make demo` trains it: checkpoint='runs/demo'

Each model's card (`psreg_jax/model/data/<name>.md`) says what it was trained on, how, and what it
scores against FPFH + RANSAC. `Domain` holds the input statistics measured on its training inputs;
`domain_warning` compares a cloud to them and names the shipped model that fits it better.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from psreg_jax.checkpoints import CheckpointError
from psreg_jax.io import median_spacing

DATA_DIR = pathlib.Path(__file__).parents[1] / "model" / "data"
DEFAULT_MODEL = "objects"


@dataclasses.dataclass(frozen=True)
class Domain:
    """What the training inputs looked like, per cloud: the 1st-99th percentile ranges of
    `radius` (farthest point from the centroid) and `spacing` (median nearest-neighbour distance),
    in the model's units."""

    units: str
    radius: tuple[float, float]
    spacing: tuple[float, float]
    radius_slack: float = 2.0  # a warning outside [lo / slack, hi * slack]
    spacing_slack: float = 3.0

    def mismatch(self, radius: float, spacing: float) -> list[str]:
        """Why a cloud of this radius and spacing is outside the domain (empty: inside)."""
        why = []
        lo, hi = self.radius
        if radius < lo / self.radius_slack or radius > hi * self.radius_slack:
            why.append(f"radius {radius:.3g} (trained on {lo:g}-{hi:g})")
        lo, hi = self.spacing
        if spacing < lo / self.spacing_slack or spacing > hi * self.spacing_slack:
            why.append(f"point spacing {spacing:.3g} (trained on {lo:g}-{hi:g})")
        return why


@dataclasses.dataclass(frozen=True)
class ShippedModel:
    name: str
    file: str  # under psreg_jax/model/data/
    summary: str
    domain: Domain
    how_to_get: str = ""  # what to do when the weights are not in the package
    input_voxel: float | None = None  # the voxel its training inputs were voxelised at (None: not voxelised)
    # how `register` runs it, over the config stored with the weights ("prior.select=fitness", ...)
    inference: tuple[str, ...] = ()

    @property
    def path(self) -> pathlib.Path:
        return DATA_DIR / self.file

    @property
    def card(self) -> pathlib.Path:
        return DATA_DIR / f"{self.name}.md"


# Domains measured on the training inputs (experiments/model_domains.py -> experiments/results/model_domains.md):
# objects: 717-point ModelNet-protocol crops of furniture_train + robots_train at p_keep 0.5 and 0.7;
# scans: configs/rooms.py:mix's training draws (1.25 m crops of the rendered rooms and the packaged real scans).
_OBJECTS = Domain("objects centred and scaled into the unit sphere", radius=(0.56, 1.22), spacing=(0.010, 0.054))
_SCANS = Domain("scan fragments in metres, 2.5 cm voxels, about 1.5-3 m across", radius=(0.81, 1.64),
                spacing=(0.011, 0.068))
SHIPPED_MODELS: dict[str, ShippedModel] = {
    "objects": ShippedModel(
        "objects", "objects.psreg",
        "PSReg trained on real CAD shapes (furniture + robot links) in the unit sphere, 717-point crops",
        _OBJECTS,
        # clouds in any pose: the confidence and its threshold (false accepts <= 10 %); a pose search
        # over the icosahedral group's 60 rotations when the first answer's confidence is below that
        # threshold, the passes run from its 8 fittest distinct seeds, and the search estimate its
        # correspondences agree with most replaces the first answer when it is more confident; all
        # chosen on furniture_val (experiments/results/any_pose.md)
        inference=("prior.fallback=search", "prior.search_below_confidence=0.65", "prior.search_group=I",
                   "prior.search_seeds=8", "prior.search_select=agreement",
                   "eval.confidence_weights=(-2.1498, 0.1558, 2.0188, 2.4667)", "eval.min_confidence=0.65")),
    "scans": ShippedModel(
        "scans", "scans.psreg",
        "PSReg for scan fragments in metres at 2.5 cm voxels, trained on its first model's priors on rendered "
        "rooms and real scans",
        _SCANS,
        how_to_get="the package was installed without it; train it in the paper's two stages with configs/rooms.py "
                   "(its docstring has the commands, about 3 h on 2 CPU cores) and pass checkpoint=",
        input_voxel=0.025,
        # chosen on the real-scan validation split and the rendered rooms' validation pairs, whole fragments
        # (experiments/results/scans_protocol.md): FPFH + spectral consistency as the prior, its voxel from
        # the clouds (5 cm, coarser until a cloud has at most 2000 points), and the fittest of the prior
        # and the passes, a pass only when it fits better than the prior by 0.02
        inference=("prior.eval_source=fpfh_sc2", "eval.fpfh_voxel=0.05", "eval.fpfh_normal_factor=2.0",
                   "eval.fpfh_feature_factor=5.0", "eval.fpfh_orient=centroid", "eval.fpfh_max_points=2000",
                   "prior.select=fitness", "prior.select_gain=0.02")),
    "scans_geotransformer": ShippedModel(
        "scans_geotransformer", "scans_geotransformer.psreg",
        "GeoTransformer (no prior) on the rendered rooms: the first model, whose estimate is the 'scans' model's "
        "prior", _SCANS, input_voxel=0.025),
    "objects_geotransformer": ShippedModel(
        "objects_geotransformer", "objects_geotransformer.psreg",
        "GeoTransformer (no prior) on the same real CAD shapes: the first model, whose estimate is the "
        "'objects' model's prior", _OBJECTS),
    "demo": ShippedModel(
        "demo", "demo_packaged_objects.psreg",
        "make demo's model: 15 minutes on pybullet's procedural blobs, unit sphere",
        _OBJECTS,
        how_to_get="it is not in the package (the weights budget); `make demo` trains it in 15 minutes: "
                   "pass checkpoint='runs/demo'"),
}


def shipped_model(name: str) -> ShippedModel:
    """The entry of a shipped model by name; a one-line error for unknown names."""
    if name not in SHIPPED_MODELS:
        raise CheckpointError(f"unknown model {name!r}: the shipped models are {', '.join(SHIPPED_MODELS)} "
                              "(or pass a checkpoint: a training workdir or an export file)")
    return SHIPPED_MODELS[name]


def shipped_model_path(name: str) -> pathlib.Path:
    """The weights file of a shipped model; CheckpointError saying how to get it if it is absent."""
    entry = shipped_model(name)
    if not entry.path.is_file():
        reason = entry.how_to_get or "the package was installed without it"
        raise CheckpointError(f"the {name!r} model's weights ({entry.path}) are not available: {reason}")
    return entry.path


def cloud_statistics(points: np.ndarray) -> tuple[float, float]:
    """(radius, median spacing) of a cloud [N, 3], the two numbers a `Domain` is about."""
    pts = np.asarray(points, np.float64)
    radius = float(np.linalg.norm(pts - pts.mean(0), axis=1).max())
    return radius, median_spacing(pts)


def domain_warning(points: np.ndarray, name: str, what: str = "cloud") -> str | None:
    """A warning when a cloud is outside the named shipped model's training domain, naming the
    shipped model whose domain it fits (None: it fits)."""
    entry = shipped_model(name)
    radius, spacing = cloud_statistics(points)
    why = entry.domain.mismatch(radius, spacing)
    if not why:
        return None
    others = [m for m in SHIPPED_MODELS.values()
              if m.name not in (name, "demo") and not m.domain.mismatch(radius, spacing)]
    if others:
        fit = others[0]
        hint = f"it fits the {fit.name!r} model ({fit.domain.units}): model={fit.name!r}, --model {fit.name}"
        if not fit.path.is_file():
            hint += " (not in this package yet: a trained workdir of its config through checkpoint=)"
    else:
        hint = ("rescale it (--normalize for an object in any unit), thin it (--voxel-size / --max-points) or cut "
                "a larger scene into pieces the size the models were trained on")
    return (f"{what}: {', '.join(why)} is outside what the {name!r} model was trained on "
            f"({entry.domain.units}); {hint}")
