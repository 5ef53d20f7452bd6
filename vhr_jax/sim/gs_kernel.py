"""One coloured Gauss-Seidel sweep of the cloth constraints as a single Pallas kernel.

The XLA form of the sweep (``xpbd._solve_gauss_seidel``) is a loop over colours whose every trip
is a few kernels: gather the colour's particles, project, scatter the corrections. A cloth has
dozens of colours, so a substep is hundreds of small kernels, each reading and writing the
batch's whole displacement array. Here one kernel program per scene runs every colour of
every kind (stretch, shear, isometric bend) in turn: a colour is projected in chunks of
at most ``chunk`` constraints (rows of one colour share no particle, so a chunk's stores never
collide), and a barrier between colours makes one colour's corrections visible to the next.
A scene's displacements stay in the GPU's caches through the sweep instead of travelling
through memory once per colour. Under ``jax.vmap`` the scenes become the kernel's grid.

On a GPU the kernel is compiled through Pallas' Triton backend; elsewhere it runs in Pallas'
interpret mode (the same program as XLA ops), which is what the tests compare with the XLA
sweep. The sweep is forward only: ``xpbd`` wraps it in a ``jax.custom_vjp`` whose backward pass
is the XLA sweep's, so rollouts through it stay differentiable.

Layout (``Packed``, built once per frame by ``pack``): each kind's colour blocks (K colours of
S rows) padded to S' rows and flattened colour-major to R = K S' rows, every field stored
component-major as (n, R) so a chunk's loads are contiguous. A colour is projected as whole
chunks and then its remainder as power-of-two pieces (Triton's blocks are powers of two), the
remainder rounded up to whole ``lane`` rows (one row per thread of the program: 32 x warps) so
that a piece never leaves a thread idle that a larger piece would use (``padded_rows``,
``color_pieces``). Rounding a colour up to one power of two instead padded the gown's 35,992
rows to 49,152 at 1,024-row chunks; to whole lanes of 128 it pads them to 38,272. Multipliers use the
same (n, R) layout: (1, R) for stretch and shear, (3, R) for the bending hinges' vectors.

A particle's x0 and dx are read and written either as three scattered 4-byte words of the (P, 3)
arrays (``layout="components"``) or as one aligned 16-byte row of (P, 4) copies with a zero fourth
lane (``"vec4"``: a bending row's 24 scattered loads and 12 scattered stores become 8 and 4); the
projection is written once over a small vector algebra (``LAYOUTS``) and the same for both.
vec4 is the default: on an H100 it ran the sweep of 256 gown-sized sheets 1.48x faster (132 -> 89 ms
per two frames, 2026-12-24), the padding copies included. A third layout, x0 and dx side by side in
one 32-byte row of a (P, 2, 4) copy (one L2 sector read a particle where vec4 reads two), was
removed: on an H200 it ran the sweep of a 68 x 68 sheet in 256 scenes 1.58x slower than vec4
(114.3 against 72.3 ms per two frames, 2026-12-24).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from vhr_jax import safe

#: Kinds in sweep order, with the particles per row and the multiplier components per row.
KINDS = (("stretch", 2, 1), ("shear", 3, 1), ("bend", 4, 3))


class Packed(NamedTuple):
    """One constraint kind's colour blocks in kernel layout (R = colours x padded rows).

    idx and w are (arity, R); rest and compliance (R,); aux (n_aux, R) (shear: the rest-frame
    inverse's entries a00, a01, a10, a11; bend: the hinge weights K_0..K_3; stretch: none, a
    (1, R) zero row); mask (R,) int32, 0 for padding rows (whose idx point at particle 0).
    """

    idx: jax.Array
    w: jax.Array
    rest: jax.Array
    compliance: jax.Array
    aux: jax.Array
    mask: jax.Array


#: The smallest piece of a colour: 16 rows (a tiny colour pads to a power of two >= this).
MIN_ROWS = 16


def padded_rows(rows_per_color: int, chunk: int, lane: int) -> int:
    """Rows per colour after padding (S -> S'): whole chunks of `chunk` rows, then the remainder
    rounded up to whole `lane`s (a colour of at most one lane: to the next power of two, at
    least `MIN_ROWS`). `chunk` and `lane` are powers of two; a lane above the chunk is the chunk."""
    lane = min(lane, chunk)
    if rows_per_color <= lane:
        return max(MIN_ROWS, 1 << max(rows_per_color - 1, 0).bit_length())
    return -(-rows_per_color // lane) * lane


def color_pieces(padded: int, chunk: int) -> tuple[int, tuple[int, ...]]:
    """How a colour of `padded` rows (`padded_rows`) is projected: (number of whole chunks,
    the remainder's power-of-two pieces, largest first); the pieces sum to ``padded % chunk``."""
    q, r = divmod(padded, chunk)
    return q, tuple(1 << b for b in reversed(range(r.bit_length())) if r >> b & 1)


def pack(idx, w, rest, compliance, aux, mask, chunk: int, lane: int) -> Packed:
    """Kernel layout of one kind's colour blocks: arrays of shape (K, S, ...) -> `Packed`."""
    k, s, arity = idx.shape
    sp = padded_rows(s, chunk, lane)
    pad = sp - s

    def rows(a, fill=0):
        a = jnp.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2), constant_values=fill)
        return a.reshape((k * sp,) + a.shape[2:])

    aux = aux.reshape(k, s, -1) if aux.size else jnp.zeros((k, s, 1), w.dtype)
    return Packed(
        idx=rows(idx).T.astype(jnp.int32),
        w=rows(w).T,
        rest=rows(rest),
        compliance=rows(compliance),
        aux=rows(aux).T,
        mask=rows(mask.astype(jnp.int32)),
    )


def unpack_rows(packed: Packed, colors: int):
    """(K, S', ...) arrays (idx, w, rest, compliance, aux, mask) of a `Packed` kind: the XLA
    sweep's layout, used by the reference and by the backward pass."""
    r = packed.rest.shape[0]
    sp = r // colors
    blk = lambda a: a.reshape((colors, sp) + a.shape[1:])
    return (blk(packed.idx.T), blk(packed.w.T), blk(packed.rest), blk(packed.compliance),
            blk(packed.aux.T), blk(packed.mask) != 0)


def norm3(x, y, z):
    """|(x, y, z)| of component arrays, 0 (not NaN, finite gradient) below ``safe.TINY_SQ``."""
    return _root(x * x + y * y + z * z)


def _root(sq):
    nz = sq > safe.TINY_SQ
    return jnp.where(nz, jnp.sqrt(jnp.where(nz, sq, 1.0)), 0.0)


class _Components:
    """Vector algebra of the ``"components"`` layout: positions (P, 3); a vector of a chunk's
    rows is a list of three (rows,) arrays, a particle read or written as three 4-byte words."""

    width = 3

    @staticmethod
    def load(ref, i):
        return [ref[i, c] for c in range(3)]

    @staticmethod
    def store(ref, i, v, m):
        for c in range(3):
            plt.store(ref.at[i, c], v[c], mask=m)

    add = staticmethod(lambda u, v: [a + b for a, b in zip(u, v)])
    sub = staticmethod(lambda u, v: [a - b for a, b in zip(u, v)])
    neg = staticmethod(lambda v: [-a for a in v])
    scale = staticmethod(lambda v, s: [a * s for a in v])
    div = staticmethod(lambda v, s: [safe.safe_div(a, s) for a in v])
    dot = staticmethod(lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2])
    norm = staticmethod(lambda v: norm3(*v))
    component = staticmethod(lambda v, q: v[q])
    of_components = staticmethod(list)


class _Vec4:
    """Vector algebra of the ``"vec4"`` layout: positions (P, 4), the fourth lane zero; a vector
    of a chunk's rows is one (rows, 4) array, a particle read or written as one 16-byte row
    (one aligned vector load or store a particle instead of three scattered words)."""

    width = 4

    @staticmethod
    def load(ref, i):
        return ref[i[:, None], jnp.arange(4)[None, :]]  # both indices arrays (interpret mode)

    @staticmethod
    def store(ref, i, v, m):
        plt.store(ref.at[i[:, None], jnp.arange(4)[None, :]], v, mask=jnp.broadcast_to(m[:, None], v.shape))

    add = staticmethod(lambda u, v: u + v)
    sub = staticmethod(lambda u, v: u - v)
    neg = staticmethod(lambda v: -v)
    scale = staticmethod(lambda v, s: v * s[:, None])
    div = staticmethod(lambda v, s: safe.safe_div(v, s[:, None]))
    dot = staticmethod(lambda u, v: jnp.sum(u * v, axis=1))
    norm = staticmethod(lambda v: _root(jnp.sum(v * v, axis=1)))

    @staticmethod
    def component(v, q):
        return jnp.sum(jnp.where(jnp.arange(4)[None, :] == q, v, 0.0), axis=1)

    @staticmethod
    def of_components(cs):
        lanes = jnp.arange(4)[None, :]
        out = jnp.where(lanes == 0, cs[0][:, None], 0.0)
        for q in range(1, len(cs)):
            out = jnp.where(lanes == q, cs[q][:, None], out)
        return out


#: Particle layouts of the kernel (``sweep``'s ``gather``).
LAYOUTS = {"components": _Components, "vec4": _Vec4}


def _kernel(colors: dict, chunk: int, alpha_scale: float, barrier: bool, V=_Components, fresh: bool = False):
    """The kernel body for `colors` = {kind: K} with vector algebra `V` (a ``LAYOUTS`` entry);
    refs are ordered as in `sweep`. `fresh`: the multipliers start at zero and are neither read
    nor written (no multiplier refs)."""

    def kernel(*refs):
        n_in = 6 * len(KINDS) + 2 + (0 if fresh else len(KINDS))
        ins, outs = refs[:n_in], refs[n_in:]
        sets = {name: ins[6 * i:6 * i + 6] for i, (name, _, _) in enumerate(KINDS)}
        x0_ref = ins[6 * len(KINDS)]
        dx_ref = outs[0]
        lam_refs = dict.fromkeys([k for k, _, _ in KINDS]) if fresh else dict(zip([k for k, _, _ in KINDS], outs[1:]))

        def gather(i):
            """Positions x0 + dx of particles i, relative coordinates come from differences."""
            return V.load(x0_ref, i), V.load(dx_ref, i)

        def rel(a, b):
            """(x_b - x_a) evaluated as (x0_b - x0_a) + (dx_b - dx_a)."""
            return V.add(V.sub(b[0], a[0]), V.sub(b[1], a[1]))

        n_particles = x0_ref.shape[0]

        def add(i, d, corr, m):
            # Padding rows point at particle 0: masked, and also sent out of bounds, where the
            # interpret mode's scatter (which writes masked lanes' old values) drops them.
            V.store(dx_ref, jnp.where(m, i, n_particles), V.add(d, corr), m)

        for name, arity, n_lam in KINDS:
            idx_ref, w_ref, rest_ref, comp_ref, aux_ref, mask_ref = sets[name]
            lam_ref = lam_refs[name]
            padded = rest_ref.shape[0] // colors[name]
            n_chunks, pieces = color_pieces(padded, chunk)

            def project(start, rows, name=name, arity=arity, n_lam=n_lam, idx_ref=idx_ref,
                        w_ref=w_ref, rest_ref=rest_ref, comp_ref=comp_ref, aux_ref=aux_ref,
                        mask_ref=mask_ref, lam_ref=lam_ref):
                """Rows [start, start + rows) of one colour (`rows` static, a power of two)."""
                sl = pl.ds(start, rows)
                ids = [idx_ref[a, sl] for a in range(arity)]
                ws = [w_ref[a, sl] for a in range(arity)]
                m = mask_ref[sl] != 0
                at = comp_ref[sl] * alpha_scale
                pts = [gather(i) for i in ids]
                lams = [0.0] * n_lam if fresh else [lam_ref[c, sl] for c in range(n_lam)]
                if name == "stretch":
                    d = rel(pts[0], pts[1])
                    length = V.norm(d)
                    n = V.div(d, length)
                    dlam = safe.safe_div(-(length - rest_ref[sl]) - at * lams[0], ws[0] + ws[1] + at)
                    dlam = jnp.where(m, dlam, 0.0)
                    grads = [V.neg(n), n]
                    dlams = [dlam]
                    corr = [V.scale(V.scale(grads[a], ws[a]), dlam) for a in range(2)]
                elif name == "shear":
                    a00, a01, a10, a11 = (aux_ref[q, sl] for q in range(4))
                    e1, e2 = rel(pts[0], pts[1]), rel(pts[0], pts[2])
                    f1 = V.add(V.scale(e1, a00), V.scale(e2, a10))
                    f2 = V.add(V.scale(e1, a01), V.scale(e2, a11))
                    n1, n2 = V.norm(f1), V.norm(f2)
                    inv12 = safe.safe_div(1.0, n1 * n2)
                    cos = V.dot(f1, f2) * inv12
                    s1, s2 = safe.safe_div(cos, n1 * n1), safe.safe_div(cos, n2 * n2)
                    g1 = V.sub(V.scale(f2, inv12), V.scale(f1, s1))
                    g2 = V.sub(V.scale(f1, inv12), V.scale(f2, s2))
                    ge1 = V.add(V.scale(g1, a00), V.scale(g2, a01))
                    ge2 = V.add(V.scale(g1, a10), V.scale(g2, a11))
                    grads = [V.neg(V.add(ge1, ge2)), ge1, ge2]
                    sq = [V.dot(g, g) for g in grads]
                    denom = ws[0] * sq[0] + ws[1] * sq[1] + ws[2] * sq[2] + at
                    dlam = safe.safe_div(-(cos - rest_ref[sl]) - at * lams[0], denom)
                    dlam = jnp.where(m, dlam, 0.0)
                    dlams = [dlam]
                    corr = [V.scale(V.scale(grads[a], ws[a]), dlam) for a in range(3)]
                else:  # isometric bend: c = sum_a K_a x_a, a vector constraint
                    kw = [aux_ref[a, sl] for a in range(4)]
                    xs = [rel(pts[0], pts[a]) for a in range(1, 4)]
                    c = V.add(V.add(V.scale(xs[0], kw[1]), V.scale(xs[1], kw[2])), V.scale(xs[2], kw[3]))
                    denom = (ws[0] * kw[0] * kw[0] + ws[1] * kw[1] * kw[1] + ws[2] * kw[2] * kw[2]
                             + ws[3] * kw[3] * kw[3] + at)
                    dlams = [jnp.where(m, safe.safe_div(-V.component(c, q) - at * lams[q], denom), 0.0)
                             for q in range(3)]
                    dlam_v = V.of_components(dlams)
                    corr = [V.scale(dlam_v, ws[a] * kw[a]) for a in range(4)]
                for a in range(arity):
                    add(ids[a], pts[a][1], corr[a], m)
                if not fresh:
                    for q in range(n_lam):
                        lam_ref[q, sl] = lams[q] + dlams[q]

            def color_step(k, carry, padded=padded, n_chunks=n_chunks, pieces=pieces, project=project):
                base = k * padded
                if n_chunks:
                    def chunk_step(j, c):
                        project(base + j * chunk, chunk)
                        return c
                    jax.lax.fori_loop(0, n_chunks, chunk_step, 0)
                offset = n_chunks * chunk
                for rows in pieces:  # the remainder, largest piece first (static sizes)
                    project(base + offset, rows)
                    offset += rows
                if barrier:
                    plt.debug_barrier()  # this colour's stores before the next colour's loads
                return carry

            jax.lax.fori_loop(0, colors[name], color_step, 0)

    return kernel


def sweep(packed: dict, colors: dict, x0, dx, lams: dict, alpha_scale: float, *, chunk: int,
          num_warps: int = 4, layout: str = "vec4", interpret: bool | None = None):
    """One Gauss-Seidel sweep over every colour of stretch, shear and bend (in that order).

    Args:
      packed: kind -> `Packed` (shared by all scenes or batched with them).
      colors: kind -> number of colours K (static).
      x0: (P, 3) substep-start positions; dx: (P, 3) displacements so far.
      lams: kind -> (n, R) accumulated multipliers, or None: all zero (a substep's first
        iteration) and not returned; the kernel then reads and writes none (on a GPU the
        multipliers were 69 MB a substep for 256 gowns, zeros broadcast, read and written back).
      alpha_scale: 1 / h^2. chunk: rows per chunk (a power of two; `pack`'s chunk; each
        colour's remainder pieces follow from its padded size, `color_pieces`).
      num_warps: warps of a scene's program on the GPU.
      layout: how the kernel reads and writes a particle (``LAYOUTS``): ``"vec4"`` (default), one
        16-byte row of (P, 4) copies padded with a zero lane (made here, two (P, 4) arrays a call);
        ``"components"``, three scattered 4-byte words of the (P, 3) arrays.
      interpret: run as XLA ops (default: unless the default backend is a GPU).

    Returns (dx, lams) after the sweep (lams None if given None).
    """
    if chunk & (chunk - 1):
        raise ValueError(f"chunk must be a power of two, got {chunk}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    algebra = LAYOUTS[layout]
    width = x0.shape[-1]
    if algebra.width != width:
        x0, dx = (jnp.pad(a, [(0, 0), (0, algebra.width - width)]) for a in (x0, dx))
    names = [name for name, _, _ in KINDS]
    fresh = lams is None
    carried = [] if fresh else names
    args = [a for name in names for a in packed[name]] + [x0, dx] + [lams[n] for n in carried]
    n_lead = len(args) - 1 - len(carried)  # index of dx among the inputs
    out_shape = [jax.ShapeDtypeStruct(dx.shape, dx.dtype)] + [
        jax.ShapeDtypeStruct(lams[n].shape, lams[n].dtype) for n in carried]
    aliases = {n_lead + i: i for i in range(1 + len(carried))}
    extra = {} if interpret else {"compiler_params": plt.CompilerParams(num_warps=num_warps, num_stages=1)}
    out = pl.pallas_call(
        _kernel(dict(colors), chunk, float(alpha_scale), barrier=not interpret, V=algebra, fresh=fresh),
        out_shape=out_shape,
        input_output_aliases=aliases,
        interpret=interpret,
        name="xpbd_gauss_seidel_sweep",
        **extra,
    )(*args)
    return out[0][:, :width], (None if fresh else dict(zip(names, out[1:])))
