"""The shared-memory CUDA sweep (``sweep.cu``) behind ``jax.ffi``: build with nvcc, register, call.

``sweep`` is ``vhr_jax.sim.gs_kernel.sweep(..., lams=None)`` (a substep's only iteration: the
multipliers start at zero and are not returned) on the same packed layout (``gs_kernel.Packed``),
for a CUDA GPU. A prototype beside the solver, not used by it: ``experiments/bench_cuda_sweep.py``
checks it against the XLA sweep and times it against the Pallas kernel.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import subprocess

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.sim import gs_kernel

HERE = pathlib.Path(__file__).resolve().parent
TARGET = "vhr_xpbd_sweep"
_registered: set[str] = set()


def build(out_dir: str | os.PathLike | None = None, nvcc: str = "nvcc", arch: str = "sm_90") -> pathlib.Path:
    """Compiles ``sweep.cu`` into a shared library named by the source's hash (reused if present)."""
    src = HERE / "sweep.cu"
    digest = hashlib.sha256(src.read_bytes() + arch.encode()).hexdigest()[:12]
    out = pathlib.Path(out_dir) if out_dir is not None else HERE / "build"
    out.mkdir(parents=True, exist_ok=True)
    lib = out / f"sweep_{arch}_{digest}.so"
    if not lib.exists():
        tmp = out / f".{lib.name}.{os.getpid()}.tmp"
        cmd = [nvcc, "-O3", "-std=c++17", f"-arch={arch}", "--shared", "-Xcompiler", "-fPIC,-Wno-return-type",
               f"-I{jax.ffi.include_dir()}", str(src), "-o", str(tmp)]
        subprocess.run(cmd, check=True)
        os.replace(tmp, lib)  # atomic: a half-written library is never loaded
    return lib


def register(lib: str | os.PathLike) -> None:
    """Registers the library's handler as the CUDA FFI target ``vhr_xpbd_sweep`` (once a process)."""
    if TARGET in _registered:
        return
    handle = ctypes.cdll.LoadLibrary(str(lib))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handle.VhrXpbdSweep), platform="CUDA")
    _registered.add(TARGET)


def sweep(packed: dict, colors: dict, x0: jax.Array, dx: jax.Array, alpha_scale: float, *, threads: int = 512):
    """One sweep over every colour of stretch, shear and bend from zero multipliers.

    Args:
      packed: kind -> ``gs_kernel.Packed`` (shared by all scenes or batched with them).
      colors: kind -> number of colours K. x0: (P, 3) substep-start positions; dx: (P, 3).
      alpha_scale: 1 / h^2. threads: CUDA threads per scene's block.

    Returns dx (P, 3) after the sweep; ``jax.vmap`` over scenes makes them the kernel's blocks.
    """
    width = x0.shape[-1]
    x0, dx = (jnp.pad(a.astype(jnp.float32), [(0, 0), (0, 4 - width)]) for a in (x0, dx))
    args = [a for name, _, _ in gs_kernel.KINDS for a in packed[name]] + [x0, dx]
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(dx.shape, dx.dtype), vmap_method="expand_dims",
                            input_output_aliases={len(args) - 1: 0})
    out = call(*args, stretch_colors=np.int64(colors["stretch"]), shear_colors=np.int64(colors["shear"]),
               bend_colors=np.int64(colors["bend"]), alpha_scale=np.float32(alpha_scale), threads=np.int64(threads))
    return out[:, :width]


def host_sweep(lib: str | os.PathLike, packed: dict, colors: dict, x0, dx, alpha_scale: float) -> np.ndarray:
    """The kernel's projection run on the host for one scene (``VhrXpbdSweepHost``): dx (P, 3) after
    the sweep, for checking ``sweep.cu``'s arithmetic where no GPU is."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    arrays = [np.ascontiguousarray(np.asarray(a), dtype=np.int32 if np.asarray(a).dtype.kind in "iu" else np.float32)
              for name, _, _ in gs_kernel.KINDS for a in packed[name]]
    p = np.asarray(x0).shape[0]
    arrays += [np.ascontiguousarray(np.pad(np.asarray(a, np.float32), [(0, 0), (0, 1)])) for a in (x0, dx)]
    ptrs = (ctypes.c_void_p * len(arrays))(*[a.ctypes.data for a in arrays])
    dims = np.asarray([d for name, _, _ in gs_kernel.KINDS
                       for d in (packed[name].rest.shape[0], colors[name], packed[name].aux.shape[0])], np.int32)
    out = np.zeros((p, 4), np.float32)
    handle.VhrXpbdSweepHost(ptrs, dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), ctypes.c_int(p),
                            ctypes.c_float(alpha_scale), out.ctypes.data_as(ctypes.POINTER(ctypes.c_float)))
    return out[:, :3]
