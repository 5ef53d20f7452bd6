"""Sensor noise: Gaussian point jitter (the paper's sensitivity study) and stereo depth noise.

Randomness only through explicit ``jax.random`` keys: the same key gives the same noise.

Depth noise model. An active stereo camera measures disparity; a disparity error of ``subpixel``
pixels becomes a depth error that grows with the square of the depth,
``sigma_z = z^2 * subpixel / (focal_px * baseline_m)``. This is the RMS error formula of Intel's
RealSense D400 tuning guide (Grunnet-Jepsen et al., "Tuning depth cameras for best
performance"); Ahn et al. 2019 ("Analysis and noise modeling of the Intel RealSense D435 for
mobile robots", cited by the VHR paper for its noise study) measured the same quadratic growth.
Defaults: D435i baseline 50 mm, the depth stream's focal length at 848 x 480 (87 degree field of
view, about 430 px; the sensor's native focal, not the reduced render's), subpixel 0.08 (the
guide's typical value for a well textured scene): about 3.7 mm at 1 m. Optionally a share of
valid pixels drops out (reads 0, no return), as stereo matching fails on some pixels.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vhr_jax.sense.observation import Observation, PointKind

#: RealSense D435i stereo baseline [m].
D435I_BASELINE_M = 0.050
#: D435i depth stream focal length at 848 x 480 [px].
D435I_DEPTH_FOCAL_PX = 430.0
#: Typical subpixel disparity RMS of a D400 on a textured scene [px].
D435I_SUBPIXEL_RMS = 0.08


def add_point_noise(key, points, mask, std_m: float):
    """Adds isotropic Gaussian noise of standard deviation ``std_m`` [m] to the masked points.

    Args:
      key: PRNG key. points: (N, 3) [m]. mask: (N,) bool (unmasked points are unchanged).

    Returns:
      (N, 3) noisy points [m].
    """
    noise = std_m * jax.random.normal(key, points.shape, points.dtype)
    return jnp.where(mask[:, None], points + noise, points)


def add_position_noise(key, obs: Observation, std_m: float,
                       kinds=(PointKind.OBJECT, PointKind.CLOTH)) -> Observation:
    """The paper's noise study: Gaussian noise on the observed points' positions.

    Applied after labelling, so labels stay those of the clean positions. By default the gripper
    point is left exact (it comes from the robot's kinematics, not the camera).

    Args:
      key: PRNG key. obs: the observation. std_m: standard deviation [m].
      kinds: point kinds that get noise.
    """
    selected = jnp.zeros_like(obs.mask)
    for kind in kinds:
        selected = selected | obs.is_kind(kind)
    return obs.replace(points=add_point_noise(key, obs.points, selected, std_m))


@dataclasses.dataclass(frozen=True)
class StereoDepthNoise:
    """Depth-dependent noise of an active stereo camera (see module docstring).

    Attributes:
      baseline_m: stereo baseline [m].
      focal_px: focal length of the depth stream [px].
      subpixel: disparity error RMS [px].
      dropout: probability that a valid pixel reads no return [-].
    """

    baseline_m: float = D435I_BASELINE_M
    focal_px: float = D435I_DEPTH_FOCAL_PX
    subpixel: float = D435I_SUBPIXEL_RMS
    dropout: float = 0.0

    def __post_init__(self):
        if not (self.baseline_m > 0 and self.focal_px > 0 and self.subpixel >= 0):
            raise ValueError(
                f"StereoDepthNoise needs baseline_m > 0, focal_px > 0, subpixel >= 0; got "
                f"{self.baseline_m}, {self.focal_px}, {self.subpixel}"
            )
        if self.baseline_m > 1.0:
            raise ValueError(f"baseline_m = {self.baseline_m} m; this looks like millimetres")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def std(self, depth):
        """Depth noise standard deviation [m] at depth [m]."""
        return depth * depth * (self.subpixel / (self.focal_px * self.baseline_m))


def add_depth_noise(key, depth, model: StereoDepthNoise = StereoDepthNoise()):
    """Noisy depth image: Gaussian with ``model.std(z)`` per valid pixel, and dropouts.

    Pixels without a return (0 or non-finite) stay without a return.

    Args:
      key: PRNG key. depth: (H, W) depth [m], 0 for no return. model: the noise model.

    Returns:
      (H, W) noisy depth [m].
    """
    k_noise, k_drop = jax.random.split(key)
    valid = jnp.isfinite(depth) & (depth > 0)
    z = jnp.where(valid, depth, 0.0)
    noisy = z + model.std(z) * jax.random.normal(k_noise, depth.shape, z.dtype)
    keep = valid & (noisy > 0)
    if model.dropout > 0:
        keep = keep & (jax.random.uniform(k_drop, depth.shape) >= model.dropout)
    return jnp.where(keep, noisy, 0.0)
