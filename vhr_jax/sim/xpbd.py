"""XPBD cloth solver: substepped projection of cloth, grasp and contact constraints, with forces.

Shape glossary: B scenes, T frames, P particles, C constraints, A anchors, G geoms.

The scheme is extended position-based dynamics (Macklin, Mueller, Chentanez 2016) with many
substeps and few iterations (Macklin et al. 2019, "Small steps in physics simulation"). Each
substep of length h:

1. v += h g;  dx = h v                                   (explicit prediction)
2. per iteration: cloth constraints (stretch, shear, bend), self-collision, grasp anchors,
   tethers (if the cloth has them), contacts with the rigid world (normal, then
   position-based Coulomb friction)
3. v = dx / h, then linear damping;  x += dx.

The solver works on the substep displacement dx rather than on positions (see ``_project``):
in float32, x_new - x_old on metre-sized coordinates loses a few percent of a micrometre-sized
substep motion, and with it a few percent of every force.

The Lagrange multiplier of every constraint is reset each substep and accumulated over its
iterations, so lambda / h^2 is the constraint force. A frame reports each particle's contact
normal force as the average of lambda_n / h^2 over its substeps, which is what the paper takes
as the ground-truth label (their FleX solver is PBD; ours is XPBD so the force is well defined).

Parallel projection of the cloth constraints, a static choice:
- ``"gauss_seidel"``: constraints are coloured so that no two of one colour share a particle;
  colours are solved one after another, each colour in parallel (converges like Gauss-Seidel).
- ``"jacobi"``: every constraint is projected from the same positions and the corrections are
  summed. Each constraint's step is scaled by relaxation / (largest constraint count of its
  particles). This is FleX's constraint averaging (Macklin et al. 2014) moved from particles to
  constraints, which keeps it stable and, unlike per-particle averaging, conserves momentum,
  so the contact and grasp forces still balance gravity at rest.

Contacts: each particle collides with its closest geom, c(x) = phi(x) - d >= 0 with separation
d (5 mm in the paper), as an accumulated inequality multiplier lambda_n >= 0 (zero compliance).
Friction is position based: the tangential slip of the substep is cancelled while the
accumulated tangential multiplier stays within mu_s lambda_n (sticking), else clamped to
mu_k lambda_n (sliding). The rigid world is static, as in the paper. An ellipsoid's distance
is a root search (the costliest part of the contacts); with ``ellipsoid_capacity`` a frame
solves it only for the particles a cheap bound puts near an ellipsoid at the frame's start and
holds the others off by the bound, flagging a frame where that was not enough
(``Rollout.contact_cull_miss``).

Static (recompiles) vs dynamic: everything in ``SolverConfig`` is static; cloth, colliders,
state and gripper paths are arrays (batched with vmap, differentiable with grad).

Self-collision is particle-particle (spheres of diameter ``self_collision_distance``), with
cloth-on-cloth friction; a truncated neighbour list is flagged per frame
(``Rollout.neighbor_overflow``) and ``check_rollout`` raises on it.

Limitations: rigid geoms do not move during a rollout and receive no reaction; one geom (the
closest) per particle per substep; self-collision is not continuous (a particle faster than
the collision distance per substep can tunnel) and not triangle-based.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import safe
from vhr_jax.packing import pack_slots
from vhr_jax.safe import EXACT
from vhr_jax.sim import colliders as colliders_lib
from vhr_jax.sim import cuda_sweep, gs_kernel, pair_kernel
from vhr_jax.sim import neighbors as neighbors_lib
from vhr_jax.sim.cloth import ClothModel, ConstraintSet, dihedral_angle

#: Standard gravity [m/s^2].
STANDARD_GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Static solver settings (hashable: a change recompiles).

    Attributes:
      frame_dt: frame length [s]; one frame is one observation / label.
      substeps: substeps per frame.
      iterations: constraint iterations per substep.
      method: 'gauss_seidel' (coloured) or 'jacobi' (constraint-scaled).
      relaxation: over-relaxation factor of the Jacobi step [-].
      gravity: (3,) gravitational acceleration [m/s^2].
      damping: linear velocity damping rate [1/s].
      contact_distance: separation d kept between a particle and a geom surface [m].
      kinetic_friction_ratio: mu_k / mu_s; mu_s is the geom's friction coefficient.
      self_collision: particle-particle repulsion within the cloth.
      self_collision_distance: smallest distance between two cloth particles [m]; it must
        exceed the particle spacing / sqrt(2), or a particle slips through the middle of a quad
        of another layer (collision is particle-particle, not triangle-triangle).
      self_collision_exclusion: pairs closer than this at rest never collide [m].
      self_collision_friction: cloth-on-cloth Coulomb friction coefficient mu_s (mu_k =
        mu_s * kinetic_friction_ratio). Without it a layer resting on another slides on the
        bumps of the particle spheres into the dimples between them and sinks.
      self_collision_margin: the neighbour list is built once per frame with radius
        distance + margin, so a pair may close in by up to the margin within a frame [m].
      neighbor_capacity, cell_capacity, hash_table_size: neighbour list budgets.
      candidate_capacity: candidates a particle reads when its list is built (None: every
        cell_capacity slot of the cells it reads): the list's time grows with it, and a particle
        with more is an overflow. Without a ``pair_capacity`` a particle reads its 27 cells
        (``neighbors.neighbor_list``); with one, its own and 13 of them (a half shell,
        ``neighbors.neighbor_pairs``), about half the candidates.
      pair_capacity: None: the self-collision solve runs over the (P, neighbor_capacity)
        neighbour table, every slot, each pair twice (once from each end). An int M: the
        frame's distinct pairs are found once each (``neighbors.neighbor_pairs``: a half shell
        of cells, no neighbour table), packed into a list of M (i < j), and the solve runs over
        it, scattering each pair's correction to both ends: the same result up to float
        rounding, and M / (P K / 2) of the pair work where the table is mostly empty (a gown
        that folds onto itself here and there); more than M pairs in a frame is an overflow
        (``check_rollout`` raises), as a full neighbour table is.
      ellipsoid_capacity: None: every substep solves every particle's distance to every
        ellipsoid exactly (a root search, the contacts' costliest part). An int E: at a frame's
        start the particles that ``colliders.ellipsoid_distance_bound`` puts within
        contact_distance + ``contact_margin`` of an ellipsoid are packed into E slots, and only
        they get the exact distance that frame; the others get the bound, which holds them
        farther than contact_distance, where no contact acts. A frame with more than E such
        particles, or where one of the others comes within contact_distance of an ellipsoid
        by its bound (it moved more than the margin), is not valid (``Contacts.valid``,
        ``Rollout.contact_cull_miss``; ``check_rollout`` raises).
      contact_margin: how far a particle may close in on an ellipsoid within a frame (the
        ``ellipsoid_capacity`` cull) [m].
      blowup_speed: a particle faster than this marks the scene as blown up [m/s].
      grasp_force_limit: the robot's force limit [N] (None: none). A frame whose grasp force
        (``|Contacts.anchor_force|``, what a wrist force sensor reads) passes it is the
        trajectory's last: the gripper stops for good (``ClothState.stopped``), later frames
        are not valid and the state is frozen, the way an assistive robot's safety stop ends a
        motion. The cloth cannot tear: a snag pulled on past what the fabric would bear only
        stretches edges many times their length (RESULTS.md, dressing scene 49).
      remat_frames: recompute each frame in the backward pass (memory ~ T, not T x substeps).
      color_unroll: unroll factor of the Gauss-Seidel colour loop (``lax.scan(unroll=...)``);
        on a GPU each loop trip costs kernel launches and a loop-condition round trip, so
        unrolling trades compile time for fewer trips. True unrolls fully.
      color_update: how a Gauss-Seidel colour's corrections reach the particles (static; the
        same results up to float32 rounding). ``"scatter"``: ``dx.at[idx].add(corr)``, a scatter of the
        colour's rows. ``"gather"``: every particle gathers its correction from the colour's
        rows through a per-frame (colours, P) table of which row slot touches it (rows of one
        colour share no particle), a dense read-add-write of dx with no scatter; under ``vmap``
        on a GPU a scatter becomes atomics with per-scene index arrays. ``"kernel"``: the
        sweep as one Pallas program per scene (``gs_kernel``), and self-collision over a pair
        list as another that reads only the frame's pairs, not every slot (``pair_kernel``).
        ``"coalesced"``: under ``vmap`` over scenes that share the cloth, the colour loop runs on particle-major (P, B, 3)
        arrays, so each row's gather and scatter moves one contiguous (B, 3) block per particle
        instead of B scattered 12-byte reads (``_coalesced_rule``); one scene: the scatter.
        ``"cuda"``: as ``"kernel"``, the sweep by a CUDA kernel that holds each scene's particles in
        shared memory through the sweep (``cuda_sweep``; a CUDA GPU and nvcc, one iteration a substep),
        and self-collision over a pair list in the same kernel after the sweep (``cuda_sweep.sweep_pairs``).
      kernel_rows: rows the ``"kernel"`` sweep projects at once (a power of two); a colour runs
        as whole chunks, then its remainder as power-of-two pieces of whole lanes.
      kernel_warps: GPU warps of the ``"kernel"`` sweep's program per scene; a lane is one row
        per thread (32 x warps rows), the unit a colour is padded to (``gs_kernel.padded_rows``).
      kernel_layout: how the ``"kernel"`` sweep reads and writes a particle (``gs_kernel.LAYOUTS``;
        the same results up to float32 rounding): ``"vec4"`` (the default), one 16-byte row of
        (P, 4) copies (a zero lane); ``"components"``, three scattered 4-byte words of the (P, 3)
        positions. On an H100 (2026-12-24) vec4 took the sweep of 256 gown-sized sheets from 132 to
        89 ms per two frames and dressing generation from 2,344 to 3,355 frames/s (RESULTS.md).
        A third layout, x0 and dx side by side in one 32-byte row, was removed: on an H200 it ran
        the sweep 1.58x slower than vec4 (``gs_kernel``).
      cuda_threads: CUDA threads of a scene's block in the ``"cuda"`` sweep (a multiple of 32, <= 1024;
        None: ``cuda_sweep.default_threads``, 128 to 1,024 by the scenes an SM holds).
      cuda_x0: where the ``"cuda"`` sweep reads x0 (``cuda_sweep.LAYOUTS``): ``"shared"`` (copied into
        shared memory beside dx), ``"global"`` (where it lies, through the read-only cache; half the
        shared memory a scene, so more scenes to an SM), ``"positions"`` (the positions x0 + dx held
        instead of dx: half the shared memory and no reads of x0 in the rows), ``"auto"`` (positions,
        the fastest on an H100: ``cuda_sweep.sweep``).
      cuda_scenes_per_block: scenes a block of the ``"cuda"`` sweep holds side by side, `cuda_threads`
        each (``cuda_sweep.sweep``'s `scenes_per_block`; None: the kernel's default). The results do not
        depend on it.
      cuda_contacts: the ``"cuda"`` path also runs each substep's tethers, contacts with the rigid
        geoms and end in one CUDA kernel (``cuda_sweep.contacts_end``; every primitive type, not
        meshes: a world with a mesh keeps the XLA forms); on an H100 it took dressing generation
        from 7,527 to 10,677 labelled frames a second with the labels kernel (``experiments/RESULTS.md``).
    """

    frame_dt: float = 1.0 / 60.0
    substeps: int = 40
    iterations: int = 1
    method: Literal["gauss_seidel", "jacobi"] = "gauss_seidel"
    relaxation: float = 1.0
    gravity: tuple[float, float, float] = (0.0, 0.0, -STANDARD_GRAVITY)
    damping: float = 0.5
    contact_distance: float = 0.005
    kinetic_friction_ratio: float = 0.8
    self_collision: bool = False
    self_collision_distance: float = 0.0125
    self_collision_exclusion: float = 0.03
    self_collision_friction: float = 0.5
    self_collision_margin: float = 0.015
    neighbor_capacity: int = 16
    pair_capacity: int | None = None
    cell_capacity: int = 16
    candidate_capacity: int | None = None
    hash_table_size: int = 4096
    ellipsoid_capacity: int | None = None
    contact_margin: float = 0.015
    blowup_speed: float = 50.0
    grasp_force_limit: float | None = None
    remat_frames: bool = False
    color_unroll: int | bool = 1
    color_update: Literal["scatter", "gather", "kernel", "coalesced", "cuda"] = "scatter"
    kernel_rows: int = 1024
    kernel_warps: int = 4
    kernel_layout: Literal["components", "vec4"] = "vec4"
    cuda_threads: int | None = None
    cuda_x0: Literal["auto", "shared", "global", "positions"] = "auto"
    cuda_scenes_per_block: int | None = None
    cuda_contacts: bool = True

    def __post_init__(self):
        errors = []
        if not self.frame_dt > 0:
            errors.append(f"frame_dt must be > 0 s, got {self.frame_dt}")
        if self.frame_dt > 0.1:
            errors.append(f"frame_dt = {self.frame_dt} s is implausibly long (unit mistake?)")
        if self.substeps < 1 or self.iterations < 1:
            errors.append(f"substeps and iterations must be >= 1, got {self.substeps}, {self.iterations}")
        if self.method not in ("gauss_seidel", "jacobi"):
            errors.append(f"method must be 'gauss_seidel' or 'jacobi', got {self.method!r}")
        if not 0 < self.relaxation < 2:
            errors.append(f"relaxation must be in (0, 2), got {self.relaxation}")
        if self.damping < 0:
            errors.append(f"damping must be >= 0 1/s, got {self.damping}")
        if not 0 <= self.contact_distance < 0.1:
            errors.append(f"contact_distance must be in [0, 0.1) m, got {self.contact_distance}")
        if not 0 <= self.kinetic_friction_ratio <= 1:
            errors.append(f"kinetic_friction_ratio must be in [0, 1], got {self.kinetic_friction_ratio}")
        if self.color_update not in ("scatter", "gather", "kernel", "coalesced", "cuda"):
            errors.append(f"color_update must be 'scatter', 'gather', 'kernel', 'coalesced' or 'cuda', "
                          f"got {self.color_update!r}")
        if self.color_update == "cuda" and (self.iterations != 1 or self.method != "gauss_seidel"):
            errors.append("color_update='cuda' sweeps Gauss-Seidel from zero multipliers: it needs iterations == 1 "
                          f"and method 'gauss_seidel', got {self.iterations} and {self.method!r}")
        if self.kernel_rows < 16 or self.kernel_rows & (self.kernel_rows - 1):
            errors.append(f"kernel_rows must be a power of two >= 16, got {self.kernel_rows}")
        if self.kernel_warps not in (1, 2, 4, 8, 16, 32):
            errors.append(f"kernel_warps must be a power of two in [1, 32], got {self.kernel_warps}")
        if self.kernel_layout not in gs_kernel.LAYOUTS:
            errors.append(f"kernel_layout must be one of {sorted(gs_kernel.LAYOUTS)}, got {self.kernel_layout!r}")
        if self.cuda_threads is not None and not (32 <= self.cuda_threads <= 1024 and self.cuda_threads % 32 == 0):
            errors.append(f"cuda_threads must be a multiple of 32 in [32, 1024], got {self.cuda_threads}")
        if self.cuda_x0 not in ("auto", "shared", "global", "positions"):
            errors.append(f"cuda_x0 must be 'auto', 'shared', 'global' or 'positions', got {self.cuda_x0!r}")
        if self.cuda_scenes_per_block is not None and not 1 <= self.cuda_scenes_per_block <= 32:
            errors.append(f"cuda_scenes_per_block must be in [1, 32] or None, got {self.cuda_scenes_per_block}")
        if not (isinstance(self.color_unroll, bool) or self.color_unroll >= 1):
            errors.append(f"color_unroll must be >= 1 or a bool, got {self.color_unroll}")
        if self.ellipsoid_capacity is not None and self.ellipsoid_capacity < 1:
            errors.append(f"ellipsoid_capacity must be >= 1 or None, got {self.ellipsoid_capacity}")
        if not 0 <= self.contact_margin < 1.0:
            errors.append(f"contact_margin must be in [0, 1) m, got {self.contact_margin}")
        if self.grasp_force_limit is not None and not self.grasp_force_limit > 0:
            errors.append(f"grasp_force_limit must be > 0 N or None, got {self.grasp_force_limit}")
        if self.pair_capacity is not None and self.pair_capacity < 1:
            errors.append(f"pair_capacity must be >= 1 or None, got {self.pair_capacity}")
        if self.candidate_capacity is not None and self.candidate_capacity < 1:
            errors.append(f"candidate_capacity must be >= 1 or None, got {self.candidate_capacity}")
        if self.self_collision_friction < 0:
            errors.append(f"self_collision_friction must be >= 0, got {self.self_collision_friction}")
        if len(self.gravity) != 3:
            errors.append(f"gravity must have 3 components, got {self.gravity}")
        if errors:
            raise ValueError("invalid SolverConfig: " + "; ".join(errors))

    @property
    def h(self) -> float:
        """Substep length [s]."""
        return self.frame_dt / self.substeps


@struct.dataclass
class ClothState:
    """Changing state of one cloth.

    Attributes:
      x: (P, 3) positions [m]; v: (P, 3) velocities [m/s].
      gripper: (3,) gripper point at the end of the last frame [m].
      frame: () int32 frames simulated.
      blown_up: () bool, the scene failed its health check and is frozen since.
      blowup_frame: () int32 frame of the failure, -1 if none.
      stopped: () bool, the grasp force passed ``SolverConfig.grasp_force_limit``: the robot
        stopped, the trajectory ended and the state is frozen since (not a failure).
      stop_frame: () int32 the frame that passed the limit (its labels are valid), -1 if none.
    """

    x: jax.Array
    v: jax.Array
    gripper: jax.Array
    frame: jax.Array
    blown_up: jax.Array
    blowup_frame: jax.Array
    stopped: jax.Array
    stop_frame: jax.Array


@struct.dataclass
class Contacts:
    """What one frame reports (forces are averages over the frame's substeps).

    Attributes:
      touching: (P,) bool, the particle pressed on a geom in some substep.
      point: (P, 3) contact point on the geom surface [m] (last substep in contact).
      normal: (P, 3) outward surface normal at that point.
      force: (P,) normal force magnitude on the particle, mean lambda_n / h^2 [N].
      friction: (P, 3) friction force on the particle [N].
      geom: (P,) int32 index of the geom touched (-1 if none).
      anchor_force: (3,) total force of the grasp anchors and tethers on the cloth [N] (the
        gripper feels minus this).
      valid: () bool, False when the scene is blown up, was stopped by the force limit in
        an earlier frame, or the frame's self-collision pairs overflowed a capacity (its labels
        must not be used).
    """

    touching: jax.Array
    point: jax.Array
    normal: jax.Array
    force: jax.Array
    friction: jax.Array
    geom: jax.Array
    anchor_force: jax.Array
    valid: jax.Array


def init_state(model: ClothModel, gripper: jax.Array, x: jax.Array | None = None) -> ClothState:
    """Cloth at rest at `x` (default: the rest shape) with the gripper at `gripper` [m]."""
    x = model.rest_positions if x is None else x
    return ClothState(
        x=jnp.asarray(x, jnp.float32) if x.dtype != jnp.float64 else x,
        v=jnp.zeros_like(x),
        gripper=jnp.asarray(gripper, x.dtype),
        frame=jnp.zeros((), jnp.int32),
        blown_up=jnp.zeros((), bool),
        blowup_frame=jnp.full((), -1, jnp.int32),
        stopped=jnp.zeros((), bool),
        stop_frame=jnp.full((), -1, jnp.int32),
    )


# --- constraint functions: one constraint, its particles' positions -> scalar -----------------
# The dihedral bend is projected through jax.grad of its function (``_project``); stretch and
# shear have written-out projections, and their functions here are the definitions those are
# tested against.


def _stretch_c(xs, rest, aux):
    del aux
    return safe.safe_norm(xs[1] - xs[0]) - rest


def _shear_c(xs, rest, aux):
    deformed = jnp.stack([xs[1] - xs[0], xs[2] - xs[0]], axis=1)  # (3, 2)
    f = jnp.matmul(deformed, aux, precision=EXACT)  # deformation gradient (3, 2), columns f1, f2
    f1, f2 = f[:, 0], f[:, 1]
    return safe.safe_div(jnp.dot(f1, f2, precision=EXACT), safe.safe_norm(f1) * safe.safe_norm(f2)) - rest


def _bend_c(xs, rest, aux):
    del aux
    d = dihedral_angle(xs[0], xs[1], xs[2], xs[3]) - rest
    # Wrap into (-pi, pi] so a fold through +-pi does not read as a full turn.
    return safe.safe_atan2(jnp.sin(d), jnp.cos(d))


_CONSTRAINT_FNS = {"stretch": _stretch_c, "shear": _shear_c, "bend": _bend_c}


class _Rows(NamedTuple):
    """Constraint rows gathered for one projection: (R, ...) slices of a ConstraintSet.

    ``w`` is (R, arity), the inverse masses of each row's particles (constant in a rollout).
    """

    idx: jax.Array
    rest: jax.Array
    compliance: jax.Array
    aux: jax.Array
    mask: jax.Array
    w: jax.Array


def _all_rows(cs: ConstraintSet, w: jax.Array) -> _Rows:
    return _Rows(cs.idx, cs.rest, cs.compliance, cs.aux, cs.mask, w[cs.idx])


def _color_blocks(cs: ConstraintSet, w: jax.Array) -> _Rows:
    """The rows of each colour as (K, S, ...) blocks; padding rows are masked.

    Gathered once per frame so the colour loop of every substep slices contiguous blocks
    instead of gathering constraint data (and inverse masses) again.
    """
    valid = cs.colors < cs.count
    rows = jnp.where(valid, cs.colors, 0)
    idx = cs.idx[rows]
    return _Rows(idx, cs.rest[rows], cs.compliance[rows], cs.aux[rows], cs.mask[rows] & valid, w[idx])


def _color_slots(rows: _Rows, particle_count: int) -> jax.Array:
    """(K, P) int32: for colour k and particle p, the flat index s * arity + a of the row slot
    (row s, position a) of that colour touching p, or S * arity (a zero row) if none does."""
    k, s, arity = rows.idx.shape
    flat = jnp.broadcast_to(jnp.arange(s * arity, dtype=jnp.int32).reshape(1, s, arity), (k, s, arity))
    target = jnp.where(rows.mask[..., None], rows.idx, particle_count)  # masked rows: dropped
    colour = jnp.broadcast_to(jnp.arange(k)[:, None, None], (k, s, arity))
    slots = jnp.full((k, particle_count), s * arity, jnp.int32)
    return slots.at[colour, target].set(flat, mode="drop")


def _relative(idx, x0, dx):
    """(R, arity, 3) positions x0 + dx of each row's particles relative to its first particle.

    Constraints are translation invariant, so each is evaluated in coordinates relative to its
    first particle: (x0_i - x0_first) + (dx_i - dx_first). Differences of nearby float32 values
    are exact, which keeps corrections of a few micrometres accurate on coordinates of metres.
    """
    xs0, dxs = x0[idx], dx[idx]  # one gather each; the first particle is a slice of it
    return (xs0 - xs0[:, :1]) + (dxs - dxs[:, :1])


def _project(c_fn, rows: _Rows, xs, lam, alpha_scale, step_scale):
    """XPBD step of scalar constraint rows at relative positions xs (Macklin et al. 2016).

    Every projection takes its rows' particle positions as ``_relative`` returns them
    (R, arity, 3), so the gather can be done in another layout (``_solve_coalesced``).

    Args:
      lam: (R,) the rows' accumulated multipliers. step_scale: (R,) or scalar factor on dlam.

    Returns the per-particle corrections (R, arity, 3) and the multiplier increments (R,).
    alpha_scale = 1 / h^2 turns compliance into alpha_tilde.
    """
    ws = rows.w
    c, grad_c = jax.vmap(jax.value_and_grad(c_fn))(xs, rows.rest, rows.aux)
    alpha_tilde = rows.compliance * alpha_scale
    denom = jnp.sum(ws * jnp.sum(grad_c * grad_c, axis=-1), axis=-1) + alpha_tilde
    dlam = safe.safe_div(-c - alpha_tilde * lam, denom)
    dlam = jnp.where(rows.mask, dlam, 0.0) * step_scale
    corr = ws[..., None] * grad_c * dlam[:, None, None]
    return corr, dlam


def _project_stretch(rows: _Rows, xs, lam, alpha_scale, step_scale):
    """XPBD distance constraint C = |x_1 - x_0| - rest with its gradient written out."""
    d = xs[:, 1]
    length = safe.safe_norm(d)
    n = safe.safe_div(d, length[:, None])
    ws = rows.w
    alpha_tilde = rows.compliance * alpha_scale
    dlam = safe.safe_div(-(length - rows.rest) - alpha_tilde * lam, ws[:, 0] + ws[:, 1] + alpha_tilde)
    dlam = jnp.where(rows.mask, dlam, 0.0) * step_scale
    step = n * dlam[:, None]
    corr = jnp.stack([-ws[:, :1] * step, ws[:, 1:] * step], axis=1)
    return corr, dlam


def _project_shear(rows: _Rows, xs, lam, alpha_scale, step_scale):
    """XPBD in-plane shear C = cos(angle(f1, f2)) - rest, f = [x1 - x0, x2 - x0] @ aux.

    The same constraint as `_shear_c` with the gradient written out (autodiff of the cosine
    costs about twice as much): dC/df1 = f2 / (|f1||f2|) - C f1 / |f1|^2, likewise for f2, and
    dC/dx_{m+1} = sum_j dC/df_j aux[m, j], dC/dx_0 = -(dC/dx_1 + dC/dx_2).
    """
    edges = xs[:, 1:]  # (R, 2, 3): x1 - x0, x2 - x0
    f = jnp.einsum("rmd,rmj->rjd", edges, rows.aux, precision=EXACT)  # (R, 2, 3): f1, f2
    f1, f2 = f[:, 0], f[:, 1]
    n1, n2 = safe.safe_norm(f1), safe.safe_norm(f2)
    inv12 = safe.safe_div(1.0, n1 * n2)
    cos = jnp.sum(f1 * f2, axis=-1) * inv12
    g1 = f2 * inv12[:, None] - f1 * safe.safe_div(cos, n1 * n1)[:, None]
    g2 = f1 * inv12[:, None] - f2 * safe.safe_div(cos, n2 * n2)[:, None]
    g_edges = jnp.einsum("rmj,rjd->rmd", rows.aux, jnp.stack([g1, g2], axis=1), precision=EXACT)  # (R, 2, 3)
    grad_c = jnp.concatenate([-jnp.sum(g_edges, axis=1, keepdims=True), g_edges], axis=1)
    ws = rows.w
    alpha_tilde = rows.compliance * alpha_scale
    denom = jnp.sum(ws * jnp.sum(grad_c * grad_c, axis=-1), axis=-1) + alpha_tilde
    dlam = safe.safe_div(-(cos - rows.rest) - alpha_tilde * lam, denom)
    dlam = jnp.where(rows.mask, dlam, 0.0) * step_scale
    return ws[..., None] * grad_c * dlam[:, None, None], dlam


def _project_isometric_bend(rows: _Rows, xs, lam, alpha_scale, step_scale):
    """XPBD step of isometric bending hinges: the vector constraint c = sum_a K_a x_a (3,).

    c is linear, so grad_{x_a} c = K_a I and the update is closed-form (Bergou et al. 2006
    energy, solved as one vector XPBD constraint per hinge). lam is (R, 3).
    """
    k = rows.aux  # (R, 4)
    ws = rows.w
    c = jnp.einsum("ra,rad->rd", k, xs, precision=EXACT)
    alpha_tilde = rows.compliance * alpha_scale
    denom = jnp.sum(ws * k * k, axis=-1) + alpha_tilde
    dlam = safe.safe_div(-c - alpha_tilde[:, None] * lam, denom[:, None])
    dlam = jnp.where(rows.mask[:, None], dlam, 0.0) * jnp.expand_dims(step_scale, -1)
    corr = (ws * k)[..., None] * dlam[:, None, :]
    return corr, dlam


def _sets(model: ClothModel):
    """(name, constraint set, projection, multiplier shape per row) of each constraint kind."""
    if model.bending == "isometric":
        bend, bend_lam = _project_isometric_bend, (3,)
    else:
        bend, bend_lam = functools.partial(_project, _bend_c), ()
    return (
        ("stretch", model.stretch, _project_stretch, ()),
        ("shear", model.shear, _project_shear, ()),
        ("bend", model.bend, bend, bend_lam),
    )


def _solve_gauss_seidel(model, x0, dx, lams, alpha_scale, blocks, color_unroll=1, slots=None):
    """One Gauss-Seidel sweep over the colours of each kind; lams are in colour layout (K, S, ...).

    With `slots` (name -> (K, P) from ``_color_slots``) the corrections are gathered per particle
    instead of scattered per row."""
    new_lams = {}
    for name, _, project, _ in _sets(model):

        def color_step(dx, block, project=project):
            rows, lam, slot = block
            corr, dlam = project(rows, _relative(rows.idx, x0, dx), lam, alpha_scale, 1.0)
            if slot is None:
                # Rows of one colour share no particle: the scatter has no conflicts.
                return dx.at[rows.idx].add(corr), lam + dlam
            flat = jnp.concatenate([corr.reshape(-1, 3), jnp.zeros((1, 3), corr.dtype)])
            return dx + flat[slot], lam + dlam

        slot = None if slots is None else slots[name]
        dx, new_lams[name] = jax.lax.scan(
            color_step, dx, (blocks[name], lams[name], slot), unroll=color_unroll
        )
    return dx, new_lams


def _kernel_blocks(blocks: dict, chunk: int, warps: int) -> tuple[dict, dict]:
    """Colour blocks (kind -> _Rows) in the Pallas sweep's layout (`chunk`-row chunks, colours
    padded to whole lanes of 32 x `warps` rows), and each kind's colour count."""
    packed = {name: gs_kernel.pack(r.idx, r.w, r.rest, r.compliance, r.aux, r.mask, chunk, 32 * warps)
              for name, r in blocks.items()}
    return packed, {name: r.idx.shape[0] for name, r in blocks.items()}


def _kernel_sweep_reference(model, colors, alpha_scale, packed, x0, dx, lams):
    """The Pallas sweep's function as the XLA scatter sweep, on the kernel's layout."""
    blocks, xla_lams = {}, {}
    for name, _, n_lam in gs_kernel.KINDS:
        idx, w, rest, comp, aux, mask = gs_kernel.unpack_rows(packed[name], colors[name])
        if name == "shear":
            aux = aux.reshape(aux.shape[:2] + (2, 2))
        blocks[name] = _Rows(idx, rest, comp, aux, mask, w)
        lam = lams[name].T.reshape(idx.shape[:2] + (n_lam,))
        xla_lams[name] = lam[..., 0] if name != "bend" else lam
    dx, xla_lams = _solve_gauss_seidel(model, x0, dx, xla_lams, alpha_scale, blocks)
    out = {}
    for name, _, n_lam in gs_kernel.KINDS:
        lam = xla_lams[name]
        out[name] = lam.reshape(-1, n_lam).T
    return dx, out


def _solve_kernel(model, config: SolverConfig, colors, alpha_scale, packed, x0, dx, lams, fresh=False):
    """The Pallas sweep, differentiable: its backward pass is the XLA scatter sweep's. `fresh`:
    `lams` are zeros and not wanted back (a substep of one iteration): the kernel neither reads
    nor writes multipliers, and (dx, None) is returned."""
    sweep = functools.partial(gs_kernel.sweep, colors=colors, alpha_scale=alpha_scale, chunk=config.kernel_rows,
                              num_warps=config.kernel_warps, layout=config.kernel_layout)

    def reference(packed, x0, dx, lams):
        out = _kernel_sweep_reference(model, colors, alpha_scale, packed, x0, dx, lams)
        return out[0] if fresh else out

    def kernel(packed, x0, dx, lams):
        return sweep(packed, x0=x0, dx=dx, lams=None)[0] if fresh else sweep(packed, x0=x0, dx=dx, lams=lams)

    out = _with_backward_of(reference, kernel)(packed, x0, dx, lams)
    return (out, None) if fresh else out


def _cuda_layout(config):
    """SolverConfig.cuda_x0 as cuda_sweep's layout (None: the kernel's choice)."""
    return None if config.cuda_x0 == "auto" else config.cuda_x0


def _solve_cuda(model, config, colors, alpha_scale, packed, extents, x0, dx, lams):
    """The CUDA sweep (``cuda_sweep``) of a substep's only iteration, differentiable like
    `_solve_kernel`'s: its backward pass is the XLA scatter sweep's. `extents`: the frame's
    ``cuda_sweep.colour_extents``. Returns (dx, None)."""

    def reference(packed, extents, x0, dx, lams):
        return _kernel_sweep_reference(model, colors, alpha_scale, packed, x0, dx, lams)[0]

    def kernel(packed, extents, x0, dx, lams):
        return cuda_sweep.sweep(packed, colors, x0, dx, alpha_scale, threads=config.cuda_threads,
                                layout=_cuda_layout(config), scenes_per_block=config.cuda_scenes_per_block,
                                extents=extents)

    return _with_backward_of(reference, kernel)(packed, extents, x0, dx, lams), None


def _solve_cuda_pairs(model, config, colors, alpha_scale, packed, extents, x0, dx, w, pi, pj, count):
    """The CUDA sweep and self-collision over the frame's pair list in one kernel
    (``cuda_sweep.sweep_pairs``): `_solve_cuda` then `_solve_self_collision_kernel`, in one launch
    that keeps the scene's particles in shared memory between them. Its backward pass is the XLA
    forms'. Returns (dx, shift)."""
    # Constants (not values traced in the substep): the backward pass may not close over tracers.
    zero = {name: np.zeros((n_lam, packed[name].rest.shape[0]), dx.dtype) for name, _, n_lam in gs_kernel.KINDS}
    friction = (config.self_collision_friction, config.self_collision_friction * config.kinetic_friction_ratio)

    def reference(packed, extents, x0, dx, w, pi, pj, count):
        swept = _kernel_sweep_reference(model, colors, alpha_scale, packed, x0, dx, zero)[0]
        return _solve_self_collision_pairs(x0, swept, w, pi, pj, config.self_collision_distance, *friction)

    def kernel(packed, extents, x0, dx, w, pi, pj, count):
        return cuda_sweep.sweep_pairs(packed, colors, x0, dx, alpha_scale, w, pi, pj, count,
                                      config.self_collision_distance, *friction, threads=config.cuda_threads,
                                      layout=_cuda_layout(config), scenes_per_block=config.cuda_scenes_per_block,
                                      extents=extents)

    return _with_backward_of(reference, kernel)(packed, extents, x0, dx, w, pi, pj, count)


def _with_backward_of(reference, fast):
    """`fast`, another form of the function `reference`, with `reference`'s VJP as its backward pass."""
    wrapped = jax.custom_vjp(fast)
    wrapped.defvjp(lambda *args: (fast(*args), args), lambda res, ct: jax.vjp(reference, *res)[1](ct))
    return wrapped


def _coalesced_rule(model, alpha_scale, color_unroll, reference, axis_size, in_batched, x0, dx, lams, blocks):
    """``_solve_coalesced`` under ``vmap``: the colour loop on particle-major (P, B, 3) arrays.

    Scenes that share the cloth's constraint rows (the same ``idx``; masses, rest values and
    multipliers may differ per scene) gather and scatter whole (B, 3) rows of contiguous floats
    per particle, where the default batch-major (B, P, 3) layout reads 12 bytes per scene and
    particle from B separate places. The projections see the colour's rows of all scenes as one
    (S B, arity, 3) set. Rows with per-scene indices fall back to the plain batched sweep.
    """
    x0_b, dx_b, lams_b, blocks_b = in_batched
    if any(rows.idx for rows in blocks_b.values()):
        in_axes = jax.tree.map(lambda b: 0 if b else None, tuple(in_batched))
        out = jax.vmap(reference, in_axes=in_axes)(x0, dx, lams, blocks)
        return out, jax.tree.map(lambda _: True, out)
    b = axis_size

    def particle_major(a, batched):  # (B, P, 3) or (P, 3) -> (P, B, 3)
        return jnp.moveaxis(a, 0, 1) if batched else jnp.broadcast_to(a[:, None], (a.shape[0], b) + a.shape[1:])

    x0m, dxm = particle_major(x0, x0_b), particle_major(dx, dx_b)
    new_lams = {}
    for name, _, project, _ in _sets(model):
        rows_b = blocks_b[name]
        # Per-scene row data to (K, S, B, ...): the colour loop slices (S, B, ...) blocks.
        rows = blocks[name]._replace(
            **{f: jnp.moveaxis(getattr(blocks[name], f), 0, 2) for f in _Rows._fields if f != "idx" and getattr(rows_b, f)})
        lam = jnp.moveaxis(lams[name], 0, 2) if lams_b[name] else lams[name]

        def color_step(dxm, block, project=project, rows_b=rows_b, lam_b=lams_b[name]):
            rows, lam = block
            idx = rows.idx
            s, arity = idx.shape

            def flat(a, batched):  # (S, B, ...) or (S, ...) -> (S B, ...)
                if not batched:
                    a = jnp.broadcast_to(a[:, None], (s, b) + a.shape[1:])
                return a.reshape((s * b,) + a.shape[2:])

            g0, gd = x0m[idx], dxm[idx]  # (S, arity, B, 3): one contiguous (B, 3) row per particle
            rel = (g0 - g0[:, :1]) + (gd - gd[:, :1])
            xs = jnp.swapaxes(rel, 1, 2).reshape(s * b, arity, 3)
            flat_rows = _Rows(None, *(flat(getattr(rows, f), getattr(rows_b, f)) for f in _Rows._fields[1:]))
            corr, dlam = project(flat_rows, xs, flat(lam, lam_b), alpha_scale, 1.0)
            corr = jnp.swapaxes(corr.reshape(s, b, arity, 3), 1, 2)
            # Rows of one colour share no particle: the scatter has no conflicts.
            return dxm.at[idx].add(corr), (flat(lam, lam_b) + dlam).reshape((s, b) + dlam.shape[1:])

        dxm, lam = jax.lax.scan(color_step, dxm, (rows, lam), unroll=color_unroll)
        new_lams[name] = jnp.moveaxis(lam, 2, 0)  # (K, S, B, ...) -> (B, K, S, ...)
    out = (jnp.moveaxis(dxm, 1, 0), new_lams)
    return out, jax.tree.map(lambda _: True, out)


def _solve_coalesced(model, x0, dx, lams, alpha_scale, blocks, color_unroll=1):
    """The Gauss-Seidel sweep, batched over scenes in a particle-major layout (``color_update="coalesced"``).

    One scene: the scatter sweep itself. Under ``vmap``: ``_coalesced_rule``. Its backward pass
    is the scatter sweep's (``jax.custom_vjp``; the same function, so the same gradient).
    """

    def reference(x0, dx, lams, blocks):
        return _solve_gauss_seidel(model, x0, dx, lams, alpha_scale, blocks, color_unroll)

    batched = jax.custom_batching.custom_vmap(reference)
    batched.def_vmap(functools.partial(_coalesced_rule, model, alpha_scale, color_unroll, reference))
    return _with_backward_of(reference, batched)(x0, dx, lams, blocks)


def _constraint_counts(model: ClothModel) -> jax.Array:
    counts = jnp.zeros(model.particle_count, jnp.float32)
    for _, cs, _, _ in _sets(model):
        ones = jnp.broadcast_to(cs.mask[:, None], cs.idx.shape).astype(jnp.float32)
        counts = counts.at[cs.idx].add(ones)
    return counts


def _solve_jacobi(model, x0, dx, w, lams, alpha_scale, relaxation, counts):
    total = jnp.zeros_like(dx)
    new_lams = {}
    for name, cs, project, _ in _sets(model):
        scale = relaxation / jnp.maximum(jnp.max(counts[cs.idx], axis=1), 1.0)
        rows = _all_rows(cs, w)
        corr, dlam = project(rows, _relative(rows.idx, x0, dx), lams[name], alpha_scale, scale)
        total = total.at[cs.idx].add(corr)
        new_lams[name] = lams[name] + dlam
    return dx + total, new_lams


def _pair_response(d, rel, c, c0, active, mu_s, mu_k):
    """What a colliding pair does, from the separation d = x_i - x_j at the substep's end, the
    relative displacement rel, the gaps c (end) and c0 (start): (push along n, its stale part
    already there at the start, the unit normal n towards i, the friction displacement of i
    relative to j)."""
    push = jnp.where(active, -c, 0.0)
    stale = jnp.minimum(jnp.maximum(-c0, 0.0), push)
    n = safe.safe_normalize(d)
    slip = rel - jnp.sum(rel * n, axis=-1, keepdims=True) * n
    slip_len = safe.safe_norm(slip)
    cancel = jnp.where(slip_len < mu_s * push, slip_len, jnp.minimum(mu_k * push, slip_len))
    friction = -safe.safe_div(cancel, slip_len)[..., None] * slip
    return push, stale, n, friction


def _solve_self_collision(x0, dx, w, nl, distance, mu_s, mu_k):
    """Push apart particle pairs closer than `distance` (Jacobi, pair-scaled, momentum conserving).

    The part of an overlap that already existed at the substep start (a pair that came into
    the neighbour list late, or a cloth that starts interpenetrated) is removed as a pure
    position shift, not as velocity (pre-stabilisation, Macklin et al. 2014): resolving it
    through dx would launch the particles at overlap / h.

    Friction acts on the pair's relative tangential displacement of the substep, bounded by
    mu times the normal correction (position-based Coulomb friction, Macklin et al. 2014):
    the slip is cancelled if it is below mu_s times the push, else shortened by mu_k times it.

    Returns:
      (dx with the velocity-changing part, position shift (P, 3) applied without velocity).
    """
    p = x0.shape[0]
    j = nl.idx
    valid = j < p
    jc = jnp.where(valid, j, 0)
    d0 = x0[:, None, :] - x0[jc]
    rel = dx[:, None, :] - dx[jc]  # (P, K, 3) relative displacement of this substep
    d = d0 + rel
    c = safe.safe_norm(d) - distance
    c0 = safe.safe_norm(d0) - distance
    active = valid & (c < 0)
    n_active = jnp.sum(active, axis=1).astype(dx.dtype)
    scale = 1.0 / jnp.maximum(jnp.maximum(n_active[:, None], n_active[jc]), 1.0)
    wi = w[:, None]
    share = jnp.where(active, safe.safe_div(wi, wi + w[jc]) * scale, 0.0)
    # Particle i moves by its share w_i / (w_i + w_j) of the gap; pair (j, i) moves j.
    push, stale, n, friction = _pair_response(d, rel, c, c0, active, mu_s, mu_k)
    vel = jnp.sum(share[..., None] * ((push - stale)[..., None] * n + friction), axis=1)
    shift = jnp.sum((stale * share)[..., None] * n, axis=1)
    return dx + vel, shift


def _search_settings(model: ClothModel, config: SolverConfig) -> dict:
    """The grid, budget and exclusion settings both self-collision searches share."""
    return dict(
        radius=config.self_collision_distance + config.self_collision_margin,
        cell_capacity=config.cell_capacity,
        table_size=config.hash_table_size,
        candidate_capacity=config.candidate_capacity,
        rest_positions=model.rest_positions,
        exclusion_radius=config.self_collision_exclusion,
    )


def self_collision_neighbors(model: ClothModel, config: SolverConfig, x: jax.Array, *, selection: str = "compact"):
    """The neighbour list a frame starting at positions x (P, 3) builds for self-collision
    (``selection``: ``neighbors.SELECTIONS``, for benchmarks; the same list without overflow)."""
    return neighbors_lib.neighbor_list(x, model.mask, capacity=config.neighbor_capacity, selection=selection,
                                       **_search_settings(model, config))


def self_collision_pairs(model: ClothModel, config: SolverConfig, x: jax.Array):
    """The distinct self-collision pairs a frame starting at positions x (P, 3) solves when the
    config has a ``pair_capacity`` (``neighbors.neighbor_pairs``: found once each over a half
    shell of cells, no neighbour table). With ``color_update="cuda"`` the CUDA search
    (``cuda_sweep.find_pairs``: the same list, a scene a block) where a scene's grid fits a block's
    shared memory; the XLA search where it does not."""
    search = neighbors_lib.neighbor_pairs
    if config.color_update == "cuda" and cuda_sweep.search_fits(x.shape[0], config.hash_table_size):
        search = cuda_sweep.find_pairs
    return search(x, model.mask, capacity=config.pair_capacity, per_particle=config.neighbor_capacity,
                  **_search_settings(model, config))


def pair_list(nl, capacity: int):
    """The distinct pairs (i < j) of a symmetric neighbour table, packed into `capacity` slots.

    Returns:
      (i (M,), j (M,) int32, padded with the sentinel P; count () int32 of pairs, may exceed M;
      overflow () bool, count > M: the pairs past M are dropped).
    """
    p, k = nl.idx.shape
    first = jnp.broadcast_to(jnp.arange(p, dtype=jnp.int32)[:, None], (p, k)).reshape(-1)
    second = nl.idx.reshape(-1)
    keep = (second < p) & (first < second)
    count = jnp.sum(keep, dtype=jnp.int32)
    slot = pack_slots(keep, capacity)
    pack = lambda v: jnp.full((capacity,), p, jnp.int32).at[slot].set(v, mode="drop")  # noqa: E731
    return pack(first), pack(second), count, count > capacity


def _solve_self_collision_pairs(x0, dx, w, pi, pj, distance, mu_s, mu_k):
    """``_solve_self_collision`` over a list of distinct pairs (``pair_list``): each pair's
    correction is computed once and scattered to both ends (i by its share along n, j by its
    share against it); the same sums as the table form, in another order.

    Only touching pairs write: the others (and the padding) scatter to the row past the last
    particle, which is dropped, so a substep does as many atomic adds as there are contacts, not
    as there are slots (on a GPU the slots' six scatters were 40 % of a dressing step, the
    padding all adding zeros to particle 0)."""
    p = x0.shape[0]
    valid = pj < p
    a = jnp.where(valid, pi, 0)
    b = jnp.where(valid, pj, 0)
    d0 = x0[a] - x0[b]
    rel = dx[a] - dx[b]  # (M, 3) relative displacement of this substep
    d = d0 + rel
    c = safe.safe_norm(d) - distance
    c0 = safe.safe_norm(d0) - distance
    active = valid & (c < 0)
    ends = jnp.concatenate([jnp.where(active, a, p), jnp.where(active, b, p)])  # (2M,), p: dropped
    n_active = jnp.zeros(p, dx.dtype).at[ends].add(1.0, mode="drop")
    scale = 1.0 / jnp.maximum(jnp.maximum(n_active[a], n_active[b]), 1.0)
    wa, wb = w[a], w[b]
    share_a = jnp.where(active, safe.safe_div(wa, wa + wb) * scale, 0.0)
    share_b = jnp.where(active, safe.safe_div(wb, wa + wb) * scale, 0.0)
    push, stale, n, friction = _pair_response(d, rel, c, c0, active, mu_s, mu_k)
    # Per pair: the velocity-changing correction and the stale-overlap shift, side by side.
    both = jnp.concatenate([(push - stale)[:, None] * n + friction, stale[:, None] * n], axis=-1)  # (M, 6)
    update = jnp.concatenate([share_a[:, None] * both, -share_b[:, None] * both])  # (2M, 6)
    summed = jnp.zeros((p, 6), dx.dtype).at[ends].add(update, mode="drop")
    return dx + summed[:, :3], summed[:, 3:]


def _solve_self_collision_kernel(x0, dx, w, pi, pj, count, distance, mu_s, mu_k, config: SolverConfig):
    """``_solve_self_collision_pairs`` as one Pallas program per scene over the list's first
    `count` pairs only (``pair_kernel``), differentiable: its backward pass is the XLA form's."""

    def reference(x0, dx, w, pi, pj, count):
        new_dx, shift = _solve_self_collision_pairs(x0, dx, w, pi, pj, distance, mu_s, mu_k)
        return new_dx - dx, shift

    def kernel(x0, dx, w, pi, pj, count):
        return pair_kernel.solve(x0, dx, w, pi, pj, count, distance, mu_s, mu_k, num_warps=config.kernel_warps)

    vel, shift = _with_backward_of(reference, kernel)(x0, dx, w, pi, pj, count)
    return dx + vel, shift


class _ContactCull(NamedTuple):
    """A frame's particles near an ellipsoid (``SolverConfig.ellipsoid_capacity``)."""

    idx: jax.Array  # (E,) int32 particle indices, padded with P
    near: jax.Array  # (P,) bool
    solved: jax.Array  # (P,) bool, the particles of idx
    overflow: jax.Array  # () bool, more than E particles near
    ellipsoids: np.ndarray  # static geom indices of the ellipsoids
    others: np.ndarray  # static geom indices of the other geoms


def _contact_cull(colliders, config: SolverConfig, x, can):
    """The particles (of `can`) whose exact ellipsoid distances a frame starting at x computes,
    or None where the config culls nothing or the world has no ellipsoid."""
    types = np.asarray(colliders.geom_type)
    ellipsoids = np.flatnonzero(types == colliders_lib.GeomType.ELLIPSOID)
    if config.ellipsoid_capacity is None or ellipsoids.size == 0:
        return None
    bound = jax.vmap(lambda q: colliders_lib.ellipsoid_distance_bound(colliders, q, ellipsoids))(x)
    near = can & (jnp.min(bound, axis=-1) < config.contact_distance + config.contact_margin)
    e, p = config.ellipsoid_capacity, x.shape[0]
    idx = jnp.full((e,), p, jnp.int32).at[pack_slots(near, e)].set(jnp.arange(p, dtype=jnp.int32), mode="drop")
    solved = jnp.zeros(p, bool).at[idx].set(True, mode="drop")
    return _ContactCull(idx=idx, near=near, solved=solved, overflow=jnp.sum(near) > e, ellipsoids=ellipsoids,
                        others=np.flatnonzero(types != colliders_lib.GeomType.ELLIPSOID))


#: Rounding slack of the cull's check [m]: the bound is taken at x0 + dx as formed in float32.
_CULL_SLACK_M = 1e-6


def _contact_geometry(colliders, x0, dx, cull: _ContactCull | None = None, contact_distance: float = 0.0):
    """Closest geom of each particle at x0 + dx, phi corrected for the rounding of x0 + dx; with
    a `cull`, also (P,) bool: particles outside it that the ellipsoids' bound puts within
    `contact_distance` (their distances were not solved)."""
    p = x0 + dx
    if cull is None:
        phi, normal, geom = jax.vmap(lambda q: colliders_lib.closest_geom(colliders, q))(p)
        miss = None
    else:
        n = p.shape[0]
        dist = lambda geoms: lambda q: colliders_lib.signed_distance(colliders, q, geoms)  # noqa: E731
        phi_o, normal_o = jax.vmap(dist(cull.others))(p)  # (P, G_o)
        bound = jax.vmap(lambda q: colliders_lib.ellipsoid_distance_bound(colliders, q, cull.ellipsoids))(p)
        phi_n, normal_n = jax.vmap(dist(cull.ellipsoids))(p[jnp.minimum(cull.idx, n - 1)])  # (E, G_e)
        phi_e = bound.at[cull.idx].set(phi_n, mode="drop")
        normal_e = jnp.zeros(bound.shape + (3,), p.dtype).at[cull.idx].set(normal_n, mode="drop")
        inverse = np.argsort(np.concatenate([cull.others, cull.ellipsoids]))
        phis = jnp.concatenate([phi_o, phi_e], axis=1)[:, inverse]
        normals = jnp.concatenate([normal_o, normal_e], axis=1)[:, inverse]
        geom = jnp.argmin(phis, axis=1)
        phi = jnp.take_along_axis(phis, geom[:, None], axis=1)[:, 0]
        normal = jnp.take_along_axis(normals, geom[:, None, None], axis=1)[:, 0]
        miss = ~cull.near & (jnp.min(bound, axis=-1) < contact_distance + _CULL_SLACK_M)
    # (x0 - p) + dx is what float32 lost in forming p; exact for nearby values.
    phi = phi + jnp.sum(normal * ((x0 - p) + dx), axis=-1)
    return phi, normal, geom.astype(jnp.int32), miss


def _contacts_xla(colliders, config: SolverConfig, cull: _ContactCull | None, x, dx, lam_n, lam_t, w, mask):
    """A substep's contacts: each particle's closest geom at x + dx, its normal projection (the
    multiplier lam_n >= 0 of C = phi - d) and static / kinetic friction on the substep's slip (the
    world is static). Returns (dx, lam_n, lam_t, surface (P, 3) contact points, normal (P, 3), geom
    (P,) int32, miss (P,) bool: outside the cull but within reach of an ellipsoid)."""
    phi, normal, geom, miss = _contact_geometry(colliders, x, dx, cull, config.contact_distance)
    surface = (x + dx) - phi[:, None] * normal
    c = phi - config.contact_distance
    can = mask & (w > 0)
    lam_new = jnp.where(can, jnp.maximum(lam_n + safe.safe_div(-c, w), 0.0), 0.0)
    dlam_n = lam_new - lam_n
    lam_n = lam_new
    dx = dx + (w * dlam_n)[:, None] * normal
    # Friction on the slip of this substep (the world is static).
    slip_t = dx - jnp.sum(dx * normal, -1, keepdims=True) * normal
    cand = lam_t - safe.safe_div(slip_t, w[:, None])
    cand_norm = safe.safe_norm(cand)
    # Strict: with mu_s = 0 nothing sticks, not even a rounding-sized slip.
    stick = cand_norm < colliders.friction[geom] * lam_n
    slide = cand * safe.safe_div(colliders.friction[geom] * config.kinetic_friction_ratio * lam_n, cand_norm)[:, None]
    lam_t_new = jnp.where((lam_n > 0)[:, None], jnp.where(stick[:, None], cand, slide), 0.0)
    dx = dx + w[:, None] * (lam_t_new - lam_t)
    if miss is None:
        miss = jnp.zeros(mask.shape, bool)
    return dx, lam_n, lam_t_new, surface, normal, geom, miss


def _cuda_contacts_apply(colliders) -> bool:
    """Whether the CUDA contacts kernel knows every geom of the world (no mesh)."""
    return set(np.asarray(colliders.geom_type).tolist()) <= set(cuda_sweep.CONTACT_TYPES)


def _substep_end(x, dx, lam_n, lam_t, sums, h, damp, alpha_scale, surface=None, normal=None, geom=None):
    """The substep's new positions and velocities and the frame's sums after it: force and friction
    multipliers times 1 / h^2 added; where a particle touches (lam_n > 0), its contact point, normal
    and geom kept and `touching` set (with geoms: `surface` given). sums: (force, friction, touching,
    point, normal, geom)."""
    force, friction, touching, point, nrm, gidx = sums
    if surface is not None:
        in_contact = lam_n > 0
        touching = touching | in_contact
        point = jnp.where(in_contact[:, None], surface, point)
        nrm = jnp.where(in_contact[:, None], normal, nrm)
        gidx = jnp.where(in_contact, geom, gidx)
    sums = (force + lam_n * alpha_scale, friction + lam_t * alpha_scale, touching, point, nrm, gidx)
    return x + dx, dx / h * damp, sums


def _tether_step(tethers, points, x, dx, w, lam_l):
    """The tethers' projection (zero compliance): C = |x_p - points[anchor_p]| - length_p <= 0; every
    tether has one moving particle, so all are projected at once, exactly. points: (A, 3) the anchor
    points (gripper point plus grasp offsets); lam_l: (P,) the multipliers so far (<= 0). Returns (dx,
    the multipliers, the step lam n of this projection)."""
    d = (x - points[tethers.anchor]) + dx
    c = safe.safe_norm(d) - tethers.length
    n = safe.safe_normalize(d)
    lam_new = jnp.where(tethers.mask & (w > 0), jnp.minimum(lam_l + safe.safe_div(-c, w), 0.0), 0.0)
    step = (lam_new - lam_l)[:, None] * n
    return dx + w[:, None] * step, lam_new, step


def _contacts_end_cuda(colliders, config: SolverConfig, cull: _ContactCull | None, x, dx, lam_n, lam_t, w, mask, sums,
                       h, alpha_scale, tethers=None, points=None, reaction=None):
    """`_contacts_xla` and `_substep_end` in one CUDA kernel (``cuda_sweep.contacts_end``), with their
    XLA forms' backward pass; with `tethers` (and the anchor `points`, the frame's tether `reaction`
    (``cuda_sweep.reaction_slots``, 3)) the substep's tether projection first. Returns (x, v, sums,
    miss, reaction: each block's tether steps added; None without tethers)."""
    types = np.asarray(colliders.geom_type)
    p = x.shape[0]
    idx = cull.idx if cull is not None else jnp.zeros((1,), jnp.int32)
    near = cull.near if cull is not None else jnp.zeros(p, bool)
    solved = cull.solved if cull is not None else jnp.zeros(p, bool)
    damp = float(np.exp(-config.damping * h))  # a constant of the config (the XLA path's, to float32 rounding)
    tether_in = None if tethers is None else (tethers.anchor, tethers.length, tethers.mask, points, reaction)

    def reference(pos, rot, size, friction, x, dx, lam_n, lam_t, w, mask, idx, near, solved, sums, tether_in):
        world = colliders.replace(pos=pos, rot=rot, size=size, friction=friction)
        frame_cull = None if cull is None else cull._replace(idx=idx, near=near, solved=solved)
        reaction = None
        if tether_in is not None:
            anchor, length, tether_mask, points, reaction = tether_in
            dx, _, step = _tether_step(tethers.replace(anchor=anchor, length=length, mask=tether_mask), points, x, dx,
                                       w, jnp.zeros_like(lam_n))
            reaction = reaction + cuda_sweep.block_sums(step)
        dx, lam_n, lam_t, surface, normal, geom, miss = _contacts_xla(world, config, frame_cull, x, dx, lam_n, lam_t,
                                                                       w, mask)
        return _substep_end(x, dx, lam_n, lam_t, sums, h, damp, alpha_scale, surface, normal, geom) + (miss, reaction)

    def kernel(pos, rot, size, friction, x, dx, lam_n, lam_t, w, mask, idx, near, solved, sums, tether_in):
        geoms = cuda_sweep.contact_geoms(pos, rot, size, friction, friction * config.kinetic_friction_ratio)
        return cuda_sweep.contacts_end(x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, sums,
                                       distance=config.contact_distance, slack=_CULL_SLACK_M, cull=cull is not None,
                                       h=h, damp=damp, alpha=alpha_scale, tethers=tether_in)

    return _with_backward_of(reference, kernel)(colliders.pos, colliders.rot, colliders.size, colliders.friction, x,
                                                dx, lam_n, lam_t, w, mask, idx, near, solved, tuple(sums), tether_in)


def _frame(model: ClothModel, colliders, config: SolverConfig, state: ClothState, gripper_target):
    """One frame: `config.substeps` substeps moving the gripper linearly to `gripper_target`."""
    h = config.h
    alpha_scale = 1.0 / (h * h)
    w = model.inv_mass
    mask = model.mask
    dtype = state.x.dtype
    gravity = jnp.asarray(config.gravity, dtype)
    damp = jnp.exp(-config.damping * h).astype(dtype)
    has_geoms = colliders is not None and colliders.geom_count > 0
    # The CUDA path (one iteration a substep: the contacts are its last projection) runs the tethers,
    # the contacts and the substep's end in one kernel where it knows every geom.
    fused_end = (has_geoms and config.color_update == "cuda" and config.cuda_contacts
                 and _cuda_contacts_apply(colliders))
    counts = blocks = slots = extents = None
    if config.method == "jacobi":
        counts = _constraint_counts(model)
        lam_shapes = {name: (cs.count,) + shape for name, cs, _, shape in _sets(model)}
    else:
        blocks = {name: _color_blocks(cs, w) for name, cs, _, _ in _sets(model)}
        lam_shapes = {name: cs.colors.shape + shape for name, cs, _, shape in _sets(model)}
        if config.color_update == "gather":
            slots = {name: _color_slots(rows, model.particle_count) for name, rows in blocks.items()}
        elif config.color_update in ("kernel", "cuda"):
            if model.bending != "isometric":
                raise ValueError(f"color_update={config.color_update!r} needs isometric bending, the cloth has "
                                 f"{model.bending!r}")
            packed, colors = _kernel_blocks(blocks, config.kernel_rows, config.kernel_warps)
            if config.color_update == "cuda":  # once a frame, not in every substep's sweep
                extents = cuda_sweep.colour_extents(packed, colors)
            lam_shapes = {name: (n_lam, packed[name].rest.shape[0])
                          for name, _, n_lam in gs_kernel.KINDS}
    with jax.named_scope("neighbor_list"):
        nl = pairs = pair_count = None
        overflow = jnp.zeros((), bool)
        if config.self_collision and config.pair_capacity is not None:
            found = self_collision_pairs(model, config, state.x)
            pairs, pair_count, overflow = (found.i, found.j), found.count, found.overflow
        elif config.self_collision:
            nl = self_collision_neighbors(model, config, state.x)
            overflow = nl.overflow
    cull = None
    if has_geoms:
        with jax.named_scope("contact_cull"):
            cull = _contact_cull(colliders, config, state.x, mask & (w > 0))
    grasp = model.grasp
    tethers = model.tethers
    grip0 = state.gripper
    p = model.particle_count
    zeros_p = jnp.zeros(p, dtype)

    def substep(carry, s):
        # Positions stay at the substep start x; the substep works on the displacement dx, small
        # numbers that float32 holds to far below the micrometre corrections forces come from.
        x, v, acc = carry
        with jax.named_scope("predict"):
            v = v + jnp.where(mask[:, None], h * gravity, 0.0)
            dx = h * v
        grip = grip0 + (s + 1.0) / config.substeps * (gripper_target - grip0)
        lams = {name: jnp.zeros(lam_shapes[name], dtype) for name in lam_shapes}
        lam_a = jnp.zeros(grasp.offset.shape, dtype)
        lam_n = zeros_p
        lam_t = jnp.zeros_like(x)
        lam_l = zeros_p  # tether multipliers (<= 0) and their force directions summed
        lam_lv = jnp.zeros_like(x)
        normal = geom = surface = None
        # The CUDA sweep projects the frame's self-collision pairs too, in the same kernel.
        fused_pairs = config.color_update == "cuda" and config.self_collision and pairs is not None
        for _ in range(config.iterations):
            with jax.named_scope("cloth_constraints"):
                if config.color_update == "kernel" and config.method == "gauss_seidel":
                    # One iteration: its multipliers start at zero and nothing reads them after.
                    dx, lams = _solve_kernel(model, config, colors, alpha_scale, packed, x, dx, lams,
                                             fresh=config.iterations == 1)
                elif fused_pairs:
                    dx, shift = _solve_cuda_pairs(model, config, colors, alpha_scale, packed, extents, x, dx, w,
                                                  *pairs, pair_count)
                elif config.color_update == "cuda":
                    dx, lams = _solve_cuda(model, config, colors, alpha_scale, packed, extents, x, dx, lams)
                elif config.color_update == "coalesced" and config.method == "gauss_seidel":
                    dx, lams = _solve_coalesced(model, x, dx, lams, alpha_scale, blocks, config.color_unroll)
                elif config.method == "gauss_seidel":
                    dx, lams = _solve_gauss_seidel(
                        model, x, dx, lams, alpha_scale, blocks, config.color_unroll, slots
                    )
                else:
                    dx, lams = _solve_jacobi(
                        model, x, dx, w, lams, alpha_scale, config.relaxation, counts
                    )
            if config.self_collision:
                with jax.named_scope("self_collision"):
                    mu = (config.self_collision_friction,
                          config.self_collision_friction * config.kinetic_friction_ratio)
                    if fused_pairs:
                        pass  # projected with the sweep: dx and shift are the kernel's
                    elif pairs is None:
                        dx, shift = _solve_self_collision(x, dx, w, nl, config.self_collision_distance, *mu)
                    elif config.color_update in ("kernel", "cuda"):
                        dx, shift = _solve_self_collision_kernel(x, dx, w, *pairs, pair_count,
                                                                 config.self_collision_distance, *mu, config)
                    else:
                        dx, shift = _solve_self_collision_pairs(x, dx, w, *pairs, config.self_collision_distance, *mu)
                    x = x + shift
            with jax.named_scope("grasp"):
                # Rigid anchor: C = x_p - target (vector), zero compliance.
                wp = w[grasp.particle][:, None]
                c = (x[grasp.particle] - (grip[None] + grasp.offset)) + dx[grasp.particle]
                dlam = jnp.where(grasp.mask[:, None] & (wp > 0), safe.safe_div(-c, wp), 0.0)
                lam_a = lam_a + dlam
                dx = dx.at[grasp.particle].add(wp * dlam)
            if tethers is not None and not fused_end:
                with jax.named_scope("tethers"):
                    # Unilateral C = |x_p - anchor point| - L <= 0 (the fused end projects them in its kernel).
                    dx, lam_l, step_l = _tether_step(tethers, grip[None] + grasp.offset, x, dx, w, lam_l)
                    lam_lv = lam_lv + step_l
            if has_geoms and not fused_end:
                with jax.named_scope("contacts"):
                    dx, lam_n, lam_t, surface, normal, geom, miss = _contacts_xla(
                        colliders, config, cull, x, dx, lam_n, lam_t, w, mask)
        force, friction, anchor, touching, point, nrm, gidx, missed, reaction = acc
        sums = (force, friction, touching, point, nrm, gidx)
        if fused_end:
            # The tethers too: each block of particles adds its tether steps to the frame's reaction, summed
            # once at the frame's end (not over all particles every substep).
            with jax.named_scope("contacts"):
                x, v, sums, miss, fused_reaction = _contacts_end_cuda(
                    colliders, config, cull, x, dx, lam_n, lam_t, w, mask, sums, h, alpha_scale, tethers,
                    grip[None] + grasp.offset, reaction)
            if tethers is not None:
                reaction = fused_reaction
        else:
            x, v, sums = _substep_end(x, dx, lam_n, lam_t, sums, h, damp, alpha_scale, surface, normal, geom)
        if cull is not None:
            missed = missed | jnp.any(miss & mask & (w > 0))
        force, friction, touching, point, nrm, gidx = sums
        tether_sum = 0.0 if fused_end else jnp.sum(lam_lv, axis=0)
        anchor = anchor + (jnp.sum(jnp.where(grasp.mask[:, None], lam_a, 0.0), axis=0) + tether_sum) * alpha_scale
        acc = (force, friction, anchor, touching, point, nrm, gidx, missed, reaction)
        return (x, v, acc), None

    acc0 = (
        zeros_p,
        jnp.zeros_like(state.x),
        jnp.zeros(3, dtype),
        jnp.zeros(p, bool),
        jnp.zeros_like(state.x),
        jnp.zeros_like(state.x),
        jnp.full(p, -1, jnp.int32),
        jnp.zeros((), bool),
        jnp.zeros((cuda_sweep.reaction_slots(p) if fused_end and tethers is not None else 0, 3), dtype),
    )
    steps = jnp.arange(config.substeps, dtype=dtype)
    (x, v, acc), _ = jax.lax.scan(substep, (state.x, state.v, acc0), steps)
    force, friction, anchor, touching, point, nrm, gidx, missed, reaction = acc
    anchor = anchor + jnp.sum(reaction, axis=0) * alpha_scale  # the fused end's tether reaction
    # A frame whose ellipsoid cull was too small, or missed a particle, has suspect contacts.
    cull_miss = missed if cull is None else missed | cull.overflow
    inv_s = 1.0 / config.substeps

    # Health check: freeze a scene whose particles went non-finite or faster than blowup_speed.
    speed = jnp.max(jnp.where(mask, safe.safe_norm(v), 0.0))
    healthy = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(v)) & (speed < config.blowup_speed)
    # A stopped scene is frozen like a blown-up one, but it is not a failure.
    live = ~state.blown_up & ~state.stopped
    ok = healthy & live
    failed = live & ~healthy
    stop = jnp.zeros((), bool)
    if config.grasp_force_limit is not None:
        stop = ok & (safe.safe_norm(anchor * inv_s) > config.grasp_force_limit)
    new_state = ClothState(
        x=jnp.where(ok, x, state.x),
        v=jnp.where(ok, v, state.v),
        gripper=jnp.where(ok, gripper_target, state.gripper),
        frame=state.frame + 1,
        blown_up=state.blown_up | failed,
        blowup_frame=jnp.where(failed, state.frame, state.blowup_frame),
        stopped=state.stopped | stop,
        stop_frame=jnp.where(stop, state.frame, state.stop_frame),
    )
    contacts = Contacts(
        touching=touching & ok,
        point=jnp.where(ok, point, 0.0),
        normal=jnp.where(ok, nrm, 0.0),
        force=jnp.where(ok, force * inv_s, 0.0),
        friction=jnp.where(ok, friction * inv_s, 0.0),
        geom=jnp.where(ok, gidx, -1),
        anchor_force=jnp.where(ok, anchor * inv_s, 0.0),
        # A frame whose self-collision pairs were truncated missed some: its labels are suspect
        # wherever they are used (``check_rollout`` raises on it; a stream drops the frame).
        # So is one whose ellipsoid cull was short (SolverConfig.ellipsoid_capacity).
        valid=ok & ~overflow & ~cull_miss,
    )
    return new_state, contacts, overflow, cull_miss


def step(model: ClothModel, colliders, state: ClothState, gripper_target: jax.Array, *, config: SolverConfig):
    """Advance one frame, moving the gripper from ``state.gripper`` to `gripper_target` [m].

    Args:
      model: the cloth.
      colliders: the rigid world (``colliders.Colliders``) or None for none.
      state: the cloth state at the frame start.
      gripper_target: (3,) gripper point at the frame end [m].
      config: static solver settings.

    Returns:
      (new state, Contacts of the frame).
    """
    new_state, contacts, _, _ = _frame(model, colliders, config, state, gripper_target)
    return new_state, contacts


@struct.dataclass
class Rollout:
    """Per-frame outputs of a rollout.

    Attributes:
      x: (T, P, 3) positions at each frame end [m].
      max_speed: (T,) fastest valid particle at each frame end [m/s].
      contacts: Contacts with a leading T axis.
      neighbor_overflow: (T,) bool, the frame's self-collision neighbour list was truncated
        (some particle had more than ``neighbor_capacity`` neighbours or ``candidate_capacity``
        candidates, a hash bucket more than ``cell_capacity``, or the cloth more than
        ``pair_capacity`` distinct pairs):
        pairs were missed; raise the capacities. Always False
        without self-collision. ``check_rollout`` turns it into an error on the host.
      contact_cull_miss: (T,) bool, the frame's ellipsoid cull (``ellipsoid_capacity``) had more
        near particles than slots, or a particle outside it came within contact_distance of an
        ellipsoid: a contact may have been missed; raise ``ellipsoid_capacity`` or
        ``contact_margin``. Always False without the cull; None where not recorded.
    """

    x: jax.Array
    max_speed: jax.Array
    contacts: Contacts
    neighbor_overflow: jax.Array
    contact_cull_miss: jax.Array | None = None


def rollout(model: ClothModel, colliders, state: ClothState, gripper_path: jax.Array, *, config: SolverConfig):
    """Simulate len(gripper_path) frames (``lax.scan``); vmappable over scenes, differentiable.

    Args:
      gripper_path: (T, 3) gripper point at the end of each frame [m].

    Returns:
      (final state, Rollout).
    """
    frame = functools.partial(_frame, model, colliders, config)
    if config.remat_frames:
        frame = jax.checkpoint(frame)

    def body(st, target):
        st, contacts, overflow, cull_miss = frame(st, target)
        speed = jnp.max(jnp.where(model.mask, safe.safe_norm(st.v), 0.0))
        return st, Rollout(x=st.x, max_speed=speed, contacts=contacts, neighbor_overflow=overflow,
                           contact_cull_miss=cull_miss)

    return jax.lax.scan(body, state, gripper_path)


class SimulationError(RuntimeError):
    """A rollout whose results must not be used (blown up, or self-collision pairs missed)."""


def check_rollout(state: ClothState, out: Rollout, config: SolverConfig, *, seeds=None) -> dict:
    """Host-side health report of a (possibly batched) rollout; raises on missed collisions.

    Blown-up scenes are frozen and flagged inside ``jit``; here they are counted and named
    (by their position in the batch, or by ``seeds`` (B,) when given) so they can be rerun.
    A truncated self-collision neighbour list means pairs were missed and the cloth may have
    passed through itself: that raises ``SimulationError`` naming the capacities.

    Args:
      state: final ClothState (leading batch axes allowed).
      out: the Rollout.
      config: the SolverConfig it ran with.
      seeds: optional per-scene identifiers (same leading shape as ``state.blown_up``).

    Returns:
      {"scenes": int, "blown_up": int, "blown_up_scenes": [(seed or index, frame), ...]}.
    """
    blown = np.asarray(state.blown_up).reshape(-1)
    frames = np.asarray(state.blowup_frame).reshape(-1)
    names = np.arange(blown.size) if seeds is None else np.asarray(seeds).reshape(-1)
    def frames_flagged(flags):
        """Frames (the last axis) flagged in any scene."""
        flags = np.asarray(flags)
        return int(flags.reshape(-1, flags.shape[-1]).any(axis=0).sum()) if flags.ndim else int(flags)

    if np.asarray(out.neighbor_overflow).any():
        raise SimulationError(
            f"self-collision neighbour list overflowed in {frames_flagged(out.neighbor_overflow)} frame(s): more than "
            f"neighbor_capacity={config.neighbor_capacity} candidates within "
            f"{config.self_collision_distance + config.self_collision_margin:.4g} m of a particle "
            f"or more than cell_capacity={config.cell_capacity} particles in a hash bucket"
            + ("" if config.candidate_capacity is None else
               f", or more than candidate_capacity={config.candidate_capacity} candidates in a particle's cells")
            + ("" if config.pair_capacity is None else
               f", or more than pair_capacity={config.pair_capacity} pairs in the cloth")
            + "; raise neighbor_capacity / cell_capacity / candidate_capacity / pair_capacity"
            " (or lower self_collision_margin)"
        )
    if out.contact_cull_miss is not None and np.asarray(out.contact_cull_miss).any():
        raise SimulationError(
            f"the ellipsoid contact cull missed in {frames_flagged(out.contact_cull_miss)} frame(s): more than "
            f"ellipsoid_capacity={config.ellipsoid_capacity} particles within "
            f"{config.contact_distance + config.contact_margin:.4g} m of an ellipsoid at a frame's start, or a "
            f"particle closing in by more than contact_margin={config.contact_margin} m within a frame; "
            "raise ellipsoid_capacity / contact_margin (or set ellipsoid_capacity=None)"
        )
    bad = [(names[i].item(), int(frames[i])) for i in np.flatnonzero(blown)]
    return {"scenes": int(blown.size), "blown_up": len(bad), "blown_up_scenes": bad}
