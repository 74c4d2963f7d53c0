"""A structured-light depth camera of the Kinect / RealSense class, rendered by ray casting.

The noise model follows Nguyen, Izadi and Lovell (3DIMPVT 2012) for the Kinect v1 and Khoshelham
and Elberink (Sensors 2012) for its disparity quantisation:
  axial    sigma_z(z) = axial_a + axial_b (z - 0.4)^2   [m], z the depth along the optical axis
  lateral  sigma_px = lateral_px (at the disparity camera's focal length; scaled to this one's)
  quantisation  disparity d = f_d b / z rounded to 1 / disparity_subpixel px, z = f_d b / d
  missing  grazing angles (incidence above grazing_start_deg, all lost at grazing_end_deg), beyond
           max_range or under min_range, dark surfaces (albedo under dark_albedo, more so far away)
           and depth edges (a jump of more than edge_jump * z to a 4-neighbour).
Everything here is NumPy; ray casting is Open3D's `RaycastingScene`.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class DepthSensor:
    width: int = 320
    height: int = 240
    fx: float = 292.5  # 640 x 480 Kinect intrinsics (585 px) at half resolution
    fy: float = 292.5
    min_range: float = 0.45
    max_range: float = 4.0
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    lateral_px: float = 0.8  # at disparity_focal
    disparity_focal: float = 585.0
    baseline: float = 0.075
    disparity_subpixel: float = 8.0
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 85.0
    dark_albedo: float = 0.2
    dark_dropout: float = 0.6
    far_dropout: float = 0.3  # extra loss probability reached at max_range, linear from 0.6 max_range
    edge_jump: float = 0.04

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def axial_sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise standard deviation [m] at depth z [m]."""
        return self.axial_a + self.axial_b * (np.asarray(z) - 0.4) ** 2

    def quantize(self, z: np.ndarray) -> np.ndarray:
        """Depth after rounding the disparity to the sensor's sub-pixel step."""
        fb = self.disparity_focal * self.baseline
        d = np.round(fb / np.maximum(z, 1e-6) * self.disparity_subpixel) / self.disparity_subpixel
        return fb / np.maximum(d, 1.0 / self.disparity_subpixel)

    def pixel_rays(self) -> np.ndarray:
        """[H, W, 3] ray directions in the camera frame (x right, y down, z forward), z = 1."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)

    def keep_probability(self, z: np.ndarray, cos_incidence: np.ndarray, albedo: np.ndarray) -> np.ndarray:
        """Per-pixel probability that a return is measured (before the range and edge cuts)."""
        angle = np.degrees(np.arccos(np.clip(np.abs(cos_incidence), 0.0, 1.0)))
        keep = np.clip((self.grazing_end_deg - angle) / (self.grazing_end_deg - self.grazing_start_deg), 0.0, 1.0)
        far = np.clip((z - 0.6 * self.max_range) / (0.4 * self.max_range), 0.0, 1.0)
        dark = np.clip((self.dark_albedo - albedo) / self.dark_albedo, 0.0, 1.0)
        keep = keep * (1.0 - self.far_dropout * far) * (1.0 - self.dark_dropout * dark * (0.5 + 0.5 * far))
        return keep

    def measure(self, z: np.ndarray, cos_incidence: np.ndarray, albedo: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """True depth [H, W] (inf = no hit) -> (noisy depth [H, W], valid mask [H, W]).

        The lateral noise is returned separately by `lateral_offsets`; the depth here carries the
        axial noise and the disparity quantisation."""
        z = np.asarray(z, np.float64)
        hit = np.isfinite(z)
        zf = np.where(hit, z, self.max_range * 2)
        valid = hit & (zf >= self.min_range) & (zf <= self.max_range)
        valid &= ~depth_edges(zf, hit, self.edge_jump)
        valid &= rng.random(z.shape) < self.keep_probability(zf, cos_incidence, albedo)
        noisy = zf + rng.standard_normal(z.shape) * self.axial_sigma(zf)
        noisy = self.quantize(noisy)
        valid &= (noisy >= self.min_range) & (noisy <= self.max_range)
        return np.where(valid, noisy, np.inf), valid

    def lateral_offsets(self, shape, rng: np.random.Generator) -> np.ndarray:
        """[H, W, 2] pixel offsets of the lateral noise, in this camera's pixels."""
        sigma = self.lateral_px * self.fx / self.disparity_focal
        return rng.standard_normal((*shape, 2)) * sigma

    def back_project(self, depth: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Valid pixels of a noisy depth image -> [N, 3] camera-frame points."""
        v, u = np.nonzero(np.isfinite(depth))
        z = depth[v, u]
        x = (u + offsets[v, u, 0] - self.cx) / self.fx * z
        y = (v + offsets[v, u, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)


def depth_edges(z: np.ndarray, hit: np.ndarray, jump: float) -> np.ndarray:
    """Pixels next to a depth discontinuity larger than jump * z (or next to no return)."""
    edge = np.zeros(z.shape, bool)
    for axis in (0, 1):
        dz = np.abs(np.diff(z, axis=axis))
        nb_hit = np.logical_and(np.take(hit, range(1, z.shape[axis]), axis=axis),
                                np.take(hit, range(0, z.shape[axis] - 1), axis=axis))
        zmin = np.minimum(np.take(z, range(1, z.shape[axis]), axis=axis),
                          np.take(z, range(0, z.shape[axis] - 1), axis=axis))
        step = (dz > jump * zmin) | ~nb_hit
        pad = [(0, 0), (0, 0)]
        pad[axis] = (1, 0)
        edge |= np.pad(step, pad)
        pad[axis] = (0, 1)
        edge |= np.pad(step, pad)
    return edge & hit


class Renderer:
    """Ray casting of one triangle mesh with per-triangle albedo: `render(cam_to_world, rng)` gives
    the noisy camera-frame points [N, 3] of one depth frame."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, albedo: np.ndarray,
                 sensor: DepthSensor = DepthSensor()):
        import open3d as o3d  # Open3D (~1 s to import) only where it runs

        self.sensor, self.albedo = sensor, np.asarray(albedo, np.float64)
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.asarray(triangles, np.int32))
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        self.rays_cam = sensor.pixel_rays()

    def true_depth(self, cam_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free (depth [H, W], cos of incidence [H, W], albedo [H, W]) of one pose."""
        r, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        d = self.rays_cam @ r.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], axis=-1).astype(np.float32)
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        z = hit["t_hit"].numpy().astype(np.float64)  # the ray's z component is 1: t is the depth
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
        cos = np.abs(np.sum(normals * unit, axis=-1))
        ok = np.isfinite(z)
        albedo = np.where(ok, self.albedo[np.where(ok, prim, 0)], 1.0)
        return z, cos, albedo

    def render(self, cam_to_world: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        z, cos, albedo = self.true_depth(cam_to_world)
        depth, _ = self.sensor.measure(z, cos, albedo, rng)
        return self.sensor.back_project(depth, self.sensor.lateral_offsets(depth.shape, rng))
