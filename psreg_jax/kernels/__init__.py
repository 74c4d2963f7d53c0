"""CPU kernels as XLA FFI custom calls, compiled with the system C++ compiler on first use.

`kpconv_point_weighting(q_points, s_points, neighbors, kernel_points, feats, sigma) -> [2, M, K, C]`
is KPConv's linear influence and neighbour weighting in one pass (psreg_jax/kernels/kpconv.cc),
with its own VJP.
`max_pool(padded [.., N, C], neighbors [.., M, H])` is the strided blocks' max pool and
`embedding_lookup(table_d, table_a, pos_d, pos_a)` the structure embedding's interpolated table
lookups with the maximum over angles (forward in XLA, gradient in the kernel); all with own VJPs.
`kernels_available()` says whether the library built and loaded here; callers fall back to the
XLA formulation when it did not (`model.cpu_kernels="auto"`).

The shared library is cached under $PSREG_KERNEL_CACHE (default ~/.cache/psreg_jax/kernels), one
file per source, jaxlib version, compiler flags and CPU, so a fresh machine compiles once (~3 s).
PSREG_KERNELS=0 turns the kernels off. PSREG_KERNEL_MARCH sets the compiler's -march (default
native; x86-64-v3 = AVX2 without AVX-512, to time the code path of such CPUs here, together with
XLA_FLAGS=--xla_cpu_max_isa=AVX2 for XLA's own code).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax.kernels.reference import SHADOW_COORDINATE, linear_influence, pad_shadow

# one source per kernel and what they share, built into one library
SOURCES = tuple(pathlib.Path(__file__).with_name(n) for n in ("kpconv.cc", "max_pool.cc", "embedding_lookup.cc",
                                                               "group_norm.cc"))
HEADERS = (pathlib.Path(__file__).with_name("common.h"),)
FLAGS = ("-O3", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC")


def compile_flags() -> tuple[str, ...]:
    """The compiler flags: FLAGS and -march from $PSREG_KERNEL_MARCH (default native)."""
    march = os.environ.get("PSREG_KERNEL_MARCH", "").strip() or "native"
    if not all(c.isalnum() or c in "-_." for c in march):
        raise RuntimeError(f"PSREG_KERNEL_MARCH={march!r}: not an -march value (e.g. native, x86-64-v3)")
    return (FLAGS[0], f"-march={march}", *FLAGS[1:])
TARGETS = {"psreg_kpconv_point_weighting_forward": "PsregKpconvPointWeightingForward",
           "psreg_kpconv_point_weighting_backward": "PsregKpconvPointWeightingBackward",
           "psreg_max_pool_forward": "PsregMaxPoolForward", "psreg_max_pool_backward": "PsregMaxPoolBackward",
           "psreg_embedding_lookup_backward": "PsregEmbeddingLookupBackward",
           "psreg_group_norm_forward": "PsregGroupNormForward", "psreg_group_norm_backward": "PsregGroupNormBackward"}
_lock = threading.Lock()
_state: dict = {}


def cache_dir() -> pathlib.Path:
    if os.environ.get("PSREG_KERNEL_CACHE"):
        return pathlib.Path(os.environ["PSREG_KERNEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "psreg_jax" / "kernels"


def _cpu_signature() -> str:
    try:  # -march=native: a library built for one CPU must not load on another
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line
    except OSError:
        pass

    return platform.processor() + platform.machine()


def library_path() -> pathlib.Path:
    key = hashlib.sha256()
    for part in (*(f.read_bytes() for f in (*SOURCES, *HEADERS)), jax.lib.__version__.encode(), " ".join(compile_flags()).encode(),
                 _cpu_signature().encode()):
        key.update(part)
    return cache_dir() / f"psreg_kernels-{key.hexdigest()[:16]}.so"


def _build(path: pathlib.Path) -> None:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise RuntimeError("no C++ compiler (g++ / c++ / $CXX) found")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        cmd = [compiler, *compile_flags(), f"-I{jax.ffi.include_dir()}", *map(str, SOURCES), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(f"{compiler} failed (exit {done.returncode}): {done.stderr.strip()[-400:]}")
        os.replace(tmp, path)  # atomic: concurrent processes each build, the last rename wins
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> bool:
    with _lock:
        if "ok" in _state:
            return _state["ok"]
        _state["ok"] = False
        if os.environ.get("PSREG_KERNELS", "1") == "0":
            _state["error"] = "PSREG_KERNELS=0"
            return False
        try:
            path = library_path()
            if not path.exists():
                _build(path)
            lib = ctypes.cdll.LoadLibrary(str(path))
            for target, symbol in TARGETS.items():
                jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
            _state.update(ok=True, lib=lib, path=path)
        except Exception as err:  # no compiler, read-only cache, ...: the XLA path still works
            _state["error"] = f"{type(err).__name__}: {' '.join(str(err).split())[:300]}"
            warnings.warn(f"psreg_jax CPU kernels unavailable, using the XLA formulation ({_state['error']}); "
                          f"to get them: a C++ compiler on PATH (g++, or $CXX) and a writable {cache_dir()} "
                          f"($PSREG_KERNEL_CACHE); PSREG_KERNELS=0 silences this", RuntimeWarning, stacklevel=3)
        return _state["ok"]


_platforms = threading.local()


class target_platforms:
    """`with target_platforms(("cuda",)):` traces for other platforms than this process's backend
    (a jax.export for a GPU made on a CPU host): model.cpu_kernels="auto" then resolves to the XLA
    formulation, so no CPU custom call enters the program."""

    def __init__(self, platforms):
        self.platforms = tuple(platforms)

    def __enter__(self):
        self._saved = getattr(_platforms, "value", None)
        _platforms.value = self.platforms
        return self

    def __exit__(self, *exc):
        _platforms.value = self._saved


def tracing_platforms() -> tuple[str, ...] | None:
    """The platforms set by `target_platforms` (None: this process's backend)."""
    return getattr(_platforms, "value", None)


def export_checks() -> list:
    """jax.export's disabled checks that let a program call these kernels (same machine kind only)."""
    return [jax.export.DisabledSafetyCheck.custom_call(target) for target in TARGETS]


def kernels_available() -> bool:
    """True when the CPU kernels are built and registered (builds them on the first call)."""
    return _load()


def unavailable_reason() -> str | None:
    _load()
    return _state.get("error")


def _require():
    if not _load():
        raise RuntimeError(f"psreg_jax CPU kernels unavailable: {_state.get('error')}")


def _point_call(kind: str, out_shape, q_points, s_points, neighbors, kernel_points, x, sigma: float):
    kp = jnp.broadcast_to(kernel_points, q_points.shape[:-2] + kernel_points.shape)
    return jax.ffi.ffi_call(f"psreg_kpconv_point_weighting_{kind}", jax.ShapeDtypeStruct(out_shape, jnp.float32),
                            vmap_method="broadcast_all")(q_points, s_points, neighbors, kp, x, sigma=np.float32(sigma))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _point_weighting(q_points, s_points, neighbors, kernel_points, feats, sigma):
    shape = neighbors.shape[:-1] + kernel_points.shape[:1] + feats.shape[-1:]
    return _point_call("forward", shape, q_points, s_points, neighbors, kernel_points, feats, sigma)


def _point_weighting_fwd(q_points, s_points, neighbors, kernel_points, feats, sigma):
    out = _point_weighting(q_points, s_points, neighbors, kernel_points, feats, sigma)
    return out, (q_points, s_points, neighbors, kernel_points, feats)


def _point_weighting_bwd(sigma, residuals, g):
    q_points, s_points, neighbors, kernel_points, feats = residuals
    g = g.astype(jnp.float32)
    g_feats = _point_call("backward", feats.shape, q_points, s_points, neighbors, kernel_points, g, sigma)
    # the geometry's cotangents through the XLA influence: only alive when points or kernel points
    # are differentiated (XLA drops all of this otherwise)
    in_range = (neighbors >= 0) & (neighbors < feats.shape[-2])
    rows = jnp.where(in_range, neighbors, feats.shape[-2])
    gathered = jnp.take_along_axis(pad_shadow(feats)[..., None, :, :], rows[..., None], axis=-2)
    g_influence = jnp.einsum("...mkc,...mhc->...mkh", g, gathered)
    _, vjp = jax.vjp(lambda q, s, k: linear_influence(q, pad_shadow(s, SHADOW_COORDINATE), rows, k, sigma),
                     q_points, s_points, kernel_points)
    g_q, g_s, g_k = vjp(g_influence)
    return g_q, g_s, None, g_k, g_feats


_point_weighting.defvjp(_point_weighting_fwd, _point_weighting_bwd)


def kpconv_point_weighting(q_points, s_points, neighbors, kernel_points, feats, sigma: float):
    """KPConv's neighbour weighting with the linear influence computed inside the kernel:

      out[c, m, k, :] = sum_h max(1 - |s[c, nbr[c, m, h]] - q[c, m] - kp[k]| / sigma, 0) * feats[c, nbr[c, m, h], :]

    q_points [2, M, 3], s_points [2, N, 3], neighbors [2, M, H] int32 (rows outside [0, N), e.g.
    the shadow index N, contribute nothing), kernel_points [K, 3], feats [2, N, C] -> [2, M, K, C]
    float32 (one leading cloud axis; vmap for more). Differentiable in feats, the points and the
    kernel points (the geometry's gradient through the XLA formulation, kernels/reference.py).
    """
    _require()
    if (q_points.ndim != 3 or neighbors.shape[:2] != q_points.shape[:2] or s_points.shape[:2] != feats.shape[:2]
            or q_points.shape[-1] != 3 or s_points.shape[-1] != 3 or kernel_points.ndim != 2
            or kernel_points.shape[-1] != 3 or feats.ndim != 3 or q_points.shape[0] != s_points.shape[0]):
        raise ValueError(f"kpconv_point_weighting: shapes {q_points.shape}, {s_points.shape}, {neighbors.shape}, "
                         f"{kernel_points.shape}, {feats.shape} are not [B, M, 3], [B, N, 3], [B, M, H], [K, 3], [B, N, C]")
    f32 = lambda x: x.astype(jnp.float32)
    return _point_weighting(f32(q_points), f32(s_points), neighbors.astype(jnp.int32), f32(kernel_points),
                            f32(feats), float(sigma))


def _max_pool_call(padded, neighbors):
    shape = neighbors.shape[:-1] + padded.shape[-1:]
    return jax.ffi.ffi_call("psreg_max_pool_forward", (jax.ShapeDtypeStruct(shape, jnp.float32),
                                                       jax.ShapeDtypeStruct(shape, jnp.int32)),
                            vmap_method="broadcast_all")(padded, neighbors)


@jax.custom_vjp
def _max_pool(padded, neighbors):
    return _max_pool_call(padded, neighbors)[0]


def _max_pool_fwd(padded, neighbors):
    best, rows = _max_pool_call(padded, neighbors)
    return best, (rows, jnp.zeros(padded.shape[:-1] + (0,), jnp.float32))


def _max_pool_bwd(residuals, g):
    rows, shape_of = residuals
    g_feats = jax.ffi.ffi_call("psreg_max_pool_backward",
                               jax.ShapeDtypeStruct(shape_of.shape[:-1] + g.shape[-1:], jnp.float32),
                               vmap_method="broadcast_all")(rows, g.astype(jnp.float32))
    return g_feats, None


_max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


def max_pool(padded, neighbors):
    """max_h padded[.., neighbors[.., m, h], :] -> [.., M, C], float32; the gradient goes to the first
    maximum (torch's max(dim)). padded [.., N, C] (a shadow row included), neighbors [.., M, H]."""
    _require()
    if padded.ndim != neighbors.ndim:
        raise ValueError(f"max_pool: shapes {padded.shape}, {neighbors.shape} are not [.., N, C], [.., M, H]")
    return _max_pool(padded.astype(jnp.float32), neighbors.astype(jnp.int32))


def _lerp(table, pos):
    t = table.shape[-2]
    i0 = jnp.minimum(jnp.floor(pos).astype(jnp.int32), t - 2)
    frac = (pos - i0)[..., None]
    return jnp.take(table, i0, axis=-2) * (1.0 - frac) + jnp.take(table, i0 + 1, axis=-2) * frac


def lookup_reference(table_d, table_a, pos_d, pos_a):
    """The lookups in XLA (tables [T, D]): the forward of `embedding_lookup` (XLA fuses these gathers
    well: faster than the kernel's forward here); only the gradient runs in the kernel."""
    best = _lerp(table_a, pos_a[..., 0])
    for m in range(1, pos_a.shape[-1]):
        cand = _lerp(table_a, pos_a[..., m])
        best = jnp.where(cand > best, cand, best)  # strict: the first maximum
    return _lerp(table_d, pos_d) + best


@jax.custom_vjp
def _lookup(table_d, table_a, pos_d, pos_a):
    return lookup_reference(table_d, table_a, pos_d, pos_a)


def _lookup_fwd(table_d, table_a, pos_d, pos_a):
    return lookup_reference(table_d, table_a, pos_d, pos_a), (table_a, pos_d, pos_a)


def _lookup_bwd(residuals, g):
    table_a, pos_d, pos_a = residuals
    spec = jax.ShapeDtypeStruct(table_a.shape, jnp.float32)
    g_d, g_a = jax.ffi.ffi_call("psreg_embedding_lookup_backward", (spec, spec), vmap_method="broadcast_all")(
        table_a, pos_d, pos_a, g.astype(jnp.float32))
    # positions come from the geometry, which the reference computes without gradient
    return g_d, g_a, jnp.zeros_like(pos_d), jnp.zeros_like(pos_a)


_lookup.defvjp(_lookup_fwd, _lookup_bwd)


def embedding_lookup(table_d, table_a, pos_d, pos_a):
    """lerp(table_d, pos_d) + max_m lerp(table_a, pos_a[:, m]) -> [E, D], float32 (vmap for a batch).

    tables [T, D] sampled at 0, 1, .., T - 1; pos_d [E] and pos_a [E, A] positions in
    table steps, clipped to [0, T - 1]; lerp(t, p) = t[i] (1 - f) + t[i + 1] f, i = min(floor p, T - 2).
    The maximum over angles is per channel; its gradient goes to the first maximum. Differentiable
    in the tables; the positions get no gradient (the reference computes them under no_grad).
    """
    _require()
    if table_d.ndim != 2 or table_d.shape != table_a.shape or pos_a.shape[:-1] != pos_d.shape or pos_d.ndim != 1:
        raise ValueError(f"embedding_lookup: shapes {table_d.shape}, {table_a.shape}, {pos_d.shape}, {pos_a.shape} "
                         "are not [T, D] x 2, [E], [E, A]")
    f32 = lambda x: x.astype(jnp.float32)
    return _lookup(f32(table_d), f32(table_a), jax.lax.stop_gradient(f32(pos_d)), jax.lax.stop_gradient(f32(pos_a)))


def _group_norm_call(x, mask, scale, bias, groups: int, pooled: int, eps: float):
    f32 = jax.ShapeDtypeStruct
    stats = f32(x.shape[:x.ndim - 1 - pooled] + (groups,), jnp.float32)
    return jax.ffi.ffi_call("psreg_group_norm_forward", (f32(x.shape, jnp.float32), stats, stats),
                            vmap_method="broadcast_all")(x, mask, scale, bias, groups=np.int64(groups),
                                                         pooled=np.int64(pooled), eps=np.float32(eps))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _group_norm(x, mask, scale, bias, groups, eps):
    return _group_norm_call(x, mask, scale, bias, groups, x.ndim - 1, eps)[0]


def _group_norm_fwd(x, mask, scale, bias, groups, eps):
    y, mean, inv = _group_norm_call(x, mask, scale, bias, groups, x.ndim - 1, eps)
    return y, (x, mask, scale, mean, inv)


def _group_norm_bwd(groups, eps, residuals, g):
    x, mask, scale, mean, inv = residuals
    spec = lambda a: jax.ShapeDtypeStruct(a.shape, jnp.float32)
    g_x, g_scale, g_bias = jax.ffi.ffi_call(
        "psreg_group_norm_backward", (spec(x), spec(scale), spec(scale)), vmap_method="broadcast_all")(
        x, mask, scale, mean, inv, g.astype(jnp.float32), groups=np.int64(groups), pooled=np.int64(x.ndim - 1))
    return g_x, jnp.zeros_like(mask), g_scale, g_bias


_group_norm.defvjp(_group_norm_fwd, _group_norm_bwd)


def group_norm(x, mask, num_groups: int, scale, bias, eps: float):
    """GroupNorm of x [.., C] over the valid rows (mask [..], bool or 0/1) of all leading axes
    together, as the model's XLA GroupNorm (model/layers.py); float32; padded rows come out 0.
    Differentiable in x, scale [C] and bias [C] (two-pass statistics, analytic backward)."""
    _require()
    if x.ndim < 2 or mask.shape != x.shape[:-1] or scale.shape != x.shape[-1:] or bias.shape != x.shape[-1:]:
        raise ValueError(f"group_norm: shapes {x.shape}, {mask.shape}, {scale.shape}, {bias.shape} are not "
                         "[.., C], [..], [C], [C]")
    if x.shape[-1] % num_groups:
        raise ValueError(f"{x.shape[-1]} channels do not split into {num_groups} groups")
    f32 = lambda a: a.astype(jnp.float32)
    return _group_norm(f32(x), jax.lax.stop_gradient(f32(mask)), f32(scale), f32(bias), int(num_groups), float(eps))
