"""Trained models as one pure function of an ``Observation``: per-point force, contact probability and the combined force.

    predictor = load_predictor("runs/bathing-force", "runs/bathing-contact")
    out = predictor(obs)                                  # parameters closed over
    out = predictor.apply(predictor.params, obs)          # parameters passed explicitly

``apply`` is pure: it works under ``jax.jit``, ``jax.vmap``, ``jax.grad`` (with respect to the
parameters or to the observation: point positions, gripper velocity) and inside ``lax.scan``
in a controller. The parameters are an argument, never compiled in, so swapping weights does
not recompile (RELIABILITY row 14). An observation of one frame has points (N, 3); a batch
(B, N, 3) is accepted too; anything else is an error naming the shape (row 18). Float64 inputs
are cast to float32 by the models.

The combined force is the paper's final estimate (Sec. IV-C): the force model's output where
the contact probability exceeds beta (chosen on the validation set by ``vhr_jax.evaluate``,
stored in the contact run's ``eval.json``), 0 elsewhere.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import struct

from vhr_jax.models import losses
from vhr_jax.models.common import Model, Target, check_params
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import rgbd
from vhr_jax.sense.observation import Observation

#: beta when the contact run has no evaluation record yet.
DEFAULT_BETA = 0.5


@struct.dataclass
class ForceEstimate:
    """Per-point outputs for one frame (a leading B for a batch).

    Attributes:
      force: (N,) force model output [N] (0 off the object points; 0 without a force model).
      contact_probability: (N,) sigmoid of the contact logit (0 without a contact model).
      combined: (N,) ``force`` where ``contact_probability > beta``, else 0 [N] (the force alone
        without a contact model).
      valid: (N,) bool, the object points the estimate is for.
      overflow: () bool, the observation or a model capacity overflowed (the estimate is incomplete).
    """

    force: jax.Array
    contact_probability: jax.Array
    combined: jax.Array
    valid: jax.Array
    overflow: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: jax.jit(predictor) works
class Predictor:
    """A force model and/or a contact model with their parameters.

    Attributes:
      force_model / contact_model: the models (None if absent; at least one is given).
      params: ``{"force": ..., "contact": ...}`` parameter pytrees (entries of absent models are None).
      beta: the contact probability threshold of the combined force.
      sense: the observation settings the models were trained with (for ``predict_rgbd``).
    """

    force_model: Model | None
    contact_model: Model | None
    params: dict
    beta: float = DEFAULT_BETA
    sense: observe_lib.SenseConfig | None = None

    def __post_init__(self):
        if self.force_model is None and self.contact_model is None:
            raise ValueError("a Predictor needs a force model, a contact model or both")
        for name, model, target in (("force", self.force_model, Target.FORCE),
                                    ("contact", self.contact_model, Target.CONTACT)):
            if model is not None and Target(model.config.target) is not target:
                raise ValueError(f"the {name} model predicts {Target(model.config.target).value}, not {target.value}")

    def apply(self, params: dict, obs: Observation) -> ForceEstimate:
        """The estimate for `obs` (one frame (N, 3) or a batch (B, N, 3)) with explicit parameters."""
        rank = obs.points.ndim
        if rank not in (2, 3) or obs.points.shape[-1] != 3:
            raise ValueError(f"predict takes observations with points (N, 3) or (B, N, 3), got "
                             f"{tuple(obs.points.shape)}; vmap over further leading axes")
        if rank == 3:
            return jax.vmap(lambda o: self.apply(params, o))(obs)
        outputs = {}
        for name, model in (("force", self.force_model), ("contact", self.contact_model)):
            if model is not None:
                outputs[name] = model.apply(params[name], obs)
        first = next(iter(outputs.values()))
        zero = jnp.zeros_like(first.value)
        force = outputs["force"].value if "force" in outputs else zero
        probability = jnp.where(first.valid, jax.nn.sigmoid(outputs["contact"].value), 0.0) if "contact" in outputs else zero
        if "contact" in outputs:
            combined = losses.combined_force(force, outputs["contact"].value, self.beta)
        else:
            combined = force
        overflow = jnp.any(jnp.stack([p.overflow for p in outputs.values()]))
        return ForceEstimate(force=force, contact_probability=probability, combined=jnp.where(first.valid, combined, 0.0),
                             valid=first.valid, overflow=overflow)

    def __call__(self, obs: Observation) -> ForceEstimate:
        """``apply`` with the stored parameters."""
        return self.apply(self.params, obs)

    def check(self, example: Observation) -> None:
        """Host: the stored parameters fit observations like `example` (no compile; names a mismatch)."""
        for name, model in (("force", self.force_model), ("contact", self.contact_model)):
            if model is not None:
                check_params(model, self.params[name], example)


def load_predictor(run_dir_force=None, run_dir_contact=None, *, beta: float | None = None,
                   step: int | None = None) -> Predictor:
    """A ``Predictor`` from training run directories (the best checkpoint of each by validation loss).

    Args:
      run_dir_force: a force run of ``python -m vhr_jax.train`` (or None).
      run_dir_contact: a contact run (or None).
      beta: the contact threshold (default: the contact run's validation-chosen beta, else 0.5).
      step: a checkpoint step instead of the best (both runs).

    Returns:
      the Predictor, its parameters checked against the runs' observation capacity.
    """
    from vhr_jax import config as config_lib
    from vhr_jax import train as train_lib

    if run_dir_force is None and run_dir_contact is None:
        raise ValueError("load_predictor needs a force run directory, a contact run directory or both")
    loaded = {}
    sense = None
    for name, run_dir, target in (("force", run_dir_force, Target.FORCE), ("contact", run_dir_contact, Target.CONTACT)):
        if run_dir is None:
            continue
        config = train_lib.load_config(run_dir)
        if config.model.target is not target:
            raise ValueError(f"{run_dir} trained a {config.model.target.value} model; pass it as the "
                             f"{config.model.target.value} run")
        model, params = train_lib.load_model(run_dir, step=step)
        loaded[name] = (model, params)
        this_sense = config_lib.sense_config(config.data)
        if sense is not None and this_sense.capacity != sense.capacity:
            raise ValueError(f"the runs' observation capacities differ ({sense.capacity} vs {this_sense.capacity})")
        sense = this_sense
    if beta is None:
        beta = DEFAULT_BETA
        if run_dir_contact is not None:
            record = Path(run_dir_contact) / "eval.json"
            if record.exists():
                beta = float(json.loads(record.read_text())["beta"])
    predictor = Predictor(force_model=loaded.get("force", (None, None))[0],
                          contact_model=loaded.get("contact", (None, None))[0],
                          params={k: v[1] for k, v in loaded.items()}, beta=beta, sense=sense)
    example = train_lib.example_observation(sense.capacity)
    predictor.check(example)
    return predictor


def predict_rgbd(predictor: Predictor, pose, objects, depth, rgb, gripper, gripper_velocity, *,
                 segmentation: rgbd.ColourSegmentation = rgbd.ColourSegmentation(),
                 depth_scale: float | None = None) -> tuple[ForceEstimate, Observation]:
    """Forces from a raw RGB-D frame through the real-world path (``vhr_jax.sense.rgbd``).

    Args:
      predictor: the loaded models (their ``sense`` settings give the camera and the capacities).
      pose: the camera pose (``vhr_jax.sense.camera.CameraPose``).
      objects: P_O, the object cloud taken before the cloth occluded it
        (``rgbd.object_cloud_rgbd``).
      depth: (H, W) depth image [m] (or raw units with `depth_scale`).
      rgb: (H, W, 3) colour image.
      gripper: (3,) gripper point [m]; gripper_velocity: (3,) [m/s].

    Returns:
      (the estimate, the observation it was made from).
    """
    if predictor.sense is None:
        raise ValueError("this Predictor has no SenseConfig: build it with load_predictor or pass sense=")
    obs, _ = rgbd.observe_rgbd(predictor.sense, pose, objects, depth, rgb, gripper, gripper_velocity,
                               segmentation=segmentation, depth_scale=depth_scale)
    return predictor(obs), obs
