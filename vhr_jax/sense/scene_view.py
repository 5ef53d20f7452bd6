"""From a task ``Scene`` and its simulated frames to ``Observation``, ``ObservationInfo`` and ``Labels``.

Shape glossary: G geoms, M meshes, T triangles per mesh, P particles, F faces, N points,
K frames picked from a rollout.

The glue between ``vhr_jax.tasks`` and the observation pipeline: the camera pose comes from
``scene.camera``, the object render from ``scene.colliders`` (once per scene: the object is
static), the cloth render from each frame's particle positions and ``scene.cloth.faces``, and the
labels from the frame's ``Contacts`` (the VHR paper, Sec. III-B and III-C).

``geom_enabled`` is respected: a disabled geom is neither rendered (it does not occlude either)
nor labelled. Its pose is a dynamic array, so it cannot be dropped statically; it is moved, for
the render only, behind the camera and shrunk to a point there, where no ray (all leave the
camera forwards) can reach it. The geom types stay static, so one compile serves every scene.

Mesh geoms (the dish-washing plates) are ray cast against triangles. The colliders carry only
signed-distance grids, so the triangles come from the plates' revolved meshes
(``garments.plate_mesh``), selected by ``scene.variant`` and scaled by ``scene.scale`` as
``dish_washing.make`` does with the grids: ``task_meshes`` builds them on the host once per task.

Limitations: contacts with a geom that is not part of the observed object (disabled geoms;
planes, which ``raycast.default_object_geoms`` treats as scenery) are left out of the labels
rather than counted as unassigned force. A mesh shared by an enabled and a disabled geom is
hidden for both (no task has one).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import labels as labels_lib
from vhr_jax.sense import camera as camera_lib
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import raycast
from vhr_jax.sense.camera import CameraPose
from vhr_jax.sense.voxel import VoxelCloud
from vhr_jax.sim.colliders import Colliders, GeomType
from vhr_jax.tasks import Task, garments

#: How far behind the camera a disabled geom is put for the render [m].
HIDDEN_DEPTH_M = 1.0
#: The size a disabled geom is shrunk to there [m] (positive: a plane of size 0 is unbounded).
HIDDEN_SIZE_M = 1e-6
#: Sections of the revolved plate meshes (chord error 0.2 mm at the dinner plate's rim).
PLATE_MESH_SECTIONS = 64
#: Capacities of ``smoke_config``: room for every task's smoke scene (a smoke dressing frame
#: has about 260 object and 500 cloth voxels before the crop).
SMOKE_OBJECT_VOXEL_CAPACITY = 1024
SMOKE_CLOTH_VOXEL_CAPACITY = 1024
SMOKE_CAPACITY = 2048


def smoke_config() -> observe_lib.SenseConfig:
    """A CPU-sized ``SenseConfig`` for the tasks' ``smoke_config`` scenes (64 x 48 camera).

    The camera is ``observe.smoke_config``'s; its pixel (about 1.1 cm at 0.7 m) is close to the
    1.56 cm voxel, so clouds are somewhat sparser than with the default 320 x 240 camera, whose
    pixels are finer than the smoke cloths' triangles need (they overflow its raster window).
    """
    return dataclasses.replace(observe_lib.smoke_config(),
                               object_voxel_capacity=SMOKE_OBJECT_VOXEL_CAPACITY,
                               cloth_voxel_capacity=SMOKE_CLOTH_VOXEL_CAPACITY,
                               capacity=SMOKE_CAPACITY)


@struct.dataclass
class SceneView:
    """What the camera sees of a scene's static object (computed once per scene).

    Attributes:
      pose: the camera pose (from ``scene.camera``).
      object_image: the (H, W) render of the enabled geoms without the cloth.
      objects: P_O, the voxel-filtered object cloud of that render.
      object_geoms: (G,) bool, geoms that are part of the observed object (enabled, not planes).
    """

    pose: CameraPose
    object_image: raycast.Image
    objects: VoxelCloud
    object_geoms: jax.Array


def scene_pose(scene) -> CameraPose:
    """The ``CameraPose`` of ``scene.camera`` (OpenCV axes, as ``Camera.world_from_camera``)."""
    return camera_lib.look_at(scene.camera.position, scene.camera.look_at, scene.camera.up)


def object_geoms(scene) -> jax.Array:
    """(G,) bool: the enabled geoms that are part of the observed object (planes are scenery)."""
    return jnp.asarray(scene.geom_enabled, bool) & jnp.asarray(
        raycast.default_object_geoms(scene.colliders))


def visible_colliders(colliders: Colliders, enabled, pose: CameraPose) -> Colliders:
    """`colliders` with every disabled geom moved behind the camera and shrunk to a point.

    Args:
      colliders: the rigid world (G geoms).
      enabled: (G,) bool, the geoms to keep where they are.
      pose: the camera pose.

    Returns:
      Colliders for rendering only (not for simulation).
    """
    enabled = jnp.asarray(enabled, bool)
    hidden = pose.position - HIDDEN_DEPTH_M * pose.rotation[:, 2]
    pos = jnp.where(enabled[:, None], colliders.pos, hidden[None])
    size = jnp.where(enabled[:, None], colliders.size, HIDDEN_SIZE_M)
    return colliders.replace(pos=pos, size=size)


def visible_meshes(colliders: Colliders, enabled, meshes: raycast.MeshTriangles | None):
    """`meshes` with the triangles of the meshes of disabled geoms masked out (None stays None)."""
    if meshes is None:
        return None
    mesh_id = np.asarray(colliders.mesh_id)
    is_mesh = np.asarray(colliders.geom_type) == int(GeomType.MESH)
    mask = meshes.mask
    for g in np.flatnonzero(is_mesh & (mesh_id >= 0)):
        m = int(mesh_id[g])
        mask = mask.at[m].set(mask[m] & jnp.asarray(enabled, bool)[g])
    return meshes.replace(mask=mask)


def view_scene(config: observe_lib.SenseConfig, scene,
               meshes: raycast.MeshTriangles | None = None) -> SceneView:
    """Renders a scene's object once: pose, object image and object cloud (pure; jit above).

    Args:
      config: observation settings.
      scene: a ``vhr_jax.tasks.Scene``.
      meshes: triangles of its MESH geoms (``task_meshes(task, scene)``), None if it has none.

    Returns:
      The ``SceneView``.
    """
    pose = scene_pose(scene)
    geoms = object_geoms(scene)
    colliders = visible_colliders(scene.colliders, scene.geom_enabled, pose)
    meshes = visible_meshes(scene.colliders, scene.geom_enabled, meshes)
    with jax.named_scope("render_object"):
        image = raycast.render_geoms(config.camera, pose, colliders, meshes, object_geoms=geoms)
    with jax.named_scope("object_cloud"):
        objects = observe_lib.object_cloud(config, pose, image)
    return SceneView(pose=pose, object_image=image, objects=objects, object_geoms=geoms)


def label_mask(scene, view: SceneView, contacts) -> jax.Array:
    """(P,) bool: real particles whose contact is with a geom of the observed object."""
    geom = jnp.asarray(contacts.geom)
    on_object = view.object_geoms[jnp.clip(geom, 0, None)] & (geom >= 0)
    return jnp.asarray(scene.cloth.mask, bool) & on_object


def observe_frame(config: observe_lib.SenseConfig, scene, view: SceneView, x, contacts, frame,
                  label_config: labels_lib.LabelConfig = labels_lib.LabelConfig()):
    """Observation, counts and labels of one simulated frame (pure; vmap over frames).

    Args:
      config: observation settings.
      scene: the ``vhr_jax.tasks.Scene``.
      view: ``view_scene(config, scene, ...)``.
      x: (P, 3) particle positions at the end of the frame [m].
      contacts: the frame's ``vhr_jax.sim.xpbd.Contacts``.
      frame: () int frame index (selects the gripper point and velocity).
      label_config: eps and xi of the labels.

    Returns:
      (Observation, ObservationInfo, Labels).
    """
    gripper = scene.gripper_path[frame]
    velocity = scene.gripper_velocity[frame]
    obs, info = observe_lib.observe(config, view.pose, view.object_image, view.objects, x,
                                    scene.cloth.faces, gripper, velocity,
                                    particle_mask=scene.cloth.mask)
    with jax.named_scope("labels"):
        labels = labels_lib.make_labels(obs, contacts, label_config,
                                        particle_mask=label_mask(scene, view, contacts),
                                        object_slots=config.object_slots)
    labels = labels.replace(valid=labels.valid & scene.frame_mask[frame])
    return obs, info, labels


def observe_rollout(config: observe_lib.SenseConfig, scene, view: SceneView, rollout, frames,
                    label_config: labels_lib.LabelConfig = labels_lib.LabelConfig(), *,
                    frames_at_once: int | None = None):
    """``observe_frame`` over K frames of a rollout.

    Args:
      rollout: a ``vhr_jax.sim.xpbd.Rollout`` of the scene (leading axis T).
      frames: (K,) int frame indices.
      frames_at_once: observe the frames in groups of this many (``jax.lax.map``), which bounds
        the memory of the renderings alive at once; None: all K at once (``vmap``). Static.

    Returns:
      (Observation, ObservationInfo, Labels), each with a leading axis K.
    """
    frames = jnp.asarray(frames, jnp.int32)
    x = rollout.x[frames]
    contacts = jax.tree.map(lambda leaf: leaf[frames], rollout.contacts)

    def one(args):
        xi, ci, fi = args
        return observe_frame(config, scene, view, xi, ci, fi, label_config)

    if frames_at_once is None or frames_at_once >= frames.shape[0]:
        return jax.vmap(one)((x, contacts, frames))
    return jax.lax.map(one, (x, contacts, frames), batch_size=int(frames_at_once))


@functools.lru_cache(maxsize=None)
def plate_triangles(sections: int = PLATE_MESH_SECTIONS) -> raycast.MeshTriangles:
    """Triangles of every plate at scale 1 (host side, cached), indexed by plate.

    Returns:
      ``MeshTriangles`` with M = the number of plates, in the plate-local frame of the grids.
    """
    meshes = [garments.plate_mesh(plate, sections) for plate in garments.PLATES]
    # Concrete arrays even when first called inside a trace: a cached tracer would leak into the next one.
    with jax.ensure_compile_time_eval():
        return raycast.make_mesh_triangles([(m.vertices, m.faces) for m in meshes])


def task_meshes(task, scene, sections: int = PLATE_MESH_SECTIONS) -> raycast.MeshTriangles | None:
    """Triangles of the MESH geoms of a scene of `task` (traceable in `scene`), None if none.

    Dish washing: its one mesh is plate ``scene.variant`` at scale ``scene.scale``.
    """
    if Task(task) != Task.DISH_WASHING:
        if np.any(np.asarray(scene.colliders.geom_type) == int(GeomType.MESH)):
            raise ValueError(f"task {Task(task).name} has MESH geoms but no triangles to render them")
        return None
    bank = plate_triangles(sections)
    plate = jnp.asarray(scene.variant, jnp.int32)
    return raycast.MeshTriangles(triangles=(bank.triangles[plate] * scene.scale)[None],
                                 mask=bank.mask[plate][None])
