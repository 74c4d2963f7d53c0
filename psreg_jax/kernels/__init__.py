"""CPU kernels as XLA FFI custom calls, compiled with the system C++ compiler on first use.

`kpconv_weighting(influence [.., M, K, H], neighbors [.., M, H], feats [.., N, C]) -> [.., M, K, C]`
is KPConv's neighbour weighting (psreg_jax/kernels/kpconv_cpu.cc) with its own VJP.
`max_pool(padded [.., N, C], neighbors [.., M, H])` is the strided blocks' max pool and
`embedding_lookup(table_d, table_a, pos_d, pos_a)` the structure embedding's interpolated table
lookups with the maximum over angles (forward in XLA, gradient in the kernel); all with own VJPs.
`kernels_available()` says whether the library built and loaded here; callers fall back to the
XLA formulation when it did not (`model.cpu_kernels="auto"`).

The shared library is cached under $PSREG_KERNEL_CACHE (default ~/.cache/psreg_jax/kernels), one
file per source, jaxlib version, compiler flags and CPU, so a fresh machine compiles once (~3 s).
PSREG_KERNELS=0 turns the kernels off.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile
import threading
import warnings

import jax
import jax.numpy as jnp

SOURCE = pathlib.Path(__file__).with_name("kpconv_cpu.cc")
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")
TARGETS = {"psreg_kpconv_weighting_forward": "PsregKpconvWeightingForward",
           "psreg_kpconv_weighting_backward": "PsregKpconvWeightingBackward",
           "psreg_max_pool_forward": "PsregMaxPoolForward", "psreg_max_pool_backward": "PsregMaxPoolBackward",
           "psreg_embedding_lookup_backward": "PsregEmbeddingLookupBackward"}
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
    import platform

    return platform.processor() + platform.machine()


def library_path() -> pathlib.Path:
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), jax.lib.__version__.encode(), " ".join(FLAGS).encode(), _cpu_signature().encode()):
        key.update(part)
    return cache_dir() / f"kpconv_cpu-{key.hexdigest()[:16]}.so"


def _build(path: pathlib.Path) -> None:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise RuntimeError("no C++ compiler (g++ / c++ / $CXX) found")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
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
            _state["error"] = f"{type(err).__name__}: {err}"
            warnings.warn(f"psreg_jax CPU kernels unavailable, using the XLA formulation ({_state['error']})",
                          RuntimeWarning, stacklevel=3)
        return _state["ok"]


def export_checks() -> list:
    """jax.export's disabled checks that let a program call these kernels (same machine kind only)."""
    return [jax.export.DisabledSafetyCheck.custom_call(target) for target in TARGETS]


def kernels_available() -> bool:
    """True when the CPU kernels are built and registered (builds them on the first call)."""
    return _load()


def unavailable_reason() -> str | None:
    _load()
    return _state.get("error")


def _call(kind: str, out_shape, *args):
    return jax.ffi.ffi_call(f"psreg_kpconv_weighting_{kind}", jax.ShapeDtypeStruct(out_shape, jnp.float32),
                            vmap_method="broadcast_all")(*args)


def _require():
    if not _load():
        raise RuntimeError(f"psreg_jax CPU kernels unavailable: {_state.get('error')}")


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _weighting(num_rows: int, influence, neighbors, feats):
    return _call("forward", influence.shape[:-1] + feats.shape[-1:], influence, neighbors, feats)


def _weighting_fwd(num_rows, influence, neighbors, feats):
    return _weighting(num_rows, influence, neighbors, feats), (influence, neighbors, feats)


def _weighting_bwd(num_rows, residuals, g):
    influence, neighbors, feats = residuals
    g = g.astype(jnp.float32)
    g_feats = _call("backward", feats.shape, influence, neighbors, g)
    # the influence's cotangent (only alive when points are differentiated; XLA drops it otherwise)
    gathered = jnp.take_along_axis(feats[..., None, :, :], neighbors[..., None], axis=-2, mode="fill", fill_value=0)
    g_influence = jnp.einsum("...mkc,...mhc->...mkh", g, gathered)
    return g_influence, None, g_feats


_weighting.defvjp(_weighting_fwd, _weighting_bwd)


def kpconv_weighting(influence, neighbors, feats):
    """sum_h influence[.., m, k, h] * feats[.., neighbors[.., m, h], :] -> [.., M, K, C], float32.

    influence [.., M, K, H] float32, neighbors [.., M, H] int32 (rows outside [0, N) contribute
    nothing), feats [.., N, C]. Differentiable in influence and feats.
    """
    _require()
    if influence.ndim != neighbors.ndim + 1 or feats.ndim != neighbors.ndim:
        raise ValueError(f"kpconv_weighting: shapes {influence.shape}, {neighbors.shape}, {feats.shape} are not "
                         "[.., M, K, H], [.., M, H], [.., N, C]")
    return _weighting(feats.shape[-2], influence.astype(jnp.float32), neighbors.astype(jnp.int32),
                      feats.astype(jnp.float32))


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
