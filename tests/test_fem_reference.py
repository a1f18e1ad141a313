"""The voxel finite-element reference (tests/fem_reference.py) against closed-form elasticity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse.linalg as sla

import contact_cases
import fem_contact as fc
import fem_reference as fem

MM = 1e-3


def _bar_mesh(shape, spacing, **frame):
    return fem.voxel_mesh(np.ones(shape, dtype=bool), spacing, **frame)


def _face(mesh, axis, end):
    """Nodes on the min (end=0) or max (end=1) face of a box mesh along ``axis``."""
    c = mesh.corners[:, axis]
    return c == (c.min() if end == 0 else c.max())


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# --- geometry -------------------------------------------------------------------------------------

def test_voxel_centres_corners_and_shared_nodes():
    spacing = np.array([1.0, 2.0, 3.0]) * MM
    origin = np.array([0.1, -0.2, 0.3])
    mask = np.zeros((4, 3, 2), dtype=bool)
    mask[2, 1, 0] = mask[3, 1, 0] = True  # two voxels sharing a face
    mesh = fem.voxel_mesh(mask, spacing, origin=origin)
    assert mesh.hexes.shape == (2, 8) and mesh.nodes.shape == (12, 3)
    for e, ijk in enumerate(mesh.voxels):
        centre = origin + spacing * ijk
        np.testing.assert_allclose(mesh.nodes[mesh.hexes[e]], centre + (fem.CORNERS - 0.5) * spacing,
                                   rtol=0, atol=1e-15)
    assert len(np.intersect1d(mesh.hexes[0], mesh.hexes[1])) == 4


def test_element_matrix_has_exactly_the_rigid_modes_as_null_space():
    ke = fem.hex_stiffness(np.array([1.0, 2.0, 1.5]) * MM, 0.3)
    eig = np.linalg.eigvalsh(ke)
    assert np.all(eig[:6] < 1e-12 * eig[-1]) and eig[6] > 1e-3 * eig[-1]
    assert np.allclose(ke, ke.T)


def test_coarsen_majority_and_shift():
    mask = np.zeros((4, 2, 2), dtype=bool)
    mask[0:2].reshape(-1)[:4] = True     # block 0: 4 of 8 -> kept
    mask[2:4].reshape(-1)[:3] = True     # block 1: 3 of 8 -> dropped
    coarse, spacing, shift = fem.coarsen(mask, 1 * MM)
    np.testing.assert_array_equal(coarse[:, 0, 0], [True, False])
    np.testing.assert_allclose(spacing, 2 * MM)
    # the coarse voxel's centre is the mean of its fine block's centres
    fine_centres = np.argwhere(np.ones((2, 2, 2))) * MM
    np.testing.assert_allclose(shift, fine_centres.mean(axis=0))
    odd, _, _ = fem.coarsen(np.ones((5, 3, 3), dtype=bool), MM)  # padded: last block half or less
    assert odd.shape == (3, 2, 2)


# --- 1. uniaxial stretch (uniform strain: exact for trilinear hexahedra) ------------------------

@pytest.mark.parametrize("axis, nu", [(0, 0.3), (1, 0.3), (2, 0.3), (0, 0.0)])
def test_uniaxial_stretch_with_rollers_is_exact(axis, nu):
    E, d = 12e3, 0.05 * MM
    shape = [3, 3, 3]
    shape[axis] = 7
    spacing = np.array([1.0, 2.0, 1.5]) * MM
    mesh = _bar_mesh(tuple(shape), spacing, origin=np.array([0.01, 0.02, -0.03]))
    lateral = [a for a in range(3) if a != axis]
    clamped = np.zeros((len(mesh.nodes), 3), dtype=bool)
    clamped[_face(mesh, axis, 0), axis] = True              # rollers on the min face
    low = (mesh.corners == mesh.corners.min(axis=0)).all(axis=1)
    clamped[low] = True                                     # one corner fully fixed
    edge_corner = mesh.corners.min(axis=0).copy()           # ... and its neighbour along the first
    edge_corner[lateral[0]] = mesh.corners[:, lateral[0]].max()
    second = (mesh.corners == edge_corner).all(axis=1)      # lateral axis held in the second one
    clamped[second, lateral[1]] = True
    prescribed = np.zeros_like(clamped)
    prescribed[_face(mesh, axis, 1), axis] = True
    u = np.zeros(3)
    u[axis] = d
    sol = fem.solve(mesh, youngs_modulus=E, poisson_ratio=nu, clamped=clamped, prescribed=prescribed,
                    displacement=u)
    length = shape[axis] * spacing[axis]
    area = np.prod([shape[a] * spacing[a] for a in lateral])
    assert sol.reaction[axis] == pytest.approx(E * area * d / length, rel=1e-6)
    assert sol.stiffness == pytest.approx(E * area / length, rel=1e-6)
    # and the field is the uniform one: strain d/L along the axis, -nu d/L across
    strain = d / length
    x = mesh.nodes - mesh.nodes[low][0]
    exact = -nu * strain * x
    exact[:, axis] = strain * x[:, axis]
    np.testing.assert_allclose(sol.displacement, exact, rtol=0, atol=1e-6 * d)


# --- 2. clamped stretch: lateral restraint --------------------------------------------------------

def test_fully_clamped_stretch_between_uniaxial_and_confined():
    E, nu, d = 10e3, 0.3, 0.01 * MM
    mesh = _bar_mesh((16, 4, 4), MM)
    sol = fem.solve(mesh, youngs_modulus=E, poisson_ratio=nu, clamped=_face(mesh, 0, 0),
                    prescribed=_face(mesh, 0, 1), displacement=[d, 0, 0])
    A, L = (4 * MM) ** 2, 16 * MM
    uniaxial = E * A / L
    confined = E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)) * A / L
    assert uniaxial * 1.001 < sol.stiffness < confined
    assert sol.reaction[1:] == pytest.approx([0, 0], abs=1e-9 * sol.reaction[0])  # symmetric bar


# --- 3. cantilever bending ------------------------------------------------------------------------

def _cantilever(mask, spacing, origin, *, nu, rigid_tip):
    mesh = fem.voxel_mesh(mask, spacing, origin=origin)
    tip = _face(mesh, 0, 1)
    if not rigid_tip:                     # only the sideways component: the tip may rotate
        tip = tip[:, None] & np.array([False, True, False])
    return fem.solve(mesh, youngs_modulus=10e3, poisson_ratio=nu, clamped=_face(mesh, 0, 0),
                     prescribed=tip, displacement=[0, 0.1 * MM, 0]).stiffness


# Coarse (3 voxels thick) vs fine (6): Q1 locking grows with nu, so the gap is wider at 0.45.
@pytest.mark.parametrize("nu, gap", [(0.3, 0.10), (0.45, 0.15)])
def test_cantilever_between_free_and_guided_and_converging(nu, gap):
    E, L, b = 10e3, 60 * MM, 6 * MM
    mask = np.ones((60, 6, 6), dtype=bool)
    EI_L3 = E * b**4 / 12 / L**3
    coarse, spacing, shift = fem.coarsen(mask, MM)
    for rigid_tip in (False, True):
        fine_k = _cantilever(mask, MM, None, nu=nu, rigid_tip=rigid_tip)
        coarse_k = _cantilever(coarse, spacing, shift, nu=nu, rigid_tip=rigid_tip)
        # nested meshes, same boundary data: the finer one has the lower energy, and it is close
        assert fine_k < coarse_k < (1 + gap) * fine_k
        if rigid_tip:   # guided tip: near 12EI/L^3 (shear flexibility vs Q1 bending stiffening)
            assert fine_k == pytest.approx(12 * EI_L3, rel=0.10)
        else:           # tip free to rotate: between free-tip and guided, near the free-tip value
            assert 3 * EI_L3 < fine_k < 12 * EI_L3
            assert fine_k < 1.10 * 3 * EI_L3
            free_k = fine_k
    assert free_k < fine_k / 3


# --- 4. linearity, materials ----------------------------------------------------------------------

def _block_problem():
    mask = np.ones((8, 6, 6), dtype=bool)
    mesh = fem.voxel_mesh(mask, MM)
    return mask, mesh, dict(poisson_ratio=0.4, clamped=_face(mesh, 0, 0), prescribed=_face(mesh, 0, 1))


def test_linear_in_displacement_and_modulus():
    rng = np.random.default_rng(7)
    _, mesh, bc = _block_problem()
    d = rng.normal(size=3) * 0.01 * MM
    one = fem.solve(mesh, youngs_modulus=5e3, displacement=d, **bc)
    two = fem.solve(mesh, youngs_modulus=5e3, displacement=2 * d, **bc)
    np.testing.assert_allclose(two.reaction, 2 * one.reaction, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(two.displacement, 2 * one.displacement, rtol=0, atol=1e-8 * np.abs(d).max())
    assert two.stiffness == pytest.approx(one.stiffness, rel=1e-8)
    stiff = fem.solve(mesh, youngs_modulus=10e3, displacement=d, **bc)
    assert stiff.stiffness == pytest.approx(2 * one.stiffness, rel=1e-8)
    per_element = fem.solve(mesh, youngs_modulus=np.full(len(mesh.hexes), 5e3), displacement=d, **bc)
    assert per_element.stiffness == pytest.approx(one.stiffness, rel=1e-10)


def test_stiff_inclusion_stiffens():
    mask, mesh, bc = _block_problem()
    soft = np.full(mask.shape, 5e3)
    hard = soft.copy()
    hard[3:5, 2:4, 2:4] = 50e3                       # mask-shaped modulus: a stiff core
    d = [0.01 * MM, 0, 0]
    k_soft = fem.solve(mesh, youngs_modulus=soft, displacement=d, **bc).stiffness
    k_hard = fem.solve(mesh, youngs_modulus=hard, displacement=d, **bc).stiffness
    assert k_soft * 1.01 < k_hard < 10 * k_soft


def test_amg_cg_matches_a_direct_solve():
    _, mesh, bc = _block_problem()
    E, d = 5e3, np.array([0.0, 0.0, 0.02 * MM])
    sol = fem.solve(mesh, youngs_modulus=E, displacement=d, **bc)
    K = fem.assemble(mesh, youngs_modulus=E, poisson_ratio=bc["poisson_ratio"]).tocsr()
    fixed = np.repeat(bc["clamped"] | bc["prescribed"], 3)
    u = np.zeros(K.shape[0])
    u[np.repeat(bc["prescribed"], 3)] = np.tile(d, bc["prescribed"].sum())
    u[~fixed] = sla.spsolve(K[~fixed][:, ~fixed].tocsc(), -(K[~fixed][:, fixed] @ u[fixed]))
    reaction = (K @ u).reshape(-1, 3)[bc["prescribed"]].sum(axis=0)
    np.testing.assert_allclose(sol.reaction, reaction, rtol=1e-7, atol=1e-9 * np.abs(reaction).max())
    assert sol.dofs == K.shape[0] and sol.iterations > 0 and sol.seconds > 0


# --- 5. bad input -------------------------------------------------------------------------------

def test_bad_mesh_input():
    box = np.ones((2, 2, 2), dtype=bool)
    with pytest.raises(ValueError, match="mask is empty"):
        fem.voxel_mesh(np.zeros((2, 2, 2), dtype=bool), MM)
    with pytest.raises(ValueError, match="3-D"):
        fem.voxel_mesh(np.ones((2, 2), dtype=bool), MM)
    with pytest.raises(ValueError, match="boolean"):
        fem.voxel_mesh(np.ones((2, 2, 2)), MM)
    with pytest.raises(ValueError, match="spacing"):
        fem.voxel_mesh(box, [MM, -MM, MM])
    with pytest.raises(ValueError, match="direction"):
        fem.voxel_mesh(box, MM, direction=np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="origin"):
        fem.voxel_mesh(box, MM, origin=[0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="factor"):
        fem.coarsen(box, MM, factor=0)
    with pytest.raises(ValueError, match="empty"):
        sparse = np.zeros((4, 4, 4), dtype=bool)
        sparse[0, 0, 0] = True
        fem.coarsen(sparse, MM)


def test_bad_solve_input():
    _, mesh, bc = _block_problem()
    n, m = len(mesh.nodes), len(mesh.hexes)
    good = dict(bc, youngs_modulus=5e3, displacement=[MM, 0, 0])

    def refused(match, **change):
        with pytest.raises(ValueError, match=match):
            fem.solve(mesh, **dict(good, **change))

    refused("youngs_modulus must be positive", youngs_modulus=0.0)
    refused("youngs_modulus must be positive", youngs_modulus=np.inf)
    refused("youngs_modulus must be positive", youngs_modulus=np.r_[np.full(m - 1, 5e3), np.nan])
    refused("youngs_modulus must be a scalar", youngs_modulus=np.full(m + 1, 5e3))
    refused("incompressible", poisson_ratio=0.5)
    refused("poisson_ratio", poisson_ratio=np.nan)
    refused("poisson_ratio", poisson_ratio=-0.2)
    refused("clamped must have shape", clamped=np.ones(n + 1, dtype=bool))
    refused("prescribed must be a boolean", prescribed=np.flatnonzero(bc["prescribed"]))
    refused("overlap", prescribed=bc["prescribed"] | bc["clamped"])
    refused("prescribed is empty", prescribed=np.zeros(n, dtype=bool))
    refused("nothing is clamped", clamped=np.zeros(n, dtype=bool))
    refused("displacement must be", displacement=[0.0, 0.0, 0.0])
    refused("displacement must be", displacement=[MM, 0.0])
    # rollers only (x held on one face, x pulled on the other): the body can slide and spin
    rollers = np.zeros((n, 3), dtype=bool)
    rollers[bc["clamped"], 0] = True
    pull = np.zeros((n, 3), dtype=bool)
    pull[bc["prescribed"], 0] = True
    refused("rigid-body motion free", clamped=rollers, prescribed=pull)
    # a second voxel block touching the first only along an edge hinges on it
    mask = np.zeros((4, 4, 2), dtype=bool)
    mask[:2, :2] = mask[2:, 2:] = True
    hinged = fem.voxel_mesh(mask, MM)
    with pytest.raises(ValueError, match="piece 2 of 2"):
        fem.solve(hinged, youngs_modulus=5e3, poisson_ratio=0.3, clamped=hinged.corners[:, 0] == 0,
                  prescribed=hinged.corners[:, 0] == 1, displacement=[MM, 0, 0])


# --- 6. frame: rotation and origin ----------------------------------------------------------------

def test_rotated_grid_gives_the_same_stiffness():
    rng = np.random.default_rng(3)
    R = _random_rotation(rng)
    origin = rng.normal(size=3) * 0.05
    mask = np.ones((10, 4, 3), dtype=bool)
    mask[5:, 2:, :] = False                                  # not symmetric, so rotations matter
    spacing = np.array([1.0, 1.5, 2.0]) * MM
    flat = fem.voxel_mesh(mask, spacing)
    turned = fem.voxel_mesh(mask, spacing, origin=origin, direction=R)
    np.testing.assert_allclose(turned.nodes, origin + flat.nodes @ R.T, rtol=0, atol=1e-15)
    d = np.array([0.3, -0.2, 0.5]) * 0.01 * MM
    bc = dict(youngs_modulus=8e3, poisson_ratio=0.35, clamped=_face(flat, 0, 0), prescribed=_face(flat, 0, 1))
    a = fem.solve(flat, displacement=d, **bc)
    b = fem.solve(turned, displacement=R @ d, **bc)
    assert b.stiffness == pytest.approx(a.stiffness, rel=1e-7)
    np.testing.assert_allclose(b.reaction, R @ a.reaction, rtol=0, atol=1e-7 * np.linalg.norm(a.reaction))
    np.testing.assert_allclose(b.displacement, a.displacement @ R.T, rtol=0, atol=1e-7 * np.linalg.norm(d))
    # and the same displacement un-rotated is a different load on the turned body
    c = fem.solve(turned, displacement=d, **bc)
    assert abs(c.stiffness - a.stiffness) > 1e-3 * a.stiffness


# --- the 100 x 20 x 20 mm beam the sim is compared with --------------------------------------------

@pytest.mark.slow
def test_soft_beam_1mm_and_coarsened():
    mask = np.ones((100, 20, 20), dtype=bool)
    coarse, spacing, shift = fem.coarsen(mask, MM)
    k = {}
    for name, (m, s, o) in {"fine": (mask, MM, None), "coarse": (coarse, spacing, shift)}.items():
        mesh = fem.voxel_mesh(m, s, origin=o)
        x, z = mesh.nodes[:, 0], mesh.nodes[:, 2]
        tip = np.hypot(x - x.max(), z - z.max()) <= 2.5 * MM + 1e-9
        sol = fem.solve(mesh, youngs_modulus=20e3, poisson_ratio=0.45, clamped=np.isclose(x, x.min()),
                        prescribed=tip, displacement=[0, 0, MM])
        k[name] = sol.stiffness
        print(f"{name}: {sol.dofs} dofs, {sol.iterations} CG iterations, {sol.seconds:.1f} s, "
              f"{sol.stiffness:.4f} N/m")
    EI_L3 = 20e3 * (20 * MM) ** 4 / 12 / (100 * MM) ** 3
    assert 3 * EI_L3 < k["fine"] < 12 * EI_L3
    assert k["coarse"] == pytest.approx(k["fine"], rel=0.10)


# --- 7. graded grids ------------------------------------------------------------------------------

def test_box_stiffnesses_are_hex_stiffness_for_any_box():
    rng = np.random.default_rng(11)
    sizes = rng.uniform(0.2, 4.0, size=(5, 3)) * MM
    R = _random_rotation(rng)
    many = fem.box_stiffnesses(sizes, 0.45, R)
    for size, k in zip(sizes, many):
        np.testing.assert_allclose(k, fem.hex_stiffness(size, 0.45, R), rtol=0, atol=1e-12 * np.abs(k).max())


def test_graded_mesh_with_even_edges_is_the_voxel_mesh():
    mask = np.ones((4, 3, 2), dtype=bool)
    mask[0, 0, 0] = False
    spacing = np.array([1.0, 2.0, 1.5]) * MM
    voxels = fem.voxel_mesh(mask, spacing)
    edges = [(np.arange(n + 1) - 0.5) * s for n, s in zip(mask.shape, spacing)]
    graded = fem.graded_mesh(edges, mask=mask)
    np.testing.assert_allclose(graded.nodes, voxels.nodes, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(graded.hexes, voxels.hexes)
    np.testing.assert_allclose(graded.origin, voxels.origin, rtol=0, atol=1e-15)
    a = fem.assemble(voxels, youngs_modulus=5e3, poisson_ratio=0.3)
    b = fem.assemble(graded, youngs_modulus=5e3, poisson_ratio=0.3)
    assert abs(a - b).max() <= 1e-10 * abs(a).max()


def test_graded_uniaxial_stretch_is_exact():
    # uniform strain is in the span of trilinear boxes of any sizes: the graded bar is exact too
    rng = np.random.default_rng(5)
    E, nu, d = 12e3, 0.3, 0.05 * MM
    edges = [np.concatenate([[0.0], np.cumsum(rng.uniform(0.3, 3.0, n))]) * MM for n in (9, 3, 4)]
    mesh = fem.graded_mesh(edges, origin=[0.01, 0.0, -0.02])
    c = mesh.corners
    clamped = np.zeros((len(c), 3), dtype=bool)
    clamped[c[:, 0] == 0, 0] = True
    clamped[(c[:, 0] == 0) & (c[:, 1] == 0) & (c[:, 2] == 0)] = True
    clamped[(c[:, 0] == 0) & (c[:, 1] == c[:, 1].max()) & (c[:, 2] == 0), 2] = True
    prescribed = np.zeros_like(clamped)
    prescribed[c[:, 0] == c[:, 0].max(), 0] = True
    sol = fem.solve(mesh, youngs_modulus=E, poisson_ratio=nu, clamped=clamped, prescribed=prescribed,
                    displacement=[d, 0, 0])
    length, area = edges[0][-1], edges[1][-1] * edges[2][-1]
    assert sol.reaction[0] == pytest.approx(E * area * d / length, rel=1e-6)
    x = mesh.nodes - mesh.nodes[(c == 0).all(axis=1)][0]
    exact = -nu * d / length * x
    exact[:, 0] = d / length * x[:, 0]
    np.testing.assert_allclose(sol.displacement, exact, rtol=0, atol=1e-6 * d)


def test_bad_graded_mesh_input():
    with pytest.raises(ValueError, match="strictly increasing"):
        fem.graded_mesh([[0, 1, 1], [0, 1], [0, 1]])
    with pytest.raises(ValueError, match="three"):
        fem.graded_mesh([[0, 1], [0, 1]])
    with pytest.raises(ValueError, match="grid's shape"):
        fem.graded_mesh([[0, 1, 2], [0, 1], [0, 1]], mask=np.ones((1, 1, 1), dtype=bool))


# --- 8. frictionless contact of a rigid sphere ----------------------------------------------------

def _pressed_block(shape, *, quarter: bool = False):
    """A block of 1 mm voxels on [0, X] x [0, Y] x [0, Z] mm, bottom clamped, to be pressed at the
    top centre; ``quarter``: only x, y >= the centre, with rollers on the two cut planes."""
    X, Y, Z = shape
    if quarter:
        mesh = fem.voxel_mesh(np.ones((X // 2, Y // 2, Z), dtype=bool), MM,
                              origin=np.array([X / 2 + 0.5, Y / 2 + 0.5, 0.5]) * MM)
    else:
        mesh = fem.voxel_mesh(np.ones(shape, dtype=bool), MM, origin=np.full(3, 0.5 * MM))
    clamped = np.zeros((len(mesh.nodes), 3), dtype=bool)
    clamped[mesh.corners[:, 2] == 0] = True
    if quarter:
        clamped[mesh.corners[:, 0] == 0, 0] = True
        clamped[mesh.corners[:, 1] == 0, 1] = True
    return mesh, clamped, np.array([X / 2, Y / 2, Z]) * MM


def _press(mesh, clamped, point, *, radius=4 * MM, depth=0.8 * MM, **options):
    options = dict(youngs_modulus=18e3, poisson_ratio=0.45, rtol=1e-10) | options
    return fc.solve_contact(mesh, clamped=clamped, centre=point + [0, 0, radius], radius=radius,
                            axis_direction=[0, 0, -1], depth=depth, **options)


def test_contact_on_a_quarter_with_rollers_is_the_whole_block():
    full = _press(*_pressed_block((12, 12, 6)))
    mesh, clamped, point = _pressed_block((12, 12, 6), quarter=True)
    quarter = _press(mesh, clamped, point)
    assert 4 * quarter.force == pytest.approx(full.force, rel=1e-6)
    assert full.reaction[:2] == pytest.approx([0, 0], abs=1e-6 * full.force)
    copies = np.where(mesh.corners[:, 0] == 0, 1, 2) * np.where(mesh.corners[:, 1] == 0, 1, 2)
    assert copies[quarter.active].sum() == full.active_count
    assert quarter.contact_radius == pytest.approx(full.contact_radius, rel=1e-12)
    assert 4 * quarter.contact_area == pytest.approx(full.contact_area, rel=1e-12)


def test_contact_reactions_are_normal_compressive_and_balanced():
    mesh, clamped, point = _pressed_block((12, 12, 6))
    radius, depth = 4 * MM, 0.8 * MM
    sol = _press(mesh, clamped, point, radius=radius, depth=depth)
    f = (fem.assemble(mesh, youngs_modulus=18e3, poisson_ratio=0.45) @ sol.displacement.ravel()).reshape(-1, 3)
    centre = point + [0, 0, radius - depth]
    normals = (mesh.nodes - centre) / np.linalg.norm(mesh.nodes - centre, axis=1, keepdims=True)
    scale = sol.normal_reaction.max()
    active = sol.active
    # frictionless: the force at a contact node is along the sphere's normal, pushing (no adhesion)
    tangential = f[active] - sol.normal_reaction[active, None] * normals[active]
    assert np.abs(tangential).max() <= 1e-6 * scale
    assert sol.normal_reaction[active].min() > 0
    np.testing.assert_allclose(sol.normal_reaction[active], np.einsum("ij,ij->i", f[active], normals[active]),
                               rtol=1e-12, atol=1e-12 * scale)
    # every other unclamped node is traction-free; the clamps hold what the sphere pushes
    free = ~active & ~clamped.any(axis=1)
    assert np.abs(f[free]).max() <= 1e-6 * scale
    np.testing.assert_allclose(f[clamped.all(axis=1)].sum(axis=0), -sol.reaction, rtol=0, atol=1e-6 * sol.force)
    # the rim the sphere overlaps at first was released (at least one more solve), nothing pulls
    # and nothing free sits inside the sphere; the contact nodes lie on its surface
    overlapped = fc.surface_nodes(mesh) & (np.linalg.norm(mesh.nodes - centre, axis=1) < radius)
    assert sol.solves >= 2 and sol.active_count < overlapped.sum() and not (active & ~overlapped).any()
    assert sol.max_penetration <= 1e-3 * depth
    # (n . u = gap exactly, so a contact node sits at sqrt(R^2 + slide^2) from the centre: on
    # the sphere but for the linearisation's second-order lift, 1.5 um here)
    u = sol.displacement[active]
    slide = u - np.einsum("ij,ij->i", u, normals[active])[:, None] * normals[active]
    moved = np.linalg.norm(mesh.nodes[active] + u - centre, axis=1)
    np.testing.assert_allclose(moved, np.sqrt(radius**2 + np.einsum("ij,ij->i", slide, slide)), rtol=1e-9)
    # the contact nodes slide: across the press they move, as no-slip ones would not
    lateral = np.hypot(*sol.displacement[active, :2].T)
    off_axis = np.hypot(*(mesh.nodes[active, :2] - point[:2]).T) > 0.5 * MM
    assert lateral[off_axis].min() > 1e-3 * depth


def test_contact_force_is_linear_in_the_modulus():
    block = _pressed_block((12, 12, 6), quarter=True)
    soft, stiff = _press(*block), _press(*block, youngs_modulus=2 * 18e3)
    assert stiff.force == pytest.approx(2 * soft.force, rel=1e-8)
    np.testing.assert_array_equal(stiff.active, soft.active)


def test_touching_centre_on_a_face_and_a_bump():
    mesh, _, point = _pressed_block((12, 12, 6))
    top = mesh.nodes[mesh.corners[:, 2] == mesh.corners[:, 2].max()]
    down = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(fc.touching_centre(top, point, 2 * down, 3 * MM), point + [0, 0, 3 * MM],
                               rtol=0, atol=1e-15)
    bump = np.vstack([top, point + [1 * MM, 0, 0.4 * MM]])          # a point standing proud
    centre = fc.touching_centre(bump, point, down, 3 * MM)
    assert np.linalg.norm(bump - centre, axis=1).min() == pytest.approx(3 * MM, rel=1e-12)
    assert centre[2] > point[2] + 3 * MM


def test_bad_contact_input():
    mesh, clamped, point = _pressed_block((6, 6, 3))
    good = dict(youngs_modulus=18e3, poisson_ratio=0.45, clamped=clamped, centre=point + [0, 0, 2 * MM],
                radius=2 * MM, axis_direction=[0, 0, -1], depth=0.5 * MM)

    def refused(match, **change):
        with pytest.raises(ValueError, match=match):
            fc.solve_contact(mesh, **(good | change))

    for radius in (0.0, -MM, np.nan, np.inf):
        refused("radius must be positive", radius=radius)
    for depth in (0.0, -MM, np.nan):
        refused("depth must be positive", depth=depth)
    refused("axis_direction must be a finite, non-zero", axis_direction=[0, 0, 0])
    refused("axis_direction must be", axis_direction=[0, 1])
    refused("centre must be", centre=[0.0, np.nan, 0.0])
    refused("overlaps no surface node", centre=point + [0, 0, 5 * MM])
    refused("overlaps no surface node", centre=point + [0, 0, 2 * MM], surface=np.zeros(len(mesh.nodes), dtype=bool))
    refused("surface must be a boolean", surface=np.ones(len(mesh.nodes)))
    refused("contact_points must be", contact_points=mesh.nodes[:-1])
    refused("normal must be", normal="vertical")
    refused("nothing is clamped", clamped=np.zeros(len(mesh.nodes), dtype=bool))
    refused("poisson_ratio", poisson_ratio=0.5)
    on_axis = clamped.copy()
    on_axis[np.argmin(np.linalg.norm(mesh.nodes - point, axis=1)), 2] = True   # held along the push
    refused("clamped along axes", clamped=on_axis)
    with pytest.raises(ValueError, match="direction must be"):
        fc.touching_centre(mesh.nodes, point, [0, 0, 0], MM)
    with pytest.raises(ValueError, match="nothing to touch"):
        fc.touching_centre(mesh.nodes, point + [1.0, 0, 0], [0, 0, -1], MM)


# --- 9. Hertz: a sphere on a (nearly) half-space --------------------------------------------------
#
# How big the block must be (axis normal, nu = 0.45, R = 8 mm, 1 mm deep, a = 2.8 mm; a cube of
# side L, bottom bonded, sides free; 1 mm cells under the sphere growing x1.3 outward):
# F / Hertz = 1.137 / 1.055 / 1.021 / 1.007 at L = 21 / 46 / 101 / 221 mm, about 1 + 2.3 mm / L,
# so L = 100 mm (35 contact radii) for 2 %. The 40 x 40 x 20 mm block of the palpation cases
# (sphere normal, selective) is 1.050 x Hertz at R = 5 mm, 1 mm deep. The mesh: 0.5 mm cells
# under the sphere change the force by 0.2 % at nu = 0.45 (full integration: 1.0211 -> 1.0196).

def _graded_edges(fine: float, extent: float, total: float, growth: float) -> np.ndarray:
    """0 ... >= ``total``: cells of ``fine`` up to ``extent``, then each ``growth`` times the last."""
    edges = list(np.arange(0.0, extent + fine / 2, fine))
    width = fine
    while edges[-1] < total:
        width *= growth
        edges.append(edges[-1] + width)
    return np.array(edges)


def _half_space(fine=1 * MM, growth=1.3, size=100 * MM):
    """A quarter of a cube of side ``2 size`` (rollers on the planes x = 0 and y = 0, bottom clamped),
    its top face at z = 0 pressed at the origin; cells of ``fine`` within 4.5 mm of the press."""
    lateral = _graded_edges(fine, 4.5 * MM, size, growth)
    vertical = _graded_edges(fine, 4.5 * MM, size, growth)
    mesh = fem.graded_mesh([lateral, lateral, vertical[-1] - vertical[::-1]], origin=[0, 0, -vertical[-1]])
    clamped = np.zeros((len(mesh.nodes), 3), dtype=bool)
    clamped[mesh.corners[:, 2] == 0] = True
    clamped[mesh.corners[:, 0] == 0, 0] = True
    clamped[mesh.corners[:, 1] == 0, 1] = True
    return mesh, clamped


def _hertz(E, nu, radius, depth):
    return 4 / 3 * E / (1 - nu**2) * np.sqrt(radius) * depth**1.5


def _press_half_space(mesh, clamped, *, nu, radius=8 * MM, depth=1 * MM, E=18e3, **options):
    sol = fc.solve_contact(mesh, youngs_modulus=E, poisson_ratio=nu, clamped=clamped, centre=[0, 0, radius],
                           radius=radius, axis_direction=[0, 0, -1], depth=depth, **options)
    return sol, 4 * sol.force / _hertz(E, nu, radius, depth)   # the whole body: four quarters


def test_hertz_and_johnson_with_the_axis_normal():
    """Hertz's own idealisation (held along the press, frictionless across it): the force, the
    contact radius, and the surface's radial displacement (Johnson, Contact Mechanics, eq. 3.41),
    which a bonded or sticking contact would not have (zero under the sphere)."""
    E, nu, radius, depth = 18e3, 0.3, 8 * MM, 1 * MM
    mesh, clamped = _half_space()
    sol, ratio = _press_half_space(mesh, clamped, nu=nu, normal="axis")
    a = np.sqrt(radius * depth)
    print(f"nu {nu}, axis normal: F / Hertz {ratio:.4f}, contact radius / sqrt(R d) "
          f"{sol.contact_radius / a:.3f}, {sol.dofs} dofs, {sol.seconds:.1f} s")
    assert ratio == pytest.approx(1.0, abs=0.04)
    assert abs(sol.contact_radius - a) <= 1 * MM and abs(2 * sol.area_radius - a) <= 1 * MM
    # radial displacement along the top face's x axis; p0 the peak pressure of the FE's force
    line = (mesh.corners[:, 2] == mesh.corners[:, 2].max()) & (mesh.corners[:, 1] == 0)
    r = mesh.nodes[line, 0]
    keep = (r >= 1 * MM) & (r <= 16 * MM)
    r, u_r = r[keep], sol.displacement[line, 0][keep]
    p0 = 3 * (4 * sol.force) / (2 * np.pi * a**2)
    inside = np.clip(1 - r**2 / a**2, 0, None) ** 1.5
    johnson = -(1 - 2 * nu) * (1 + nu) / (3 * E) * a**2 / r * p0 * (1 - inside)
    assert np.all(u_r < 0)                                   # inward, towards the axis
    np.testing.assert_allclose(u_r[r > a], johnson[r > a], rtol=0.15)
    np.testing.assert_allclose(u_r[r <= a], johnson[r <= a], rtol=0.20)


@pytest.mark.slow
@pytest.mark.parametrize("nu", [0.45, 0.49])
def test_hertz_at_tissue_poisson_ratios(nu):
    """Both normals, both quadratures: selective integration is within 3 % of Hertz (its 2 %
    block-size excess included) where full integration locks at nu = 0.49 (+11.7 % measured)."""
    mesh, clamped = _half_space()
    ratios = {}
    for normal, integration in [("axis", "full"), ("axis", "selective"), ("sphere", "selective")]:
        sol, ratios[normal, integration] = _press_half_space(mesh, clamped, nu=nu, normal=normal,
                                                             integration=integration)
        print(f"nu {nu}, {normal} normal, {integration}: F / Hertz {ratios[normal, integration]:.4f}, "
              f"contact radius {sol.contact_radius / MM:.2f} mm, {sol.active_count} nodes, "
              f"{sol.dofs} dofs, {sol.seconds:.1f} s")
        assert abs(sol.contact_radius - np.sqrt(8 * MM * 1 * MM)) <= 1 * MM
        assert sol.max_penetration <= 1e-3 * MM
    assert ratios["axis", "selective"] == pytest.approx(1.0, abs=0.03)
    # the sphere's own normal: its pressure pushes outward across the press too (r / R), and the
    # body resists less than the idealisation; by a/R = 0.35 it is a few per cent off Hertz
    assert ratios["sphere", "selective"] == pytest.approx(1.0, abs=0.06)
    assert ratios["sphere", "selective"] < ratios["axis", "selective"]
    if nu == 0.49:
        assert ratios["axis", "full"] > ratios["axis", "selective"] + 0.08   # volumetric locking
    else:
        assert ratios["axis", "full"] == pytest.approx(ratios["axis", "selective"], abs=0.05)


# --- 10. the palpation cases (tests/contact_cases.py) ---------------------------------------------

def _heart():
    heart = contact_cases.heart_wall()
    if heart is None:
        pytest.skip(f"real volume {contact_cases.MMWHS_1002} not found (set PALPATE_DATA)")
    return heart


def test_block_case_geometry_and_hold():
    case = contact_cases.block()
    volume = case.volume
    assert volume.mask.shape == (40, 40, 20) and volume.mask.all()
    centres = volume.index_to_physical(np.argwhere(volume.mask))
    np.testing.assert_allclose(centres.min(axis=0), 0.5 * MM)
    held = case.held_voxels(centres)
    np.testing.assert_array_equal(held, np.argwhere(volume.mask)[:, 2] == 0)   # the bottom layer
    np.testing.assert_allclose(case.press_point, [20 * MM, 20 * MM, 20 * MM])
    np.testing.assert_array_equal(case.press_direction, [0, 0, -1])
    np.testing.assert_allclose(case.sphere_start(5 * MM), [20 * MM, 20 * MM, 25 * MM], rtol=0, atol=1e-15)
    # the FE quarter covers x, y in [20, 40] mm, z in [0, 20] mm; bottom clamped, rollers on the cuts
    mesh = case.fem_mesh
    np.testing.assert_allclose(mesh.nodes.min(axis=0), [20 * MM, 20 * MM, 0], atol=1e-15)
    np.testing.assert_allclose(mesh.nodes.max(axis=0), [40 * MM, 40 * MM, 20 * MM], atol=1e-15)
    assert np.isclose(mesh.element_sizes().prod(axis=1).sum(), (20 * MM) ** 2 * 20 * MM, rtol=1e-12)
    bottom = mesh.corners[:, 2] == 0
    assert case.fem_clamped[bottom].all() and not case.fem_clamped[~bottom, 2].any()
    np.testing.assert_array_equal(case.fem_clamped[~bottom, 0], mesh.corners[~bottom, 0] == 0)
    with pytest.raises(ValueError, match="voxel_positions"):
        case.held_voxels(np.zeros(3))


@pytest.mark.slow
def test_heart_case_press_on_the_free_wall_and_hold():
    heart = _heart()
    volume, point, direction = heart.volume, heart.press_point, heart.press_direction
    assert np.linalg.norm(direction) == pytest.approx(1.0)
    centres = volume.index_to_physical(np.argwhere(volume.mask))
    # the press point is on the surface: voxels just inside it along the press, none just outside
    inside = np.rint(((point + 0.5 * MM * direction - volume.origin) @ volume.direction) / volume.spacing)
    outside = np.rint(((point - 0.5 * MM * direction - volume.origin) @ volume.direction) / volume.spacing)
    assert volume.mask[tuple(inside.astype(int))] and not volume.mask[tuple(outside.astype(int))]
    # ... mid-way along the long axis (the axis from the held base towards the apex), facing away
    # from the right ventricle (the free wall), pressed inward: towards the long axis
    held = heart.held_voxels(centres)
    assert 0.01 < held.mean() < 0.2
    base, rest = centres[held].mean(axis=0), centres[~held].mean(axis=0)
    axis = (rest - base) / np.linalg.norm(rest - base)
    rv_side = contact_cases.label_centre(600) - centres.mean(axis=0)
    assert (point - centres.mean(axis=0)) @ rv_side < 0
    assert abs(direction @ axis) < 0.5
    assert (centres.mean(axis=0) - point) @ direction > 10 * MM
    # the FE body: one piece, its base clamped, its contact points on the smooth surface near the press
    mesh = heart.fem_mesh
    assert heart.fem_clamped.all(axis=1).sum() > 100
    moved = np.linalg.norm(heart.fem_contact_points - mesh.nodes, axis=1)
    near = fc.surface_nodes(mesh) & (np.linalg.norm(mesh.nodes - point, axis=1) < 5 * MM)
    assert moved[near].max() < 2 * MM
    start = heart.sphere_start(5 * MM)
    distances = np.linalg.norm(heart.fem_contact_points[fc.surface_nodes(mesh)] - start, axis=1)
    assert distances.min() == pytest.approx(5 * MM, rel=1e-9)


def test_fem_force_is_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setattr(contact_cases, "CACHE", tmp_path)
    mesh, clamped, point = _pressed_block((8, 8, 4), quarter=True)
    volume = contact_cases.Volume(mask=np.ones((8, 8, 4), dtype=bool), spacing=np.full(3, MM),
                                  origin=np.full(3, 0.5 * MM), direction=np.eye(3))
    case = contact_cases.ContactCase(
        name="small block", volume=volume, press_point=point, press_direction=np.array([0.0, 0, -1]),
        fem_mesh=mesh, fem_clamped=clamped, fem_contact_points=None, symmetry=4, note="test",
        hold=lambda p: p[:, 2] < MM)
    first = case.fem_force(3 * MM, 0.5 * MM, 0.45)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    contact_cases.fem_force.cache_clear()
    second = case.fem_force(3 * MM, 0.5 * MM, 0.45)
    assert second is not first
    for field in dataclasses.fields(fc.ContactSolution):
        np.testing.assert_array_equal(getattr(second, field.name), getattr(first, field.name))
    # the whole block's totals from the quarter: four times its force, the rim nodes counted once
    direct = fc.solve_contact(mesh, youngs_modulus=contact_cases.YOUNGS_MODULUS, poisson_ratio=0.45,
                              clamped=clamped, centre=point + [0, 0, 3 * MM], radius=3 * MM,
                              axis_direction=[0, 0, -1], depth=0.5 * MM, integration=contact_cases.INTEGRATION)
    assert first.force == pytest.approx(4 * direct.force, rel=1e-12)
    assert first.contact_area == pytest.approx(4 * direct.contact_area, rel=1e-12)
    assert case.fem_force(3 * MM, 0.5 * MM, 0.49).force != first.force    # another key
    assert len(list(tmp_path.glob("*.npz"))) == 2


@pytest.mark.slow
def test_block_case_fe_is_converged_on_its_voxels():
    """The block's FE (0.5 mm cells under the sphere, selective integration) at its smallest
    contact (R = 3 mm, 1 mm deep, a = 1.7 mm) against full integration on the same mesh and both on
    the block's own 1 mm voxels (the quarter, which the rollers make the whole block exactly).
    Measured here, 1 / 0.5 mm cells: selective 46.4 / 50.5 mN, full 50.6 / 51.4 mN: on the case's
    mesh the two quadratures agree within 2 %; on the 1 mm voxels selective is 8 % low."""
    case = contact_cases.block()
    radius, depth = 3 * MM, 1 * MM
    voxels = _pressed_block((40, 40, 20), quarter=True)
    force = {}
    for integration in ("selective", "full"):
        on_mesh = fc.solve_contact(case.fem_mesh, youngs_modulus=contact_cases.YOUNGS_MODULUS, poisson_ratio=0.45,
                                   clamped=case.fem_clamped, centre=case.sphere_start(radius), radius=radius,
                                   axis_direction=case.press_direction, depth=depth, integration=integration)
        on_voxels = _press(*voxels, radius=radius, depth=depth, rtol=1e-8, integration=integration)
        force[integration] = 4 * on_mesh.force, 4 * on_voxels.force
        print(f"{integration}: {1e3 * force[integration][0]:.2f} mN on the case's mesh, "
              f"{1e3 * force[integration][1]:.2f} mN on the 1 mm voxels")
    assert case.fem_force(radius, depth, 0.45).force == pytest.approx(force["selective"][0], rel=1e-6)
    (low, low_voxels), (high, high_voxels) = force["selective"], force["full"]
    assert low_voxels < low and abs(high - low) < 0.03 * low
