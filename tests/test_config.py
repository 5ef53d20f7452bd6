"""The run config's presets: what they and the data overrides give the camera, the labels and the GNS's edge slots."""

import dataclasses

import jax
import pytest

from vhr_jax import cli, tasks
from vhr_jax import config as config_lib
from vhr_jax.tasks import Task


def _sense(preset, *overrides):
    return config_lib.sense_config(cli.apply_overrides(config_lib.preset(preset, "dressing"), list(overrides)).data)


def test_paper_preset_packs_the_render_and_the_cloth_pixels():
    sense = _sense("paper")
    assert sense.camera.raster_window_px == config_lib.PAPER_RASTER_WINDOW_PX
    assert sense.camera.raster_pair_capacity == config_lib.PAPER_RASTER_PAIR_CAPACITY
    assert sense.cloth_pixel_capacity == config_lib.PAPER_CLOTH_PIXEL_CAPACITY
    # Packing is worth it only below the full windows and the full image.
    intr = sense.camera.intrinsics
    assert config_lib.PAPER_CLOTH_PIXEL_CAPACITY < intr.width * intr.height


@pytest.mark.parametrize("preset", ["smoke", "paper"])
def test_data_overrides_set_or_clear_the_capacities(preset):
    base = _sense(preset)
    assert _sense(preset, "data.raster_pair_capacity=0", "data.cloth_pixel_capacity=0") == base
    off = _sense(preset, "data.raster_pair_capacity=none", "data.cloth_pixel_capacity=none")
    assert off.camera.raster_pair_capacity is None and off.cloth_pixel_capacity is None
    set_ = _sense(preset, "data.raster_pair_capacity=1234", "data.cloth_pixel_capacity=567")
    assert set_.camera.raster_pair_capacity == 1234 and set_.cloth_pixel_capacity == 567
    assert set_.camera.raster_window_px == base.camera.raster_window_px


@pytest.mark.parametrize("field", ["raster_pair_capacity", "cloth_pixel_capacity"])
def test_negative_capacity_is_refused_naming_the_field(field):
    with pytest.raises(cli.ConfigError, match=f"data.{field}"):
        cli.apply_overrides(config_lib.preset("paper", "dressing"), [f"data.{field}=-1"])


def _labels(preset, *overrides):
    return config_lib.label_config(cli.apply_overrides(config_lib.preset(preset, "dressing"), list(overrides)).data)


def test_label_contact_capacity_of_the_presets_and_its_override():
    assert _labels("paper").contact_capacity == config_lib.PAPER_LABEL_CONTACT_CAPACITY
    assert _labels("smoke").contact_capacity is None
    for preset in ("smoke", "paper"):
        assert _labels(preset, "data.label_contact_capacity=none").contact_capacity is None
        assert _labels(preset, "data.label_contact_capacity=77").contact_capacity == 77
    with pytest.raises(cli.ConfigError, match="data.label_contact_capacity"):
        cli.apply_overrides(config_lib.preset("paper", "dressing"), ["data.label_contact_capacity=-1"])


def test_paper_capacity_follows_the_task_and_the_architectures_do_not():
    pn2 = config_lib.preset("paper", "dressing").model.pointnet2
    for task, capacity in config_lib.PAPER_CAPACITY.items():
        config = config_lib.preset("paper", task.name.lower())
        assert config.data.capacity == capacity == config_lib.sense_config(config.data).capacity
        # PointNet++ samples the same centroids at every level whatever the task's capacity.
        assert pn2.level_sizes(capacity) == pn2.level_sizes(config_lib.PAPER_CAPACITY[Task.DRESSING])
    # A mix takes its largest task's capacity; dressing's 4,096 is the observation default.
    assert config_lib.sense_config(config_lib.preset("paper", "agnostic").data).capacity == 4096
    assert config_lib.PAPER_CAPACITY[Task.DRESSING] == config_lib.observe_lib.SenseConfig().capacity
    assert config_lib.PAPER_CAPACITY[Task.BATHING] < config_lib.PAPER_CAPACITY[Task.PRIMITIVE_SHAPES] < 4096
    # 0 means the preset's; an override restores any other.
    zero = cli.apply_overrides(config_lib.preset("paper", "bathing"), ["data.capacity=0"]).data
    assert config_lib.sense_config(zero).capacity == config_lib.PAPER_CAPACITY[Task.BATHING]
    wide = cli.apply_overrides(config_lib.preset("paper", "bathing"), ["data.capacity=4096"]).data
    assert config_lib.sense_config(wide).capacity == 4096
    # The smoke preset keeps its own capacities.
    smoke = config_lib.sense_config(config_lib.preset("smoke", "bathing").data)
    assert smoke.capacity == config_lib.SMOKE_CAPACITY[Task.BATHING]


def test_paper_gns_edge_slots_follow_the_task_and_the_architecture_does_not():
    dressing = config_lib.preset("paper", "dressing").model.gns
    n = config_lib.sense_config(config_lib.preset("paper", "dressing").data).capacity
    assert dressing.edge_capacity_for(n) == 24 * n and dressing.batch_edges_per_frame == 16 * n
    # The mix holds dressing frames: dressing's slots.
    assert config_lib.preset("paper", "agnostic").model.gns == dressing
    for task, (capacity, budget) in config_lib.PAPER_GNS_EDGES.items():
        g = config_lib.preset("paper", task.name.lower()).model.gns
        assert (g.edge_capacity_for(n), g.batch_edges_per_frame) == (capacity, budget)
        assert budget <= capacity < dressing.edge_capacity_for(n)
        # Only the edge slots and the graph's candidates differ: the same network, so a checkpoint of one task
        # loads in another.
        assert g.cell_candidates == config_lib.PAPER_CELL_CANDIDATES[task]
        assert dataclasses.replace(g, edge_capacity=None, batch_edges_per_frame=dressing.batch_edges_per_frame,
                                   cell_candidates=dressing.cell_candidates) == dressing
    assert dressing.cell_candidates == config_lib.PAPER_CELL_CANDIDATES[Task.DRESSING] < 27 * dressing.cell_capacity
    bathing = cli.apply_overrides(config_lib.preset("paper", "bathing"),
                                  ["model.gns.edge_capacity=none", "model.gns.batch_edges_per_frame=none"])
    restored, n_bathing = bathing.model.gns, config_lib.sense_config(bathing.data).capacity
    assert restored.edge_capacity_for(n_bathing) == 24 * n_bathing and restored.batch_edges_per_frame is None


def test_auto_colour_update_is_the_fastest_sweep_on_a_gpu_and_the_tasks_elsewhere(monkeypatch):
    """``data.color_update=auto`` (the default): ``cuda`` on a GPU where its kernel builds, ``kernel`` where
    it does not or the solver needs more than one iteration, the task's own (None) on a CPU; an
    explicit choice is kept everywhere."""
    solver = tasks.default_config(tasks.Task.DRESSING).solver_config
    assert config_lib.DataConfig().color_update == "auto"
    assert config_lib.resolve_color_update("auto", solver, "gpu", lambda: True) == "cuda"
    assert config_lib.resolve_color_update("auto", solver, "gpu", lambda: False) == "kernel"
    two = dataclasses.replace(solver, iterations=2)
    assert config_lib.resolve_color_update("auto", two, "gpu", lambda: True) == "kernel"
    assert config_lib.resolve_color_update("auto", solver, "cpu", lambda: True) is None
    for choice in ("scatter", "kernel", "cuda", None):
        assert config_lib.resolve_color_update(choice, solver, "gpu", lambda: True) == choice
    # On this machine's backend the task config follows: on a CPU the preset's own solver, untouched.
    data = config_lib.DataConfig(task=config_lib.TaskChoice.BATHING)
    if jax.default_backend() == "cpu":
        own = config_lib.task_config(dataclasses.replace(data, color_update=None), tasks.Task.BATHING)
        assert config_lib.task_config(data, tasks.Task.BATHING) == own
        assert own.solver_config.color_update == "scatter"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    from vhr_jax.sim import cuda_sweep

    monkeypatch.setattr(cuda_sweep, "available", lambda: False)
    assert config_lib.task_config(data, tasks.Task.BATHING).solver_config.color_update == "kernel"
    with pytest.raises(ValueError, match="data.color_update must be auto, scatter"):
        config_lib.DataConfig(color_update="fast")
    # The cuda path's options reach the solver (the contacts kernel is on unless turned off).
    data = config_lib.DataConfig(task=config_lib.TaskChoice.DRESSING, color_update="cuda")
    assert config_lib.task_config(data, tasks.Task.DRESSING).solver_config.cuda_contacts
    off = config_lib.task_config(dataclasses.replace(data, cuda_contacts=False, cuda_x0="global"), tasks.Task.DRESSING)
    assert not off.solver_config.cuda_contacts and off.solver_config.cuda_x0 == "global"
    assert not cli.apply_overrides(config_lib.preset("paper", "dressing"),
                                   ["data.cuda_contacts=false"]).data.cuda_contacts
    # The labels kernel: auto (the default) is the CUDA one on a GPU where its kernels build, XLA's elsewhere.
    assert config_lib.DataConfig().label_kernel == "auto"
    assert config_lib.resolve_label_kernel("auto", "gpu", lambda: True) == "cuda"
    assert config_lib.resolve_label_kernel(None, "gpu", lambda: True) == "cuda"
    assert config_lib.resolve_label_kernel("auto", "gpu", lambda: False) == "xla"
    assert config_lib.resolve_label_kernel("auto", "cpu", lambda: True) == "xla"
    for choice in ("xla", "cuda"):
        assert config_lib.resolve_label_kernel(choice, "cpu", lambda: False) == choice
    monkeypatch.setattr(cuda_sweep, "available", lambda: True)  # on the "gpu" backend above
    assert config_lib.label_config(config_lib.DataConfig()).kernel == "cuda"
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert config_lib.label_config(config_lib.DataConfig()).kernel == "xla"
    assert config_lib.label_config(config_lib.DataConfig(label_kernel="cuda")).kernel == "cuda"
    with pytest.raises(ValueError, match="data.label_kernel must be auto, xla, cuda or none"):
        config_lib.DataConfig(label_kernel="triton")
