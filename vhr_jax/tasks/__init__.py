"""The four tasks of the VHR paper: randomised scenes, garments and gripper trajectories."""

from vhr_jax.tasks.registry import (Task, default_config, geom_names, make_scene, scaled_config, scene_maker,
                                    smoke_config, solver_config)
from vhr_jax.tasks.scene import Camera, Scene, contact_summary, simulate, simulate_summary
from vhr_jax.tasks.splits import Split, scene_keys

__all__ = ["Task", "Split", "Scene", "Camera", "make_scene", "scene_maker", "scene_keys", "default_config",
           "smoke_config", "scaled_config", "solver_config", "geom_names", "simulate", "simulate_summary", "contact_summary"]
