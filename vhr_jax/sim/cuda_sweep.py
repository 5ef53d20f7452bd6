"""The constraint sweep as a shared-memory CUDA kernel (``cuda_sweep.cu``) behind ``jax.ffi``.

``sweep`` is ``gs_kernel.sweep(..., lams=None)`` (a substep's only iteration: the multipliers
start at zero and are not returned) on the same packed layout (``gs_kernel.Packed``), for a CUDA
GPU; ``xpbd`` runs it for ``SolverConfig(color_update="cuda")``, with the XLA sweep's backward
pass. Where the Pallas kernel gathers each row's particles from global memory (Triton cannot
gather from a scratch buffer), a block of threads here holds its scene in shared memory through
the whole sweep (``LAYOUTS``: the positions x0 + dx, x0 and dx, or dx alone). ``sweep_pairs`` runs
self-collision over the frame's pair list after the sweep in the same kernel (``xpbd`` uses it where
the solver has a pair list), where ``"kernel"`` launches a second Pallas program (``pair_kernel``)
that reads the scene again.
``find_pairs`` is the frame's self-collision pair search (``neighbors.neighbor_pairs``, the same
list slot for slot) with a scene's grid, sort and half-shell search in one block's shared memory.
``contacts_end`` is a substep's tethers, contacts with the rigid geoms and end (positions, velocities,
the frame's force and contact sums updated in place, the tether reaction a block of particles;
``xpbd._tether_step``, ``xpbd._contacts_xla`` and ``xpbd._substep_end``), a thread a particle;
``contacts`` the contact step alone, which the tests compare with XLA's on every particle.
``label_forces`` spreads a frame's contact forces over its object points (``labels.distribute_forces``)
as one block a frame. The search and the contacts run wherever the solver runs ``"cuda"``
(``SolverConfig.cuda_contacts`` turns the contacts off), the labels where ``LabelConfig.kernel`` asks.

The kernel is compiled on first use with the CUDA toolkit's ``nvcc`` (``$VHR_JAX_NVCC`` or the
one on ``PATH``) into a cache directory (``$VHR_JAX_CACHE_DIR``, default ``~/.cache/vhr_jax``),
named by a hash of the source, the architecture and the JAX headers, so it is built once per
machine. Compiled as plain C++ (``build_host``, any C++ compiler) the same source is the
projection on the host, rows one after another: ``host_sweep`` (and ``host_find_pairs``,
``host_contacts``, ``host_contacts_end``, ``host_label_forces``), which the tests compare with the XLA
forms where no GPU is.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.sim import gs_kernel, neighbors

SOURCE = pathlib.Path(__file__).resolve().with_suffix(".cu")
#: Shared memory a block may opt into on an H100 / H200 (227 KB).
SHARED_MEMORY_BYTES = 232_448
#: Shared-memory bytes of a particle's dx (three float32); x0 held too doubles it.
BYTES_PER_PARTICLE = 12
#: What a sweep's block holds in shared memory (the kernel's `layout` attribute): ``"shared"`` x0 beside
#: dx (24 bytes a particle); ``"global"`` dx alone, x0 read from global memory in every row; ``"positions"``
#: the positions x0 + dx alone (12 bytes a particle, x0 read once more at the end, for the result dx).
LAYOUTS = {"global": 0, "shared": 1, "positions": 2}
#: Threads and blocks an SM holds at once (H100 / H200), for the default threads of a block.
SM_THREADS, SM_BLOCKS = 2048, 32
TARGET = "vhr_xpbd_sweep"
#: The sweep followed by self-collision over the frame's pair list, in the same kernel.
PAIRS_TARGET = "vhr_xpbd_sweep_pairs"
#: The frame's self-collision pair search.
SEARCH_TARGET = "vhr_pair_search"
#: Threads of a scene's block in the pair search.
SEARCH_THREADS = 1024
_registered: set[str] = set()


def _as_f32(a):
    return jnp.asarray(a).astype(jnp.float32)


def _as_bool(a):
    return jnp.asarray(a).astype(jnp.bool_)


def _host(a, dtype):
    """A C-contiguous NumPy copy for the host library."""
    return np.ascontiguousarray(np.asarray(a).astype(dtype))


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.c_void_p)


def _f32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def _i32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.int32)


def _b8(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.bool_)


def cache_dir() -> pathlib.Path:
    """Where compiled kernels are kept: ``$VHR_JAX_CACHE_DIR`` or ``~/.cache/vhr_jax``."""
    return pathlib.Path(os.environ.get("VHR_JAX_CACHE_DIR") or pathlib.Path.home() / ".cache" / "vhr_jax")


def _compile(cmd_head: list[str], name: str, out_dir) -> pathlib.Path:
    out = pathlib.Path(out_dir) if out_dir is not None else cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join(cmd_head).encode()).hexdigest()[:16]
    lib = out / f"{name}_{key}.so"
    if not lib.exists():
        tmp = out / f".{lib.name}.{os.getpid()}.tmp"
        result = subprocess.run(cmd_head + [str(SOURCE), "-o", str(tmp)], capture_output=True, text=True)
        if result.returncode:
            raise RuntimeError(f"compiling {SOURCE.name} failed ({' '.join(cmd_head)}):\n{result.stderr[-4000:]}")
        os.replace(tmp, lib)  # atomic: a half-written library is never loaded
    return lib


def build(out_dir=None, arch: str = "sm_90") -> pathlib.Path:
    """The GPU library (nvcc; `arch` the CUDA architecture, sm_90 for H100 / H200). ``$VHR_JAX_NVCC_FLAGS``
    adds flags (for experiments: ``-DVHR_CONTACT_MIN_BLOCKS=4``, ``-DVHR_SWEEP_FAST_MATH=0``); they are part of
    the library's name."""
    nvcc = os.environ.get("VHR_JAX_NVCC") or shutil.which("nvcc")
    if nvcc is None:
        raise RuntimeError("color_update='cuda' compiles its kernel with nvcc (the CUDA toolkit), which is not on "
                           "PATH; set VHR_JAX_NVCC to it, or use color_update='kernel'")
    extra = os.environ.get("VHR_JAX_NVCC_FLAGS", "").split()
    return _compile([nvcc, "-O3", "-std=c++17", f"-arch={arch}", "--shared", "-Xcompiler", "-fPIC,-Wno-return-type",
                     f"-I{jax.ffi.include_dir()}", *extra], f"cuda_sweep_{arch}", out_dir)


def build_host(out_dir=None, flags=()) -> pathlib.Path:
    """The host library (a C++ compiler: ``$CXX``, ``c++`` or ``g++``), no CUDA; `flags` as ``build``'s."""
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        raise RuntimeError("building the sweep's host check needs a C++ compiler (CXX, c++ or g++)")
    return _compile([cxx, "-x", "c++", "-O2", "-std=c++17", "-shared", "-fPIC", *flags], "cuda_sweep_host", out_dir)


@functools.cache
def available() -> bool:
    """Whether ``color_update="cuda"`` can run here: a CUDA GPU is JAX's default backend and the
    kernel builds (nvcc found, the compile succeeds; built once a machine, then cached). A failed
    build is reported as a warning, naming why. Asked once a process."""
    if jax.default_backend() != "gpu":
        return False
    try:
        build()
    except RuntimeError as e:
        warnings.warn(f"color_update='cuda' is not available, using 'kernel': {e}", stacklevel=2)
        return False
    return True


def ensure_registered() -> None:
    """Builds the GPU library if needed and registers its handler as the CUDA FFI target (once a process)."""
    if TARGET in _registered:
        return
    if jax.default_backend() != "gpu":
        raise RuntimeError(f"color_update='cuda' needs a CUDA GPU; the default backend is {jax.default_backend()!r} "
                           "(color_update='kernel' runs the same sweep everywhere)")
    handle = ctypes.cdll.LoadLibrary(str(build()))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handle.VhrXpbdSweep), platform="CUDA")
    jax.ffi.register_ffi_target(PAIRS_TARGET, jax.ffi.pycapsule(handle.VhrXpbdSweepPairs), platform="CUDA")
    jax.ffi.register_ffi_target(SEARCH_TARGET, jax.ffi.pycapsule(handle.VhrPairSearch), platform="CUDA")
    jax.ffi.register_ffi_target(CONTACTS_TARGET, jax.ffi.pycapsule(handle.VhrContacts), platform="CUDA")
    jax.ffi.register_ffi_target(CONTACT_END_TARGET, jax.ffi.pycapsule(handle.VhrContactEnd), platform="CUDA")
    jax.ffi.register_ffi_target(LABELS_TARGET, jax.ffi.pycapsule(handle.VhrLabelForces), platform="CUDA")
    _registered.add(TARGET)


def _arrays_held(layout: str) -> int:
    return 2 if layout == "shared" else 1


def scene_bytes(p: int, layout: str = "positions") -> int:
    """Shared memory a scene of `p` particles takes in a sweep's block in `layout` (``LAYOUTS``)."""
    return p * BYTES_PER_PARTICLE * _arrays_held(layout)


def capacity(layout: str = "positions") -> int:
    """The most particles a scene may have in `layout` (``LAYOUTS``): what it holds in a block's shared memory."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    return SHARED_MEMORY_BYTES // (BYTES_PER_PARTICLE * _arrays_held(layout))


def _launch_shape(p: int, threads: int | None, layout: str | None,
                  group: int | None = None) -> tuple[int, str, int]:
    """(threads a scene, layout, scenes a block) of a scene of `p` particles, the defaults filled in;
    raises where what the layout holds does not fit a block's shared memory, or the group its threads."""
    if layout is None:
        layout = "positions"
    if p > capacity(layout):
        need = scene_bytes(p, layout)
        held = {"shared": "x0 and dx", "global": "dx", "positions": "positions"}[layout]
        raise ValueError(f"color_update='cuda' holds a scene's {held} in shared memory (layout {layout!r}): "
                         f"{p} particles need {need} bytes, a block has at most {SHARED_MEMORY_BYTES} "
                         f"({capacity(layout)} particles); use color_update='kernel'")
    if group is None:
        group = 1
    if not isinstance(group, (int, np.integer)) or group < 1:
        raise ValueError(f"scenes_per_block must be a positive integer, got {group!r}")
    if threads is None:  # the default, fewer where a block of `group` scenes would pass 1,024 threads
        threads = max(32, min(default_threads(p, layout), 1024 // group // 32 * 32))
    if group * threads > 1024:
        raise ValueError(f"scenes_per_block={group} x {threads} threads a scene = {group * threads} threads, "
                         "a block has at most 1024")
    if group * scene_bytes(p, layout) > SHARED_MEMORY_BYTES:
        raise ValueError(f"scenes_per_block={group} scenes of {p} particles (layout {layout!r}) need "
                         f"{group * scene_bytes(p, layout)} bytes of shared memory, a block "
                         f"has at most {SHARED_MEMORY_BYTES}")
    return threads, layout, int(group)


def default_threads(p: int, layout: str = "positions") -> int:
    """Threads of a scene's block: the fewest of 128, 256, 512 with which the blocks an SM's shared memory
    holds have at least three quarters of its threads resident, else 1,024. Small blocks wait less at the
    colours' barriers, more of them keep the SM busy. On an H100 (2026-12-25, the positions layout, 1,024
    scenes a substep): 25 x 25 sheets 158 us at 128 threads against 178 at 256 and 230 at 512; 50 x 50
    499 at 256 against 539 at 512 and 651 at 128; 100 x 100 1.97 ms at 1,024 (one block an SM)."""
    held = max(1, scene_bytes(p, layout))
    for threads in (128, 256, 512):
        resident = min(SHARED_MEMORY_BYTES // held, SM_THREADS // threads, SM_BLOCKS)
        if resident * threads >= 3 * SM_THREADS // 4:
            return threads
    return 1024


def _attrs(colors: dict, alpha_scale: float, threads: int, layout: str, group: int) -> dict:
    return dict(stretch_colors=np.int64(colors["stretch"]), shear_colors=np.int64(colors["shear"]),
                bend_colors=np.int64(colors["bend"]), alpha_scale=np.float32(alpha_scale), threads=np.int64(threads),
                layout=np.int64(LAYOUTS[layout]), group=np.int64(group))


def _sweep_args(packed: dict, x0, dx) -> list:
    """The handlers' first 20 operands: the 18 packed constraint arrays, then x0 and dx (float32)."""
    constraints = [a for name, _, _ in gs_kernel.KINDS for a in packed[name]]
    return constraints + [x0.astype(jnp.float32), dx.astype(jnp.float32)]


def colour_extents(packed: dict, colors: dict) -> dict:
    """kind -> (K,) int32: each colour's rows up to and with its last unmasked one. The rows past it (a
    colour's padding to the longest colour, masked rows at its end) change nothing, and the kernel
    does not visit them: on a 25 x 25 sheet 45 % of the packed rows. Computed where the rows are packed
    (once a frame) and passed to `sweep`, or by `sweep` itself."""
    out = {}
    for name, _, _ in gs_kernel.KINDS:
        mask = jnp.asarray(packed[name].mask)
        k = colors[name]
        live = mask.reshape(mask.shape[:-1] + (k, mask.shape[-1] // k)) != 0
        ends = jnp.arange(1, live.shape[-1] + 1, dtype=jnp.int32)
        out[name] = jnp.max(jnp.where(live, ends, 0), axis=-1).astype(jnp.int32)
    return out


def _extent_args(packed: dict, colors: dict, extents: dict | None) -> list:
    extents = colour_extents(packed, colors) if extents is None else extents
    return [jnp.asarray(extents[name]).astype(jnp.int32) for name, _, _ in gs_kernel.KINDS]


def sweep(packed: dict, colors: dict, x0: jax.Array, dx: jax.Array, alpha_scale: float, *,
          threads: int | None = None, layout: str | None = None, scenes_per_block: int | None = None,
          extents: dict | None = None):
    """One sweep over every colour of stretch, shear and bend from zero multipliers.

    Args:
      packed: kind -> ``gs_kernel.Packed`` (shared by all scenes or batched with them).
      colors: kind -> number of colours K. x0: (P, 3) substep-start positions; dx: (P, 3).
      alpha_scale: 1 / h^2. threads: CUDA threads of a scene's block (a multiple of 32, <= 1024);
        None: ``default_threads`` (128 for a 25 x 25 sheet, 256 for 50 x 50, 512 for the gown, 1,024
        for 100 x 100 in the positions layout).
      layout: what a scene's block holds in shared memory (``LAYOUTS``): ``"shared"`` (x0 and dx, up to
        ``capacity("shared")``, 9,685 particles), ``"global"`` (dx; x0 read from global memory, up to
        19,370) or ``"positions"`` (x0 + dx, up to 19,370); None: ``"positions"``, the fastest of the three
        on an H100 (1,024 100 x 100 sheets: 1.97 against 2.25 ms a substep for dx alone, 50 x 50: 499 against
        549 us for x0 beside dx, both at their best threads; dressing generation 12,255 against 11,992
        frames/s). Its results differ from the others' by float32 rounding at the positions' magnitude.
      scenes_per_block: scenes a block holds side by side (`threads` each, at most 1,024 threads and the
        shared memory of a block in all), stepping through the colours together so that a colour's rows,
        read once from L2, serve the block's other scenes from L1; None: 1. Each scene's result does not
        depend on it. On an H100 it did not pay (1,024 25 x 25 sheets at 128 threads: 150 us a substep
        alone, 154 / 166 / 178 with 2 / 4 / 8 scenes a block): the sweep waits on each row's chain of
        dependent instructions, not on the rows' bytes. Built with ``-DVHR_SWEEP_FOLD=1``
        (``$VHR_JAX_NVCC_FLAGS``, an experiment) a block's threads instead all step through the rows, each
        projecting every row it loads for each of the block's scenes (the positions layout, rows shared
        by the scenes).
      extents: ``colour_extents(packed, colors)`` if already computed (None: computed here).

    On a GPU the rows divide and take square roots with the quick forms, subnormals flushed
    (``VHR_SWEEP_FAST_MATH`` in the source; within two ulps of IEEE, tested against the XLA sweep like
    the rest): 1.13-1.20x on an H100 without the flush, 1.03-1.04x more with it on an H200.

    Returns dx (P, 3) after the sweep; under ``jax.vmap`` the scenes are the kernel's blocks.
    """
    threads, layout, group = _launch_shape(x0.shape[0], threads, layout, scenes_per_block)
    attrs = _attrs(colors, alpha_scale, threads, layout, group)
    ensure_registered()
    args = _sweep_args(packed, x0, dx) + _extent_args(packed, colors, extents)
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(dx.shape, dx.dtype), vmap_method="expand_dims",
                            input_output_aliases={19: 0})
    return call(*args, **attrs)


def sweep_pairs(packed: dict, colors: dict, x0: jax.Array, dx: jax.Array, alpha_scale: float, w: jax.Array,
                pi: jax.Array, pj: jax.Array, count: jax.Array, distance: float, mu_s: float, mu_k: float, *,
                threads: int | None = None, layout: str | None = None, scenes_per_block: int | None = None,
                extents: dict | None = None):
    """`sweep`, then cloth self-collision over the frame's pair list in the same kernel, on the
    displacements the sweep left (``xpbd._solve_self_collision_pairs``, the pass of ``pair_kernel``).

    Args (beyond `sweep`'s):
      w: (P,) inverse masses. pi, pj: (M,) int32 pair ends, the first `count` real, the rest the
        sentinel P. count: () int32 pairs listed (may exceed M: the list holds M).
      distance: the self-collision distance [m]; mu_s, mu_k: static and kinetic friction.

    Returns (dx (P, 3) after the sweep and the pairs' velocity-changing corrections, the pairs'
    stale-overlap shift (P, 3)).
    """
    threads, layout, group = _launch_shape(x0.shape[0], threads, layout, scenes_per_block)
    attrs = _attrs(colors, alpha_scale, threads, layout, group)
    ensure_registered()
    p = x0.shape[0]
    args = _sweep_args(packed, x0, dx)
    args += [w.astype(jnp.float32), pi.astype(jnp.int32), pj.astype(jnp.int32),
             jnp.reshape(count, (1,)).astype(jnp.int32)]
    args += _extent_args(packed, colors, extents)
    call = jax.ffi.ffi_call(PAIRS_TARGET, (_f32(p, 3), _f32(p, 3), _f32(p), _f32(p, 3)), vmap_method="expand_dims",
                            input_output_aliases={19: 0})
    out, shift, _, _ = call(*args, **attrs, distance=np.float32(distance),
                            mu_s=np.float32(mu_s), mu_k=np.float32(mu_k))
    return out, shift


def _host_args(packed: dict, colors: dict, x0, dx, extents=None):
    """What the host entry points take for one scene: (the arrays, which must outlive the call: the
    18 constraint arrays, x0, dx and the kinds' colour extents; their pointers; the rows, colours
    and aux rows of each kind; P)."""
    arrays = [np.ascontiguousarray(np.asarray(a), dtype=np.int32 if np.asarray(a).dtype.kind in "iu" else np.float32)
              for name, _, _ in gs_kernel.KINDS for a in packed[name]]
    arrays += [np.ascontiguousarray(np.asarray(a, np.float32)) for a in (x0, dx)]
    arrays += [np.ascontiguousarray(np.asarray(a), dtype=np.int32) for a in _extent_args(packed, colors, extents)]
    ptrs = (ctypes.c_void_p * len(arrays))(*[a.ctypes.data for a in arrays])
    dims = np.asarray([d for name, _, _ in gs_kernel.KINDS
                       for d in (packed[name].rest.shape[0], colors[name], packed[name].aux.shape[0])], np.int32)
    return arrays, ptrs, dims, np.asarray(x0).shape[0]


def _floats(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_float))


def host_sweep(lib, packed: dict, colors: dict, x0, dx, alpha_scale: float, layout: str = "shared",
               extents: dict | None = None) -> np.ndarray:
    """`sweep` of one scene by the host library (`build_host`): dx (P, 3) after the sweep, the scene
    held as the kernel's `layout` (``LAYOUTS``) holds it, each colour's rows visited up to its extent
    (`extents`, ``colour_extents``; None: computed here)."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    arrays, ptrs, dims, p = _host_args(packed, colors, x0, dx, extents)
    out = np.zeros((p, 3), np.float32)
    handle.VhrXpbdSweepHost(ptrs, dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), ctypes.c_int(p),
                            ctypes.c_float(alpha_scale), ctypes.c_int(LAYOUTS[layout]), _floats(out))
    return out


def host_sweep_fold(lib, packed: dict, colors: dict, x0, dx, alpha_scale: float,
                    extents: dict | None = None) -> np.ndarray:
    """The sweep of several scenes whose rows are the same, each row projected for every scene before
    the next (the ``-DVHR_SWEEP_FOLD=1`` build's blocks of ``scenes_per_block`` scenes, in the positions
    layout), by the host library: x0, dx (S, P, 3) -> dx (S, P, 3)."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    x0, dx = np.asarray(x0, np.float32), np.asarray(dx, np.float32)
    if x0.ndim != 3 or x0.shape != dx.shape or x0.shape[-1] != 3:
        raise ValueError(f"x0 and dx must be the same (S, P, 3), got {x0.shape} and {dx.shape}")
    arrays, ptrs, dims, _ = _host_args(packed, colors, x0, dx, extents)
    scenes, p = x0.shape[:2]
    out = np.zeros((scenes, p, 3), np.float32)
    handle.VhrXpbdSweepFoldHost(ptrs, dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), ctypes.c_int(p),
                                ctypes.c_int(scenes), ctypes.c_float(alpha_scale), _floats(out))
    return out


def host_sweep_pairs(lib, packed: dict, colors: dict, x0, dx, alpha_scale: float, w, pi, pj, count, distance: float,
                     mu_s: float, mu_k: float, layout: str = "shared",
                     extents: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`sweep_pairs` of one scene by the host library (`build_host`): (dx, shift), each (P, 3)."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    arrays, ptrs, dims, p = _host_args(packed, colors, x0, dx, extents)
    pairs = [np.ascontiguousarray(np.asarray(w, np.float32))]
    pairs += [np.ascontiguousarray(np.asarray(a).reshape(-1), dtype=np.int32) for a in (pi, pj, count)]
    pair_ptrs = (ctypes.c_void_p * len(pairs))(*[a.ctypes.data for a in pairs])
    out, shift = np.zeros((p, 3), np.float32), np.zeros((p, 3), np.float32)
    handle.VhrXpbdSweepPairsHost(ptrs, dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), ctypes.c_int(p),
                                 ctypes.c_float(alpha_scale), ctypes.c_int(LAYOUTS[layout]),
                                 pair_ptrs, ctypes.c_int(pairs[1].shape[0]), ctypes.c_float(distance), ctypes.c_float(mu_s),
                                 ctypes.c_float(mu_k), _floats(out), _floats(shift))
    return out, shift


def search_bytes(p: int, table_size: int, threads: int = SEARCH_THREADS) -> int:
    """Shared memory of a scene's pair search: a 16-byte table row and a count a particle, a bucket
    end a bucket, the block's scan slots and a few scalars (``search_scratch`` in the source)."""
    return 4 * (5 * p + table_size + max(threads + 1, 96) + 7)


def search_fits(p: int, table_size: int) -> bool:
    """Whether `find_pairs` holds a scene of `p` particles and `table_size` buckets in a block's shared
    memory (the gown: 4,638 particles, 16,384 buckets, 162 KB)."""
    return search_bytes(p, table_size) <= SHARED_MEMORY_BYTES


def _search_inputs(x, mask, radius, exclusion_radius, rest_positions):
    """(x, mask, rest, scalars) as the search kernel reads them; the scalars 1 / cell edge, radius^2 and
    exclusion radius^2 computed by the operations ``neighbors`` uses, so the float tests are its own."""
    radius = jnp.asarray(radius, jnp.float32)
    exclusion = jnp.asarray(exclusion_radius, jnp.float32)
    scalars = jnp.stack([1.0 / (radius * (1.0 + neighbors.CELL_PAD)), radius * radius, exclusion * exclusion])
    x = jnp.where(mask[:, None], jax.lax.stop_gradient(x), 0.0).astype(jnp.float32)
    rest = (jnp.zeros((1, 3), jnp.float32) if rest_positions is None
            else jax.lax.stop_gradient(rest_positions).astype(jnp.float32))
    return x, mask.astype(jnp.int32), rest, scalars


def _search_attrs(per_particle, cell_capacity, table_size, candidate_capacity) -> tuple[dict, bool]:
    packed = candidate_capacity is not None and candidate_capacity < 14 * cell_capacity
    limit = candidate_capacity if packed else 2**31 - 1
    return dict(per_particle=per_particle, cell_capacity=cell_capacity, table_size=table_size,
                candidate_limit=limit), packed


def _pairs_of(pi, pj, stats, *, capacity, per_particle, cell_capacity, candidate_capacity, packed):
    """The NeighborPairs of the kernel's results, the overflow as ``neighbors.neighbor_pairs`` sets it."""
    total, max_pairs, max_cell_count, max_candidates = (stats[..., k] for k in range(4))
    overflow = (total > capacity) | (max_pairs > per_particle) | (max_cell_count > cell_capacity)
    if packed:
        overflow = overflow | (max_candidates > candidate_capacity)
    return neighbors.NeighborPairs(i=pi, j=pj, count=total, overflow=overflow, max_pairs=max_pairs,
                                   max_cell_count=max_cell_count, max_candidates=max_candidates)


def find_pairs(x: jax.Array, mask: jax.Array, *, radius: float, capacity: int, per_particle: int, cell_capacity: int,
               table_size: int, rest_positions: jax.Array | None = None, exclusion_radius: float = 0.0,
               candidate_capacity: int | None = None) -> neighbors.NeighborPairs:
    """``neighbors.neighbor_pairs`` as one CUDA block a scene: the same pairs in the same slots, the
    same statistics and overflow (arguments and result as there). Under ``jax.vmap`` the scenes are
    the kernel's blocks. The scene's table, bucket ends and counts must fit a block's shared memory
    (``search_fits``); ``xpbd`` uses the XLA search where they do not."""
    neighbors._check_args(x, mask, per_particle, rest_positions)
    if capacity < 1 or cell_capacity < 1 or table_size < 1:
        raise ValueError(f"capacity, cell_capacity and table_size must be >= 1, got {capacity}, {cell_capacity}, "
                         f"{table_size}")
    if candidate_capacity is not None and candidate_capacity < 1:
        raise ValueError(f"candidate_capacity must be >= 1 or None, got {candidate_capacity}")
    p = x.shape[0]
    if not search_fits(p, table_size):
        raise ValueError(f"the CUDA pair search holds a scene in shared memory: {p} particles and {table_size} "
                         f"buckets need {search_bytes(p, table_size)} bytes, a block has at most "
                         f"{SHARED_MEMORY_BYTES}; use neighbors.neighbor_pairs")
    attrs, packed = _search_attrs(per_particle, cell_capacity, table_size, candidate_capacity)
    ensure_registered()
    x, mask_i, rest, scalars = _search_inputs(x, mask, radius, exclusion_radius, rest_positions)
    call = jax.ffi.ffi_call(SEARCH_TARGET, (_i32(capacity), _i32(capacity), _i32(4)), vmap_method="expand_dims")
    pi, pj, stats = call(x, mask_i, rest, scalars, **{k: np.int64(v) for k, v in attrs.items()},
                         has_rest=np.int64(rest_positions is not None), threads=np.int64(SEARCH_THREADS))
    return _pairs_of(pi, pj, stats, capacity=capacity, per_particle=per_particle, cell_capacity=cell_capacity,
                     candidate_capacity=candidate_capacity, packed=packed)


def host_find_pairs(lib, x, mask, *, radius: float, capacity: int, per_particle: int, cell_capacity: int,
                    table_size: int, rest_positions=None, exclusion_radius: float = 0.0,
                    candidate_capacity: int | None = None) -> neighbors.NeighborPairs:
    """`find_pairs` of one scene by the host library (`build_host`), on NumPy arrays."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    attrs, packed = _search_attrs(per_particle, cell_capacity, table_size, candidate_capacity)
    xs, mask_i, rest, scalars = (np.ascontiguousarray(np.asarray(a)) for a in _search_inputs(
        jnp.asarray(x), jnp.asarray(mask, bool), radius, exclusion_radius, rest_positions))
    pi, pj, stats = np.zeros(capacity, np.int32), np.zeros(capacity, np.int32), np.zeros(4, np.int32)
    ints = lambda a: a.ctypes.data_as(ctypes.POINTER(ctypes.c_int32))  # noqa: E731
    handle.VhrPairSearchHost(_floats(xs), ints(mask_i), _floats(rest) if rest_positions is not None else None,
                             _floats(scalars), ctypes.c_int(xs.shape[0]), ctypes.c_int(capacity),
                             *(ctypes.c_int(attrs[k]) for k in ("per_particle", "cell_capacity", "table_size",
                                                                "candidate_limit")),
                             ints(pi), ints(pj), ints(stats))
    return _pairs_of(pi, pj, stats, capacity=capacity, per_particle=per_particle, cell_capacity=cell_capacity,
                     candidate_capacity=candidate_capacity, packed=packed)


#: The contacts kernel.
CONTACTS_TARGET = "vhr_contacts"
#: The contacts followed by the substep's end (positions, velocities, the frame's sums).
CONTACT_END_TARGET = "vhr_contact_end"
#: Floats of a geom in the contacts kernel's table: pos (3), rot (9, row-major), size (3), mu_s, mu_k.
GEOM_FLOATS = 17
#: The geom types the contacts kernel knows (``colliders.GeomType``: plane, sphere, capsule,
#: ellipsoid, cylinder, box); a world with another (a mesh) keeps the XLA contacts.
CONTACT_TYPES = (0, 2, 3, 4, 5, 6)


def contact_geoms(pos, rot, size, mu_s, mu_k) -> jax.Array:
    """The (G, 17) geom table of `contacts` from the colliders' arrays (pos (G, 3), rot (G, 3, 3),
    size (G, 3)) and each geom's static and kinetic friction (G,)."""
    g = pos.shape[0]
    return jnp.concatenate([pos, rot.reshape(g, 9), size, mu_s[:, None], mu_k[:, None]], axis=1).astype(jnp.float32)


def _contact_types(types) -> np.ndarray:
    """The static geom types as the kernels take them, (G,) int32; raises on a type they do not know."""
    types = np.asarray(types, np.int32)
    if not set(types.tolist()) <= set(CONTACT_TYPES):
        raise ValueError(f"the CUDA contacts know geom types {CONTACT_TYPES}, the world has {sorted(set(types.tolist()))}")
    return types


def _contact_outputs(p: int):
    return (_f32(p, 3), _f32(p), _f32(p, 3), _f32(p, 3), _f32(p, 3), _i32(p), _b8(p))


def contacts(x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, *, distance: float, slack: float, cull: bool):
    """A substep's contacts with the rigid geoms (``xpbd._contacts_xla``), a CUDA thread a particle.

    Args:
      x, dx: (P, 3) substep-start positions and displacement; lam_n (P,), lam_t (P, 3): the
        contact and friction multipliers so far. w: (P,) inverse masses; mask: (P,) valid particles.
      solved, near: (P,) bool, the frame's ellipsoid cull (the particles whose exact ellipsoid
        distance is solved; those near an ellipsoid at the frame's start); ignored without `cull`.
      geoms: (G, 17) from `contact_geoms`; types: static (G,) ``GeomType`` values (``CONTACT_TYPES``).
      distance: the contact distance [m]; slack: the cull check's rounding slack [m].

    Returns:
      (dx, lam_n, lam_t, surface (P, 3), normal (P, 3), geom (P,) int32, miss (P,) bool); under
      ``jax.vmap`` the scenes are the kernel's grid rows.

    On a GPU the divisions and roots take the quick forms (``VHR_CONTACT_FAST_MATH`` in the source;
    the ellipsoid's Newton steps excepted), tested against the XLA forms like the rest.
    """
    types = _contact_types(types)
    ensure_registered()
    p = x.shape[0]
    call = jax.ffi.ffi_call(CONTACTS_TARGET, _contact_outputs(p), vmap_method="expand_dims")
    return tuple(call(*map(_as_f32, (x, dx, lam_n, lam_t, w)), *map(_as_bool, (mask, solved, near)), geoms,
                      jnp.asarray(types), distance=np.float32(distance), slack=np.float32(slack),
                      cull=np.int64(int(cull))))


def host_contacts(lib, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, *, distance: float, slack: float,
                  cull: bool):
    """`contacts` of one scene by the host library (`build_host`), on NumPy arrays."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    floats = [_host(a, np.float32) for a in (x, dx, lam_n, lam_t, w, geoms)]
    bools = [_host(a, np.bool_) for a in (mask, solved, near)]
    types = _host(types, np.int32)
    p, g = floats[0].shape[0], types.shape[0]
    outs = [np.zeros(s.shape, s.dtype) for s in _contact_outputs(p)]
    handle.VhrContactsHost(*map(_ptr, floats[:5]), *map(_ptr, bools), _ptr(floats[5]), _ptr(types), ctypes.c_int(p),
                           ctypes.c_int(g), ctypes.c_float(distance), ctypes.c_float(slack), ctypes.c_int(int(cull)),
                           *map(_ptr, outs))
    return tuple(outs)


#: Threads of a contacts block, a thread a particle; with tethers, the substep's end sums each block's
#: tether reaction into one slot (``reaction_slots``) of the frame's reaction.
CONTACT_THREADS = 256


def reaction_slots(p: int) -> int:
    """The slots of `contacts_end`'s tether reaction for P particles: one a block of ``CONTACT_THREADS``."""
    return -(-p // CONTACT_THREADS)


def block_sums(v: jax.Array) -> jax.Array:
    """(P, 3) -> (reaction_slots(P), 3): the sums over each block of ``CONTACT_THREADS`` particles, as
    `contacts_end` adds a substep's tether steps to the frame's reaction."""
    slots = reaction_slots(v.shape[0])
    v = jnp.pad(v, ((0, slots * CONTACT_THREADS - v.shape[0]), (0, 0)))
    return jnp.sum(v.reshape(slots, CONTACT_THREADS, 3), axis=1)


def _end_outputs(p: int):
    return (_f32(p, 3), _f32(p, 3), _f32(p), _f32(p, 3), _b8(p), _f32(p, 3), _f32(p, 3), _i32(p), _b8(p),
            _f32(reaction_slots(p), 3))


#: contacts_end's inputs that share their results' buffers (input index: result index): x, the frame's
#: sums and (with tethers) its reaction are updated in place, so a solver's loop carries them without a
#: copy a substep.
END_ALIASES = {0: 0, 10: 2, 11: 3, 12: 4, 13: 5, 14: 6, 15: 7}
TETHER_ALIAS = {20: 9}


def contacts_end(x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, sums, *, distance: float, slack: float,
                 cull: bool, h: float, damp: float, alpha: float, tethers=None):
    """The tethers (if given), `contacts`, then the substep's end in the same kernel (``xpbd._frame``
    with one iteration): v = dx / h * damp, x + dx, and the frame's sums.

    Args (beyond `contacts`'):
      sums: (force (P,), friction (P, 3), touching (P,) bool, point (P, 3), normal (P, 3), geom (P,)
        int32), the frame's sums before this substep.
      h: the substep [s]; damp: the velocity damping factor; alpha: 1 / h^2.
      tethers: None, or (anchor (P,) int32, length (P,), mask (P,) bool, points (A, 3), reaction
        (reaction_slots(P), 3)): each particle's tether to anchor point points[anchor] projected first
        (``xpbd._tether_step`` from zero multipliers), and the frame's tether reaction so far, to which
        each block of particles adds its tether steps' sum (``block_sums``).

    Returns:
      (x (P, 3), v (P, 3), the sums after the substep as `sums`, miss (P,) bool, the reaction after the
      substep (None without tethers)). x, the sums and the reaction are updated in place
      (``END_ALIASES``, ``TETHER_ALIAS``): under ``jax.vmap`` they must carry the scenes' axis as the
      results do (a loop's carry does), where the other inputs may be shared.
    """
    types = _contact_types(types)
    ensure_registered()
    p = x.shape[0]
    force, friction, touching, point, normal, geom = sums
    if tethers is None:
        # Placeholders the kernel does not read (its reaction result is left unwritten and dropped).
        tether_args = (jnp.zeros(1, jnp.int32), jnp.zeros(1, jnp.float32), jnp.zeros(1, bool),
                       jnp.zeros((1, 3), jnp.float32), jnp.zeros((reaction_slots(p), 3), jnp.float32))
    else:
        anchor, length, tether_mask, points, reaction = tethers
        tether_args = (jnp.asarray(anchor).astype(jnp.int32), _as_f32(length), _as_bool(tether_mask), _as_f32(points),
                       _as_f32(reaction))
    call = jax.ffi.ffi_call(CONTACT_END_TARGET, _end_outputs(p), vmap_method="expand_dims",
                            input_output_aliases=END_ALIASES | (TETHER_ALIAS if tethers is not None else {}))
    out = call(*map(_as_f32, (x, dx, lam_n, lam_t, w)), *map(_as_bool, (mask, solved, near)), geoms,
               jnp.asarray(types), _as_f32(force), _as_f32(friction), _as_bool(touching), _as_f32(point),
               _as_f32(normal), jnp.asarray(geom).astype(jnp.int32), *tether_args, distance=np.float32(distance),
               slack=np.float32(slack), cull=np.int64(int(cull)), h=np.float32(h), damp=np.float32(damp),
               alpha=np.float32(alpha), tethers=np.int64(tethers is not None))
    x, v, force, friction, touching, point, normal, geom, miss, reaction = out
    return x, v, (force, friction, touching, point, normal, geom), miss, reaction if tethers is not None else None


def host_contacts_end(lib, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, sums, *, distance: float,
                      slack: float, cull: bool, h: float, damp: float, alpha: float, tethers=None,
                      in_place: bool = True):
    """`contacts_end` of one scene by the host library (`build_host`), on NumPy arrays. `in_place`: the sums
    updated where they lie, as on the GPU (END_ALIASES; a particle touching nothing leaves them unread and
    unwritten), else written to fresh buffers."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    f = lambda a: _host(a, np.float32)  # noqa: E731
    b = lambda a: _host(a, np.bool_)  # noqa: E731
    force, friction, touching, point, normal, geom = sums
    keep = [f(x), f(dx), f(lam_n), f(lam_t), f(w), b(mask), b(solved), b(near), f(geoms), _host(types, np.int32),
            f(force), f(friction), f(point), f(normal), b(touching), _host(geom, np.int32)]
    p, g = keep[0].shape[0], keep[9].shape[0]
    if tethers is None:
        tkeep = [np.zeros(1, np.int32), np.zeros(1, np.float32), np.zeros(1, bool), np.zeros((1, 3), np.float32),
                 np.zeros((reaction_slots(p), 3), np.float32)]
    else:
        anchor, length, tether_mask, points, reaction = tethers
        tkeep = [_host(anchor, np.int32), f(length), b(tether_mask), f(points), f(reaction)]
    outs = [np.zeros(s.shape, s.dtype) for s in _end_outputs(p)]  # x, v, force, friction, touching, point, normal, ...
    order = [outs[0], outs[1], outs[2], outs[3], outs[5], outs[6], outs[4], outs[7], outs[8], outs[9]]
    # In place, as on the GPU (END_ALIASES): each result starts as its input and is passed as both.
    for result, given in zip(order[2:8], keep[10:16]):
        result[...] = given if in_place else 0
    inputs = order[2:8] if in_place else [keep[k] for k in (10, 11, 12, 13, 14, 15)]
    handle.VhrContactEndHost(*map(_ptr, keep[:10]), ctypes.c_int(p), ctypes.c_int(g), ctypes.c_float(distance),
                             ctypes.c_float(slack), ctypes.c_int(int(cull)), *map(_ptr, inputs), ctypes.c_float(h),
                             ctypes.c_float(damp), ctypes.c_float(alpha), *map(_ptr, tkeep[:4]),
                             ctypes.c_int(tkeep[3].shape[0]), _ptr(tkeep[4]), ctypes.c_int(int(tethers is not None)),
                             *map(_ptr, order))
    x, v, force, friction, touching, point, normal, geom, miss, reaction = outs
    return x, v, (force, friction, touching, point, normal, geom), miss, reaction if tethers is not None else None


#: The force labels kernel.
LABELS_TARGET = "vhr_label_forces"


def label_bytes(n: int, m: int) -> int:
    """Shared memory of a scene's labels: 16 bytes a point, 24 a contact and a few scalars."""
    return 4 * (4 * n + 6 * m + 4)


def label_fits(n: int, m: int) -> bool:
    """Whether `label_forces` holds a scene of `n` points and `m` contacts in a block's shared memory."""
    return label_bytes(n, m) <= SHARED_MEMORY_BYTES


def _label_attrs(radius: float, exponent: float) -> dict:
    # The threshold as labels._weights compares: the Python product, rounded to float32.
    return dict(r2=np.float32(radius * radius), exponent=np.float32(exponent),
                paper=np.int64(exponent == 0.5))


def label_forces(points, point_mask, contact_points, contact_forces, contact_mask, *, radius: float, exponent: float):
    """``labels.distribute_forces`` as one CUDA block a scene (arguments and results as there: force
    (N,), unassigned ()). Not differentiable (labels are targets): the inputs are stop_gradient-ed.
    Under ``jax.vmap`` the scenes are the kernel's blocks."""
    n, m = points.shape[0], contact_points.shape[0]
    if not label_fits(n, m):
        raise ValueError(f"the CUDA labels hold a scene in shared memory: {n} points and {m} contacts need "
                         f"{label_bytes(n, m)} bytes, a block has at most {SHARED_MEMORY_BYTES}; use the XLA labels")
    ensure_registered()
    f32 = lambda a: _as_f32(jax.lax.stop_gradient(a))  # noqa: E731
    ints = lambda a: jnp.asarray(a).astype(jnp.int32)  # noqa: E731
    call = jax.ffi.ffi_call(LABELS_TARGET, (_f32(n), _f32(1)), vmap_method="expand_dims")
    force, unassigned = call(f32(points), ints(point_mask), f32(contact_points), f32(contact_forces),
                             ints(contact_mask), **_label_attrs(radius, exponent))
    return force, unassigned[0]


def host_label_forces(lib, points, point_mask, contact_points, contact_forces, contact_mask, *, radius: float,
                      exponent: float):
    """`label_forces` of one scene by the host library (`build_host`), on NumPy arrays."""
    handle = ctypes.cdll.LoadLibrary(str(lib))
    keep = [_host(points, np.float32), _host(point_mask, np.int32), _host(contact_points, np.float32),
            _host(contact_forces, np.float32), _host(contact_mask, np.int32)]
    n, m = keep[0].shape[0], keep[2].shape[0]
    force, unassigned = np.zeros(n, np.float32), np.zeros(1, np.float32)
    attrs = _label_attrs(radius, exponent)
    handle.VhrLabelForcesHost(*map(_ptr, keep), ctypes.c_int(n), ctypes.c_int(m), ctypes.c_float(attrs["r2"]),
                              ctypes.c_float(attrs["exponent"]), ctypes.c_int(int(attrs["paper"])), _ptr(force),
                              _ptr(unassigned))
    return force, unassigned[0]
