"""The shared-memory CUDA sweep (SolverConfig.color_update="cuda", ``cuda_sweep``) against the XLA sweep.

On a GPU the kernel itself runs (``jax.ffi``, scenes under ``vmap``, shared constraint rows); on a
machine without one, the same source compiled as plain C++ (``cuda_sweep.build_host``: the
projection's arithmetic, rows one after another, which within a colour is the kernel's result).
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import cuda_sweep, gs_kernel, xpbd

from test_gs_kernel import ONE_FRAME_ATOL_M, H, _grasped_drape, _grid_sheet, _irregular_sheet, _larger_grid_sheet

ON_GPU = jax.default_backend() == "gpu"


def _gown():
    from vhr_jax.tasks import dressing

    c = dressing.default()
    return dressing.gown_cloth(c.gown, c.material, c.pose, c.tether_slack)[0]


@pytest.fixture(scope="module")
def host_lib(tmp_path_factory):
    return cuda_sweep.build_host(tmp_path_factory.mktemp("cuda_sweep"))


@pytest.mark.parametrize("make", [_grid_sheet, _irregular_sheet, _larger_grid_sheet, _gown])
def test_cuda_sweep_equals_the_xla_sweep(make, host_lib):
    """Three scenes displaced at random from the rest shape: dx after one sweep from zero multipliers
    equals the XLA scatter sweep on the kernel's packed rows, scene by scene, in each layout (on a GPU
    with its quick divisions and roots, ``VHR_SWEEP_FAST_MATH``, within the same tolerance)."""
    model = make()
    blocks = {name: xpbd._color_blocks(cs, model.inv_mass) for name, cs, _, _ in xpbd._sets(model)}
    packed, colors = xpbd._kernel_blocks(blocks, 1024, 4)
    zero = {k: jnp.zeros((n, packed[k].rest.shape[0]), jnp.float32) for k, _, n in gs_kernel.KINDS}
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(np.asarray(model.rest_positions)[None] + rng.normal(size=(3, 1, 3)) * 0.1, jnp.float32)
    dx = jnp.asarray(rng.normal(size=x0.shape) * 5e-3, jnp.float32)
    alpha = 1.0 / H**2
    want = np.asarray(jax.jit(jax.vmap(
        lambda x, d: xpbd._kernel_sweep_reference(model, colors, alpha, packed, x, d, zero)[0]))(x0, dx))
    moved = float(np.abs(want - np.asarray(dx)).max())
    assert moved > 1e-3  # the sweep does real work on these states
    # x0 held in shared memory beside dx, read where it lies, or the positions x0 + dx held instead of dx.
    for layout in cuda_sweep.LAYOUTS:
        if ON_GPU:
            one = lambda x, d, layout=layout: cuda_sweep.sweep(packed, colors, x, d, alpha, layout=layout)  # noqa: E731
            got = np.asarray(jax.jit(jax.vmap(one))(x0, dx))
            # Scenes side by side in a block (two: the second block half empty; four: more than the
            # batch) project the same rows in the same colours: the same bits.
            held = cuda_sweep.scene_bytes(model.particle_count, layout)
            for group in (g for g in (2, 4) if g * held <= cuda_sweep.SHARED_MEMORY_BYTES):
                grouped = lambda x, d, layout=layout, g=group: cuda_sweep.sweep(  # noqa: E731
                    packed, colors, x, d, alpha, layout=layout, scenes_per_block=g)
                np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(grouped))(x0, dx)), got,
                                              err_msg=f"{layout}, {group} scenes a block")
        else:
            got = np.stack([cuda_sweep.host_sweep(host_lib, packed, colors, x0[b], dx[b], alpha, layout)
                            for b in range(3)])
        atol = 2e-5 * moved  # float32 rounding of dx through ~40 colours
        if layout == "positions":
            # Each correction rounds a position at its own magnitude (a half ulp of |x|), not dx's; a particle
            # takes some 20 corrections a sweep.
            atol += 20 * 0.5 * np.finfo(np.float32).eps * float(np.abs(np.asarray(x0)).max())
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=layout)


@pytest.mark.parametrize("make", [_grid_sheet, _irregular_sheet])
def test_the_folded_sweep_gives_each_scene_the_bits_of_its_own_sweep(make, host_lib):
    """The ``-DVHR_SWEEP_FOLD=1`` build's block of several scenes (``fold_sweep``: each row a thread loads
    is projected for every scene of the block before the next row, the scenes' positions one after
    another) gives each scene the bits of its own sweep in the positions layout: three scenes displaced
    at random, on the host (on a GPU, that build's blocks are checked against one scene a block by
    ``test_cuda_sweep_equals_the_xla_sweep``)."""
    model = make()
    blocks = {name: xpbd._color_blocks(cs, model.inv_mass) for name, cs, _, _ in xpbd._sets(model)}
    packed, colors = xpbd._kernel_blocks(blocks, 1024, 4)
    rng = np.random.default_rng(3)
    x0 = (np.asarray(model.rest_positions)[None] + rng.normal(size=(3, 1, 3)) * 0.1).astype(np.float32)
    dx = (rng.normal(size=x0.shape) * 5e-3).astype(np.float32)
    alpha = 1.0 / H**2
    got = cuda_sweep.host_sweep_fold(host_lib, packed, colors, x0, dx, alpha)
    want = np.stack([cuda_sweep.host_sweep(host_lib, packed, colors, x0[b], dx[b], alpha, "positions")
                     for b in range(3)])
    np.testing.assert_array_equal(got, want)
    moved = got - dx
    assert np.abs(moved).max() > 1e-3 and not np.array_equal(moved[0], moved[1])  # real, and each scene its own
    with pytest.raises(ValueError, match=r"x0 and dx must be the same \(S, P, 3\)"):
        cuda_sweep.host_sweep_fold(host_lib, packed, colors, x0[0], dx[0], alpha)


def test_the_sweep_visits_each_colour_up_to_its_last_unmasked_row(host_lib):
    """``colour_extents`` is each colour's last unmasked row + 1 (a NumPy scan of the packed masks, with
    rows masked at random, the last rows of some colours among them); the sweep visiting each colour
    up to it gives the bits of the sweep visiting every packed row, and stopping one row short of one
    colour's extent changes the result (the kernel reads the extents it is given)."""
    model = _grid_sheet()
    blocks = {name: xpbd._color_blocks(cs, model.inv_mass) for name, cs, _, _ in xpbd._sets(model)}
    packed, colors = xpbd._kernel_blocks(blocks, 1024, 4)
    rng = np.random.default_rng(3)
    packed = {k: p._replace(mask=jnp.asarray(np.asarray(p.mask) * (rng.uniform(size=p.mask.shape) > 0.3), jnp.int32))
              for k, p in packed.items()}
    extents = cuda_sweep.colour_extents(packed, colors)
    for name, p in packed.items():
        rows = np.asarray(p.mask).reshape(colors[name], -1)
        want = [max([s + 1 for s in range(rows.shape[1]) if rows[c, s]], default=0) for c in range(colors[name])]
        np.testing.assert_array_equal(np.asarray(extents[name]), want, err_msg=name)
        assert min(want) < rows.shape[1]  # padding is skipped in every colour of this sheet
    everything = {k: np.full(colors[k], p.rest.shape[0] // colors[k], np.int32) for k, p in packed.items()}
    short = {k: np.asarray(v).copy() for k, v in extents.items()}
    short["shear"][2] -= 1
    rng = np.random.default_rng(4)
    x0 = np.asarray(model.rest_positions) + rng.normal(size=(1, 3)) * 0.1
    dx = rng.normal(size=x0.shape) * 5e-3
    alpha = 1.0 / H**2
    if ON_GPU:
        run = lambda e: np.asarray(jax.jit(lambda x, d: cuda_sweep.sweep(  # noqa: E731
            packed, colors, x, d, alpha, extents=e))(jnp.asarray(x0, jnp.float32), jnp.asarray(dx, jnp.float32)))
    else:
        run = lambda e: cuda_sweep.host_sweep(host_lib, packed, colors, x0, dx, alpha, "positions", e)  # noqa: E731
    got = run(None)
    np.testing.assert_array_equal(run(everything), got)
    assert np.abs(run(short) - got).max() > 1e-6


def test_cuda_needs_one_iteration_and_names_what_it_lacks():
    with pytest.raises(ValueError, match="iterations == 1"):
        xpbd.SolverConfig(color_update="cuda", iterations=2)
    with pytest.raises(ValueError, match="'scatter', 'gather', 'kernel', 'coalesced' or 'cuda'"):
        xpbd.SolverConfig(color_update="triton")
    assert cuda_sweep.capacity("shared") == 9685 and cuda_sweep.capacity() == cuda_sweep.capacity("positions") == 19370
    big = np.zeros((cuda_sweep.capacity("shared") + 1, 3), np.float32)
    with pytest.raises(ValueError, match=r"x0 and dx in shared memory \(layout 'shared'\): 9686 particles need 232464"):
        cuda_sweep.sweep({}, {}, big, big, 1.0, layout="shared")  # before any GPU is asked for
    bigger = np.zeros((cuda_sweep.capacity() + 1, 3), np.float32)
    with pytest.raises(ValueError, match=r"dx in shared memory \(layout 'global'\): 19371 particles need 232452 bytes"):
        cuda_sweep.sweep({}, {}, bigger, bigger, 1.0, layout="global")
    with pytest.raises(ValueError, match=r"positions in shared memory \(layout 'positions'\): 19371 particles"):
        cuda_sweep.sweep({}, {}, bigger, bigger, 1.0)  # the default layout
    with pytest.raises(ValueError, match="layout must be one of"):
        cuda_sweep.sweep({}, {}, big, big, 1.0, layout="float4")
    with pytest.raises(ValueError, match="cuda_threads must be a multiple of 32"):
        xpbd.SolverConfig(color_update="cuda", cuda_threads=100)
    with pytest.raises(ValueError, match="cuda_x0 must be"):
        xpbd.SolverConfig(color_update="cuda", cuda_x0="texture")
    with pytest.raises(ValueError, match=r"cuda_scenes_per_block must be in \[1, 32\]"):
        xpbd.SolverConfig(color_update="cuda", cuda_scenes_per_block=0)
    small = np.zeros((625, 3), np.float32)
    with pytest.raises(ValueError, match="scenes_per_block=8 x 256 threads a scene = 2048 threads, a block has at most"):
        cuda_sweep.sweep({}, {}, small, small, 1.0, threads=256, scenes_per_block=8)
    with pytest.raises(ValueError, match="scenes_per_block must be a positive integer, got 0"):
        cuda_sweep.sweep({}, {}, small, small, 1.0, scenes_per_block=0)
    gown_sized = np.zeros((4638, 3), np.float32)  # 55,656 bytes a scene held as positions: four fit, five do not
    assert cuda_sweep._launch_shape(4638, None, None, 4)[2] == 4
    with pytest.raises(ValueError, match=r"scenes_per_block=5 scenes of 4638 particles \(layout 'positions'\) need "
                                         r"278280 bytes of shared memory, a block has at most 232448"):
        cuda_sweep.sweep({}, {}, gown_sized, gown_sized, 1.0, scenes_per_block=5)
    # Without threads given, a group takes the default threads, fewer where the block would pass 1,024.
    assert cuda_sweep._launch_shape(625, None, None, 4) == (128, "positions", 4)
    assert cuda_sweep._launch_shape(625, None, None, 16) == (64, "positions", 16)
    if not ON_GPU:  # a step asks for the GPU by name, before anything compiles
        model = _grid_sheet()
        state = xpbd.init_state(model, jnp.zeros(3))
        with pytest.raises(RuntimeError, match="needs a CUDA GPU"):
            xpbd.step(model, None, state, jnp.zeros(3), config=xpbd.SolverConfig(color_update="cuda"))


def _spy(monkeypatch, name: str, calls: list, host):
    """Replaces ``cuda_sweep.<name>`` by a wrapper that records the shape of its first argument in
    `calls` (once per trace) and runs the kernel: on a GPU the real one, elsewhere `host`."""
    run = getattr(cuda_sweep, name) if ON_GPU else host
    monkeypatch.setattr(cuda_sweep, name, lambda x, *a, **k: calls.append(x.shape) or run(x, *a, **k))


def _host_contact_end_call(host_lib):
    """`cuda_sweep.contacts_end` by its host build, called back from the program scene by scene."""
    def contacts_end(x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, sums, tethers=None, **kw):
        def call(x, dx, lam_n, lam_t, w, mask, solved, near, geoms, sums, tethers):
            return cuda_sweep.host_contacts_end(host_lib, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types,
                                                sums, tethers=tethers, **kw)
        p = x.shape[0]
        f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
        sums_shape = (f32(p), f32(p, 3), jax.ShapeDtypeStruct((p,), bool), f32(p, 3), f32(p, 3),
                      jax.ShapeDtypeStruct((p,), jnp.int32))
        reaction = None if tethers is None else f32(cuda_sweep.reaction_slots(p), 3)
        shapes = (f32(p, 3), f32(p, 3), sums_shape, jax.ShapeDtypeStruct((p,), bool), reaction)
        return jax.pure_callback(call, shapes, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, sums, tethers,
                                 vmap_method="sequential")
    return contacts_end


@pytest.mark.parametrize("tethers,cuda_x0", [(False, "auto"), (True, "auto"), (False, "shared")])
def test_a_cuda_frame_equals_the_scatter_frame_and_differentiates(monkeypatch, host_lib, tethers, cuda_x0):
    """The solver's "cuda" path (packing, the kernel's arguments, the XLA backward pass, vmap over
    scenes): ten frames of a grasped cloth pulled over a sphere with friction, each started from the
    scatter rollout's state at that frame, end where the scatter frames end, with the same contact
    forces and gripper reaction; the gradient of the end positions with respect to the gripper target
    is the scatter path's. The sphere's contacts and the substep's end run in one kernel
    (``cuda_sweep.contacts_end``), with the tethers (taut ones among them) where the cloth has them;
    the sweep holds the positions (auto) or x0 beside dx. On a CPU the kernels are their host builds,
    called back from the program per scene, in the layout the kernel would take."""
    ended = []
    _spy(monkeypatch, "contacts_end", ended, _host_contact_end_call(host_lib))
    if not ON_GPU:
        def host(packed, colors, x0, dx, alpha_scale, *, threads, layout, scenes_per_block, extents):
            def call(packed, extents, x0, dx):  # the frame's extents: rows past them are not visited
                held = cuda_sweep._launch_shape(x0.shape[0], threads, layout, scenes_per_block)[1]
                return cuda_sweep.host_sweep(host_lib, packed, colors, x0, dx, alpha_scale, held, extents)
            return jax.pure_callback(call, jax.ShapeDtypeStruct(dx.shape, jnp.float32), packed, extents, x0, dx,
                                     vmap_method="sequential")
        monkeypatch.setattr(cuda_sweep, "sweep", host)
    model, colliders, path = _grasped_drape(tethers=tethers)
    frames = 10
    configs = {u: xpbd.SolverConfig(substeps=8, color_update=u, kernel_rows=32, cuda_contacts=u == "cuda",
                                    cuda_x0=cuda_x0 if u == "cuda" else "auto")
               for u in ("scatter", "cuda")}

    def scatter_frames(state, targets):
        def body(s, target):
            new, contacts = xpbd.step(model, colliders, s, target, config=configs["scatter"])
            return new, (s, new, contacts)
        return jax.lax.scan(body, state, targets)[1]

    starts, ends, contacts = jax.jit(scatter_frames)(xpbd.init_state(model, path[0]), path[:frames])
    assert np.abs(np.asarray(ends.x) - np.asarray(starts.x)).max() > 1e-3
    f0 = np.asarray(contacts.force)
    assert f0[-1].sum() > 0.01
    cuda_frame = jax.jit(jax.vmap(lambda s, t: xpbd.step(model, colliders, s, t, config=configs["cuda"])))
    c_ends, c_contacts = cuda_frame(starts, path[:frames])
    assert ended == [starts.x.shape[1:]]  # the frame's substeps end in the kernel (traced once, under vmap)
    np.testing.assert_allclose(np.asarray(c_ends.x), np.asarray(ends.x), atol=ONE_FRAME_ATOL_M)
    np.testing.assert_allclose(np.asarray(c_ends.v), np.asarray(ends.v), atol=ONE_FRAME_ATOL_M / configs["cuda"].frame_dt)
    np.testing.assert_allclose(np.asarray(c_contacts.force).sum(-1), f0.sum(-1), rtol=1e-3)
    anchor = np.asarray(contacts.anchor_force)
    np.testing.assert_allclose(np.asarray(c_contacts.anchor_force), anchor, rtol=1e-3, atol=1e-4 * np.abs(anchor).max())
    if tethers:  # some tethers taut: at their length, where the projection holds them
        t = model.tethers
        reach = np.linalg.norm(np.asarray(ends.x) - (np.asarray(path[:frames])[:, None]
                                                       + np.asarray(model.grasp.offset)[np.asarray(t.anchor)]), axis=-1)
        taut = np.asarray(t.mask) & (reach > np.asarray(t.length) * (1 - 1e-4))
        assert taut.sum() >= 5, taut.sum()
    start = jax.tree.map(lambda a: a[3], starts)
    grads = {u: np.asarray(jax.jit(jax.grad(lambda t, c=c: jnp.sum(xpbd.step(model, colliders, start, t, config=c)[0].x[:, 2])))(path[3]))
             for u, c in configs.items()}
    assert np.all(np.isfinite(grads["cuda"])) and np.abs(grads["scatter"]).max() > 1e-3
    np.testing.assert_allclose(grads["cuda"], grads["scatter"], rtol=1e-3, atol=1e-4 * np.abs(grads["scatter"]).max())


def test_a_failed_build_makes_cuda_unavailable_with_a_warning_that_says_why(monkeypatch, tmp_path):
    """``data.color_update=auto`` asks ``cuda_sweep.available()``: where nvcc is missing or its compile
    fails, the answer is False and the warning names the cause (the stream then runs the Pallas kernel);
    on a CPU it is False without building anything."""
    monkeypatch.setenv("VHR_JAX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert cuda_sweep.available.__wrapped__() is False
    assert not list(tmp_path.iterdir())
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    nvcc = tmp_path / "nvcc"
    nvcc.write_text("#!/bin/sh\necho 'fatal: cannot find cuda_runtime.h' >&2\nexit 1\n")
    nvcc.chmod(0o755)
    monkeypatch.setenv("VHR_JAX_NVCC", str(nvcc))
    with pytest.warns(UserWarning, match="(?s)not available, using 'kernel'.*cannot find cuda_runtime.h"):
        assert cuda_sweep.available.__wrapped__() is False
    monkeypatch.setenv("VHR_JAX_NVCC", "")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.warns(UserWarning, match="nvcc .* not on PATH"):
        assert cuda_sweep.available.__wrapped__() is False


PAIR_ARGS = (0.0125, 0.5, 0.4)  # self-collision distance [m], mu_s, mu_k


def _crumpled():
    """A 9 x 9 sheet crumpled at random (many touching pairs), a displacement, inverse masses with a
    pinned particle, the cloth's packed rows and the frame's pair list."""
    from vhr_jax.sim import neighbors
    from vhr_jax.sim import validation as val

    n = 9
    model = val.flat_cloth(n, 0.02 * (n - 1), 0.0)
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.uniform([-0.05, -0.05, -0.01], [0.05, 0.05, 0.01], size=(n * n, 3)), jnp.float32)
    dx = jnp.asarray(rng.normal(scale=2e-3, size=x.shape), jnp.float32)
    w = model.inv_mass.at[3].set(0.0)
    model = dataclasses.replace(model, inv_mass=w)
    blocks = {name: xpbd._color_blocks(cs, w) for name, cs, _, _ in xpbd._sets(model)}
    packed, colors = xpbd._kernel_blocks(blocks, 1024, 4)
    nl = neighbors.neighbor_list_brute_force(x, model.mask, 0.03, 48, rest_positions=model.rest_positions,
                                             exclusion_radius=0.025)
    pi, pj, count, overflow = xpbd.pair_list(nl, 700)
    assert not bool(overflow) and int(count) > 50
    return model, packed, colors, x, dx, w, pi, pj, count


def test_the_sweep_with_its_pair_pass_equals_the_sweep_then_the_xla_pair_solve(host_lib):
    """``sweep_pairs``: the sweep, then self-collision over the pair list on the sweep's dx, in one
    kernel, equals the XLA sweep followed by the XLA pair solve (dx and the stale-overlap shift);
    slots past the count are never read; a pinned particle does not move."""
    model, packed, colors, x, dx, w, pi, pj, count = _crumpled()
    alpha = 1.0 / H**2
    zero = {k: jnp.zeros((n, packed[k].rest.shape[0]), jnp.float32) for k, _, n in gs_kernel.KINDS}
    swept = xpbd._kernel_sweep_reference(model, colors, alpha, packed, x, dx, zero)[0]
    want_dx, want_shift = xpbd._solve_self_collision_pairs(x, swept, w, pi, pj, *PAIR_ARGS)
    assert float(jnp.abs(want_dx - swept).max()) > 1e-4 and float(jnp.abs(want_shift).max()) > 1e-4
    junk = jnp.arange(pi.shape[0], dtype=jnp.int32) % model.particle_count
    tail = jnp.arange(pi.shape[0]) >= count
    lists = {"list": (pi, pj), "garbage past the count": (jnp.where(tail, junk, pi), jnp.where(tail, junk[::-1], pj))}
    for name, (a, b) in lists.items():
        for layout in cuda_sweep.LAYOUTS:
            if ON_GPU:
                one = jax.jit(lambda x0, d, a=a, b=b, s=layout: cuda_sweep.sweep_pairs(
                    packed, colors, x0, d, alpha, w, a, b, count, *PAIR_ARGS, layout=s))
                got_dx, got_shift = (np.asarray(v) for v in one(x, dx))
            else:
                got_dx, got_shift = cuda_sweep.host_sweep_pairs(host_lib, packed, colors, x, dx, alpha, w, a, b, count,
                                                                *PAIR_ARGS, layout=layout)
            where = f"{name}, {layout}"
            np.testing.assert_allclose(got_dx, np.asarray(want_dx), rtol=0, atol=1e-6, err_msg=where)
            np.testing.assert_allclose(got_shift, np.asarray(want_shift), rtol=0, atol=2e-7, err_msg=where)
            assert np.abs(got_dx[3] - np.asarray(dx)[3]).max() == 0.0 and np.abs(got_shift[3]).max() == 0.0


def _host_search(host_lib):
    """`cuda_sweep.find_pairs` by its host build, called back from the program scene by scene."""
    from vhr_jax.sim import neighbors

    def search(x, mask, *, rest_positions=None, capacity, **settings):
        def call(x, mask, rest):
            found = cuda_sweep.host_find_pairs(host_lib, x, mask, rest_positions=rest, capacity=capacity, **settings)
            return tuple(np.asarray(getattr(found, f)) for f in FIELDS)
        i32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.int32)  # noqa: E731
        shapes = (i32(capacity), i32(capacity), i32(), jax.ShapeDtypeStruct((), bool), i32(), i32(), i32())
        return neighbors.NeighborPairs(*jax.pure_callback(call, shapes, jax.lax.stop_gradient(x), mask,
                                                          rest_positions, vmap_method="sequential"))
    return search


def test_a_cuda_frame_with_self_collision_equals_the_kernel_frame_and_differentiates(monkeypatch, host_lib):
    """The solver's "cuda" path with a pair list finds the frame's pairs with the CUDA search
    (``cuda_sweep.find_pairs``) and projects them in the sweep's kernel (``_solve_cuda_pairs``): two
    crumpled scenes under vmap, one frame each, end where the "kernel" path's frames end (the XLA
    search, the Pallas sweep and pair kernel, each compared with its reference in its own tests), and
    the gradient of the end positions with respect to the start positions is the "kernel" path's
    (both take the XLA forms' backward passes). On a CPU the kernels are their host builds."""
    searched = []
    _spy(monkeypatch, "find_pairs", searched, _host_search(host_lib))
    if not ON_GPU:
        def host(packed, colors, x0, dx, alpha_scale, w, pi, pj, count, distance, mu_s, mu_k, *, threads, layout,
                 scenes_per_block, extents):
            def call(packed, extents, x0, dx, w, pi, pj, count):
                held = cuda_sweep._launch_shape(x0.shape[0], threads, layout, scenes_per_block)[1]
                return cuda_sweep.host_sweep_pairs(host_lib, packed, colors, x0, dx, alpha_scale, w, pi, pj, count,
                                                   distance, mu_s, mu_k, held, extents)
            shape = jax.ShapeDtypeStruct(dx.shape, jnp.float32)
            return jax.pure_callback(call, (shape, shape), packed, extents, x0, dx, w, pi, pj, count,
                                     vmap_method="sequential")
        monkeypatch.setattr(cuda_sweep, "sweep_pairs", host)
    model, _, _, x, _, _, _, _, _ = _crumpled()
    base = xpbd.SolverConfig(damping=2.0, self_collision=True, substeps=4, pair_capacity=2048, kernel_rows=64)
    configs = {u: dataclasses.replace(base, color_update=u) for u in ("kernel", "cuda")}

    def end(x0, update):
        state = xpbd.init_state(model, jnp.zeros(3), x=x0)
        return xpbd.step(model, None, state, jnp.zeros(3), config=configs[update])[0].x

    shifts = jnp.array([[0.0, 0.0, 0.0], [0.01, -0.02, 0.005]])
    ends = {u: np.asarray(jax.jit(jax.vmap(lambda d, u=u: end(x + d, u)))(shifts)) for u in configs}
    assert searched == [x.shape]  # the cuda frame's search, traced once (under vmap)
    assert np.abs(ends["kernel"] - (np.asarray(x) + np.asarray(shifts)[:, None])).max() > 1e-3  # the crumple moves
    np.testing.assert_allclose(ends["cuda"], ends["kernel"], rtol=0, atol=4e-6)
    grads = {u: np.asarray(jax.jit(jax.grad(lambda x0, u=u: jnp.sum(end(x0, u)[:, 2])))(x)) for u in configs}
    assert np.all(np.isfinite(grads["cuda"])) and np.abs(grads["kernel"]).max() > 1e-2
    # Float32 differences of the forward states, amplified by the crumple's contacts, part the two by up
    # to 2.4e-4 (relative) on this CPU; a backward pass without the pairs' term is off by far more.
    np.testing.assert_allclose(grads["cuda"], grads["kernel"], rtol=1e-3, atol=1e-4 * np.abs(grads["kernel"]).max())


def test_the_ffi_calls_lower_for_cuda_as_the_handlers_bind_them(monkeypatch):
    """What a GPU compiles, lowered without one: one custom call per sweep, with the handlers'
    operands (18 constraint arrays, x0, dx; for the pairs also w, pi, pj, count), results (dx; dx,
    shift and two scratch buffers), attributes and dx aliased to the first result; under vmap the
    shared constraint rows enter once (a size-1 scene axis) and the scenes' arrays with theirs."""
    monkeypatch.setattr(cuda_sweep, "ensure_registered", lambda: None)
    model, packed, colors, x, dx, w, pi, pj, count = _crumpled()
    alpha = 1.0 / H**2
    batch = lambda a: jnp.stack([a] * 3)  # noqa: E731
    p = model.particle_count
    plain = jax.vmap(lambda x0, d: cuda_sweep.sweep(packed, colors, x0, d, alpha, layout="global"))
    text = jax.jit(plain).trace(batch(x), batch(dx)).lower(lowering_platforms=("cuda",)).as_text()
    call = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_xpbd_sweep(" in line]
    assert len(call) == 1
    assert "layout = 0 : i64" in call[0] and f"threads = {cuda_sweep.default_threads(p, 'global')} : i64" in call[0]
    assert "group = 1 : i64" in call[0]
    grouped = jax.vmap(lambda x0, d: cuda_sweep.sweep(packed, colors, x0, d, alpha, threads=64, scenes_per_block=3))
    text = jax.jit(grouped).trace(batch(x), batch(dx)).lower(lowering_platforms=("cuda",)).as_text()
    call_g = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_xpbd_sweep(" in line]
    assert len(call_g) == 1 and "group = 3 : i64" in call_g[0] and "threads = 64 : i64" in call_g[0]
    # 18 shared constraint arrays and the three kinds' colour extents (shared: from the shared masks).
    assert "operand_index = 19" in call[0] and call[0].split("-> (")[0].count("tensor<1x") == 21
    ext = f"tensor<1x{colors['stretch']}xi32>, tensor<1x{colors['shear']}xi32>, tensor<1x{colors['bend']}xi32>"
    assert call[0].endswith(f"tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, {ext}) -> tensor<3x{p}x3xf32>")

    pairs = jax.vmap(lambda x0, d, a, b, n: cuda_sweep.sweep_pairs(packed, colors, x0, d, alpha, w, a, b, n,
                                                                    *PAIR_ARGS))
    text = jax.jit(pairs).trace(*map(batch, (x, dx, pi, pj, count))).lower(lowering_platforms=("cuda",)).as_text()
    call = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_xpbd_sweep_pairs(" in line]
    assert len(call) == 1
    call = call[0]
    assert "operand_index = 19" in call and "output_tuple_indices = [0]" in call
    for name, value in (("distance", "1.250000e-02 : f32"), ("mu_s", "5.000000e-01 : f32"), ("mu_k", "4.000000e-01 : f32"),
                        ("layout", "2 : i64"), ("threads", f"{cuda_sweep.default_threads(p)} : i64"), ("group", "1 : i64"),
                        ("stretch_colors", f"{colors['stretch']} : i64")):
        assert f"{name} = {value}" in call, name
    m = pi.shape[0]
    operands = call.split("-> (")[0]
    # 18 constraint arrays with a size-1 scene axis (shared), then x0, dx, w (shared), pi, pj, count (the
    # scenes'), then the extents (shared).
    assert operands.count("tensor<1x") == 22 and f"tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<1x{p}xf32>" in operands
    assert f"tensor<3x{m}xi32>, tensor<3x{m}xi32>, tensor<3x1xi32>, {ext})" in operands
    results = call.split("-> (")[1]
    assert f"tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xf32>, tensor<3x{p}x3xf32>" in results

    # The pair search: x and mask the scenes', rest and the three scalars shared; pi, pj and stats out.
    search = jax.vmap(lambda a, k: cuda_sweep.find_pairs(a, k, radius=0.03, capacity=96, per_particle=12,
                                                         cell_capacity=8, table_size=200, candidate_capacity=50,
                                                         rest_positions=model.rest_positions, exclusion_radius=0.025))
    text = jax.jit(search).trace(batch(x), batch(model.mask)).lower(lowering_platforms=("cuda",)).as_text()
    call = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_pair_search(" in line]
    assert len(call) == 1
    call = call[0]
    for name, value in (("per_particle", 12), ("cell_capacity", 8), ("table_size", 200), ("candidate_limit", 50),
                        ("has_rest", 1), ("threads", 1024)):
        assert f"{name} = {value} : i64" in call, name
    assert call.split("-> (")[0].rstrip().endswith(f"(tensor<3x{p}x3xf32>, tensor<3x{p}xi32>, tensor<1x{p}x3xf32>, tensor<1x3xf32>)")
    assert call.split("-> (")[1].startswith("tensor<3x96xi32>, tensor<3x96xi32>, tensor<3x4xi32>)")


def _search_cases():
    """Clouds and settings for the pair search: (name, x (3, P, 3), mask (3, P), rest (P, 3) or None,
    settings). The gown squashed to half its width with a millimetre of jitter a scene, under the
    dressing solver's search (thousands of pairs, buckets of up to ~20), with and without the rest
    exclusion (then the mesh's own neighbours fill the list past its 16,384 slots); with holes in the
    mask and one scene all masked; and with every budget short (a table of 257 buckets, so cells
    collide, four slots a bucket, 20 candidates, 4 pairs a particle, 5 slots), where the lists are cut
    and each statistic says by how much; and with the candidates alone cut, at 24 a particle."""
    from vhr_jax.tasks import dressing

    config = dressing.default()
    model = _gown()
    solver = config.solver_config
    settings = dict(xpbd._search_settings(model, solver), capacity=solver.pair_capacity,
                    per_particle=solver.neighbor_capacity)
    rest = np.asarray(model.rest_positions, np.float32)
    rng = np.random.default_rng(5)
    squashed = rest * np.asarray([0.5, 1.0, 1.0], np.float32) + np.asarray([rest[:, 0].mean() / 2, 0.0, 0.0], np.float32)
    x = (squashed[None] + rng.normal(scale=1e-3, size=(3,) + rest.shape)).astype(np.float32)
    full = np.ones((3, rest.shape[0]), bool)
    holes = rng.uniform(size=full.shape) > 0.2
    holes[2] = False
    short = dict(settings, table_size=257, cell_capacity=4, candidate_capacity=20, per_particle=4, capacity=5)
    no_rest = {k: v for k, v in settings.items() if k != "rest_positions"}
    return [("dressing settings", x, full, settings), ("no rest exclusion", x, full, no_rest),
            ("holes in the mask, one scene all masked", x, holes, settings), ("every budget short", x, full, short),
            ("candidates cut at 24", x, full, dict(settings, candidate_capacity=24))]


FIELDS = ("i", "j", "count", "overflow", "max_pairs", "max_cell_count", "max_candidates")


@pytest.mark.parametrize("case", range(5))
def test_the_cuda_pair_search_is_the_xla_search_slot_for_slot(case, host_lib):
    """``find_pairs`` (one block a scene: the grid, the counting sort and the half-shell search in
    shared memory) lists the pairs of ``neighbors.neighbor_pairs`` in the same slots, with the same
    count, statistics and overflow, for each scene of a batch (under vmap on a GPU)."""
    from vhr_jax.sim import neighbors

    name, x, mask, settings = _search_cases()[case]
    settings = dict(settings)
    rest = settings.pop("rest_positions", None)
    want = jax.jit(jax.vmap(lambda a, m: neighbors.neighbor_pairs(a, m, rest_positions=rest, **settings)))(x, mask)
    if ON_GPU:
        got = jax.jit(jax.vmap(lambda a, m: cuda_sweep.find_pairs(a, m, rest_positions=rest, **settings)))(x, mask)
        got = {f: np.asarray(getattr(got, f)) for f in FIELDS}
    else:
        scenes = [cuda_sweep.host_find_pairs(host_lib, x[b], mask[b], rest_positions=rest, **settings) for b in range(3)]
        got = {f: np.stack([np.asarray(getattr(s, f)) for s in scenes]) for f in FIELDS}
    for f in FIELDS:
        np.testing.assert_array_equal(got[f], np.asarray(getattr(want, f)), err_msg=f"{name}: {f}")
    count = np.asarray(want.count)
    if name == "every budget short":
        assert np.all(np.asarray(want.overflow)) and np.all(count > settings["capacity"])
        assert np.all(np.asarray(want.max_cell_count) > 4) and np.all(np.asarray(want.max_candidates) > 20)
    elif name.startswith("holes"):
        assert count[2] == 0 and np.all(count[:2] > 1000) and not np.any(np.asarray(want.overflow))
    elif name.startswith("candidates cut"):
        assert np.all(np.asarray(want.max_candidates) > 40) and np.all(np.asarray(want.overflow)) and np.all(count > 1000)
    elif name == "no rest exclusion":
        assert np.all(count > settings["capacity"]) and np.all(np.asarray(want.overflow))
    else:
        assert np.all(count > 1000) and not np.any(np.asarray(want.overflow))


def test_the_cuda_pair_search_says_when_a_scene_does_not_fit():
    """The search holds a scene's table (16 bytes a particle), counts and bucket ends in a block's
    shared memory: the gown fits (162 KB); a larger scene is refused with the bytes it needs, and
    the solver then takes the XLA search."""
    assert cuda_sweep.search_bytes(4638, 16384) == 4 * (5 * 4638 + 16384 + 1025 + 7)
    assert cuda_sweep.search_fits(4638, 16384) and not cuda_sweep.search_fits(40_000, 65536)
    big = jnp.zeros((40_000, 3))
    with pytest.raises(ValueError, match="40000 particles and 65536 buckets need 1066272 bytes"):
        cuda_sweep.find_pairs(big, jnp.ones(40_000, bool), radius=0.02, capacity=8, per_particle=8, cell_capacity=8,
                              table_size=65536)
    config = xpbd.SolverConfig(color_update="cuda", self_collision=True, pair_capacity=1024, hash_table_size=65536)
    model = dataclasses.replace(_gown(), mask=jnp.ones(40_000, bool))  # only its mask and rest are read
    found = jax.eval_shape(lambda a: xpbd.self_collision_pairs(dataclasses.replace(model, rest_positions=None), config, a), big)
    assert found.i.shape == (1024,)  # traced through the XLA search, no FFI call


def _contact_worlds():
    """Worlds for the contacts kernel: the dressing body (an ellipsoid torso, capsules, a sphere), and
    one geom of every primitive type, rotated at random, beside one another."""
    from scipy.spatial.transform import Rotation
    from vhr_jax import tasks
    from vhr_jax.sim import validation as val
    from vhr_jax.sim.colliders import GeomType
    from vhr_jax.tasks import registry

    task = tasks.Task.DRESSING
    body = registry.make_scene(tasks.scene_keys(task, tasks.Split.TRAIN, 1, 0)[0], task, tasks.Split.TRAIN,
                               registry.smoke_config(task)).colliders
    geoms = [(GeomType.PLANE, (0.0, 0.0, -0.3), (1.0, 1.0, 0.1)), (GeomType.SPHERE, (0.3, 0.0, 0.0), (0.1, 0, 0)),
             (GeomType.CAPSULE, (-0.3, 0.0, 0.0), (0.05, 0.12, 0)), (GeomType.ELLIPSOID, (0.0, 0.3, 0.0), (0.06, 0.15, 0.1)),
             (GeomType.CYLINDER, (0.0, -0.3, 0.0), (0.07, 0.1, 0)), (GeomType.BOX, (0.0, 0.0, 0.3), (0.1, 0.05, 0.08))]
    rotations = Rotation.random(len(geoms), random_state=4).as_matrix()
    rotations[0] = np.eye(3)
    every = val.colliders_of(geoms, rotations=rotations)
    every = every.replace(friction=jnp.asarray([0.2, 0.5, 0.8, 0.4, 0.6, 0.3], jnp.float32))
    return {"dressing body": body, "every primitive": every}


@pytest.mark.parametrize("world", ["dressing body", "every primitive"])
@pytest.mark.parametrize("culled", [False, True])
def test_the_cuda_contacts_equal_the_xla_contacts(world, culled, host_lib):
    """``cuda_sweep.contacts`` (a thread a particle: every geom's distance, the closest, the normal
    projection, friction) against ``xpbd._contacts_xla``: particles around and inside the geoms, a
    substep's displacement, multipliers from an earlier iteration, pinned and masked particles; with the
    frame's ellipsoid cull (some particles solved exactly, the rest on the bound, some missed) and
    without. The same closest geom and miss flags; positions, multipliers, contact points and normals
    up to float32 rounding. Both sticking and sliding contacts are among them."""
    colliders = _contact_worlds()[world]
    rng = np.random.default_rng(7)
    p = 4000
    centre = np.asarray(colliders.pos)[rng.integers(0, colliders.geom_count, p)]
    x = jnp.asarray(centre + rng.normal(scale=0.1, size=(p, 3)), jnp.float32)
    dx = jnp.asarray(rng.normal(scale=2e-3, size=(p, 3)), jnp.float32)
    lam_n = jnp.asarray(np.where(rng.uniform(size=p) < 0.5, rng.uniform(0, 2e-3, p), 0.0), jnp.float32)
    lam_t = jnp.asarray(rng.normal(scale=3e-4, size=(p, 3)), jnp.float32)
    w = jnp.asarray(np.where(rng.uniform(size=p) < 0.05, 0.0, rng.uniform(50, 200, p)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=p) > 0.05)
    config = xpbd.SolverConfig(ellipsoid_capacity=100 if culled else None, contact_distance=0.005)
    cull = xpbd._contact_cull(colliders, config, x, mask & (w > 0)) if culled else None
    if culled:
        assert 0 < int(jnp.sum(cull.solved)) < int(jnp.sum(cull.near))  # some solved, some past the capacity
    want = jax.jit(lambda *a: xpbd._contacts_xla(colliders, config, cull, *a))(x, dx, lam_n, lam_t, w, mask)
    geoms = cuda_sweep.contact_geoms(colliders.pos, colliders.rot, colliders.size, colliders.friction,
                                     colliders.friction * config.kinetic_friction_ratio)
    types = np.asarray(colliders.geom_type)
    zeros = jnp.zeros(p, bool)
    args = (x, dx, lam_n, lam_t, w, mask, cull.solved if culled else zeros, cull.near if culled else zeros, geoms)
    kw = dict(distance=config.contact_distance, slack=xpbd._CULL_SLACK_M, cull=culled)
    if ON_GPU:
        got = jax.jit(lambda *a: cuda_sweep.contacts(*a, types, **kw))(*args)
    else:
        got = cuda_sweep.host_contacts(host_lib, *args, types, **kw)
    got, want = [np.asarray(a) for a in got], [np.asarray(a) for a in want]
    names = ("dx", "lam_n", "lam_t", "surface", "normal", "geom", "miss")
    np.testing.assert_array_equal(got[5], want[5], err_msg="geom")
    np.testing.assert_array_equal(got[6], want[6], err_msg="miss")
    for k, atol in ((0, 2e-7), (1, 2e-9), (2, 2e-9), (3, 2e-7), (4, 2e-6)):
        np.testing.assert_allclose(got[k], want[k], rtol=2e-5, atol=atol, err_msg=names[k])
    touching = want[1] > 0
    slip = np.linalg.norm(want[2], axis=-1)
    assert touching.sum() > 100 and len(np.unique(want[5][touching])) >= 3
    mu_s = np.asarray(colliders.friction)[want[5]]
    assert np.sum(touching & (slip < 0.999 * mu_s * want[1])) > 10  # sticking
    assert np.sum(touching & (slip > 0) & np.isclose(slip, 0.8 * mu_s * want[1], rtol=1e-4)) > 10  # sliding
    if culled:
        assert want[6].sum() > 0 or world == "every primitive"


@pytest.mark.parametrize("in_place", [True] if ON_GPU else [True, False])
@pytest.mark.parametrize("tethered", [False, True])
@pytest.mark.parametrize("culled", [False, True])
def test_the_contacts_with_the_substep_end_equal_the_xla_forms(culled, tethered, in_place, host_lib):
    """``cuda_sweep.contacts_end``: the tethers (where given), the contacts, then the substep's end
    (x + dx, v = dx / h damp, the frame's sums: force and friction added, a touching particle's point,
    normal and geom kept; the tether steps summed a block of particles into the frame's reaction) in
    one kernel, against ``xpbd._tether_step``, ``xpbd._contacts_xla``, ``xpbd._substep_end`` and
    ``cuda_sweep.block_sums``, from sums a frame had so far (some particles touched before, some not;
    some tethers taut, some slack, some masked). The sums are updated in place (as on the GPU: a particle
    touching nothing leaves them unread and unwritten) and, on a CPU, also written to fresh buffers."""
    colliders = _contact_worlds()["dressing body"]
    rng = np.random.default_rng(8)
    p = 3000
    centre = np.asarray(colliders.pos)[rng.integers(0, colliders.geom_count, p)]
    x = jnp.asarray(centre + rng.normal(scale=0.1, size=(p, 3)), jnp.float32)
    dx = jnp.asarray(rng.normal(scale=2e-3, size=(p, 3)), jnp.float32)
    zeros_p, zeros_3 = jnp.zeros(p, jnp.float32), jnp.zeros((p, 3), jnp.float32)
    w = jnp.asarray(np.where(rng.uniform(size=p) < 0.05, 0.0, rng.uniform(50, 200, p)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=p) > 0.05)
    before = rng.uniform(size=p) < 0.3
    sums = (jnp.asarray(rng.uniform(0, 5, p) * before, jnp.float32), jnp.asarray(rng.normal(size=(p, 3)), jnp.float32),
            jnp.asarray(before), jnp.asarray(rng.normal(size=(p, 3)), jnp.float32),
            jnp.asarray(rng.normal(size=(p, 3)), jnp.float32), jnp.asarray(np.where(before, 2, -1), jnp.int32))
    config = xpbd.SolverConfig(ellipsoid_capacity=100 if culled else None, substeps=40)
    h, alpha = config.h, 1.0 / config.h**2
    damp = float(np.exp(-config.damping * h))
    cull = xpbd._contact_cull(colliders, config, x, mask & (w > 0)) if culled else None
    tethers = tether_in = None
    if tethered:
        points = jnp.asarray(rng.normal(scale=0.3, size=(3, 3)), jnp.float32)
        anchor = rng.integers(0, 3, p)
        reach = np.linalg.norm(np.asarray(x + dx) - np.asarray(points)[anchor], axis=-1)
        tethers = cloth_lib.Tethers(anchor=jnp.asarray(anchor, jnp.int32),
                                    length=jnp.asarray(reach * rng.uniform(0.97, 1.03, p), jnp.float32),
                                    mask=jnp.asarray(rng.uniform(size=p) > 0.1))
        reaction = jnp.asarray(rng.normal(size=(cuda_sweep.reaction_slots(p), 3)), jnp.float32)
        tether_in = (tethers.anchor, tethers.length, tethers.mask, points, reaction)

    def xla(x, dx, sums):
        reaction = None
        if tethered:
            dx, _, step = xpbd._tether_step(tethers, points, x, dx, w, zeros_p)
            reaction = tether_in[4] + cuda_sweep.block_sums(step)
        dx, lam_n, lam_t, surface, normal, geom, miss = xpbd._contacts_xla(colliders, config, cull, x, dx, zeros_p,
                                                                           zeros_3, w, mask)
        return xpbd._substep_end(x, dx, lam_n, lam_t, sums, h, damp, alpha, surface, normal, geom) + (miss, reaction)
    want = jax.jit(xla)(x, dx, sums)
    if tethered:
        steps = np.asarray(want[4]) - np.asarray(reaction)
        assert np.abs(steps).max() > 1e-4  # taut tethers pulled their particles
    geoms = cuda_sweep.contact_geoms(colliders.pos, colliders.rot, colliders.size, colliders.friction,
                                     colliders.friction * config.kinetic_friction_ratio)
    zeros = jnp.zeros(p, bool)
    args = (x, dx, zeros_p, zeros_3, w, mask, cull.solved if culled else zeros, cull.near if culled else zeros, geoms,
            np.asarray(colliders.geom_type), sums)
    kw = dict(distance=config.contact_distance, slack=xpbd._CULL_SLACK_M, cull=culled, h=h, damp=damp, alpha=alpha)
    if ON_GPU:
        got = jax.jit(lambda *a: cuda_sweep.contacts_end(*a[:9], args[9], a[9], tethers=a[10], **kw))(
            *args[:9], args[10], tether_in)
    else:
        got = cuda_sweep.host_contacts_end(host_lib, *args, tethers=tether_in, in_place=in_place, **kw)
    flat = lambda tree: [np.asarray(a) for a in jax.tree.leaves(tree)]  # noqa: E731
    got, want = flat(got), flat(want)
    # x, v, force, friction, touching, point, normal, geom, miss (and the reaction)
    names = ("x", "v", "force", "friction", "touching", "point", "normal", "geom", "miss", "reaction")[:len(want)]
    assert len(got) == len(want)
    for k, name in enumerate(names):
        if name in ("touching", "geom", "miss"):
            np.testing.assert_array_equal(got[k], want[k], err_msg=name)
        else:
            scale = {"v": 1.0 / h, "force": alpha, "friction": alpha}.get(name, 1.0)
            atol = 2e-7
            if tethered:
                # A tether's step is |d| - length rounded at |d|'s magnitude (XLA and the kernel may round |d| an
                # ulp or two apart): positions agree to a few ulps of the longest tether; a contact normal turns
                # by that over the surface's curvature radius (down to ~2 cm on the torso), the contact point
                # moves by it times the distance.
                atol = max(atol, 4 * np.finfo(np.float32).eps * reach.max()) * {"normal": 50, "point": 5}.get(name, 1)
            np.testing.assert_allclose(got[k], want[k], rtol=2e-5, atol=atol * scale, err_msg=name)
    newly = np.asarray(want[4]) & ~before
    assert newly.sum() > 50 and (np.asarray(want[4]) & before).sum() > 50
    assert np.all(np.asarray(want[7])[~np.asarray(want[4])] == -1)


def test_the_contact_ffi_calls_lower_for_cuda_as_the_handlers_bind_them(monkeypatch):
    """The contacts' custom calls lowered for CUDA without a GPU (as the sweep's are above): under vmap
    over 3 scenes the particles' arrays enter with the scenes' axis, inverse masses, mask, the geom table,
    the static geom types and (for the substep's end) the fresh multipliers shared (a size-1 axis: the
    handlers read each input with its own per-scene stride, 0 for these); the results' shapes and dtypes and the
    attributes are those the handlers bind (VhrContacts, VhrContactEnd)."""
    monkeypatch.setattr(cuda_sweep, "ensure_registered", lambda: None)
    colliders = _contact_worlds()["dressing body"]
    g, p = colliders.geom_count, 50
    geoms = cuda_sweep.contact_geoms(colliders.pos, colliders.rot, colliders.size, colliders.friction,
                                     colliders.friction * 0.8)
    types = np.asarray(colliders.geom_type)
    w, mask = jnp.ones(p), jnp.ones(p, bool)
    x = jnp.zeros((3, p, 3))
    kw = dict(distance=0.005, slack=1e-6, cull=True)
    one = jax.vmap(lambda x, dx, ln, lt, s, n: cuda_sweep.contacts(x, dx, ln, lt, w, mask, s, n, geoms, types, **kw))
    text = jax.jit(one).trace(x, x, x[..., 0], x, x[..., 0] > 0, x[..., 0] > 0).lower(
        lowering_platforms=("cuda",)).as_text()
    call = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_contacts(" in line]
    assert len(call) == 1
    operands, results = call[0].split("-> (")
    assert (f"(tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xf32>, tensor<3x{p}x3xf32>, tensor<1x{p}xf32>, "
            f"tensor<1x{p}xi1>, tensor<3x{p}xi1>, tensor<3x{p}xi1>, tensor<1x{g}x17xf32>, "
            f"tensor<1x{g}xi32>)") in operands
    assert results.startswith(f"tensor<3x{p}x3xf32>, tensor<3x{p}xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, "
                              f"tensor<3x{p}x3xf32>, tensor<3x{p}xi32>, tensor<3x{p}xi1>)")
    assert "output_operand_alias" not in call[0]
    assert "cull = 1 : i64" in call[0] and "distance = 5.000000e-03 : f32" in call[0]

    sums = (x[..., 0], x, x[..., 0] > 0, x, x, x[..., 0].astype(jnp.int32))
    slots = cuda_sweep.reaction_slots(p)
    tether_shared = (jnp.zeros(p, jnp.int32), jnp.ones(p), mask)  # the cloth's: shared by the scenes
    for tethered in (False, True):
        def end(x, dx, s, points, reaction):
            tethers = tether_shared + (points, reaction) if tethered else None
            return cuda_sweep.contacts_end(x, dx, jnp.zeros(p), jnp.zeros((p, 3)), w, mask, mask, mask, geoms, types, s,
                                           h=1e-3, damp=0.99, alpha=1e6, tethers=tethers, **kw)
        text = jax.jit(jax.vmap(end)).trace(x, x, sums, jnp.zeros((3, 2, 3)), jnp.zeros((3, slots, 3))).lower(
            lowering_platforms=("cuda",)).as_text()
        call = [line for line in text.splitlines() if "stablehlo.custom_call @vhr_contact_end(" in line]
        assert len(call) == 1
        operands, results = call[0].split("-> (")
        assert call[0].split("@vhr_contact_end(")[1].split(")")[0].count("%") == 21
        # The substep's fresh multipliers are constants shared by the scenes (a size-1 axis), as the solver passes them.
        assert (f"(tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<1x{p}xf32>, tensor<1x{p}x3xf32>, "
                f"tensor<1x{p}xf32>, tensor<1x{p}xi1>") in operands
        assert (f"tensor<1x{g}x17xf32>, tensor<1x{g}xi32>, tensor<3x{p}xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xi1>, "
                f"tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xi32>, ") in operands
        # The tethers: the cloth's shared, the anchor points and the reaction the scenes'; placeholders without.
        tether_operands = (
            f"tensor<1x{p}xi32>, tensor<1x{p}xf32>, tensor<1x{p}xi1>, tensor<3x2x3xf32>, tensor<3x{slots}x3xf32>)"
            if tethered else
            f"tensor<1x1xi32>, tensor<1x1xf32>, tensor<1x1xi1>, tensor<1x1x3xf32>, tensor<1x{slots}x3xf32>)")
        assert operands.rstrip().endswith(tether_operands)
        assert results.startswith(f"tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xf32>, tensor<3x{p}x3xf32>, "
                                  f"tensor<3x{p}xi1>, tensor<3x{p}x3xf32>, tensor<3x{p}x3xf32>, tensor<3x{p}xi32>, "
                                  f"tensor<3x{p}xi1>, tensor<3x{slots}x3xf32>)")
        # x, the six sums and (with tethers) the reaction are updated in place (a loop carries them without a
        # copy): each aliased operand is the result of the same name, in the handler's binding order.
        operand_names = ("x", "dx", "lam_n", "lam_t", "w", "mask", "solved", "near", "geoms", "types", "force",
                         "friction", "touching", "point", "normal", "geom", "anchor", "length", "tether_mask", "points",
                         "reaction")
        result_names = ("x", "v", "force", "friction", "touching", "point", "normal", "geom", "miss", "reaction")
        aliases = re.findall(r"output_tuple_indices = \[(\d+)\], operand_index = (\d+)", call[0])
        named = sorted((operand_names[int(operand)], result_names[int(out)]) for out, operand in aliases)
        in_place = ("x", "force", "friction", "touching", "point", "normal", "geom")
        in_place += ("reaction",) if tethered else ()
        assert named == sorted((n, n) for n in in_place)
        for name, value in (("h", "1.000000e-03 : f32"), ("damp", "9.900000e-01 : f32"),
                            ("alpha", "1.000000e+06 : f32"), ("tethers", f"{int(tethered)} : i64")):
            assert f"{name} = {value}" in call[0], name
    with pytest.raises(ValueError, match=r"know geom types \(0, 2, 3, 4, 5, 6\), the world has \[2, 3, 4, 7\]"):
        cuda_sweep.contacts(x[0], x[0], x[0, :, 0], x[0], w, mask, mask, mask, geoms, np.append(types, 7), **kw)


@pytest.mark.parametrize("exponent", [0.5, 1.3])
def test_the_cuda_labels_equal_the_xla_labels(exponent, host_lib):
    """``cuda_sweep.label_forces`` (one block a frame: each contact's weight sum, then each point's share
    of every contact) spreads the forces as ``labels.distribute_forces`` does, for the paper's exponent
    (rsqrt of sqrt) and another (pow): 2,048 object points with holes in their mask, 1,536 contact slots of
    which 400 are real, some lying exactly on points (all their force to those), some reaching no point
    (their force unassigned); under vmap over 2 frames on a GPU."""
    from vhr_jax import labels

    rng = np.random.default_rng(9)
    n, m = 2048, 1536
    points = rng.uniform(0, 0.3, (2, n, 3)).astype(np.float32)
    point_mask = rng.uniform(size=(2, n)) > 0.1
    contacts = rng.uniform(0, 0.3, (2, m, 3)).astype(np.float32)
    contacts[:, :5] = points[:, :5]  # on points
    contacts[:, 5:10] += 1.0  # far from every point
    forces = rng.uniform(0, 2, (2, m)).astype(np.float32)
    contact_mask = np.broadcast_to(np.arange(m) < 400, (2, m))
    kw = dict(radius=labels.PAPER_LABEL_RADIUS_M, exponent=exponent)
    want = jax.jit(jax.vmap(lambda *a: labels.distribute_forces(*a, **kw)))(points, point_mask, contacts, forces,
                                                                           contact_mask)
    if ON_GPU:
        got = jax.jit(jax.vmap(lambda *a: cuda_sweep.label_forces(*a, **kw)))(points, point_mask, contacts, forces,
                                                                             contact_mask)
    else:
        scenes = [cuda_sweep.host_label_forces(host_lib, points[b], point_mask[b], contacts[b], forces[b],
                                               contact_mask[b], **kw) for b in range(2)]
        got = (np.stack([s[0] for s in scenes]), np.stack([s[1] for s in scenes]))
    force, unassigned = (np.asarray(a) for a in want)
    np.testing.assert_allclose(np.asarray(got[0]), force, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got[1]), unassigned, rtol=1e-5)
    assert np.all(unassigned >= forces[:, 5:10].sum(-1) - 1e-5) and np.all((force > 0).sum(-1) > 500)
    np.testing.assert_allclose(force.sum(-1) + unassigned, forces[:, :400].sum(-1), rtol=1e-4)  # no force lost
    with pytest.raises(ValueError, match="20000 points and 1536 contacts need"):
        cuda_sweep.label_forces(np.zeros((20000, 3)), np.ones(20000, bool), contacts[0], forces[0], contact_mask[0],
                                **kw)
