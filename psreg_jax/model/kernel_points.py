"""KPConv kernel points: the fixed 15-point disposition (one point at the centre).

`K015_CENTER_3D` is KPConv's optimised unit-radius disposition used by GeoTransformer
(`dispositions/k_015_center_3D.ply`). The values were recovered from the parity fixture's stored
kernel points by undoing each layer's recorded rotation, jitter and scaling (the 11 layers agree to
5e-8), then rounded to 7 decimals.

Each layer uses its own copy, randomly rotated about z, jittered with N(0, 0.01^2) and scaled by
the layer radius at initialisation; it is stored in the `constants` collection so converted
checkpoints carry the exact kernel of every layer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

K015_CENTER_3D = np.array(
    [
    (0.0000000, 0.0000000, 0.0000000),
    (-0.4982061, 0.4182680, 0.1173672),
    (-0.2412356, -0.3421405, -0.5115481),
    (-0.2828808, -0.5861427, 0.1155323),
    (0.2905404, -0.1009321, -0.5850910),
    (0.4282004, 0.3992988, -0.3068181),
    (-0.6358649, -0.0819644, -0.1609040),
    (-0.4318108, -0.1472942, 0.4783096),
    (-0.0446660, 0.2797321, 0.5972331),
    (0.2255242, -0.3446254, 0.5079466),
    (0.6388921, -0.1691491, -0.0119011),
    (-0.2255241, 0.3446254, -0.5079466),
    (0.4905466, 0.2688070, 0.3521921),
    (0.2523308, -0.5970665, -0.1295114),
    (0.0341539, 0.6585834, 0.0451396)
    ],
    dtype=np.float32,
)


def kernel_disposition(kernel_size: int) -> np.ndarray:
    """[K, 3] unit-radius disposition (only K = 15 ships with the package)."""
    if kernel_size != 15:
        raise ValueError(f"only the 15-point kernel disposition is available, not {kernel_size}")
    return K015_CENTER_3D


def init_kernel_points(key: jax.Array, kernel_size: int, radius: float) -> jax.Array:
    """[K, 3] kernel points: (disposition + N(0, 0.01^2)) * radius, rotated about z by U[0, 2pi)."""
    k_theta, k_noise = jax.random.split(key)
    theta = jax.random.uniform(k_theta, (), minval=0.0, maxval=2.0 * jnp.pi)
    c, s = jnp.cos(theta), jnp.sin(theta)
    rotation = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=jnp.float32)
    disposition = jnp.asarray(kernel_disposition(kernel_size))
    noise = 0.01 * jax.random.normal(k_noise, disposition.shape, dtype=jnp.float32)
    return ((disposition + noise) * radius) @ rotation
