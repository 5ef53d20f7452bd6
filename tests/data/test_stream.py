"""Tests of the streaming generator and the replay buffer: the buffer against a plain-Python ring;
the stream's frames against scenes rebuilt, simulated and observed one by one; its reset
bookkeeping against a host schedule; one compilation; seeds; several sources; validation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import tasks
from vhr_jax.data import frames as frames_lib
from vhr_jax.data import stream as stream_lib
from vhr_jax.labels import LabelConfig
from vhr_jax.sense import scene_view
from vhr_jax.sense.observation import Observation
from vhr_jax.tasks import Split, Task
from vhr_jax.tasks import scene as scene_lib

# --- the replay buffer ------------------------------------------------------------------------------

#: C, slots of the test buffers, and N, points per frame.
SLOTS = 5
POINTS = 4
#: Draws of the sampling tests: every held slot is expected about DRAWS / C >= 400 times.
DRAWS = 2000


#: Jitted once for all buffer tests (one program per batch size F).
_add = jax.jit(stream_lib.add)
_sample = jax.jit(stream_lib.sample, static_argnums=2)


def _random_frames(rng, valid, first_id):
    """F = len(valid) frames of N = POINTS points with random fields; ``trajectory`` numbers them."""
    valid = np.asarray(valid, bool)
    count = len(valid)
    obs = Observation(points=rng.normal(size=(count, POINTS, 3)).astype(np.float32),
                      kind=rng.integers(0, 3, (count, POINTS)).astype(np.int32),
                      mask=rng.random((count, POINTS)) < 0.5,
                      gripper_velocity=rng.normal(size=(count, 3)).astype(np.float32),
                      overflow=rng.random(count) < 0.5)
    return frames_lib.Frames(obs=obs, force=rng.random((count, POINTS)).astype(np.float32), valid=valid,
                             trajectory=np.arange(first_id, first_id + count, dtype=np.int32),
                             frame=rng.integers(0, 100, count).astype(np.int32),
                             task=rng.integers(0, 4, count).astype(np.int32))


def _rows(frames):
    """Host frames as a list of flat dicts, one per frame."""
    flat = frames_lib.to_numpy(frames)
    return [{name: leaf[i] for name, leaf in flat.items()} for i in range(frames.count)]


def _assert_rows_equal(got, expect, what):
    assert got.keys() == expect.keys()
    for name in got:
        assert got[name].dtype == expect[name].dtype, (what, name)
        np.testing.assert_array_equal(got[name], expect[name], err_msg=f"{what}: {name}")


class RingReference:
    """A ring buffer of C frames in plain Python: the valid frames, in order, overwrite the oldest."""

    def __init__(self, slots):
        self.slots = [None] * slots
        self.written = 0

    def add(self, rows):
        for row in rows:
            if row["valid"]:
                self.slots[self.written % len(self.slots)] = row
                self.written += 1


def test_buffer_matches_a_python_ring_through_wrap_around():
    rng = np.random.default_rng(0)
    buffer = stream_lib.empty_buffer(SLOTS, POINTS)
    reference = RingReference(SLOTS)
    empty_row = _rows(frames_lib.empty(1, POINTS))[0]
    # A random batch, an all-invalid one, a full all-valid one, then random ones of every kind.
    masks = [rng.random(3) < 0.5, np.zeros(2, bool), np.ones(SLOTS, bool)]
    for _ in range(15):
        count = int(rng.integers(1, SLOTS + 1))
        kind = rng.integers(0, 4)
        masks.append(np.zeros(count, bool) if kind == 0 else np.ones(count, bool) if kind == 1
                     else rng.random(count) < 0.5)
    next_id = 0
    for step, valid in enumerate(masks):
        frames = _random_frames(rng, valid, next_id)
        next_id += len(valid)
        buffer = _add(buffer, frames)
        reference.add(_rows(frames))
        assert int(buffer.written) == reference.written, step
        assert int(buffer.size) == min(reference.written, SLOTS), step
        for slot, (got, expect) in enumerate(zip(_rows(buffer.frames), reference.slots)):
            _assert_rows_equal(got, empty_row if expect is None else expect, f"add {step}, slot {slot}")
    assert reference.written > 2 * SLOTS  # wrapped around more than once


def test_add_rejects_more_frames_than_slots_and_another_point_count():
    buffer = stream_lib.empty_buffer(SLOTS, POINTS)
    jax.eval_shape(stream_lib.add, buffer, frames_lib.empty(SLOTS, POINTS))  # exactly full: fine
    with pytest.raises(ValueError, match=f"{SLOTS + 1} frames per write exceed the buffer's {SLOTS} slots"):
        jax.eval_shape(stream_lib.add, buffer, frames_lib.empty(SLOTS + 1, POINTS))
    with pytest.raises(ValueError, match=f"frames of {POINTS + 1} points cannot go into a buffer of {POINTS}"):
        jax.eval_shape(stream_lib.add, buffer, frames_lib.empty(1, POINTS + 1))
    with pytest.raises(ValueError, match="buffer slots must be >= 1, got 0"):
        stream_lib.empty_buffer(0, POINTS)


def _filled(valid_count):
    """A buffer after `valid_count` valid frames numbered 0.. went in, an invalid one after each."""
    rng = np.random.default_rng(1)
    buffer = stream_lib.empty_buffer(SLOTS, POINTS)
    for first in range(valid_count):
        buffer = _add(buffer, _random_frames(rng, [True, False], first))
    return buffer


def test_sample_of_an_empty_buffer_is_flagged_and_not_valid():
    frames, ok = _sample(stream_lib.empty_buffer(SLOTS, POINTS), jax.random.PRNGKey(0), 8)
    assert not bool(ok)
    assert frames.count == 8 and not np.asarray(frames.valid).any()


@pytest.mark.parametrize("valid_count", [3, SLOTS + 2])
def test_sample_draws_every_held_frame_and_nothing_else(valid_count):
    buffer = _filled(valid_count)
    held = np.arange(max(0, valid_count - SLOTS), valid_count)  # the newest C frames
    stored = frames_lib.to_numpy(buffer.frames)
    slot_of = {int(t): slot for slot, (t, v) in enumerate(zip(stored["trajectory"], stored["valid"])) if v}
    assert sorted(slot_of) == held.tolist()
    frames, ok = _sample(buffer, jax.random.PRNGKey(3), DRAWS)
    assert bool(ok)
    drawn = frames_lib.to_numpy(frames)
    ids = drawn["trajectory"]
    assert set(ids.tolist()) == set(held.tolist())  # never an empty slot or an overwritten frame; all held
    slots = np.array([slot_of[int(t)] for t in ids])
    for name in drawn:  # each drawn frame is its slot, whole
        np.testing.assert_array_equal(drawn[name], stored[name][slots], err_msg=name)
    counts = np.bincount(ids, minlength=valid_count)[held]
    expect = DRAWS / len(held)
    assert np.all(np.abs(counts - expect) < 0.25 * expect), counts  # > 5 standard deviations
    again, _ = _sample(buffer, jax.random.PRNGKey(3), DRAWS)
    np.testing.assert_array_equal(np.asarray(again.trajectory), ids)
    other, _ = _sample(buffer, jax.random.PRNGKey(4), DRAWS)
    assert not np.array_equal(np.asarray(other.trajectory), ids)


# --- the stream -------------------------------------------------------------------------------------

TASK = Task.BATHING
#: The shortest trajectories the bathing smoke config allows (its gripper speed limit): scenes
#: of 8 to 40 frames.
MAX_FRAMES = 40
ENVS = 2
FRAME_STRIDE = 2
RESETS_PER_STEP = 1
SEED = 0
#: Generation steps run: with seed 0 scenes 0 and 1 have 21 and 14 frames, so both end and are
#: replaced (by scenes 2 and 3, observed twice each), and scene 0 is observed once past its end.
STEPS = 13
#: The uninterrupted run is compared with one resumed from a host copy of the state after this step.
RESUME_AT = 5
#: Frames of the unbatched reference rollouts, and the frames observed from them: the first two
#: a stream observes of each scene (frame_stride - 1, 2 * frame_stride - 1).
REFERENCE_FRAMES = 2 * FRAME_STRIDE
OBSERVED = np.arange(FRAME_STRIDE - 1, REFERENCE_FRAMES, FRAME_STRIDE)
#: Batched and unbatched simulation round differently in float32: over the first frames points
#: differ by up to 3e-6 m (one point of a fresh scene by 2.2e-5 m at frame 3) and forces by up
#: to 4e-6 N. Contacts amplify this until a point crosses a voxel boundary (after about 12
#: frames here; see tests/data/test_splits.py), so only the first two observations of each
#: scene are compared, and discrete fields (kinds, masks, indices, valid) must agree exactly.
FLOAT_FIELDS = ("obs.points", "obs.gripper_velocity", "force")
FLOAT_TOLERANCE = dict(rtol=0, atol=5e-5)
#: The robot's force limit of the test source [N] (``SolverConfig.grasp_force_limit``): the smoke
#: washcloth's grasp force is 0.2-2.8 N, so with seed 0 scene 0 never passes it (at most 2.39 N
#: in its 22 frames), nor scene 1 (2.41 N), scenes 2 and 3 do at frame 4 (2.53 N, 2.46 N).
FORCE_LIMIT_N = 2.45


@pytest.fixture(scope="module")
def source():
    config = tasks.scaled_config(tasks.smoke_config(TASK), max_frames=MAX_FRAMES)
    config = dataclasses.replace(config, solver=dataclasses.replace(config.solver, grasp_force_limit=FORCE_LIMIT_N))
    return stream_lib.Source(TASK, config, scene_view.smoke_config())


def _stream_config(**changes):
    # fresh_batch 1: the first scenes are made one per pass (lax.map), so the comparisons with the
    # unbatched reference below also check that making scenes in passes changes no scene.
    fields = dict(envs=ENVS, frame_stride=FRAME_STRIDE, resets_per_step=RESETS_PER_STEP, seed=SEED, fresh_batch=1)
    return stream_lib.StreamConfig(**(fields | changes))


@dataclasses.dataclass
class Run:
    init: object  # the jitted Stream.init
    step: object  # the jitted Stream.step
    first: object  # host copy of the initial envs
    snapshot: object  # host copy of the envs after RESUME_AT steps
    envs: list  # host copies of the envs after each step
    frames: list  # host Frames of each step
    infos: list  # host StepInfo of each step


@pytest.fixture(scope="module")
def run(source):
    stream = stream_lib.Stream([source], _stream_config())
    init, step = jax.jit(stream.init), jax.jit(stream.step)
    envs = init()
    first, snapshot, history = jax.device_get(envs), None, []
    for i in range(STEPS):
        if i == RESUME_AT:
            snapshot = jax.device_get(envs)
        envs, frames, info = step(envs)
        history.append(jax.device_get((envs, frames, info)))
    got_envs, got_frames, got_infos = (list(h) for h in zip(*history))
    return Run(init, step, first, snapshot, got_envs, got_frames, got_infos)


@pytest.fixture(scope="module")
def reference(source):
    """Scene index -> (frame count, Frames of the OBSERVED frames, the frame the force limit
    stopped it at or -1), made, simulated and observed one scene at a time: ``make_scene`` of the
    split's key, the scene's own cloth, a rollout of every frame."""
    config = source.task_config

    @jax.jit
    def one(key):
        scene = tasks.make_scene(key, TASK, Split.TRAIN, config)
        final, rollout = scene_lib.simulate(scene, config=config.solver_config)
        view = scene_view.view_scene(source.sense, scene, scene_view.task_meshes(TASK, scene))

        def observe(frame):
            contacts = jax.tree.map(lambda leaf: leaf[frame], rollout.contacts)
            obs, _, labels = scene_view.observe_frame(source.sense, scene, view, rollout.x[frame], contacts,
                                                      frame, source.labels)
            return obs, labels

        obs, labels = jax.lax.map(observe, jnp.asarray(OBSERVED, jnp.int32))
        return scene.frame_count, obs, labels, final.stop_frame

    cache = {}

    def get(index, seed=SEED):
        if (index, seed) not in cache:
            key = tasks.scene_keys(TASK, Split.TRAIN, index + 1, seed)[index]
            frame_count, obs, labels, stop = jax.device_get(one(key))
            cache[index, seed] = (int(frame_count), frames_lib.from_labels(obs, labels, index, OBSERVED, int(TASK)),
                                  int(stop))
        return cache[index, seed]

    return get


def _stream_rows(run):
    """(step, env, row) of every frame the run observed."""
    return [(s, e, row) for s, frames in enumerate(run.frames) for e, row in enumerate(_rows(frames))]


def test_first_frames_of_every_scene_match_an_unbatched_rollout(run, reference):
    compared = {}
    for step, env, row in _stream_rows(run):
        index, frame = int(row["trajectory"]), int(row["frame"])
        if frame not in OBSERVED:
            continue
        expect = _rows(reference(index)[1])[list(OBSERVED).index(frame)]
        assert row.keys() == expect.keys()
        for name in row:
            what = f"scene {index}, frame {frame} (step {step}, env {env}): {name}"
            if name in FLOAT_FIELDS:
                np.testing.assert_allclose(row[name], expect[name], err_msg=what, **FLOAT_TOLERANCE)
            else:
                np.testing.assert_array_equal(row[name], expect[name], err_msg=what)
        compared.setdefault(index, []).append(frame)
    # Both initial scenes, and the fresh scenes that replaced them inside the jitted step (a
    # scene started near the end of the run may have been observed once only).
    assert set(range(ENVS + 2)) <= compared.keys()
    for i, f in compared.items():
        assert sorted(f) == list(OBSERVED[: len(f)]) and (len(f) == len(OBSERVED) or i >= ENVS + 2), (i, f)
    assert any(np.asarray(reference(i)[1].force).max() > 0 for i in compared)  # contact forces compared too


def _host_schedule(frame_count, stop_frame, steps):
    """What the stream's docstring promises, played out in plain Python for B envs.

    Each step: scenes at or past their frame count, or stopped by the force limit in an earlier
    frame, are replaced, R at most and in env order, by the next fresh scene indices (starting at
    B); then every scene advances `frame_stride` frames and its last frame is observed (valid
    while inside the trajectory and not after the stop).
    """
    index, frame, next_index, completed = list(range(ENVS)), [0] * ENVS, ENVS, 0
    stopped = lambda e, f: 0 <= stop_frame(index[e]) < f  # noqa: E731 (stopped within frames 0..f-1)
    schedule = []
    for _ in range(steps):
        ended = [e for e in range(ENVS) if frame[e] >= frame_count(index[e]) or stopped(e, frame[e])]
        for e in ended[:RESETS_PER_STEP]:
            index[e], frame[e], next_index = next_index, 0, next_index + 1
        resets = min(len(ended), RESETS_PER_STEP)
        completed += resets
        stops = sum(stopped(e, f + FRAME_STRIDE) and not stopped(e, f) for e, f in enumerate(frame))
        frame = [f + FRAME_STRIDE for f in frame]
        schedule.append(dict(
            trajectory=list(index), frame=[min(f - 1, MAX_FRAMES - 1) for f in frame],
            valid=[f <= frame_count(index[e]) and not stopped(e, f - 1) for e, f in enumerate(frame)],
            resets=resets, next_index=next_index, completed=completed, force_stops=stops))
    return schedule


def test_resets_and_counters_follow_the_host_schedule(run, reference):
    schedule = _host_schedule(lambda index: reference(index)[0], lambda index: reference(index)[2], STEPS)
    for step, (expect, envs, frames, info) in enumerate(zip(schedule, run.envs, run.frames, run.infos)):
        (envs,) = envs
        np.testing.assert_array_equal(frames.trajectory, expect["trajectory"], err_msg=f"step {step}")
        np.testing.assert_array_equal(envs.scene_index, expect["trajectory"], err_msg=f"step {step}")
        np.testing.assert_array_equal(frames.frame, expect["frame"], err_msg=f"step {step}")
        np.testing.assert_array_equal(frames.valid, expect["valid"], err_msg=f"step {step}")
        np.testing.assert_array_equal(frames.task, [int(TASK)] * ENVS)
        assert int(envs.next_index) == expect["next_index"], step
        assert int(envs.completed) == expect["completed"], step
        np.testing.assert_array_equal(info.frames, [ENVS])
        np.testing.assert_array_equal(info.valid_frames, [sum(expect["valid"])])
        np.testing.assert_array_equal(info.resets, [expect["resets"]])
        np.testing.assert_array_equal(info.blown_up, [0])
        np.testing.assert_array_equal(info.force_stops, [expect["force_stops"]], err_msg=f"step {step}")
    # The run covers what it is meant to: both first scenes ended, the first replacement is scene
    # B (the next fresh index), a frame past a trajectory's end was observed and not valid, and
    # the force limit stopped some scenes mid-trajectory (their frames after it not valid) but
    # not all.
    assert schedule[-1]["completed"] >= ENVS
    first_new = next(t for s in schedule for t in s["trajectory"] if t >= ENVS)
    assert first_new == ENVS
    assert not all(v for s in schedule for v in s["valid"])
    seen = {t for s in schedule for t in s["trajectory"]}
    stops = [reference(i)[2] for i in sorted(seen)]
    assert sum(s["force_stops"] for s in schedule) >= 2
    assert any(0 < f < reference(i)[0] - FRAME_STRIDE for i, f in zip(sorted(seen), stops))
    assert any(f == -1 for f in stops)


def test_step_compiles_once_and_a_resumed_stream_continues_bit_for_bit(run):
    envs = jax.device_put(run.snapshot)
    for step in range(RESUME_AT, STEPS):
        envs, frames, info = run.step(envs)
        got, expect = jax.device_get((envs, frames, info)), (run.envs[step], run.frames[step], run.infos[step])
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expect), strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"step {step}")
    for a, b in zip(jax.tree.leaves(jax.device_get(run.init())), jax.tree.leaves(run.first), strict=True):
        np.testing.assert_array_equal(a, b)
    assert run.init._cache_size() == 1
    assert run.step._cache_size() == 1


def test_the_seed_alone_picks_the_scenes(source, run, reference):
    for seed in (0, 1, 7):
        for split in Split:
            keys = np.asarray(tasks.scene_keys(TASK, split, 4, seed))
            split_source = dataclasses.replace(source, split=split)
            for i in range(4):
                np.testing.assert_array_equal(stream_lib._scene_key(split_source, seed, i), keys[i])
    # Another stream with the same seed is the same program, so it gives the same bits (running
    # a program again does, above); compiling it again would cost a minute on CPU.
    same = stream_lib.Stream([source], _stream_config())
    assert jax.jit(same.init).lower().as_text() == run.init.lower().as_text()
    # Scene 0 of another seed is another scene: its first frame differs from the stream's.
    other = _rows(reference(0, seed=SEED + 1)[1])[0]
    ours = _rows(run.frames[0])[0]
    assert not np.array_equal(other["obs.gripper_velocity"], ours["obs.gripper_velocity"])
    assert not np.array_equal(other["obs.points"], ours["obs.points"])


def test_sources_must_share_a_capacity_and_are_concatenated_in_order(source):
    dish_config = tasks.scaled_config(tasks.smoke_config(Task.DISH_WASHING), max_frames=MAX_FRAMES)
    dish = stream_lib.Source(Task.DISH_WASHING, dish_config, source.sense)
    capacity = source.sense.capacity
    wide = dataclasses.replace(dish, sense=dataclasses.replace(source.sense, capacity=2 * capacity))
    with pytest.raises(ValueError, match=rf"capacities differ \(\[{capacity}, {2 * capacity}\]\)"):
        stream_lib.Stream([source, wide], _stream_config())
    with pytest.raises(ValueError, match="at least one source"):
        stream_lib.Stream([], _stream_config())

    mixed = stream_lib.Stream([source, dish], _stream_config())
    assert mixed.frames_per_step == 2 * ENVS and mixed.capacity == capacity
    # Only the layout is asked for, so XLA prunes the simulation and the render from this program
    # (the full two-task step compiles for minutes on CPU; each source's frames are checked above).
    envs = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(mixed.init))

    def layout(envs):
        _, frames, info = mixed.step(envs)
        return frames.task, info.frames

    task, frame_counts = jax.jit(layout)(envs)
    np.testing.assert_array_equal(task, [int(Task.BATHING)] * ENVS + [int(Task.DISH_WASHING)] * ENVS)
    np.testing.assert_array_equal(frame_counts, [ENVS, ENVS])


# --- validation -------------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("envs", 0), ("envs", 2.5), ("envs", True), ("frame_stride", 0),
                                          ("frame_stride", -1), ("resets_per_step", 0), ("fresh_batch", 0),
                                          ("seed", 0.5)])
def test_stream_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"invalid StreamConfig: {field} must be an int"):
        _stream_config(**{field: value})


def test_stream_config_reports_every_error_and_resets_beyond_envs():
    with pytest.raises(ValueError, match=rf"resets_per_step \({ENVS + 1}\) cannot exceed envs \({ENVS}\)"):
        _stream_config(resets_per_step=ENVS + 1)
    with pytest.raises(ValueError, match="envs must be an int >= 1, got 0; frame_stride must be an int >= 1"):
        stream_lib.StreamConfig(envs=0, frame_stride=0)


@pytest.mark.parametrize("field", ["task", "split", "task_config", "sense", "labels"])
def test_source_errors_name_the_field(source, field):
    bad = {"task": 99, "split": 7, "task_config": tasks.smoke_config(Task.DRESSING), "sense": LabelConfig(),
           "labels": source.sense}
    fields = {f.name: getattr(source, f.name) for f in dataclasses.fields(source)}
    fields[field] = bad[field]
    with pytest.raises(ValueError, match=rf"invalid Source: {field}\b"):
        stream_lib.Source(**fields)
