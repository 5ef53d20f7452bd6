"""The training configuration: data, model and optimisation settings, with the ``smoke`` and ``paper`` presets.

Every field is static (a change recompiles) and validated at construction. ``vhr_jax.train``
builds one with :func:`preset` and applies the command line's dotted overrides
(``train.learning_rate=3e-4``, ``model.gns.latent_size=64``; ``vhr_jax.cli``); the resolved
config is saved in the run directory and identifies the run (``vhr_jax.cli.config_hash``).
"""

from __future__ import annotations

import dataclasses
import enum

import jax

from vhr_jax import labels as labels_lib
from vhr_jax import tasks
from vhr_jax.models import gns, mlp, pointnet2
from vhr_jax.models.common import Target
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import scene_view
from vhr_jax.sim import cuda_sweep


class TaskChoice(enum.Enum):
    """What a model is trained on: one task, or the paper's task-agnostic mix."""

    DRESSING = "dressing"
    BATHING = "bathing"
    DISH_WASHING = "dish_washing"
    PRIMITIVE_SHAPES = "primitive_shapes"
    #: Dressing + bathing + dish washing (primitive shapes held out), the paper's "-A" models.
    AGNOSTIC = "agnostic"

    @property
    def tasks(self) -> tuple[tasks.Task, ...]:
        if self is TaskChoice.AGNOSTIC:
            return (tasks.Task.DRESSING, tasks.Task.BATHING, tasks.Task.DISH_WASHING)
        return (tasks.Task[self.name],)


class ModelChoice(enum.Enum):
    """The learned model families (the baselines are fitted by ``vhr_jax.evaluate``)."""

    GNN = "gnn"
    POINTNET2 = "pointnet2"
    MLP = "mlp"

    @property
    def family(self) -> str:
        """The ``vhr_jax.models.Family`` value."""
        return "gns" if self is ModelChoice.GNN else self.value


class Preset(enum.Enum):
    """Scene, camera and model sizes: ``smoke`` runs in minutes on a CPU, ``paper`` is the full run."""

    SMOKE = "smoke"
    PAPER = "paper"


#: Observation capacity N of the smoke preset per task (a smoke frame holds 100-800 points).
SMOKE_CAPACITY = {tasks.Task.DRESSING: 1024, tasks.Task.BATHING: 384, tasks.Task.DISH_WASHING: 512,
                  tasks.Task.PRIMITIVE_SHAPES: 512}
#: Trajectory length of the smoke preset [frames] (the paper's trajectories squeezed; same paths).
SMOKE_MAX_FRAMES = 120


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What the models see and how it is generated.

    Attributes:
      task: the task, or ``agnostic`` for dressing + bathing + dish washing.
      preset: scene and camera sizes (``smoke``: coarse cloths, 64 x 48 camera; ``paper``: full size).
      max_frames: squeeze every trajectory into at most this many frames (None: the preset's).
      spacing_scale: multiplies the cloth particle spacing (2 gives a quarter of the particles).
      substeps: solver substeps per frame (None: the task's).
      color_update: the solver's Gauss-Seidel colour update, ``scatter``, ``gather``,
        ``kernel``, ``coalesced`` or ``cuda`` (``xpbd.SolverConfig.color_update``; None: the task's);
        ``auto`` (the default): on a GPU the fastest measured there, ``cuda`` where nvcc builds its
        kernel, else ``kernel`` (``resolve_color_update``); elsewhere the task's.
      kernel_layout: how the ``kernel`` sweep reads a particle, ``components`` or ``vec4``
        (``xpbd.SolverConfig.kernel_layout``; None: the task's).
      cuda_threads: threads of a scene's block in the ``cuda`` sweep (``xpbd.SolverConfig.cuda_threads``;
        None: the task's).
      cuda_x0: where the ``cuda`` sweep reads x0, ``auto``, ``shared``, ``global`` or ``positions``
        (``xpbd.SolverConfig.cuda_x0``; None: the task's).
      cuda_contacts: the ``cuda`` path's tethers, contacts and substep end as one CUDA kernel
        (``xpbd.SolverConfig.cuda_contacts``, on by default; None: the task's).
      label_kernel: how the force labels are spread (``labels.LabelConfig.kernel``): ``auto`` (the
        default, also None): ``cuda`` on a GPU where nvcc builds the CUDA kernels, else ``xla``
        (``resolve_label_kernel``); or ``xla`` or ``cuda``.
      particles: the paper's "-particle" variant: ground-truth cloth particles replace the cloth cloud.
      noise_m: standard deviation of Gaussian noise on the observed points, training and evaluation [m].
      capacity: observation points N (0: the preset's).
      raster_pair_capacity: (triangle, pixel) pairs the cloth render tests per frame
        (``camera.raster_pair_capacity``; 0: the preset's; None: every triangle's whole window).
      cloth_pixel_capacity: cloth pixels packed before the voxel filter
        (``SenseConfig.cloth_pixel_capacity``; 0: the preset's; None: filter every pixel).
      label_contact_capacity: contacts packed per frame before the labels spread them
        (``LabelConfig.contact_capacity``; 0: the preset's; None: test every particle).
      envs: scenes of each task simulated together.
      frame_stride: frames simulated per observed frame.
      resets_per_step: the most fresh scenes per task and generation step.
      buffer_frames: replay buffer capacity [frames].
      min_buffer_frames: frames generated before the first optimiser step.
      generation_steps_per_chunk: generation steps per compiled chunk (with
        ``train.train_steps_per_chunk``, the generation-to-training ratio).
      seed: seed of the training scenes (evaluation sets use their own splits' keys).
      val_trajectories: validation trajectories per task (0: the preset's).
      test_trajectories: test trajectories per task (0: the preset's).
      fit_trajectories: training trajectories per task held as a fixed set to fit the baselines.
      eval_frame_stride: observe every k-th frame of the evaluation trajectories.
      eval_dir: where evaluation sets are cached ("" : ``eval_sets`` beside the run directory).
    """

    task: TaskChoice = TaskChoice.BATHING
    preset: Preset = Preset.SMOKE
    max_frames: int | None = None
    spacing_scale: float = 1.0
    substeps: int | None = None
    color_update: str | None = "auto"
    kernel_layout: str | None = None
    cuda_threads: int | None = None
    cuda_x0: str | None = None
    cuda_contacts: bool | None = None
    label_kernel: str | None = "auto"
    particles: bool = False
    noise_m: float = 0.0
    capacity: int = 0
    raster_pair_capacity: int | None = 0
    cloth_pixel_capacity: int | None = 0
    label_contact_capacity: int | None = 0
    envs: int = 8
    frame_stride: int = 2
    resets_per_step: int = 2
    buffer_frames: int = 2048
    min_buffer_frames: int = 256
    generation_steps_per_chunk: int = 4
    seed: int = 0
    val_trajectories: int = 0
    test_trajectories: int = 0
    fit_trajectories: int = 4
    eval_frame_stride: int = 5
    eval_dir: str = ""

    def __post_init__(self):
        object.__setattr__(self, "task", TaskChoice(self.task))
        object.__setattr__(self, "preset", Preset(self.preset))
        errors = []
        for name in ("envs", "frame_stride", "resets_per_step", "buffer_frames", "generation_steps_per_chunk",
                     "eval_frame_stride", "fit_trajectories"):
            if int(getattr(self, name)) < 1:
                errors.append(f"data.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("capacity", "val_trajectories", "test_trajectories", "min_buffer_frames"):
            if int(getattr(self, name)) < 0:
                errors.append(f"data.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("raster_pair_capacity", "cloth_pixel_capacity", "label_contact_capacity"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 0:
                errors.append(f"data.{name} must be >= 0 (0: the preset's) or none, got {getattr(self, name)}")
        if self.resets_per_step > self.envs:
            errors.append(f"data.resets_per_step ({self.resets_per_step}) cannot exceed data.envs ({self.envs})")
        if self.max_frames is not None and self.max_frames < 2:
            errors.append(f"data.max_frames must be >= 2 or none, got {self.max_frames}")
        if self.substeps is not None and self.substeps < 1:
            errors.append(f"data.substeps must be >= 1 or none, got {self.substeps}")
        if self.color_update not in (None, "auto", "scatter", "gather", "kernel", "coalesced", "cuda"):
            errors.append(f"data.color_update must be auto, scatter, gather, kernel, coalesced, cuda or none, "
                          f"got {self.color_update!r}")
        if self.kernel_layout not in (None, "components", "vec4"):
            errors.append(f"data.kernel_layout must be components, vec4 or none, got {self.kernel_layout!r}")
        if self.cuda_threads is not None and not (32 <= self.cuda_threads <= 1024 and self.cuda_threads % 32 == 0):
            errors.append(f"data.cuda_threads must be a multiple of 32 in [32, 1024] or none, got {self.cuda_threads}")
        if self.label_kernel not in (None, "auto", "xla", "cuda"):
            errors.append(f"data.label_kernel must be auto, xla, cuda or none, got {self.label_kernel!r}")
        if self.cuda_x0 not in (None, "auto", "shared", "global", "positions"):
            errors.append(f"data.cuda_x0 must be auto, shared, global, positions or none, got {self.cuda_x0!r}")
        if not self.spacing_scale > 0:
            errors.append(f"data.spacing_scale must be > 0, got {self.spacing_scale}")
        if not 0 <= self.noise_m <= 0.1:
            errors.append(f"data.noise_m must be in [0, 0.1] m, got {self.noise_m}"
                          + ("; this looks like millimetres: lengths are in metres" if self.noise_m > 0.1 else ""))
        frames_per_step = self.envs * len(self.task.tasks)
        if self.buffer_frames < frames_per_step:
            errors.append(f"data.buffer_frames ({self.buffer_frames}) must hold one generation step "
                          f"({frames_per_step} frames)")
        if self.min_buffer_frames > self.buffer_frames:
            errors.append(f"data.min_buffer_frames ({self.min_buffer_frames}) exceeds data.buffer_frames "
                          f"({self.buffer_frames})")
        if errors:
            raise ValueError("; ".join(errors))


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Which model, for which target, with each family's settings.

    Attributes:
      family: ``gnn`` (GNS on a radius graph), ``pointnet2`` (PointNet++ MSG) or ``mlp``.
      target: ``force`` (regression on contact points) or ``contact`` (classification).
      gns: the GNS settings (its ``target`` follows ``model.target``).
      pointnet2: the PointNet++ settings (its ``target`` follows ``model.target``).
      mlp: the MLP settings (its ``target`` follows ``model.target``).
      force_scale_n: force models predict in units of this force (a fixed target normalisation;
        ``vhr_jax.models.common.scale_output``) [N]; contact models are not scaled.
      gripper_offset: force models also see each point's offset from the gripper point (three
        more input features, ``vhr_jax.models.common.point_inputs``; not in the paper, off by
        default; every family follows it). Contact models have no gripper point and ignore it.
    """

    family: ModelChoice = ModelChoice.GNN
    target: Target = Target.FORCE
    gns: gns.GNSConfig = gns.GNSConfig()
    pointnet2: pointnet2.PointNet2Config = pointnet2.PointNet2Config()
    mlp: mlp.MLPConfig = mlp.MLPConfig()
    force_scale_n: float = 0.1
    gripper_offset: bool = False

    def __post_init__(self):
        object.__setattr__(self, "family", ModelChoice(self.family))
        object.__setattr__(self, "target", Target(self.target))
        if not 0 < self.force_scale_n <= 100:
            raise ValueError(f"model.force_scale_n must be in (0, 100] N, got {self.force_scale_n}")
        for name in ("gns", "pointnet2", "mlp"):
            object.__setattr__(self, name, dataclasses.replace(getattr(self, name), target=self.target,
                                                               gripper_offset=self.gripper_offset))

    @property
    def output_scale(self) -> float:
        """The factor on the model's raw output: ``force_scale_n`` for force models, else 1."""
        return self.force_scale_n if self.target is Target.FORCE else 1.0

    @property
    def family_config(self):
        """The selected family's config."""
        return {ModelChoice.GNN: self.gns, ModelChoice.POINTNET2: self.pointnet2, ModelChoice.MLP: self.mlp}[self.family]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation, checkpoints and logging.

    Attributes:
      steps: optimiser steps in all.
      batch_size: frames per optimiser step (paper: 8).
      learning_rate: Adam's learning rate (paper: 1e-4).
      train_steps_per_chunk: optimiser steps per compiled chunk (see ``data.generation_steps_per_chunk``).
      checkpoint_every: steps between checkpoints, each with a validation loss (a multiple of
        ``train_steps_per_chunk``).
      keep_checkpoints: latest checkpoints kept (the best by validation loss is kept too).
      max_consecutive_nonfinite: optimiser steps with a non-finite loss or gradient skipped in a
        row before the run stops.
      eval_batch_size: frames per evaluation call.
      seed: seed of the parameters and of the batch sampling.
      progress: draw a progress bar on stderr.
      force_huber_n: None (the paper's loss: squared force error), or a threshold [N] above which
        a force error counts linearly (Huber): force labels are heavy-tailed (a smoke dressing set:
        1 % of the contact points carry 60-87 % of the squared force), and under the squared error
        those few points steer the fit. The validation loss (the best checkpoint) uses the same loss.
      flat_optimizer: run Adam over the parameters raveled into one vector (``optax.flatten``'s state, the
        default): the same updates in a few large kernels, where per parameter leaf (202 in the GNS) it takes
        some six small ones (moments, update, finite check); a GPU step pays for each. A training chunk keeps
        the parameters raveled over its steps (the gradient is one vector, updated in place). On an H100
        (2026-12-24) the GNS training step at batch 8 in bfloat16 took 25.7 ms per leaf against 21.0 with
        ``optax.flatten`` (dressing size; primitive shapes 13.8 / 12.5), and in a later call 21.0 with
        ``optax.flatten`` against 18.0 kept raveled (primitive shapes 11.0 / 8.8); on a CPU they are alike.
        False: one Adam per leaf. Its optimiser state is one vector, so checkpoints of the two layouts do not
        load into each other.
    """

    steps: int = 2000
    batch_size: int = 8
    learning_rate: float = 1e-4
    train_steps_per_chunk: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    max_consecutive_nonfinite: int = 5
    eval_batch_size: int = 16
    seed: int = 0
    progress: bool = True
    force_huber_n: float | None = None
    flat_optimizer: bool = True

    def __post_init__(self):
        errors = []
        if self.force_huber_n is not None and not 0 < self.force_huber_n <= 100:
            errors.append(f"train.force_huber_n must be in (0, 100] N or None, got {self.force_huber_n}")
        for name in ("steps", "batch_size", "train_steps_per_chunk", "checkpoint_every", "keep_checkpoints",
                     "max_consecutive_nonfinite", "eval_batch_size"):
            if int(getattr(self, name)) < 1:
                errors.append(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            errors.append(f"train.learning_rate must be > 0, got {self.learning_rate}")
        if self.checkpoint_every % max(self.train_steps_per_chunk, 1):
            errors.append(f"train.checkpoint_every ({self.checkpoint_every}) must be a multiple of "
                          f"train.train_steps_per_chunk ({self.train_steps_per_chunk})")
        if self.steps % max(self.train_steps_per_chunk, 1):
            errors.append(f"train.steps ({self.steps}) must be a multiple of train.train_steps_per_chunk "
                          f"({self.train_steps_per_chunk})")
        if errors:
            raise ValueError("; ".join(errors))


@dataclasses.dataclass(frozen=True)
class Config:
    """A training run.

    Attributes:
      data: what the models see and how it is generated.
      model: the model.
      train: optimisation, checkpoints and logging.
    """

    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()


# --- presets ----------------------------------------------------------------------------------------


def smoke_model() -> ModelConfig:
    """Models small enough to train for minutes on a CPU."""
    return ModelConfig(
        gns=gns.GNSConfig(latent_size=32, hidden_size=32, message_passing_steps=3),
        pointnet2=pointnet2.PointNet2Config(
            levels=(pointnet2.SetAbstractionLevel(64, (0.04, 0.08), (8, 16), ((16, 16, 32), (16, 16, 32))),
                    pointnet2.SetAbstractionLevel(16, (0.08, 0.16), (8, 16), ((32, 32, 64), (32, 32, 64)))),
            propagation_widths=((64, 64), (64, 64)), head_width=32),
        mlp=mlp.MLPConfig(hidden_widths=(256, 128, 256)),
    )


#: The paper preset's GNS training batches share this many edge slots per frame
#: (``GNSConfig.batch_edges_per_frame``): 16 per point of the 4,096-point capacity, against the 24 per
#: point each frame keeps for the densest frames (full-size dressing frames hold up to ~55,000 edges, a
#: batch's average is lower). A third fewer edge slots for every training step's message passing; a frame
#: that does not fit is left out of the loss and counted (``overflow_frames`` in ``metrics.jsonl``).
PAPER_BATCH_EDGES_PER_FRAME = gns.EDGES_PER_POINT * observe_lib.SenseConfig().capacity
#: The paper preset's GNS edge slots for the tasks whose frames are small, as (per-frame capacity
#: ``GNSConfig.edge_capacity``, ``batch_edges_per_frame``): the dressing sizes above are 10-17x what their
#: frames hold. Full-size frames (``experiments/task_stats.py``: 4 training trajectories per task, every 8th
#: frame, 147-191 frames each; ``experiments/logs/cpu_task_stats_gns_edges.jsonl``) hold at most 5,648 edges
#: (mean 3,949, 292 points) in bathing, 6,546 (mean 4,395, 317 points) in dish washing and 31,930 (mean
#: 15,973, 1,221 points) in primitive shapes. Each capacity is 2-2.9x the largest frame seen, each budget at
#: least that frame and about twice the mean, so a batch runs out only if its frames average more than the
#: densest seen. A frame past either is flagged and left out, never cut. A run of several tasks takes the
#: largest sizes among them (dressing's for the task-agnostic mix).
PAPER_GNS_EDGES = {
    tasks.Task.BATHING: (16384, 8192),
    tasks.Task.DISH_WASHING: (16384, 8192),
    tasks.Task.PRIMITIVE_SHAPES: (65536, 32768),
}


#: Observation capacity N of the paper preset per task (``DataConfig.capacity``; a run of several tasks takes
#: the largest). Dressing frames fill most of 4,096 points (about 2,200 a frame on average: 1,966 cloth + 214
#: object, 50 trajectories on a GPU); the other tasks' frames are far smaller: at most 292 points in bathing,
#: 317 in dish washing and 1,221 in primitive shapes (``experiments/task_stats.py``'s ``max_points``: every 8th
#: frame of 4 full-size trajectories each, CPU; means 213, 305 and 660 over 50 trajectories on a GPU). Every
#: model pays for the padded points (the GNS's node MLPs, PointNet++'s sampling and grouping, the MLP's input),
#: so each task gets 1.7-3.5x its largest frame seen. A frame past it is flagged ``overflow``, never cut: training
#: leaves it out of the loss, a run's evaluation sets record it as not valid (``on_overflow="record"``).
#: PointNet++'s first level samples 1,024 centroids at every one of these capacities.
PAPER_CAPACITY = {
    tasks.Task.DRESSING: 4096,
    tasks.Task.BATHING: 1024,
    tasks.Task.DISH_WASHING: 1024,
    tasks.Task.PRIMITIVE_SHAPES: 2048,
}


def paper_capacity(task: TaskChoice | str) -> int:
    """The paper preset's observation capacity N for `task` (the largest of a mix's tasks)."""
    return max(PAPER_CAPACITY[t] for t in TaskChoice(task).tasks)


#: The paper preset's radius-graph candidates per point (``GNSConfig.cell_candidates``): a point reads only the
#: occupied slots of its 27 cell-list buckets, packed into this many, instead of all 27 x 32 = 864. Full-size
#: frames (``experiments/task_stats.py``, 2 training trajectories per task, every 8th frame, CPU;
#: ``experiments/logs/cpu_task_stats_gns_candidates.jsonl``) held at most 190 (dressing, 140 frames) and 266
#: (primitive shapes, 92 frames); bathing and dish-washing frames hold at most 292 and 317 points in all. Each
#: is 1.9-2.0x the largest seen (above every bathing or dish-washing frame's point count); a point past it flags
#: its frame, never a silent cut. On the CPU, L = 384 built the dressing graph 1.5x faster (RESULTS.md).
PAPER_CELL_CANDIDATES = {
    tasks.Task.DRESSING: 384,
    tasks.Task.BATHING: 384,
    tasks.Task.DISH_WASHING: 384,
    tasks.Task.PRIMITIVE_SHAPES: 512,
}


def paper_gns(task: TaskChoice | str) -> gns.GNSConfig:
    """The paper preset's GNS for `task`: the paper's architecture, with edge slots and radius-graph candidates
    sized for its frames (a mix takes the largest of its tasks')."""
    choice = TaskChoice(task)
    candidates = max(PAPER_CELL_CANDIDATES[t] for t in choice.tasks)
    sizes = [PAPER_GNS_EDGES.get(t) for t in choice.tasks]
    if any(size is None for size in sizes):  # dressing: 24 slots a point, 16 a point shared by a batch
        return gns.GNSConfig(edges_per_point=gns.PAPER_EDGES_PER_POINT, batch_edges_per_frame=PAPER_BATCH_EDGES_PER_FRAME,
                             cell_candidates=candidates)
    return gns.GNSConfig(edges_per_point=gns.PAPER_EDGES_PER_POINT, edge_capacity=max(c for c, _ in sizes),
                         batch_edges_per_frame=max(b for _, b in sizes), cell_candidates=candidates)


def preset(name: Preset | str, task: TaskChoice | str = TaskChoice.BATHING) -> Config:
    """The ``smoke`` (CPU, minutes) or ``paper`` (GPU, full size) config for a task."""
    name, task = Preset(name), TaskChoice(task)
    if name is Preset.SMOKE:
        return Config(
            data=DataConfig(task=task, preset=name, envs=8, frame_stride=2, buffer_frames=2048,
                            min_buffer_frames=256, generation_steps_per_chunk=2, val_trajectories=4,
                            test_trajectories=4, fit_trajectories=4, eval_frame_stride=4),
            model=smoke_model(),
            train=TrainConfig(steps=1200, train_steps_per_chunk=10, checkpoint_every=400, learning_rate=1e-3),
        )
    return Config(
        data=DataConfig(task=task, preset=name, envs=64, frame_stride=1, resets_per_step=4, capacity=paper_capacity(task),
                        buffer_frames=65536, min_buffer_frames=8192, generation_steps_per_chunk=8,
                        eval_frame_stride=1),
        model=ModelConfig(gns=paper_gns(task)),
        train=TrainConfig(steps=200_000, train_steps_per_chunk=50, checkpoint_every=5000),
    )


def resolve_color_update(choice: str | None, solver, backend: str | None = None,
                         cuda_available=None) -> str | None:
    """The colour update ``data.color_update`` stands for with a task's `solver` (``xpbd.SolverConfig``).

    ``auto`` on a GPU: ``cuda`` where the solver can take it (one Gauss-Seidel iteration a substep)
    and ``cuda_sweep.available()`` (nvcc builds the kernel), else ``kernel``; on an H100, dressing
    generation ran 4,086 (``kernel``) and 5,782 (``cuda``) labelled frames a second, the task's
    ``scatter`` far fewer (``experiments/RESULTS.md``). ``auto`` elsewhere: None, the task's own
    (the kernels run interpreted on a CPU, slower than XLA's loop). Any other value is returned as
    it is. `backend` (default ``jax.default_backend()``) and `cuda_available` (default
    ``cuda_sweep.available``) are for tests.
    """
    if choice != "auto":
        return choice
    if (backend or jax.default_backend()) != "gpu":
        return None
    if solver.iterations == 1 and solver.method == "gauss_seidel":
        if (cuda_available or cuda_sweep.available)():
            return "cuda"
    return "kernel"


def task_config(data: DataConfig, task: tasks.Task):
    """The task config a run's scenes are built with (the preset's, scaled by the data settings)."""
    if data.preset is Preset.SMOKE:
        base, max_frames = tasks.smoke_config(task), SMOKE_MAX_FRAMES
    else:
        base, max_frames = tasks.default_config(task), None
    max_frames = data.max_frames if data.max_frames is not None else max_frames
    solver = {name: getattr(data, name) for name in ("color_update", "kernel_layout", "cuda_threads", "cuda_x0",
                                                     "cuda_contacts")}
    solver["color_update"] = resolve_color_update(data.color_update, base.solver_config)
    if data.spacing_scale == 1.0 and max_frames is None and data.substeps is None and all(
            v is None for v in solver.values()):
        return base
    return tasks.scaled_config(base, spacing_scale=data.spacing_scale, max_frames=max_frames, substeps=data.substeps,
                               **solver)


def check_task_configs(data: DataConfig) -> list[str]:
    """Problems of the task configs the data settings scale (empty if none), each naming the fields."""
    errors = []
    for task in data.task.tasks:
        try:
            task_config(data, task)
        except ValueError as e:
            errors.append(f"data.max_frames={data.max_frames} / data.spacing_scale={data.spacing_scale} / "
                          f"data.substeps={data.substeps} do not give a valid {task.name.lower()} scene: {e} "
                          "(a shorter trajectory means a faster gripper: raise data.max_frames)")
    return errors


#: Raster window of the full-size cloths [px]: a stretched full-size gown triangle near the camera
#: spans more than the camera's default 16 px at 320 x 240 (seen in a dressing trajectory).
PAPER_RASTER_WINDOW_PX = 24
#: (triangle, pixel) pairs the full-size cloth render tests per frame (``camera.raster_pair_capacity``)
#: instead of every triangle's whole 24 x 24 window (the gown's 5 million): the paper's dressing
#: frames needed at most 38,802 (16 trajectories, every 20th frame, on a GPU; mean 26,128), primitive
#: shapes 15,835, bathing 3,544, dish washing 6,239 (2 trajectories each, every 8th frame;
#: ``experiments/task_stats.py`` prints ``max_raster_pairs``). A frame past it is flagged as
#: overflowing, never silently cut.
PAPER_RASTER_PAIR_CAPACITY = 65536
#: Cloth pixels packed before the voxel filter (``SenseConfig.cloth_pixel_capacity``) instead of all
#: 76,800 of the 320 x 240 image: the same frames held at most 11,625 (dressing; mean 5,310).
PAPER_CLOTH_PIXEL_CAPACITY = 20000


def sense_config(data: DataConfig) -> observe_lib.SenseConfig:
    """The observation settings of a run (one capacity N for every task of the run)."""
    if data.preset is Preset.SMOKE:
        base = scene_view.smoke_config()
    else:
        base = observe_lib.SenseConfig()
        camera = dataclasses.replace(base.camera, raster_window_px=PAPER_RASTER_WINDOW_PX,
                                     raster_pair_capacity=PAPER_RASTER_PAIR_CAPACITY)
        base = dataclasses.replace(base, camera=camera, cloth_pixel_capacity=PAPER_CLOTH_PIXEL_CAPACITY)
    capacity = data.capacity
    if capacity == 0:
        capacity = (max(SMOKE_CAPACITY[t] for t in data.task.tasks) if data.preset is Preset.SMOKE
                    else paper_capacity(data.task))
    camera = base.camera
    if data.raster_pair_capacity != 0:
        camera = dataclasses.replace(camera, raster_pair_capacity=data.raster_pair_capacity)
    pixels = base.cloth_pixel_capacity if data.cloth_pixel_capacity == 0 else data.cloth_pixel_capacity
    return dataclasses.replace(base, camera=camera, capacity=capacity, cloth_pixel_capacity=pixels,
                               cloth_source="particles" if data.particles else "depth")


#: Contacts the full-size labels pack per frame (``LabelConfig.contact_capacity``) instead of
#: testing all of a gown's 4,638 particles against the object points.
PAPER_LABEL_CONTACT_CAPACITY = 1536


def label_config(data: DataConfig) -> labels_lib.LabelConfig:
    """The paper's labels (eps = 3.12 cm, xi = 0.5); the paper preset packs its contacts
    (``PAPER_LABEL_CONTACT_CAPACITY``, overridden by ``data.label_contact_capacity``)."""
    capacity = None if data.preset is Preset.SMOKE else PAPER_LABEL_CONTACT_CAPACITY
    if data.label_contact_capacity != 0:
        capacity = data.label_contact_capacity
    return labels_lib.LabelConfig(contact_capacity=capacity, kernel=resolve_label_kernel(data.label_kernel))


def resolve_label_kernel(choice: str | None, backend: str | None = None, cuda_available=None) -> str:
    """The labels kernel ``data.label_kernel`` stands for: ``auto`` (or None) is ``cuda`` on a GPU where
    ``cuda_sweep.available()`` (nvcc builds the kernels), else ``xla``; on an H100 the CUDA labels took
    0.6 ms of a 1,024-frame dressing chunk where XLA's took 14 (``experiments/RESULTS.md``). `backend`
    (default ``jax.default_backend()``) and `cuda_available` (default ``cuda_sweep.available``) are for tests."""
    if choice not in (None, "auto"):
        return choice
    if (backend or jax.default_backend()) == "gpu" and (cuda_available or cuda_sweep.available)():
        return "cuda"
    return "xla"


def eval_trajectories(data: DataConfig, task: tasks.Task, split: tasks.Split) -> int:
    """Evaluation trajectories of a task and split: the config's, or the paper's."""
    count = data.val_trajectories if split == tasks.Split.VALIDATION else data.test_trajectories
    if count:
        return count
    from vhr_jax.tasks import splits
    table = splits.PAPER_PRIMITIVE_TRAJECTORIES if task == tasks.Task.PRIMITIVE_SHAPES else splits.PAPER_TRAJECTORIES
    return table[split]
