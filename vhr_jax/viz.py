"""Matplotlib pictures of a scene at a few frames: rigid geoms, cloth, gripper and its path.

Matplotlib is an optional dependency (the ``notebooks`` extra); it is imported when a picture is
drawn, so importing this module never needs it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from vhr_jax.sim.colliders import GeomType
from vhr_jax.tasks import garments
from vhr_jax.tasks.scene import Scene

#: Colours: rigid object, cloth, gripper, gripper path.
OBJECT_COLOR = "#c9b8a6"
CLOTH_COLOR = "#3b78c2"
GRIPPER_COLOR = "#d62728"
PATH_COLOR = "#444444"
#: Facets of the drawn primitives.
SPHERE_SUBDIVISIONS = 2
ROUND_SECTIONS = 24


def _matplotlib():
    try:
        # No backend is forced: a notebook keeps its inline one, and matplotlib itself falls back
        # to Agg without a display.
        import matplotlib.pyplot as plt
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError(
            "vhr_jax.viz needs matplotlib: pip install 'vhr_jax[notebooks]' (or matplotlib>=3.8)"
        ) from error
    return plt, Poly3DCollection


def geom_mesh(geom_type: int, size: np.ndarray, pos: np.ndarray, rot: np.ndarray, *,
              plate: int | None = None, scale: float = 1.0) -> trimesh.Trimesh:
    """A triangle mesh of one geom in world coordinates [m] (MuJoCo size conventions).

    Args:
      geom_type: a ``GeomType``. size: (3,) MuJoCo size [m]. pos: (3,) [m]. rot: (3, 3).
      plate: for MESH geoms, the index into ``garments.PLATES`` (the only meshes the tasks use).
      scale: the plate's scale [-].
    """
    geom_type = GeomType(int(geom_type))
    if geom_type == GeomType.SPHERE:
        mesh = trimesh.creation.icosphere(SPHERE_SUBDIVISIONS, radius=float(size[0]))
    elif geom_type == GeomType.ELLIPSOID:
        mesh = trimesh.creation.icosphere(SPHERE_SUBDIVISIONS)
        mesh.vertices = mesh.vertices * np.asarray(size)[None]
    elif geom_type == GeomType.CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * float(size[1]), radius=float(size[0]),
                                        count=[ROUND_SECTIONS, ROUND_SECTIONS // 2])
    elif geom_type == GeomType.CYLINDER:
        mesh = trimesh.creation.cylinder(radius=float(size[0]), height=2 * float(size[1]), sections=ROUND_SECTIONS)
    elif geom_type == GeomType.BOX:
        mesh = trimesh.creation.box(extents=2 * np.asarray(size))
    elif geom_type == GeomType.MESH:
        if plate is None:
            raise ValueError("drawing a MESH geom needs the plate index")
        mesh = garments.plate_mesh(garments.PLATES[int(plate)], sections=48)
        mesh.vertices = mesh.vertices * scale
    elif geom_type == GeomType.PLANE:
        mesh = trimesh.creation.box(extents=(1.0, 1.0, 1e-3))
    else:  # pragma: no cover - GeomType is closed
        raise ValueError(f"cannot draw geom type {geom_type}")
    vertices = np.asarray(mesh.vertices) @ np.asarray(rot).T + np.asarray(pos)[None]
    return trimesh.Trimesh(vertices, mesh.faces, process=False)


def _view(scene: Scene) -> tuple[float, float]:
    """Matplotlib (elevation, azimuth) [deg] of the scene's camera direction."""
    d = np.asarray(scene.camera.position - scene.camera.look_at, np.float64)
    d /= np.linalg.norm(d)
    return float(np.degrees(np.arcsin(d[2]))), float(np.degrees(np.arctan2(d[1], d[0])))


def draw_scene(scene: Scene, x: np.ndarray | None = None, frames: Sequence[int] | None = None, *,
               title: str | None = None, force: np.ndarray | None = None, figsize_per_frame=(4.0, 4.0)):
    """Draws `scene` at a few frames, one 3D panel each, seen from the scene's camera direction.

    Args:
      scene: one (unbatched) scene.
      x: (T, P, 3) simulated cloth positions [m] (``Rollout.x``); None draws frame 0 from ``x0``.
      frames: which frames (indices into `x`); default first, middle and last valid frame.
      title: figure title.
      force: (T, P) contact forces [N]; touching particles are drawn in red, sized by force.
      figsize_per_frame: inches per panel.

    Returns:
      The matplotlib Figure.
    """
    plt, Poly3DCollection = _matplotlib()
    if x is None:
        x = np.asarray(scene.x0)[None]
        frames = [0]
    x = np.asarray(x)
    count = min(int(scene.frame_count), x.shape[0])
    if frames is None:
        frames = sorted({0, count // 2, count - 1})
    faces = np.asarray(scene.cloth.faces)
    enabled = np.asarray(scene.geom_enabled)
    col = scene.colliders
    geoms = [geom_mesh(t, np.asarray(col.size[g]), np.asarray(col.pos[g]), np.asarray(col.rot[g]),
                       plate=int(scene.variant), scale=float(scene.scale))
             for g, t in enumerate(np.asarray(col.geom_type)) if enabled[g]]
    path = np.concatenate([np.asarray(scene.gripper_start)[None], np.asarray(scene.gripper_path)[:count]])
    points = np.concatenate([x[list(frames)].reshape(-1, 3), path] + [np.asarray(m.vertices) for m in geoms])
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    half = 0.5 * float(np.max(points.max(axis=0) - points.min(axis=0)))
    elev, azim = _view(scene)

    fig = plt.figure(figsize=(figsize_per_frame[0] * len(frames), figsize_per_frame[1]))
    for i, t in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), i + 1, projection="3d")
        for mesh in geoms:
            ax.add_collection3d(Poly3DCollection(np.asarray(mesh.vertices)[mesh.faces], facecolor=OBJECT_COLOR,
                                                 edgecolor="none", alpha=0.35))
        ax.add_collection3d(Poly3DCollection(x[t][faces], facecolor=CLOTH_COLOR, edgecolor="#1f3f66",
                                             linewidths=0.1, alpha=0.7))
        if force is not None:
            f = np.asarray(force)[t]
            on = f > 0
            ax.scatter(*x[t][on].T, s=4 + 40 * f[on] / max(float(f.max()), 1e-9), c="#b2182b", depthshade=False)
        ax.plot(*path.T, color=PATH_COLOR, linestyle="--", linewidth=0.8)
        grip = path[min(t + 1, len(path) - 1)]
        ax.scatter(*grip, color=GRIPPER_COLOR, s=30, depthshade=False)
        frame_axis(ax, centre, half, elev, azim)
        ax.set_title(f"frame {t}", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_scene_figure(path: str, scene: Scene, x: np.ndarray | None = None, frames=None, **kwargs) -> None:
    """``draw_scene`` saved to `path` (PNG, SVG, ...)."""
    plt, _ = _matplotlib()
    fig = draw_scene(scene, x, frames, **kwargs)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def frame_axis(ax, centre, half: float, elev: float, azim: float) -> None:
    """A cube of half-width `half` [m] around `centre` (3,), equal aspect, seen from (elev, azim)."""
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
