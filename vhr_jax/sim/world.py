"""The rigid world of a cloth scene: an MJX model compiled from MJCF, plus what cloth needs.

Shape glossary: G all geoms of the model, C colliding geoms (the ones the cloth sees), B bodies,
M mesh grids, R grid resolution per axis.

A geom takes part in cloth collision when ``contype | conaffinity != 0`` (MuJoCo's own marker of
a visual-only geom is both being zero). The cloth itself is not in the MJCF, so the *bits* do not
matter for cloth: they only decide which rigid pairs MJX must be able to collide, which is how an
unsupported rigid pair (e.g. ellipsoid-box) is switched off without hiding a geom from the cloth.

Everything in :class:`World` that can vary per scene (sizes, poses, friction) lives in the
``mjx.Model`` pytree and is randomised with :func:`randomize`; what the solver dispatches on
(which geoms, their types, which grid) is static.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import trimesh
from flax import struct
from mujoco import mjx

from vhr_jax.safe import EXACT, safe_normalize
from vhr_jax.sim.colliders import (
    DEFAULT_GRID_RESOLUTION,
    Colliders,
    GeomType,
    MeshGrids,
    StaticIntArray,
    build_mesh_grid,
    make_mesh_grids,
)

#: Length of one input unit in metres, for each accepted ``units`` value.
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}

#: Largest plausible geom size (half extent / radius / half length) of a cloth scene [m].
MAX_GEOM_SIZE_M = 5.0

#: Largest plausible extent of a cloth scene's non-plane geoms along any world axis [m].
MAX_SCENE_EXTENT_M = 10.0

#: Name of the material added to material-less models (``mjx.ray`` indexes ``mat_rgba``).
DUMMY_MATERIAL_NAME = "vhr_jax_dummy_material"

#: Bit shift MuJoCo uses to pack two body ids into one ``exclude_signature``.
_EXCLUDE_SIGNATURE_SHIFT = 16

#: Identity quaternion (w, x, y, z).
_QUAT_IDENTITY = (1.0, 0.0, 0.0, 0.0)

#: Model fields :func:`randomize` names explicitly (any other dynamic field goes via ``**fields``).
_NAMED_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_friction", "body_pos", "body_quat")


class WorldError(ValueError):
    """Base class of the errors raised while building a :class:`World`."""


class UnsupportedGeomError(WorldError):
    """A colliding geom has a type the cloth collision cannot handle (hfield, sdf, ...)."""


class UnitsError(WorldError):
    """The scene's sizes are implausible in metres (usually: it was written in millimetres)."""


class UnsupportedCollisionPairError(WorldError, NotImplementedError):
    """``mjx.put_model`` refused the model; the message names the offending geoms."""


@struct.dataclass
class World:
    """An MJX rigid world and the static description of its cloth colliders.

    Static fields are ``StaticIntArray`` (read-only, hashed and compared by value) so that two
    worlds loaded from the same MJCF share ``jax.jit``'s cache.

    Attributes:
      model: the ``mjx.Model`` (a pytree; its ``jax.Array`` fields are dynamic).
      meshes: signed-distance grids of the colliding meshes, each in its geom's local frame
        (the frame of the compiled model's ``mesh_vert``); None when there are none.
      geom_ids: (C,) static model geom ids of the colliding geoms, ascending.
      geom_type: (C,) static ``GeomType`` values of those geoms.
      mesh_id: (C,) static index into ``meshes`` for mesh geoms, -1 for primitives.
      geom_names: (C,) static geom names ("" where unnamed), for messages.
    """

    model: mjx.Model
    meshes: MeshGrids | None
    geom_ids: np.ndarray = struct.field(pytree_node=False)
    geom_type: np.ndarray = struct.field(pytree_node=False)
    mesh_id: np.ndarray = struct.field(pytree_node=False)
    geom_names: tuple[str, ...] = struct.field(pytree_node=False)

    def __post_init__(self):
        # A plain ndarray is unhashable and compares elementwise: it cannot be pytree metadata.
        for name in ("geom_ids", "geom_type", "mesh_id"):
            value = getattr(self, name)
            if not isinstance(value, StaticIntArray):
                object.__setattr__(self, name, StaticIntArray(value))
        object.__setattr__(self, "geom_names", tuple(self.geom_names))


# ---------------------------------------------------------------------------------------------
# Loading (host side, once per MJCF)
# ---------------------------------------------------------------------------------------------


def compile_mjcf(
    mjcf_xml: str, *, units: str = "m", assets: Mapping[str, bytes] | None = None
) -> mujoco.MjModel:
    """Compiles MJCF into a metre-unit ``MjModel`` with at least one material.

    Args:
      mjcf_xml: the MJCF document.
      units: length unit of the document, "m" or "mm". With "mm", body / geom / site / joint /
        frame / camera / light positions, geom and site sizes, ``fromto``, geom margins and gaps,
        slide-joint ranges, explicit inertias and mesh vertices (via the mesh ``scale``) are
        converted to metres before compiling. Masses [kg], densities [kg/m^3] and options
        (gravity, timestep) are taken as given.
      assets: file name -> file contents (meshes, included XML) the document refers to.

    Returns:
      The compiled model, in metres. A material named ``DUMMY_MATERIAL_NAME`` is added when the
      document has none, because ``mjx.ray`` gathers from ``mat_rgba`` and crashes on nmat = 0.
    """
    if units not in UNIT_SCALE:
        raise WorldError(f"units={units!r} is not supported; use one of {sorted(UNIT_SCALE)}")
    spec = mujoco.MjSpec.from_string(mjcf_xml, assets=dict(assets) if assets else None)
    scale = UNIT_SCALE[units]
    if scale != 1.0:
        _scale_spec_lengths(spec, scale)
    if not spec.materials:
        spec.add_material(name=DUMMY_MATERIAL_NAME)
    return spec.compile()


def load_world(
    mjcf_xml: str,
    *,
    units: str = "m",
    mesh_grid_resolution: int = DEFAULT_GRID_RESOLUTION,
    assets: Mapping[str, bytes] | None = None,
) -> World:
    """Builds the rigid world of a cloth scene from MJCF.

    Args:
      mjcf_xml: the MJCF document.
      units: length unit of the document, "m" or "mm" (see :func:`compile_mjcf`).
      mesh_grid_resolution: R, signed-distance grid nodes per axis of each colliding mesh.
      assets: file name -> file contents (meshes, included XML) the document refers to.

    Returns:
      The world; its model is in metres.

    Raises:
      UnsupportedGeomError: a colliding geom's type is not a ``GeomType`` (hfield, sdf, ...).
      UnitsError: a geom size > ``MAX_GEOM_SIZE_M`` or a scene extent > ``MAX_SCENE_EXTENT_M``.
      UnsupportedCollisionPairError: MJX cannot collide two of the geoms with each other.
    """
    mjm = compile_mjcf(mjcf_xml, units=units, assets=assets)
    colliding = np.nonzero((mjm.geom_contype | mjm.geom_conaffinity) != 0)[0]
    _check_geom_types(mjm, colliding)
    _check_units(mjm, units)
    model = _put_model(mjm)

    # One grid per distinct mesh: geoms sharing a mesh share its local frame, hence its grid.
    mesh_geoms = [g for g in colliding if mjm.geom_type[g] == GeomType.MESH]
    distinct_meshes = sorted({int(mjm.geom_dataid[g]) for g in mesh_geoms})
    grid_index = {mesh: i for i, mesh in enumerate(distinct_meshes)}
    grids = []
    for mesh in distinct_meshes:
        users = ", ".join(_geom_label(mjm, g) for g in mesh_geoms if mjm.geom_dataid[g] == mesh)
        label = f"{mjm.mesh(mesh).name or f'#{mesh}'} (used by {users})"
        grids.append(build_mesh_grid(_compiled_mesh(mjm, mesh), mesh_grid_resolution, name=label))

    return World(
        model=model,
        meshes=make_mesh_grids(grids),  # None without meshes
        geom_ids=colliding,
        geom_type=mjm.geom_type[colliding],
        mesh_id=[
            grid_index[int(mjm.geom_dataid[g])] if mjm.geom_type[g] == GeomType.MESH else -1
            for g in colliding
        ],
        geom_names=[mjm.geom(int(g)).name for g in colliding],
    )


def _scale_spec_lengths(spec: mujoco.MjSpec, scale: float) -> None:
    """Multiplies every length of ``spec`` by ``scale`` in place (see :func:`compile_mjcf`)."""
    area = scale * scale  # inertia is mass * length^2
    for body in spec.bodies:
        body.pos = body.pos * scale
        body.ipos = body.ipos * scale
        body.inertia = body.inertia * area
        body.fullinertia = body.fullinertia * area  # NaN (unset) stays NaN
    for geom in spec.geoms:
        geom.pos = geom.pos * scale
        geom.size = geom.size * scale
        geom.fromto = geom.fromto * scale
        geom.margin = geom.margin * scale
        geom.gap = geom.gap * scale
    for site in spec.sites:
        site.pos = site.pos * scale
        site.size = site.size * scale
        site.fromto = site.fromto * scale
    for joint in spec.joints:
        joint.pos = joint.pos * scale
        if joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
            joint.range = joint.range * scale
            joint.ref = joint.ref * scale
            joint.springref = joint.springref * scale
    for element in (*spec.frames, *spec.cameras, *spec.lights):
        element.pos = element.pos * scale
    for mesh in spec.meshes:
        mesh.scale = mesh.scale * scale
    for hfield in spec.hfields:
        hfield.size = hfield.size * scale


def _geom_label(mjm: mujoco.MjModel, g: int) -> str:
    name = mjm.geom(int(g)).name
    kind = _type_name(int(mjm.geom_type[g]))
    return f"geom {name!r} (#{g}, {kind})" if name else f"geom #{g} ({kind})"


def _type_name(geom_type: int) -> str:
    try:
        return mujoco.mjtGeom(geom_type).name.removeprefix("mjGEOM_").lower()
    except ValueError:
        return f"type {geom_type}"


def _check_geom_types(mjm: mujoco.MjModel, colliding: np.ndarray) -> None:
    supported = {int(t) for t in GeomType}
    for g in colliding:
        if int(mjm.geom_type[g]) not in supported:
            names = ", ".join(t.name.lower() for t in GeomType)
            raise UnsupportedGeomError(
                f"{_geom_label(mjm, g)} cannot collide with cloth: supported geom types are "
                f"{names}. Make it visual-only (contype=\"0\" conaffinity=\"0\") or replace it."
            )


def _check_units(mjm: mujoco.MjModel, units: str) -> None:
    """Raises UnitsError when sizes are implausible in metres (the compiled model is in metres)."""
    hint = (
        'this looks like millimetres: pass units="mm" to load_world'
        if units == "m"
        else "check the document's units"
    )
    solid = np.nonzero(mjm.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)[0]  # planes are infinite
    for g in solid:
        largest = float(np.max(mjm.geom_size[g]))
        if largest > MAX_GEOM_SIZE_M:
            raise UnitsError(
                f"{_geom_label(mjm, g)} has size {largest:g} m, above the {MAX_GEOM_SIZE_M:g} m "
                f"limit of a cloth scene; {hint}"
            )
    if solid.size == 0:
        return
    data = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, data)  # geom_xpos at qpos0
    radius = mjm.geom_rbound[solid, None]
    low = np.min(data.geom_xpos[solid] - radius, axis=0)
    high = np.max(data.geom_xpos[solid] + radius, axis=0)
    extent = float(np.max(high - low))
    if extent > MAX_SCENE_EXTENT_M:
        raise UnitsError(
            f"the non-plane geoms span {extent:g} m, above the {MAX_SCENE_EXTENT_M:g} m limit of "
            f"a cloth scene; {hint}"
        )


def _put_model(mjm: mujoco.MjModel) -> mjx.Model:
    """``mjx.put_model``, re-raising its NotImplementedError with the offending geoms named."""
    try:
        return mjx.put_model(mjm)
    except NotImplementedError as error:
        message = str(error)
        # MJX names only the two geom types, as mjtGeom.mjGEOM_<TYPE>.
        named_types = [
            getattr(mujoco.mjtGeom, f"mjGEOM_{t}", None)
            for t in re.findall(r"mjGEOM_(\w+)", message)
        ]
        types = {int(t) for t in named_types if t is not None}
        offenders = [
            (g1, g2)
            for g1, g2 in _collision_pairs(mjm)
            if types and {int(mjm.geom_type[g1]), int(mjm.geom_type[g2])} == types
        ]
        if not offenders:
            raise  # not about a geom pair (e.g. flex, contact sensors): MJX's message stands
        listed = "; ".join(
            f"{_geom_label(mjm, a)} with {_geom_label(mjm, b)}" for a, b in offenders
        )
        raise UnsupportedCollisionPairError(
            f"MJX cannot collide {listed} (mjx.put_model: {message}). Give these geoms "
            "contype/conaffinity bits that do not match each other, or <exclude> their bodies; "
            "the cloth still collides with every geom whose contype|conaffinity is non-zero."
        ) from error


def _collision_pairs(mjm: mujoco.MjModel) -> Iterator[tuple[int, int]]:
    """Geom pairs MuJoCo's collision filter keeps: explicit <pair>s plus filtered body pairs.

    The filter (as in ``mj_collision``): geoms on bodies welded together never collide; nor do
    parent and child weld bodies unless the filterparent flag is disabled (the world excepted);
    nor excluded body pairs; otherwise one's contype must share a bit with the other's
    conaffinity.
    """
    explicit = {tuple(sorted((int(a), int(b)))) for a, b in zip(mjm.pair_geom1, mjm.pair_geom2)}
    yield from sorted(explicit)
    excluded = {int(s) for s in mjm.exclude_signature}
    filterparent = not mjm.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    weld, parent = mjm.body_weldid, mjm.body_parentid
    contype, conaffinity = mjm.geom_contype, mjm.geom_conaffinity
    for g1 in range(mjm.ngeom):
        for g2 in range(g1 + 1, mjm.ngeom):
            if (g1, g2) in explicit:
                continue
            b1, b2 = sorted((int(mjm.geom_bodyid[g1]), int(mjm.geom_bodyid[g2])))
            if (b1 << _EXCLUDE_SIGNATURE_SHIFT) + b2 in excluded:
                continue
            w1, w2 = weld[b1], weld[b2]
            if w1 == w2:
                continue
            if filterparent and w1 and w2 and (w1 == weld[parent[w2]] or w2 == weld[parent[w1]]):
                continue
            if (contype[g1] & conaffinity[g2]) | (contype[g2] & conaffinity[g1]):
                yield g1, g2


def _compiled_mesh(mjm: mujoco.MjModel, mesh: int) -> trimesh.Trimesh:
    """Mesh ``mesh`` as compiled: MuJoCo recentres/reorients it into its geom's local frame."""
    v0, nv = mjm.mesh_vertadr[mesh], mjm.mesh_vertnum[mesh]
    f0, nf = mjm.mesh_faceadr[mesh], mjm.mesh_facenum[mesh]
    vertices = np.asarray(mjm.mesh_vert[v0 : v0 + nv], dtype=np.float64)
    faces = np.asarray(mjm.mesh_face[f0 : f0 + nf], dtype=np.int64)
    # process=True merges coincident vertices (closing seams) without moving the frame.
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=True)


# ---------------------------------------------------------------------------------------------
# Traceable parts
# ---------------------------------------------------------------------------------------------


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quat_to_mat(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _static_geom_poses(model: mjx.Model) -> tuple[jax.Array, jax.Array]:
    """Geom poses of a model without DoFs, composing the body tree level by level."""
    parent = np.asarray(model.body_parentid)
    depth = np.zeros(model.nbody, dtype=np.int64)
    for b in range(1, model.nbody):  # MuJoCo orders parents before their children
        depth[b] = depth[parent[b]] + 1
    body_quat = safe_normalize(model.body_quat)
    dtype = model.body_pos.dtype
    xpos = jnp.zeros((model.nbody, 3), dtype)
    xquat = jnp.broadcast_to(jnp.asarray(_QUAT_IDENTITY, dtype), (model.nbody, 4))
    for level in range(1, int(depth.max(initial=0)) + 1):
        ids = np.nonzero(depth == level)[0]
        p = parent[ids]
        offset = jnp.einsum("nij,nj->ni", _quat_to_mat(xquat[p]), model.body_pos[ids], precision=EXACT)
        xpos = xpos.at[ids].set(xpos[p] + offset)
        xquat = xquat.at[ids].set(safe_normalize(_quat_mul(xquat[p], body_quat[ids])))
    body = np.asarray(model.geom_bodyid)
    pos = xpos[body] + jnp.einsum("nij,nj->ni", _quat_to_mat(xquat[body]), model.geom_pos, precision=EXACT)
    rot = _quat_to_mat(safe_normalize(_quat_mul(xquat[body], model.geom_quat)))
    return pos, rot


def geom_poses(model: mjx.Model) -> tuple[jax.Array, jax.Array]:
    """World poses of all geoms at the model's reference configuration ``qpos0``.

    Traceable (jit / vmap / grad through the model's dynamic fields). Matches
    ``mujoco.mj_forward``'s ``geom_xpos`` / ``geom_xmat`` on the same model.

    Args:
      model: an ``mjx.Model``.

    Returns:
      pos: (G, 3) world position of each geom frame [m].
      rot: (G, 3, 3) world rotation; columns are the geom's local axes.
    """
    if model.nv == 0:
        # mjx.kinematics scans over DoFs and refuses models without any.
        return _static_geom_poses(model)
    data = mjx.kinematics(model, mjx.make_data(model))
    return data.geom_xpos, data.geom_xmat


def make_colliders(world: World) -> Colliders:
    """The world's colliding geoms, posed at ``qpos0``, as the cloth solver's ``Colliders``.

    Traceable; usable under ``jax.vmap`` over randomised worlds (see :func:`randomize`).

    Args:
      world: the rigid world.

    Returns:
      Colliders with C geoms: pos (C, 3) [m], rot (C, 3, 3), size (C, 3) [m] (MuJoCo's
      ``geom_size``), friction (C,) sliding friction [-], static types / mesh ids, mesh grids.
    """
    pos, rot = geom_poses(world.model)
    ids = world.geom_ids
    return Colliders(
        geom_type=world.geom_type,
        mesh_id=world.mesh_id,
        pos=pos[ids],
        rot=rot[ids],
        size=world.model.geom_size[ids],
        friction=world.model.geom_friction[ids, 0],
        meshes=world.meshes,
    )


def randomize(
    world: World,
    *,
    geom_size: jax.Array | None = None,
    geom_pos: jax.Array | None = None,
    geom_quat: jax.Array | None = None,
    geom_friction: jax.Array | None = None,
    body_pos: jax.Array | None = None,
    body_quat: jax.Array | None = None,
    **fields: jax.Array,
) -> World:
    """A world whose ``mjx.Model`` has the given fields replaced (domain randomisation, MJX style).

    Pure and traceable, so one call per key under ``jax.vmap`` gives a batch of worlds::

        jax.vmap(lambda k: make_colliders(randomize(
            world, geom_size=world.model.geom_size * jax.random.uniform(k, (G, 1), minval=0.8,
            maxval=1.2))))(keys)

    Mesh geoms keep their grid: changing a mesh geom's ``geom_size`` does not resize it.
    The load-time units check is not repeated on the new values.

    Args:
      world: the world to start from.
      geom_size: (G, 3) MuJoCo geom sizes [m].
      geom_pos: (G, 3) geom positions in their body frames [m].
      geom_quat: (G, 4) geom orientations in their body frames (w, x, y, z).
      geom_friction: (G, 3) sliding, torsional, rolling friction [-, m, m].
      body_pos: (B, 3) body positions in their parent frames [m] (ignored by MuJoCo for bodies
        on a free joint, whose pose is qpos).
      body_quat: (B, 4) body orientations in their parent frames (w, x, y, z).
      **fields: any other dynamic (``jax.Array``) field of ``mjx.Model``, same shape.

    Returns:
      The world with those model fields replaced (static parts unchanged).
    """
    named = dict(
        zip(_NAMED_FIELDS, (geom_size, geom_pos, geom_quat, geom_friction, body_pos, body_quat))
    )
    updates = {name: value for name, value in {**named, **fields}.items() if value is not None}
    model = world.model
    replaced = {}
    for name, value in updates.items():
        current = getattr(model, name, None)
        if not isinstance(current, jax.Array):
            raise WorldError(
                f"randomize: {name!r} is not a dynamic (jax.Array) field of mjx.Model"
                + ("" if current is None else f" (it is {type(current).__name__}, static)")
            )
        value = jnp.asarray(value, dtype=current.dtype)
        if value.shape != current.shape:
            raise WorldError(
                f"randomize: {name} has shape {value.shape}, the model's is {current.shape}"
            )
        replaced[name] = value
    return world.replace(model=model.replace(**replaced))
