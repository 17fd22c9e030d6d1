"""Collision spheres, self-collision pairs, the World, and the batched signed distances, checked
against the meshes themselves, analytic cases, coal (exact mesh distances through Pinocchio's
geometry model) and finite differences."""

import math

import numpy as np
import pytest
import torch

import difik
import difik.collision as C
from difik import errors
from difik.spheres import box_triangles, covers, fit_spheres, subdivide
from difik.urdf import example_robot_data_dir, quiet

ERD = example_robot_data_dir()
PANDA_SRDF = ERD / "panda_description" / "srdf" / "panda.srdf"


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


@pytest.fixture(scope="module")
def table_world():
    return (difik.World()
            .add_box("table", center=(0.5, 0, -0.03), size=(1.0, 1.2, 0.06))
            .add_box("post", center=(0.45, -0.35, 0.4), size=(0.08, 0.08, 0.8))
            .add_sphere("ball", center=(0.45, 0.3, 0.45), radius=0.08))


def surface_points(triangles, n, rng):
    """n points uniform (by area) on a triangle soup (barycentric sampling)."""
    area = 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                         triangles[:, 2] - triangles[:, 0]), axis=-1)
    i = rng.choice(len(triangles), n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    P = triangles[i]
    return P[:, 0] + u[:, None] * (P[:, 1] - P[:, 0]) + v[:, None] * (P[:, 2] - P[:, 0])


def inside_spheres(points, centres, radii):
    d = np.linalg.norm(points[:, None] - centres[None], axis=-1) - radii[None]
    return d.min(1) <= 1e-12


# --------------------------------------------------------------------------------------------
# Sphere fits
# --------------------------------------------------------------------------------------------


def test_panda_spheres_enclose_every_collision_mesh(panda):
    model = panda.collision
    rng = np.random.default_rng(0)
    assert model.links == ["panda_link0", "panda_link1", "panda_link2", "panda_link3",
                           "panda_link4", "panda_link5", "panda_link6", "panda_link7",
                           "panda_hand", "panda_leftfinger", "panda_rightfinger"]
    for link in model.links:
        c = model.centers[link].numpy()
        r = model.radii[link].numpy()
        assert 1 <= len(r) <= C.MAX_SPHERES and (r > 0).all()
        tris = np.concatenate([C.shape_triangles(s) for s in model.shapes[link]])
        pts = np.concatenate([surface_points(tris, 4000, rng), tris.reshape(-1, 3)])
        assert inside_spheres(pts, c, r).all(), link
        assert covers(subdivide(tris, 0.005), c, r).all(), link  # pieces, not only samples


def test_fit_is_tight_and_conservative_on_a_box():
    tris = box_triangles([0.3, 0.1, 0.05])
    c, r, delta = fit_spheres(tris, tolerance=0.01, max_spheres=16)
    assert len(r) <= 16
    assert covers(subdivide(tris, 0.01), c, r).all()
    # how far the union sticks out of the box along random directions (support functions)
    u = np.random.default_rng(1).normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    excess = (u @ c.T + r).max(1) - (u @ tris.reshape(-1, 3).T).max(1)
    assert excess.min() >= -1e-12 and excess.mean() < 0.015 and excess.max() < 2 * delta + 0.01


PRIMITIVES_URDF = """<robot name="prims">
  <link name="base"><collision><origin xyz="0 0 -0.05"/><geometry><box size="0.4 0.3 0.1"/>
  </geometry></collision></link>
  <link name="arm">
    <collision><origin xyz="0 0 0.2" rpy="0.3 0.2 0.1"/><geometry>
      <cylinder radius="0.04" length="0.4"/></geometry></collision>
    <collision><origin xyz="0 0 0.4"/><geometry><sphere radius="0.05"/></geometry></collision>
  </link>
  <link name="tool">
    <collision><origin xyz="0.05 0 0" rpy="0 1.57 0"/><geometry>
      <capsule radius="0.02" length="0.1"/></geometry></collision>
    <collision><origin xyz="0 0 0.02" rpy="0.5 0 0"/><geometry>
      <mesh filename="tet.stl" scale="1 2 1"/></geometry></collision>
  </link>
  <link name="marker"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="arm"/><child link="tool"/>
    <origin xyz="0 0 0.45"/><axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="j3" type="fixed"><parent link="tool"/><child link="marker"/></joint>
</robot>"""

TET = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.08, 0], [0, 0, 0.12]])


def write_primitives(tmp_path):
    lines = ["solid tet"]
    for a, b, c in [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]:
        lines += [" facet normal 0 0 0", "  outer loop"]
        lines += [f"   vertex {x} {y} {z}" for x, y, z in TET[[a, b, c]]]
        lines += ["  endloop", " endfacet"]
    (tmp_path / "tet.stl").write_text("\n".join(lines + ["endsolid tet"]))
    path = tmp_path / "prims.urdf"
    path.write_text(PRIMITIVES_URDF)
    return path


def test_primitives_are_covered(tmp_path):
    robot = difik.load(write_primitives(tmp_path))
    model = robot.collision
    assert model.links == ["base", "arm", "tool"]
    assert model.moving == {"base": False, "arm": True, "tool": True}
    rng = np.random.default_rng(2)

    def rot(rpy):
        from difik.urdf import rpy_to_matrix
        return rpy_to_matrix(rpy)

    # exact surfaces of the primitives (not their triangulations), in the link frames
    half = np.array([0.2, 0.15, 0.05])
    box = (rng.random((3000, 3)) * 2 - 1) * half
    k = rng.integers(0, 3, 3000)
    box[np.arange(3000), k] = np.where(rng.random(3000) < 0.5, -1, 1) * half[k]
    box += [0, 0, -0.05]
    a = rng.random(3000) * 2 * np.pi
    z = (rng.random(3000) - 0.5) * 0.4
    cyl = np.stack([0.04 * np.cos(a), 0.04 * np.sin(a), z], 1)
    cap = np.stack([np.sqrt(rng.random(1000)) * 0.04 * np.cos(a[:1000]),
                    np.sqrt(rng.random(1000)) * 0.04 * np.sin(a[:1000]),
                    np.where(rng.random(1000) < 0.5, -0.2, 0.2)], 1)  # the end discs
    cyl = np.concatenate([cyl, cap]) @ rot([0.3, 0.2, 0.1]).T + [0, 0, 0.2]
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ball = 0.05 * u + [0, 0, 0.4]
    # capsule: points within its radius of the segment, on its surface
    t = (rng.random(2000) - 0.5) * 0.1
    seg = np.stack([np.zeros(2000), np.zeros(2000), t], 1) + 0.02 * u
    capsule = seg @ rot([0, 1.57, 0]).T + [0.05, 0, 0]
    tet = C.shape_triangles(model.shapes["tool"][1])  # scaled, rotated, moved by the URDF
    corners = (TET * [1, 2, 1]) @ rot([0.5, 0, 0]).T + [0, 0, 0.02]
    assert len(tet) == 4 and np.abs(tet.reshape(-1, 1, 3) - corners).sum(-1).min(1).max() < 1e-6
    cases = {"base": box, "arm": np.concatenate([cyl, ball]),
             "tool": np.concatenate([capsule, surface_points(tet, 2000, rng)])}
    for link, pts in cases.items():
        assert inside_spheres(pts, model.centers[link].numpy(), model.radii[link].numpy()).all()
    # the URDF sphere is kept exactly
    c, r = model.centers["arm"].numpy(), model.radii["arm"].numpy()
    assert np.any(np.all(np.isclose(c, [0, 0, 0.4]), 1) & np.isclose(r, 0.05))


def test_missing_mesh_names_the_file(tmp_path):
    path = tmp_path / "prims.urdf"
    path.write_text(PRIMITIVES_URDF)  # no tet.stl beside it
    with pytest.raises(errors.CollisionFileNotFoundError, match="tet.stl"):
        difik.load(path).collision


def test_robot_without_geometry_has_nothing_to_check(robots):
    robot = robots("planar_2r")
    q = robot.sample(4)
    assert robot.collision.links == []
    with pytest.raises(errors.MissingCollisionGeometryError, match="link1"):
        C.distances(robot, q, world=difik.World().add_sphere("b", (0, 0, 0), 0.1))
    d = C.distances(robot, q, self_collision=False)  # nothing asked: nothing checked
    assert d.values.shape == (4, 0) and torch.isinf(d.min).all()


# --------------------------------------------------------------------------------------------
# Posing
# --------------------------------------------------------------------------------------------


def test_links_off_the_chain_are_posed_like_pinocchio(panda):
    """The Panda's fingers are no coordinates of the 7-dof chain: held at zero, on the hand."""
    import pinocchio as pin

    model = panda.collision
    assert model.anchor["panda_leftfinger"] == "panda_hand"
    ref = difik.reference.Reference(panda)
    q = panda.sample(5, generator=torch.Generator().manual_seed(3))
    X = model.sphere_positions(q)
    link = model.sphere_link.numpy()
    for k in range(5):
        pin.framesForwardKinematics(ref.model, ref.data, ref.q_pin(q[k].numpy()))
        for name in ("panda_link3", "panda_hand", "panda_leftfinger", "panda_rightfinger"):
            M = ref.data.oMf[ref.model.getFrameId(name, pin.FrameType.BODY)]
            expect = model.centers[name].numpy() @ M.rotation.T + M.translation
            got = X[k, link == model.link_index(name)].numpy()
            assert np.abs(got - expect).max() < 1e-12


def test_sphere_positions_batch_shapes_and_dtypes(panda):
    model = panda.collision
    S = model.num_spheres
    q = panda.sample(6).reshape(3, 1, 2, 7)
    assert model.sphere_positions(q).shape == (3, 1, 2, S, 3)
    assert model.sphere_positions(q[0, 0, 0]).shape == (S, 3)
    assert C.min_distance(panda, q).shape == (3, 1, 2)
    assert C.min_distance(panda, q[0, 0, 0]).shape == ()
    r32 = panda.to(dtype=torch.float32)
    d32 = C.min_distance(r32, q.float())
    assert d32.dtype == torch.float32
    assert torch.allclose(d32.double(), C.min_distance(panda, q), atol=1e-5)
    assert torch.equal(r32.collision.centers["panda_link3"],
                       model.centers["panda_link3"].float())  # the fit is reused, in float32


def test_collision_property_is_cached(panda):
    assert panda.collision is panda.collision


# --------------------------------------------------------------------------------------------
# Signed distances: analytic cases
# --------------------------------------------------------------------------------------------


def sdf(world, points):
    return world.signed_distance(torch.as_tensor(points, dtype=torch.float64))


def test_box_signed_distance_inside_outside_edge_corner():
    R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64).numpy()
    w = difik.World().add_box("b", center=(1, 2, 3), size=(0.4, 0.2, 0.6), rotation=R)
    # box axes: its x along base y, its y along base -x; half sizes 0.2, 0.1, 0.3
    pts = [[1, 2, 3],  # centre: depth of the nearest face (0.1)
           [1, 2, 3.5],  # above the top face: 0.2
           [1.15, 2, 3],  # 0.15 along base x = -box y: outside by 0.05
           [1.1 + 0.3, 2.2 + 0.4, 3],  # beyond an edge: (0.3, 0.4) -> 0.5
           [1.1 + 0.1, 2.2 + 0.2, 3.3 + 0.2],  # beyond a corner: sqrt(.01 + .04 + .04)
           [1.05, 2, 3.25]]  # inside, 0.05 below the top and 0.05 from a side face
    d = sdf(w, pts)[:, 0]
    expect = [-0.1, 0.2, 0.05, 0.5, math.sqrt(0.09), -0.05]
    assert torch.allclose(d, torch.tensor(expect, dtype=torch.float64), atol=1e-12)


def test_sphere_capsule_halfspace_points_distances():
    cloud = np.random.default_rng(4).random((3000, 3))
    w = (difik.World()
         .add_sphere("ball", center=(0, 0, 1), radius=0.5)
         .add_capsule("rod", p0=(0, 0, 0), p1=(1, 0, 0), radius=0.1)
         .add_capsule("dot", p0=(0, 2, 0), p1=(0, 2, 0), radius=0.2)
         .add_halfspace("floor", normal=(0, 0, 2), offset=-1.0)  # z <= -0.5 is solid
         .add_points("cloud", cloud, radius=0.01))
    x = np.array([[0, 0, 2.0], [0.5, 0.3, 0], [-0.3, 0.4, 0], [0, 2, 1], [0, 0, -1]])
    d = sdf(w, x).numpy()
    assert w.names == ["ball", "rod", "dot", "floor", "cloud"]
    assert np.allclose(d[:, 0], np.linalg.norm(x - [0, 0, 1], axis=1) - 0.5)
    assert np.allclose(d[1, 1], 0.3 - 0.1) and np.allclose(d[2, 1], 0.5 - 0.1)
    assert np.allclose(d[3, 2], 1 - 0.2)
    assert np.allclose(d[:, 3], x[:, 2] + 0.5)
    brute = np.linalg.norm(x[:, None] - cloud[None], axis=-1).min(1) - 0.01
    assert np.allclose(d[:, 4], brute)


def test_points_search_in_chunks(monkeypatch):
    import difik.world as W

    cloud = np.random.default_rng(5).random((500, 3))
    w = difik.World().add_points("cloud", cloud, radius=0.0)
    x = torch.rand(7, 9, 3, dtype=torch.float64)
    full = w.signed_distance(x)
    monkeypatch.setattr(W, "POINTS_CHUNK", 1000)  # two rows per chunk
    w2 = difik.World().add_points("cloud", cloud, radius=0.0)
    assert torch.allclose(w2.signed_distance(x), full)
    brute = torch.cdist(x.reshape(-1, 3), torch.as_tensor(cloud)).min(1).values
    assert torch.allclose(full.reshape(-1), brute, atol=1e-12)


def test_signed_distance_gradients_are_finite_and_match_finite_differences():
    R = np.linalg.qr(np.random.default_rng(6).normal(size=(3, 3)))[0]
    R = R * np.sign(np.linalg.det(R))
    w = (difik.World()
         .add_box("b", center=(0.1, 0.2, 0.3), size=(0.3, 0.2, 0.1), rotation=R)
         .add_sphere("s", center=(0, 0, 0), radius=0.2)
         .add_capsule("c", p0=(0, 0, 0), p1=(0, 0.5, 0.5), radius=0.05)
         .add_halfspace("h", normal=(1, 1, 0), offset=0.1)
         .add_points("p", np.random.default_rng(7).random((50, 3)), radius=0.02))
    x = torch.rand(20, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: w.signed_distance(y), (x,), atol=1e-6)
    # at the singular points (a sphere's centre, on a capsule's axis, a box's centre) the
    # gradient stays finite
    y = torch.tensor([[0, 0, 0], [0, 0.25, 0.25], [0.1, 0.2, 0.3]], dtype=torch.float64,
                     requires_grad=True)
    w.signed_distance(y).sum().backward()
    assert torch.isfinite(y.grad).all()


def _every_kind_world():
    R = np.linalg.qr(np.random.default_rng(16).normal(size=(3, 3)))[0]
    R = R * np.sign(np.linalg.det(R))
    return (difik.World()
            .add_box("b", center=(0.1, 0.2, 0.3), size=(0.3, 0.2, 0.1), rotation=R)
            .add_sphere("s", center=(0, 0, 0), radius=0.2)
            .add_capsule("c", p0=(0, 0, 0), p1=(0, 0.5, 0.5), radius=0.05)
            .add_capsule("dot", p0=(0.3, 0, 0), p1=(0.3, 0, 0), radius=0.05)
            .add_halfspace("h", normal=(1, 1, 0), offset=0.1)
            .add_points("p", np.random.default_rng(17).random((50, 3)), radius=0.02)
            .add_box("b2", center=(-0.2, 0, 0), size=(0.1, 0.1, 0.1)))


def test_numpy_fields_match_the_torch_fields_and_their_gradients():
    """The CPU IK's numpy twin of World.signed_distance: values and unit gradients against the
    torch fields and autograd, every kind, inside and outside; one obstacle at a time too."""
    w = _every_kind_world()
    x = torch.as_tensor(np.random.default_rng(18).normal(size=(400, 3)) * 0.4,
                        dtype=torch.float64).requires_grad_(True)
    d = w.signed_distance(x)
    g = torch.stack([torch.autograd.grad(d[:, k].sum(), x, retain_graph=True)[0]
                     for k in range(d.shape[1])], 1)
    dn, gn = w.signed_distance_numpy(x.detach().numpy(), gradient=True)
    assert np.allclose(dn, d.detach().numpy(), rtol=0, atol=1e-12)
    assert np.allclose(gn, g.numpy(), rtol=0, atol=1e-12)
    assert np.array_equal(w.signed_distance_numpy(x.detach().numpy()), dn)
    which = np.random.default_rng(19).integers(0, len(w), 400)
    one = w.signed_distance_numpy_one(x.detach().numpy(), which)
    assert np.allclose(one, dn[np.arange(400), which], rtol=0, atol=1e-15)
    with pytest.raises(errors.ShapeError):
        w.signed_distance_numpy(np.zeros((4, 2)))


def test_casadi_fields_match_the_torch_fields_and_their_gradients():
    """The IPOPT constraints' twin: CasADi expressions of the same fields (a point cloud as one
    row per point, whose least entry is the distance), values and derivatives."""
    import casadi as ca

    w = _every_kind_world()
    x = np.random.default_rng(20).normal(size=(60, 3)) * 0.4
    sym = ca.SX.sym("x", 3, 1)
    exprs = w.signed_distance_casadi(sym)
    assert len(exprs) == len(w) and exprs[5].shape == (50, 1)
    mins = ca.vertcat(*[ca.mmin(e) for e in exprs])
    f = ca.Function("f", [sym], [mins, ca.jacobian(mins, sym)])
    xt = torch.tensor(x, requires_grad=True)
    d = w.signed_distance(xt)
    g = torch.stack([torch.autograd.grad(d[:, k].sum(), xt, retain_graph=True)[0]
                     for k in range(d.shape[1])], 1)
    for i in range(len(x)):
        v, J = f(x[i])
        assert np.allclose(np.asarray(v).ravel(), d[i].detach().numpy(), atol=1e-12)
        assert np.allclose(np.asarray(J), g[i].numpy(), atol=1e-9)
    # finite derivatives where a square root's argument vanishes (a ball's centre, a box's
    # inside, a capsule's axis)
    J0 = np.asarray(f(np.array([0.0, 0.0, 0.0]))[1])
    assert np.isfinite(J0).all()
    # columns of points at once
    X = ca.SX.sym("X", 3, 4)
    assert w.signed_distance_casadi(X)[0].shape == (1, 4)


# --------------------------------------------------------------------------------------------
# Robot distances
# --------------------------------------------------------------------------------------------

BALLS_URDF = """<robot name="balls">
  <link name="base"/>
  <link name="a"><collision><geometry><sphere radius="0.1"/></geometry></collision></link>
  <link name="b"><collision><geometry><sphere radius="0.05"/></geometry></collision></link>
  <joint name="ja" type="prismatic"><parent link="base"/><child link="a"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="jb" type="prismatic"><parent link="base"/><child link="b"/><axis xyz="0 1 0"/>
    <origin xyz="0 0 0.5"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
</robot>"""


def test_exact_spheres_give_analytic_robot_distances():
    robot = difik.load(BALLS_URDF)
    w = (difik.World().add_box("wall", center=(1, 0, 0), size=(0.2, 4, 4))
         .add_halfspace("floor", normal=(0, 0, 1), offset=-0.3))
    q = torch.tensor([[0.0, 0.0], [0.5, 1.0], [0.95, 0.0]], dtype=torch.float64)
    res = C.distances(robot, q, world=w, self_collision=[("a", "b")])
    assert res.pairs == [("a", "b"), ("a", "wall"), ("b", "wall"), ("a", "floor"),
                         ("b", "floor")]
    a = torch.stack([q[:, 0], 0 * q[:, 0], 0 * q[:, 0]], 1)
    b = torch.stack([0 * q[:, 0], q[:, 1], 0.5 + 0 * q[:, 0]], 1)
    expect = torch.stack([(a - b).norm(dim=1) - 0.15, 0.9 - a[:, 0] - 0.1,
                          torch.full((3,), 0.9 - 0.05, dtype=torch.float64),
                          torch.full((3,), 0.3 - 0.1, dtype=torch.float64),
                          torch.full((3,), 0.8 - 0.05, dtype=torch.float64)], 1)
    assert torch.allclose(res.values, expect, atol=1e-12)
    assert res.closest_pair[2] == ("a", "wall") and res.min[2] < 0  # a penetrates the wall
    assert torch.allclose(res["b", "a"], expect[:, 0])
    assert bool(res.is_world.tolist() == [False, True, True, True, True])


def test_min_distance_gradient_matches_finite_differences(panda, table_world):
    q = panda.sample(6, generator=torch.Generator().manual_seed(8)).requires_grad_(True)

    def f(x):
        return C.distances(panda, x, world=table_world).values

    assert torch.autograd.gradcheck(f, (q,), eps=1e-7, atol=1e-6)
    d = C.min_distance(panda, q, world=table_world)
    g, = torch.autograd.grad(d.sum(), q)
    assert torch.isfinite(g).all() and (g.abs().sum(1) > 0).all()


def test_fixed_links_are_left_out_of_world_checks_by_default(panda):
    w = difik.World().add_box("table", center=(0, 0, -0.03), size=(1, 1, 0.1))  # cuts link0
    q = torch.zeros(7, dtype=torch.float64)
    res = C.distances(panda, q, world=w, self_collision=False)
    assert all(link != "panda_link0" for link, _ in res.pairs)
    res = C.distances(panda, q, world=w, self_collision=False, include_fixed_links=True)
    assert res["panda_link0", "table"] < 0


def coal_world(robot, world):
    import coal
    import pinocchio as pin

    ref = difik.reference.Reference(robot)
    with quiet():
        geom = pin.buildGeomFromUrdfString(ref.model, robot.urdf, pin.COLLISION,
                                           package_dirs=[str(ERD.parent.parent)])
    n = geom.ngeoms
    obstacles = []
    for o in world:
        shape = (coal.Box(*o.size) if isinstance(o, difik.world.Box) else coal.Sphere(o.radius))
        R = o.rotation if isinstance(o, difik.world.Box) else np.eye(3)
        obstacles.append(geom.addGeometryObject(
            pin.GeometryObject(o.name, 0, 0, pin.SE3(R, o.center), shape)))
    for g in range(n):
        if ref.model.frames[geom.geometryObjects[g].parentFrame].name != "panda_link0":
            for o in obstacles:
                geom.addCollisionPair(pin.CollisionPair(g, o))
    return ref, geom


def coal_min_distances(ref, geom, q):
    import pinocchio as pin

    data, gdata = ref.model.createData(), pin.GeometryData(geom)
    out = []
    for qi in q:
        pin.computeDistances(ref.model, data, geom, gdata, ref.q_pin(qi))
        out.append(min(r.min_distance for r in gdata.distanceResults))
    return np.array(out)


def test_world_distances_are_conservative_and_tight_against_coal(panda, table_world):
    ref, geom = coal_world(panda, table_world)
    q = panda.sample(60, generator=torch.Generator().manual_seed(9))
    exact = coal_min_distances(ref, geom, q.numpy())
    ours = C.min_distance(panda, q, world=table_world, self_collision=False).numpy()
    free = exact >= 0
    assert free.sum() > 40
    assert (ours[free] <= exact[free] + 1e-9).all()  # spheres contain the meshes
    assert np.median(exact[free] - ours[free]) < 0.02 and (exact - ours)[free].max() < 0.05
    # in penetration coal reports each triangle's own depth, the spheres their centres' depth
    # plus the radius: not comparable, but every collision is flagged
    assert (ours[~free] < 0).all()


def test_self_collisions_coal_finds_are_flagged(panda):
    import pinocchio as pin

    ref = difik.reference.Reference(panda)
    with quiet():
        geom = pin.buildGeomFromUrdfString(ref.model, panda.urdf, pin.COLLISION,
                                           package_dirs=[str(ERD.parent.parent)])
    geom.addAllCollisionPairs()
    pin.removeCollisionPairs(ref.model, geom, str(PANDA_SRDF))
    data, gdata = ref.model.createData(), pin.GeometryData(geom)
    q = panda.sample(3000, generator=torch.Generator().manual_seed(10))
    hit = np.array([pin.computeCollisions(ref.model, data, geom, gdata, ref.q_pin(qi), True)
                    for qi in q.numpy()])
    assert 60 < hit.sum() < 300  # ~4.4% of uniform configurations
    d = C.min_distance(panda, q).numpy()
    assert (d[hit] <= 0).mean() >= 0.99
    # and where coal is free, the distance of the pairs difik checks is no larger than coal's
    free = np.flatnonzero(~hit)[:30]
    exact = []
    for qi in q[free].numpy():
        pin.computeDistances(ref.model, data, geom, gdata, ref.q_pin(qi))
        exact.append(min(r.min_distance for r in gdata.distanceResults))
    assert (d[free] <= np.array(exact) + 1e-9).all()


# --------------------------------------------------------------------------------------------
# Pairs and SRDF
# --------------------------------------------------------------------------------------------


def test_panda_pairs_after_each_filter(panda):
    sp = C.self_pairs(panda)
    assert sp.srdf == str(PANDA_SRDF)
    counts = sp.counts
    assert counts["all"] == 55 and counts["after_adjacent"] == 39
    assert counts["after_disabled"] == 20  # the 20 link pairs of coal's 44 geometry pairs
    assert counts["after_always"] == len(sp.pairs) == len(C.pairs(panda))
    adjacent = {frozenset(p) for p in sp.adjacent}
    assert frozenset(("panda_link3", "panda_link4")) in adjacent  # parent and child
    assert frozenset(("panda_link7", "panda_hand")) in adjacent  # through fixed panda_link8
    assert frozenset(("panda_leftfinger", "panda_rightfinger")) in adjacent  # rigid on a chain
    assert not adjacent & {frozenset(p) for p in sp.pairs}


def test_srdf_found_given_as_text_or_path_and_refused():
    assert C.find_srdf(difik.load("ur5")).name == "ur5.srdf"
    assert C.find_srdf(difik.load("talos_left_arm")).name == "talos.srdf"
    text = PANDA_SRDF.read_text()
    pairs = C.parse_srdf(text)
    assert ("panda_link0", "panda_link1") in pairs and len(pairs) == 35
    assert C.parse_srdf(PANDA_SRDF) == pairs
    with pytest.raises(errors.InvalidArgumentError, match="SRDF"):
        C.parse_srdf("<robot><disable_collisions")
    with pytest.raises(errors.CollisionFileNotFoundError, match="nope.srdf"):
        C.parse_srdf("/nope.srdf")


def test_srdf_argument_changes_the_pairs(panda):
    none = C.self_pairs(panda, srdf=False, samples=0)
    assert none.srdf is None and none.disabled == [] and len(none.pairs) == 39
    mine = '<robot name="panda"><disable_collisions link1="panda_link5" link2="panda_link0"/>' \
           '</robot>'
    sp = C.self_pairs(panda, srdf=mine, samples=0)
    assert sp.disabled == [("panda_link0", "panda_link5")] and len(sp.pairs) == 38
    res = C.distances(panda, panda.sample(2), self_collision=sp.pairs)
    assert res.pairs == sp.pairs
    with pytest.raises(errors.UnknownLinkError, match="panda_link3"):
        C.distances(panda, panda.sample(2), self_collision=[("panda_link3", "nope")])


def test_pairs_never_seen_in_contact_stay_checked(tmp_path):
    """Regression (the sampled "never in contact" filter): 500 random configurations never
    bring the base and the tool together, but nothing proves they cannot meet, so the pair is
    checked; the sample only reports it."""
    robot = difik.load(write_primitives(tmp_path))
    sp = C.self_pairs(robot, samples=500)
    assert sp.counts == {"all": 3, "after_adjacent": 1, "after_disabled": 1,
                         "after_out_of_reach": 1, "after_always": 1}
    assert sp.never == [("base", "tool")] and sp.pairs == [("base", "tool")]
    assert sp.out_of_reach == [] and sp.reach == C.PAIR_REACH
    # and they do come within reach: the arm swung down puts the tool beside the base
    q = torch.tensor([2.0, 0.0], dtype=torch.float64)
    assert float(C.distances(robot, q).min) < 0.2


def test_reach_bounds_are_lower_bounds_and_prove_far_pairs(tmp_path):
    """reach_bounds never exceeds a sampled distance (it is a bound over every configuration),
    and a pair it proves out of reach is left out; pairs that can meet are never proven."""
    robot = difik.load(write_primitives(tmp_path))
    far = PRIMITIVES_URDF.replace('<origin xyz="0 0 0.45"/>', '<origin xyz="0 0 1.5"/>')
    path = tmp_path / "far.urdf"
    path.write_text(far)
    far_robot = difik.load(path)
    sp = C.self_pairs(far_robot, samples=200)
    assert sp.out_of_reach == [("base", "tool")] and sp.pairs == []
    b = C.reach_bounds(far_robot, [("base", "tool")])
    assert b[0] > C.PAIR_REACH
    for r, pairs in ((robot, [("base", "tool")]), (far_robot, [("base", "tool")]),
                     (difik.load("panda"), None), (difik.load("baxter_left"), None)):
        if pairs is None:
            sp = C.self_pairs(r)
            pairs = sp.pairs + sp.out_of_reach
        bound = C.reach_bounds(r, pairs)
        q = r.sample(3000, torch.Generator().manual_seed(11))
        d = C.distances(r, q, self_collision=pairs).values.amin(0).numpy()
        assert (d >= bound - 1e-12).all()
        assert np.isfinite(bound).all()


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("call, error, field", [
    (lambda w: w.add_box("b", (0, 0, 0), (1, -1, 1)), errors.InvalidArgumentError, "size"),
    (lambda w: w.add_box("b", (0, 0, math.nan), (1, 1, 1)), errors.InvalidArgumentError,
     "center"),
    (lambda w: w.add_box("b", (0, 0), (1, 1, 1)), errors.ShapeError, "center"),
    (lambda w: w.add_box("b", (0, 0, 0), (1, 1, 1), rotation=np.diag([1, 1, -1])),
     errors.InvalidArgumentError, "rotation"),
    (lambda w: w.add_box("b", (0, 0, 0), (1, 1, 1), rotation=2 * np.eye(3)),
     errors.InvalidArgumentError, "rotation"),
    (lambda w: w.add_box("b", (0, 0, 0), (1, 1, 1), rotation=np.eye(4)), errors.ShapeError,
     "rotation"),
    (lambda w: w.add_sphere("s", (0, 0, 0), -0.1), errors.InvalidArgumentError, "radius"),
    (lambda w: w.add_sphere("s", (0, 0, 0), [0.1, 0.2]), errors.ShapeError, "radius"),
    (lambda w: w.add_sphere("s", "here", 0.1), errors.InputTypeError, "center"),
    (lambda w: w.add_capsule("c", (0, 0, 0), (0, 0, math.inf), 0.1),
     errors.InvalidArgumentError, "p1"),
    (lambda w: w.add_capsule("c", (0, 0, 0), (0, 0, 1), -1), errors.InvalidArgumentError,
     "radius"),
    (lambda w: w.add_halfspace("h", (0, 0, 0), 0.0), errors.InvalidArgumentError, "normal"),
    (lambda w: w.add_halfspace("h", (0, 0, 1), math.nan), errors.InvalidArgumentError,
     "offset"),
    (lambda w: w.add_points("p", np.zeros((5, 2)), 0.01), errors.ShapeError, "points"),
    (lambda w: w.add_points("p", np.zeros((0, 3)), 0.01), errors.ShapeError, "points"),
    (lambda w: w.add_points("p", np.zeros((5, 3)), -0.01), errors.InvalidArgumentError,
     "radius"),
    (lambda w: w.add_sphere("taken", (0, 0, 0), 0.1), errors.InvalidArgumentError, "taken"),
    (lambda w: w.add_sphere("", (0, 0, 0), 0.1), errors.InputTypeError, "name"),
    (lambda w: w.add_sphere(3, (0, 0, 0), 0.1), errors.InputTypeError, "name"),
    (lambda w: w.remove("nope"), errors.InvalidArgumentError, "taken"),
])
def test_bad_world_input_raises_difik_errors(call, error, field):
    w = difik.World().add_sphere("taken", (1, 1, 1), 0.1)
    with pytest.raises(error, match=field):
        call(w)
    assert w.names == ["taken"]  # nothing half-added


def test_bad_distance_arguments(panda):
    with pytest.raises(errors.InputTypeError, match="World"):
        C.min_distance(panda, panda.sample(1), world=[("box", 1)])
    with pytest.raises(errors.ShapeError, match="dof"):
        C.min_distance(panda, torch.zeros(3, 6))
    with pytest.raises(errors.InvalidArgumentError, match="max_spheres"):
        C.CollisionModel(panda, max_spheres=0)
