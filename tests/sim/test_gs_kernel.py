"""The Pallas Gauss-Seidel sweep (SolverConfig.color_update="kernel") against the XLA sweep.

On the CPU the kernel runs in Pallas' interpret mode; its Triton lowering (what a GPU runs) is
checked by lowering for CUDA, which needs no GPU.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import gs_kernel
from vhr_jax.sim import validation as val
from vhr_jax.sim import xpbd
from vhr_jax.sim.colliders import GeomType

H = 1.0 / 60.0 / 8


def _irregular_sheet():
    """A sheet that is no grid: a disc triangulated from random points, one particle pinned."""
    rng = np.random.default_rng(3)
    ring = np.linspace(0, 2 * np.pi, 17)[:-1]
    pts = np.concatenate([0.2 * np.stack([np.cos(ring), np.sin(ring)], 1),
                          rng.uniform(-0.13, 0.13, (30, 2))])
    from scipy.spatial import Delaunay

    tri = Delaunay(pts).simplices
    mesh = trimesh.Trimesh(np.concatenate([pts, np.full((len(pts), 1), 0.4)], 1), tri, process=False)
    return cloth_lib.make_cloth(mesh, grasp_particles=[0], grasp_point=np.asarray(mesh.vertices)[0])


def _grid_sheet():
    mesh = cloth_lib.grid_mesh(0.4, 0.3, 7, 5, z=0.4)
    return cloth_lib.make_cloth(mesh, grasp_particles=[0, 6], grasp_point=np.asarray(mesh.vertices)[3])


def _larger_grid_sheet():
    """16 x 12 particles: colours of 79 stretch, 46 shear and 27 bend rows, so some colours run
    as whole chunks plus remainder pieces, or as several pieces and no whole chunk."""
    mesh = cloth_lib.grid_mesh(0.4, 0.3, 16, 12, z=0.4)
    return cloth_lib.make_cloth(mesh, grasp_particles=[0, 15], grasp_point=np.asarray(mesh.vertices)[7])


def test_colours_pad_to_whole_lanes_and_split_into_power_of_two_pieces():
    """The gown's colours (1,516 stretch, 818 shear, 704 bend rows at 1,024-row chunks and 128-row
    lanes) pad to 1,536 / 896 / 768, not to 2,048 / 1,024 / 1,024; every padded size splits into
    whole chunks and distinct power-of-two pieces that sum to it, none below the lane."""
    assert [gs_kernel.padded_rows(s, 1024, 128) for s in (1516, 818, 704)] == [1536, 896, 768]
    assert gs_kernel.color_pieces(1536, 1024) == (1, (512,))
    assert gs_kernel.color_pieces(896, 1024) == (0, (512, 256, 128))
    assert gs_kernel.padded_rows(5, 1024, 128) == 16 and gs_kernel.padded_rows(100, 1024, 128) == 128
    assert gs_kernel.padded_rows(100, 32, 128) == 128  # a lane above the chunk is the chunk
    for chunk, lane in ((16, 16), (64, 32), (1024, 128), (1024, 256)):
        for s in range(1, 3000, 7):
            sp = gs_kernel.padded_rows(s, chunk, lane)
            q, pieces = gs_kernel.color_pieces(sp, chunk)
            assert sp >= s and q * chunk + sum(pieces) == sp
            assert len(set(pieces)) == len(pieces) and all(p < chunk for p in pieces)
            if s > min(lane, chunk):
                assert sp - s < lane and all(p >= min(lane, chunk) for p in pieces)


@pytest.mark.parametrize("make", [_grid_sheet, _irregular_sheet, _larger_grid_sheet])
def test_one_kernel_sweep_equals_the_xla_sweep(make):
    """A sweep from a random displaced state with nonzero multipliers: the kernel's dx and
    multipliers equal the XLA scatter sweep on the cloth's own (unpadded) colour blocks."""
    model = make()
    w = model.inv_mass
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(model.rest_positions)
    dx = jnp.asarray(rng.normal(size=x0.shape) * 5e-3, jnp.float32)
    blocks = {name: xpbd._color_blocks(cs, w) for name, cs, _, _ in xpbd._sets(model)}
    xla_lams = {name: jnp.asarray(rng.normal(size=cs.colors.shape + shape) * 1e-6, jnp.float32)
                for name, cs, _, shape in xpbd._sets(model)}
    want_dx, want_lams = xpbd._solve_gauss_seidel(model, x0, dx, xla_lams, 1.0 / H**2, blocks)
    moved = float(jnp.abs(want_dx - dx).max())
    assert moved > 1e-3  # the sweep does real work on this state
    # Several chunks a colour; a chunk below the lane; colours of whole chunks plus remainder
    # pieces, or of pieces alone; one power-of-two piece a colour; both particle layouts.
    settings = [(16, 4, "components"), (32, 4, "components"), (64, 1, "components"), (128, 1, "components"),
                (1024, 4, "components"), (16, 4, "vec4"), (64, 1, "vec4"), (1024, 4, "vec4")]
    for chunk, warps, layout in settings:
        lane = 32 * warps
        packed, colors = xpbd._kernel_blocks(blocks, chunk, warps)
        lams = {}
        for name, _, n_lam in gs_kernel.KINDS:
            k, s = blocks[name].idx.shape[:2]
            lam = xla_lams[name].reshape(k, s, n_lam)
            sp = gs_kernel.padded_rows(s, chunk, lane)
            lam = jnp.pad(lam, [(0, 0), (0, sp - s), (0, 0)])
            lams[name] = lam.reshape(k * sp, n_lam).T
        sweep = jax.jit(functools.partial(gs_kernel.sweep, colors=colors, alpha_scale=1.0 / H**2, chunk=chunk,
                                           num_warps=warps, layout=layout))
        got_dx, got_lams = sweep(packed, x0=x0, dx=dx, lams=lams)
        np.testing.assert_allclose(np.asarray(got_dx), np.asarray(want_dx), atol=2e-5 * moved)  # float32 rounding through ~20 colours
        for name, _, n_lam in gs_kernel.KINDS:
            k, s = blocks[name].idx.shape[:2]
            sp = gs_kernel.padded_rows(s, chunk, lane)
            got = np.asarray(got_lams[name]).T.reshape(k, sp, n_lam)
            np.testing.assert_allclose(got[:, :s].reshape(want_lams[name].shape),
                                       np.asarray(want_lams[name]), rtol=1e-5,
                                       atol=1e-5 * float(jnp.abs(want_lams[name]).max()))
            assert not got[:, s:].any()  # padding rows keep zero multipliers


def test_a_sweep_from_zero_multipliers_needs_none():
    """``lams=None`` (a substep's only iteration): the kernel reads and writes no multipliers and
    gives the dx of the same sweep from all-zero multipliers, bit for bit, in both layouts."""
    model = _grid_sheet()
    rng = np.random.default_rng(1)
    x0 = jnp.asarray(model.rest_positions)
    dx = jnp.asarray(rng.normal(size=x0.shape) * 5e-3, jnp.float32)
    blocks = {name: xpbd._color_blocks(cs, model.inv_mass) for name, cs, _, _ in xpbd._sets(model)}
    for chunk, warps, layout in [(32, 4, "components"), (64, 1, "vec4")]:
        packed, colors = xpbd._kernel_blocks(blocks, chunk, warps)
        zeros = {name: jnp.zeros((n_lam, packed[name].rest.shape[0]), jnp.float32) for name, _, n_lam in gs_kernel.KINDS}
        sweep = functools.partial(gs_kernel.sweep, colors=colors, alpha_scale=1.0 / H**2, chunk=chunk,
                                  num_warps=warps, layout=layout)
        want_dx, want_lams = jax.jit(sweep)(packed, x0=x0, dx=dx, lams=zeros)
        got_dx, got_lams = jax.jit(lambda p, x, d: sweep(p, x0=x, dx=d, lams=None))(packed, x0, dx)
        assert got_lams is None and float(jnp.abs(want_lams["stretch"]).max()) > 0
        np.testing.assert_array_equal(np.asarray(got_dx), np.asarray(want_dx))
        assert float(jnp.abs(got_dx - dx).max()) > 1e-3


def _grasped_drape(tethers: bool = False):
    colliders = val.colliders_of([(GeomType.SPHERE, (0.0, 0.0, 0.3), (0.15, 0.0, 0.0))])
    mesh = cloth_lib.grid_mesh(0.4, 0.4, 9, 9, z=0.47)
    model = cloth_lib.make_cloth(mesh, grasp_particles=[0], grasp_point=np.asarray(mesh.vertices)[0], tethers=tethers)
    path = jnp.linspace(jnp.asarray(mesh.vertices[0], jnp.float32), jnp.array([-0.1, -0.1, 0.3]), 30)
    return model, colliders, path


#: One frame of the kernel sweep from the scatter sweep's own state: float32 rounding apart, the
#: same positions (a wrong sweep moves points by a correction's size, about 1e-3 m here).
ONE_FRAME_ATOL_M = 1e-5


def test_kernel_rollout_equals_the_scatter_rollout_and_vmaps():
    """Ten frames of a grasped cloth pulled over a sphere with friction, compared frame by frame:
    each frame of the kernel sweep, started from the scatter rollout's state at that frame,
    ends where the scatter frame ends, with the same contact forces. Free rollouts agree to 1e-7
    over the first frames only: on a GPU they part by 1.8 mm by frame 7 (float32 differences
    amplified by friction switching between static and kinetic, RESULTS.md), which a free
    comparison cannot tell from a wrong sweep. Under vmap (the kernel's grid) each scene equals
    its own run."""
    model, colliders, path = _grasped_drape()
    frames = 10
    configs = {u: xpbd.SolverConfig(substeps=8, color_update=u, kernel_rows=32) for u in ("scatter", "kernel")}
    components = xpbd.SolverConfig(substeps=8, color_update="kernel", kernel_rows=32, kernel_layout="components")

    def scatter_frames(state, targets):
        def body(s, target):
            new, contacts = xpbd.step(model, colliders, s, target, config=configs["scatter"])
            return new, (s, new, contacts)  # each frame's start, end and contacts
        return jax.lax.scan(body, state, targets)[1]

    state = xpbd.init_state(model, path[0])
    starts, ends, contacts = jax.jit(scatter_frames)(state, path[:frames])
    step = np.abs(np.asarray(ends.x) - np.asarray(starts.x)).max()
    assert step > 1e-3
    f0 = np.asarray(contacts.force)
    assert f0[-1].sum() > 0.01
    for config in (configs["kernel"], components):
        kernel_frame = jax.jit(jax.vmap(lambda s, t, config=config: xpbd.step(model, colliders, s, t, config=config)))
        k_ends, k_contacts = kernel_frame(starts, path[:frames])
        np.testing.assert_allclose(np.asarray(k_ends.x), np.asarray(ends.x), atol=ONE_FRAME_ATOL_M)
        np.testing.assert_allclose(np.asarray(k_ends.v), np.asarray(ends.v), atol=ONE_FRAME_ATOL_M / config.frame_dt)
        np.testing.assert_allclose(np.asarray(k_contacts.force).sum(-1), f0.sum(-1), rtol=1e-3)
    # Two iterations a substep carry the multipliers from the first into the second.
    twice = {u: dataclasses.replace(c, iterations=2) for u, c in configs.items()}
    first = jax.tree.map(lambda a: a[:3], starts)
    two = {u: jax.jit(jax.vmap(lambda s, t, c=c: xpbd.step(model, colliders, s, t, config=c)))(first, path[:3])[0]
           for u, c in twice.items()}
    np.testing.assert_allclose(np.asarray(two["kernel"].x), np.asarray(two["scatter"].x), atol=ONE_FRAME_ATOL_M)
    assert np.abs(np.asarray(two["scatter"].x) - np.asarray(ends.x[:3])).max() > 10 * ONE_FRAME_ATOL_M
    # Free rollouts, the first three frames.
    free = {u: val.run(model, colliders, path[0], 3, c, path=path[:3])[1] for u, c in configs.items()}
    np.testing.assert_allclose(np.asarray(free["kernel"].x), np.asarray(free["scatter"].x), atol=1e-7)

    config = xpbd.SolverConfig(substeps=8, color_update="kernel", kernel_rows=32)
    state = xpbd.init_state(model, path[0])
    shifts = jnp.array([[0.0, 0.0, 0.0], [0.03, -0.02, 0.01], [-0.02, 0.04, 0.02]])
    states = jax.vmap(lambda d: state.replace(x=state.x + d))(shifts)
    paths = path[None, :4] + shifts[:, None]
    run = jax.jit(lambda s, p: xpbd.rollout(model, colliders, s, p, config=config))
    batched = jax.jit(jax.vmap(lambda s, p: xpbd.rollout(model, colliders, s, p, config=config)))(states, paths)
    for b in range(3):
        one = run(jax.tree.map(lambda a: a[b], states), paths[b])
        np.testing.assert_allclose(np.asarray(batched[0].x[b]), np.asarray(one[0].x), atol=1e-6)
        np.testing.assert_allclose(np.asarray(batched[1].contacts.force[b]),
                                   np.asarray(one[1].contacts.force), rtol=1e-4, atol=1e-6)


def test_kernel_rollout_gradients_equal_the_scatter_gradients():
    """jax.grad through the kernel sweep (its backward pass is the XLA sweep's) equals jax.grad
    through the scatter sweep, wrt the stretch compliance and the gripper path."""
    model, colliders, path = _grasped_drape()
    frames = 4
    state = xpbd.init_state(model, path[0])

    def loss(update, log_scale, delta):
        config = xpbd.SolverConfig(substeps=4, color_update=update, kernel_rows=32)
        m = model.replace(stretch=model.stretch.replace(
            compliance=model.stretch.compliance * jnp.exp(log_scale)))
        final, out = xpbd.rollout(m, colliders, state, path[:frames] + delta, config=config)
        return jnp.sum(final.x[:, 2] ** 2) + jnp.sum(out.contacts.force)

    delta = jnp.zeros((frames, 3))
    grads = {u: jax.jit(jax.grad(functools.partial(loss, u), argnums=(0, 1)))(jnp.float32(2.0), delta)
             for u in ("scatter", "kernel")}
    g_s, g_k = grads["scatter"], grads["kernel"]
    assert abs(float(g_s[0])) > 1e-4 and float(jnp.abs(g_s[1]).max()) > 1e-2
    np.testing.assert_allclose(float(g_k[0]), float(g_s[0]), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(g_k[1]), np.asarray(g_s[1]), rtol=1e-3,
                               atol=1e-3 * float(jnp.abs(g_s[1]).max()))


def test_kernel_lowers_to_one_triton_call_per_substep_with_scenes_as_grid(monkeypatch):
    """What a GPU compiles: the sweep lowers (for CUDA, no GPU needed) to Triton custom calls,
    and under vmap over B scenes its grid is B programs."""
    monkeypatch.setattr(gs_kernel.jax, "default_backend", lambda: "gpu")
    model, colliders, path = _grasped_drape()
    state = xpbd.init_state(model, path[0])
    states = jax.tree.map(lambda a: jnp.stack([a] * 5), state)
    for layout in gs_kernel.LAYOUTS:
        config = xpbd.SolverConfig(substeps=4, color_update="kernel", kernel_rows=64, kernel_layout=layout)
        fn = jax.vmap(lambda s, p, config=config: xpbd.rollout(model, colliders, s, p, config=config))
        text = jax.jit(fn).trace(states, jnp.zeros((5, 2, 3))).lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("xla.gpu.triton") == 1  # one call inside the substep loop
        assert "grid_x = 5 : i32, grid_y = 1 : i32, grid_z = 1" in text


def test_kernel_needs_isometric_bending_and_valid_chunks():
    mesh = cloth_lib.grid_mesh(0.2, 0.2, 4, 4)
    model = cloth_lib.make_cloth(mesh, bending="dihedral")
    state = xpbd.init_state(model, jnp.zeros(3))
    with pytest.raises(ValueError, match="isometric"):
        xpbd.step(model, None, state, jnp.zeros(3), config=xpbd.SolverConfig(color_update="kernel"))
    with pytest.raises(ValueError, match="kernel_rows"):
        xpbd.SolverConfig(color_update="kernel", kernel_rows=100)
    for layout in ("vec3", "interleaved"):  # interleaved: removed, 1.58x slower than vec4 on an H200
        with pytest.raises(ValueError, match=r"kernel_layout must be one of \['components', 'vec4'\]"):
            xpbd.SolverConfig(color_update="kernel", kernel_layout=layout)
    with pytest.raises(ValueError, match="kernel_warps"):
        xpbd.SolverConfig(color_update="kernel", kernel_warps=3)
