"""Throughput of observation + labels per frame (render cloth, unproject, filter, crop, label).

Two scene sizes stand in for the paper's tasks until the task generators exist: "dressing" (a
capsule arm under a 0.9 m gown-sized sheet of 48 x 48 particles) and "bathing" (the same arm
under a 0.2 m washcloth of 12 x 12 particles), both seen by the default camera (D435i, 320 x 240)
from about 0.9 m. The per-scene work (rigid render, object cloud) is timed as its own row; the
per-frame rows time B frames under ``jax.vmap`` of ``observe`` + ``make_labels`` with synthetic
contacts (a third of the particles touching). Compile time (``lower().compile()``) is reported
apart from the steady state, the median of ``--repeats`` calls after one warm-up, each ended
with ``block_until_ready``. One JSON line per row on stdout, a table on stderr.

Run from the repository root, e.g.:
  python experiments/bench_observe.py                       # CPU default: batches 1, 8
  python experiments/bench_observe.py --batches 1,256        # on a GPU

The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import config as config_lib
from vhr_jax import labels as labels_lib
from vhr_jax.sense import camera, observe, raycast
from vhr_jax.sim import validation, xpbd
from vhr_jax.sim.colliders import GeomType

#: Scene sizes: (cloth particles per side, cloth width [m], capacities (object voxels, cloth
#: voxels, observation points, cloth pixels, cloth raster pairs)). The last two hold the frames
#: here with room (dressing: ~37k of 77k pixels, ~120k pairs of the 1.1M window tests; the
#: washcloth's 62k window tests are cheaper unpacked, None).
SCENES = {
    "dressing": (48, 0.9, (2048, 4096, 6144, 49152, 196608)),
    "bathing": (12, 0.2, (1024, 512, 1024, 8192, None)),
}
#: Raster window [px]: the dressing sheet's triangles near the camera, jittered, outgrow the
#: default 16 px (the paper preset's full-size cloths use the same 24).
RASTER_WINDOW_PX = {"dressing": config_lib.PAPER_RASTER_WINDOW_PX, "bathing": None}
ARM_RADIUS_M = 0.045
ARM_HALF_LENGTH_M = 0.3
ARM_HEIGHT_M = 0.5
#: Synthetic contacts: every third particle, this force [N].
CONTACT_EVERY = 3
CONTACT_FORCE_N = 0.05


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def device_info() -> dict:
    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device_kind": dev.device_kind,
            "jax": jax.__version__, "cpu_count": os.cpu_count(), "machine": platform.machine()}


def make_scene(name: str):
    n, width, (object_capacity, cloth_capacity, capacity, pixel_capacity, pair_capacity) = SCENES[name]
    horizontal = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # capsule along x
    colliders = validation.colliders_of(
        [(GeomType.PLANE, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
         (GeomType.CAPSULE, (0.0, 0.0, ARM_HEIGHT_M), (ARM_RADIUS_M, ARM_HALF_LENGTH_M, 0.0))],
        rotations=[np.eye(3), horizontal],
    )
    cloth = validation.flat_cloth(n, width, 0.0)
    x = np.asarray(cloth.rest_positions, np.float64)
    # Draped over the arm: on top of it where |y| < r, then falling away.
    r = ARM_RADIUS_M + 0.005
    y = np.abs(x[:, 1])
    x[:, 2] = ARM_HEIGHT_M + np.where(y < r, np.sqrt(np.maximum(r * r - y * y, 0.0)), -(y - r) * 0.8)
    window = {} if RASTER_WINDOW_PX[name] is None else {"raster_window_px": RASTER_WINDOW_PX[name]}
    config = observe.SenseConfig(camera=camera.CameraConfig(raster_pair_capacity=pair_capacity, **window),
                                 object_voxel_capacity=object_capacity,
                                 cloth_voxel_capacity=cloth_capacity, capacity=capacity,
                                 cloth_pixel_capacity=pixel_capacity)
    pose = camera.look_at((0.5, -0.6, 1.1), (0.0, 0.0, ARM_HEIGHT_M))
    return config, colliders, cloth, x.astype(np.float32), pose


def timed(fn, args, repeats):
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return compiled, compile_s, statistics.median(times)


def bench(name: str, batches, repeats, info):
    config, colliders, cloth, x, pose = make_scene(name)
    faces = cloth.faces

    def per_scene(pose):
        image = raycast.render_geoms(config.camera, pose, colliders)
        return image, observe.object_cloud(config, pose, image)

    compiled, compile_s, run_s = timed(per_scene, (pose,), repeats)
    image, objects = compiled(pose)
    rows = [{"scene": name, "stage": "per_scene_render", "batch": 1, "compile_s": compile_s,
             "ms_per_call": 1e3 * run_s, "object_voxels": int(objects.count)}]
    p = x.shape[0]
    touching = jnp.asarray(np.arange(p) % CONTACT_EVERY == 0)

    def frame(x, grip, vel):
        obs, obs_info = observe.observe(config, pose, image, objects, x, faces, grip, vel)
        contacts = xpbd.Contacts(
            touching=touching, point=x - jnp.array([0.0, 0.0, 0.005]),
            normal=jnp.zeros_like(x), force=jnp.where(touching, CONTACT_FORCE_N, 0.0),
            friction=jnp.zeros_like(x), geom=jnp.zeros(p, jnp.int32), anchor_force=jnp.zeros(3),
            valid=jnp.asarray(True),
        )
        return obs, obs_info, labels_lib.make_labels(obs, contacts, object_slots=config.object_slots)

    rng = np.random.default_rng(0)
    for batch in batches:
        xs = jnp.asarray(x[None] + rng.normal(0, 0.002, (batch,) + x.shape).astype(np.float32))
        grips = jnp.zeros((batch, 3))
        compiled, compile_s, run_s = timed(jax.vmap(frame), (xs, grips, grips), repeats)
        obs, obs_info, lab = compiled(xs, grips, grips)
        rows.append({
            "scene": name, "stage": "observe_and_label", "batch": batch, "particles": p,
            "compile_s": compile_s, "ms_per_call": 1e3 * run_s,
            "frames_per_s": batch / run_s,
            "cloth_voxels": float(np.mean(np.asarray(obs_info.cloth_count))),
            "object_kept": float(np.mean(np.asarray(obs_info.object_kept))),
            "overflow_frames": int(np.sum(np.asarray(obs.overflow))),
            "raster_overflow": int(np.max(np.asarray(obs_info.raster_overflow))),
            "cloth_pixels": int(np.max(np.asarray(obs_info.cloth_pixel_count))),
            "raster_pairs": int(np.max(np.asarray(obs_info.raster_pair_count))),
        })
    for row in rows:
        row.update(info)
        print(json.dumps(row), flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="dressing,bathing")
    parser.add_argument("--batches", default=None, help="comma separated (default: 1,8 on CPU, 1,256 else)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    info = device_info()
    default = "1,8" if info["backend"] == "cpu" else "1,256"
    batches = [int(b) for b in (args.batches or default).split(",")]
    rows = []
    for name in args.scenes.split(","):
        rows += bench(name, batches, args.repeats, info)
    log(f"device: {info['device_kind']} ({info['backend']}), jax {info['jax']}")
    log(f"{'scene':10s} {'stage':18s} {'batch':>5s} {'compile s':>9s} {'ms/call':>9s} {'frames/s':>10s}")
    for r in rows:
        fps = f"{r['frames_per_s']:10.1f}" if "frames_per_s" in r else f"{'':10s}"
        log(f"{r['scene']:10s} {r['stage']:18s} {r['batch']:5d} {r['compile_s']:9.2f} "
            f"{r['ms_per_call']:9.2f} {fps}")


if __name__ == "__main__":
    main()
