"""Force and contact labels: particle contact forces spread over the observed object points.

Shape glossary: N observation points, P particles (one contact per particle per frame).

The VHR paper's labels (Sec. III-B, Eq. 2): each particle contact force F_j (normal force
magnitude, at contact point x_j on the object surface) goes to the observed object points x_i
with d_ij = ||x_j - x_i|| < eps (3.12 cm), with weights w_ij = d_ij^-xi (xi = 0.5) normalised over
those points: F_{j->i} = F_j w_ij / sum_k w_kj. The label f_i = sum_j F_{j->i}; the contact label
is f_i > 0.

A contact that lands exactly on an observed point (d = 0, an infinite weight) gives its whole
force to that point, split equally if several points coincide: the limit of the weights as the
distance goes to 0. A contact with no object point within eps reaches no point: its force is
reported as ``unassigned_force``, so that sum_i f_i + unassigned = total contact force.

Cost: every (contact, point) pair is tested, P x N. ``make_labels`` with ``object_slots``
(``SenseConfig.object_slots``: the gripper slot plus C_O) tests only the leading slots where
``observe`` places every object point, a third of a dressing observation; with
``LabelConfig.contact_capacity`` M it first packs the particles that touch (a running sum places
each, in particle order) into M rows and tests only those, M x N: a frame of a full-size gown has a
few hundred contacts among its 4,638 particles. A frame with more than M contacts is not cut: its
``contact_overflow`` is set and it is not ``valid``. For the paper's xi =
0.5 the weight (d^2)^(-1/4) is ``rsqrt(sqrt(d^2))`` (two cheap correctly rounded operations
instead of ``pow``'s exp and log; the two agree to float32 rounding, ~1e-7 relative).

Gradients: the labels are targets; nothing here needs to be differentiated, but every
operation is safe (no NaN gradients) in the point positions and forces.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from vhr_jax import safe
from vhr_jax.packing import pack_slots
from vhr_jax.sense.observation import Observation, PointKind
from vhr_jax.sim import cuda_sweep

#: The VHR paper's label radius eps [m] and distance exponent xi.
PAPER_LABEL_RADIUS_M = 0.0312
PAPER_LABEL_EXPONENT = 0.5


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Static label settings.

    Attributes:
      radius_m: eps, a contact reaches object points closer than this [m].
      exponent: xi, weights are distance^-xi [-].
      contact_capacity: None (every particle is tested against the object points) or M, the
        contacts packed per frame before the test; a frame with more is flagged
        (``Labels.contact_overflow``) and not valid. The same labels up to float32 rounding.
      kernel: how the forces are spread: ``"xla"``, or ``"cuda"``, one CUDA block a frame
        (``cuda_sweep.label_forces``: the same labels up to float32 rounding; a CUDA GPU and nvcc;
        training's ``data.label_kernel=auto`` picks it on a GPU). Frames too large for a block's
        shared memory keep the XLA form.
    """

    radius_m: float = PAPER_LABEL_RADIUS_M
    exponent: float = PAPER_LABEL_EXPONENT
    contact_capacity: int | None = None
    kernel: str = "xla"

    def __post_init__(self):
        errors = []
        if not 0 < self.radius_m <= 1.0:
            errors.append(f"radius_m must be in (0, 1] m, got {self.radius_m}"
                          + ("; this looks like millimetres" if self.radius_m > 1 else ""))
        if not self.exponent >= 0:
            errors.append(f"exponent must be >= 0, got {self.exponent}")
        if self.contact_capacity is not None and int(self.contact_capacity) < 1:
            errors.append(f"contact_capacity must be >= 1 or None, got {self.contact_capacity}")
        if self.kernel not in ("xla", "cuda"):
            errors.append(f"kernel must be 'xla' or 'cuda', got {self.kernel!r}")
        if errors:
            raise ValueError("invalid LabelConfig: " + "; ".join(errors))


@struct.dataclass
class Labels:
    """Targets of one observation.

    Attributes:
      force: (N,) normal contact force on each observed point [N]; 0 off the object.
      contact: (N,) bool, force > 0.
      mask: (N,) bool, the object points the labels apply to.
      unassigned_force: () force of contacts with no object point within eps [N].
      total_force: () sum of all contact forces of the frame [N].
      valid: () bool, the frame's simulation and observation are usable (not blown up, no
        overflow, no object point past ``object_slots``, no ``contact_overflow``).
      contact_count: () int32 particles in contact (with a positive force).
      contact_overflow: () bool, contact_count > ``LabelConfig.contact_capacity``.
    """

    force: jax.Array
    contact: jax.Array
    mask: jax.Array
    unassigned_force: jax.Array
    total_force: jax.Array
    valid: jax.Array
    contact_count: jax.Array
    contact_overflow: jax.Array


def _inverse_distance_weight(d2, exponent: float):
    """d^-xi from d^2 > 0 (static xi): ``rsqrt(sqrt(d2))`` for the paper's xi = 0.5, else pow."""
    if exponent == PAPER_LABEL_EXPONENT:
        return jax.lax.rsqrt(jnp.sqrt(d2))
    return jnp.power(d2, -0.5 * exponent)


def pack_contacts(contact_points, contact_forces, contact_mask, capacity: int):
    """The contacts where contact_mask, in particle order, packed into `capacity` rows.

    Returns:
      (points (M, 3), forces (M,), mask (M,) bool, overflow () bool: more than M contacts, those
      past M dropped).
    """
    p = contact_mask.shape[0]
    slot = pack_slots(contact_mask, capacity)
    index = jnp.full((capacity,), p, jnp.int32).at[slot].set(jnp.arange(p, dtype=jnp.int32), mode="drop")
    taken = index < p
    index = jnp.minimum(index, p - 1)
    points = jnp.where(taken[:, None], contact_points[index], 0.0)
    forces = jnp.where(taken, contact_forces[index], 0.0)
    return points, forces, taken, jnp.sum(contact_mask) > capacity


def _weights(points, point_mask, contact_points, radius: float, exponent: float):
    """(P, N) inverse-distance weights of every contact at every point inside the radius (a
    contact on a point puts all its weight on the points it lies on), and (P, N) within."""
    # Summed per component (not a length-3 ``sum``): the same value, and it vectorises.
    delta = [contact_points[:, None, i] - points[None, :, i] for i in range(3)]
    d2 = delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]  # (P, N)
    within = point_mask[None, :] & (d2 < radius * radius)
    exact = within & (d2 == 0)
    any_exact = jnp.any(exact, axis=1, keepdims=True)
    positive = within & (d2 > 0)
    # w = d^-xi = (d^2)^(-xi / 2), evaluated only where d > 0.
    inverse = jnp.where(positive, _inverse_distance_weight(jnp.where(positive, d2, 1.0), exponent), 0.0)
    return jnp.where(any_exact, exact.astype(d2.dtype), inverse), within


def _recompute_weights() -> bool:
    """Whether ``distribute_forces`` computes the weights twice (see there): on an accelerator,
    where that is cheaper than writing and reading them; not on the CPU, where the powers cost."""
    return jax.default_backend() != "cpu"


def distribute_forces(points, point_mask, contact_points, contact_forces, contact_mask,
                      *, radius: float, exponent: float, recompute: bool | None = None, kernel: str = "xla"):
    """Spreads contact forces over points with inverse-distance weights inside a radius.

    Args:
      points: (N, 3) observed object points [m]; point_mask: (N,) bool.
      contact_points: (P, 3) contact points [m]; contact_forces: (P,) magnitudes [N];
      contact_mask: (P,) bool, real contacts.
      radius: eps [m]; exponent: xi.
      recompute: compute the (P, N) weights again for the sum over contacts instead of keeping
        them from the sum over points (the same bits either way). None: on an accelerator, where
        keeping them wrote and read 3.2 GB a generation step for 256 dressing frames.
      kernel: ``LabelConfig.kernel``; ``"cuda"`` where the frame fits a block (``cuda_sweep.label_fits``).

    Returns:
      force: (N,) [N]; unassigned: () force that reached no point [N].
    """
    if kernel == "cuda" and cuda_sweep.label_fits(points.shape[0], contact_points.shape[0]):
        return cuda_sweep.label_forces(points, point_mask, contact_points, contact_forces, contact_mask,
                                       radius=radius, exponent=exponent)
    recompute = _recompute_weights() if recompute is None else recompute
    contact_forces = jnp.where(contact_mask, contact_forces, 0.0)
    weight, within = _weights(points, point_mask, contact_points, radius, exponent)
    total = jnp.sum(weight, axis=1, keepdims=True)
    if recompute:
        # The barrier keeps XLA from merging the two computations back into one kept array.
        again = jax.lax.optimization_barrier((points, point_mask, contact_points))
        weight, _ = _weights(*again, radius, exponent)
    share = safe.safe_div(weight, total)
    # The barrier keeps this sum a reduction of its own: on a GPU, XLA fused it into the replay
    # buffer's scatter of the labels (``data.stream.add``), where each thread summed its point's
    # 1,536 contacts alone, a row apart from its neighbours' (3.9 ms of a dressing step's 73).
    force = jax.lax.optimization_barrier(jnp.sum(share * contact_forces[:, None], axis=0))
    reached = jnp.any(within, axis=1)
    unassigned = jnp.sum(jnp.where(reached, 0.0, contact_forces))
    return force, unassigned


def make_labels(obs: Observation, contacts, config: LabelConfig = LabelConfig(),
                particle_mask=None, *, object_slots: int | None = None) -> Labels:
    """Labels of one frame from the simulator's contacts (a ``vhr_jax.sim.xpbd.Contacts``).

    Args:
      obs: the frame's observation (labels go to its object points).
      contacts: per-particle ``touching`` (P,), ``point`` (P, 3) [m], ``force`` (P,) [N] and the
        frame's ``valid``.
      config: eps and xi.
      particle_mask: optional (P,) bool, real particles.
      object_slots: static S; when given, only the first S points are tested against the
        contacts (``SenseConfig.object_slots``: ``observe`` puts every object point there). An
        object point past S would get no force: the frame is then marked not ``valid``.

    Returns:
      ``Labels`` aligned with ``obs.points``.
    """
    on_object = obs.is_kind(PointKind.OBJECT)
    n = on_object.shape[0]
    slots = n if object_slots is None else min(int(object_slots), n)
    stray = jnp.any(on_object[slots:])
    contact_mask = jnp.asarray(contacts.touching, bool) & (contacts.force > 0)
    if particle_mask is not None:
        contact_mask = contact_mask & particle_mask
    forces = jnp.where(contact_mask, contacts.force, 0.0)
    points, tested, tested_mask = contacts.point, forces, contact_mask
    overflow = jnp.zeros((), bool)
    if config.contact_capacity is not None and config.contact_capacity < contact_mask.shape[0]:
        points, tested, tested_mask, overflow = pack_contacts(points, forces, contact_mask, int(config.contact_capacity))
    force, unassigned = distribute_forces(
        obs.points[:slots], on_object[:slots], points, tested, tested_mask,
        radius=config.radius_m, exponent=config.exponent, kernel=config.kernel,
    )
    force = jnp.where(on_object, jnp.pad(force, (0, n - slots)), 0.0)
    return Labels(
        force=force,
        contact=force > 0,
        mask=on_object,
        unassigned_force=unassigned,
        total_force=jnp.sum(forces),
        valid=jnp.asarray(contacts.valid, bool) & ~obs.overflow & ~stray & ~overflow,
        contact_count=jnp.sum(contact_mask, dtype=jnp.int32),
        contact_overflow=overflow,
    )
