"""Collision geometry of MJCF robots (difik.mjcf_collision), checked against MuJoCo itself:
``mujoco.mj_geomDistance`` gives the exact signed distance of two geoms (meshes as their convex
hulls, as MuJoCo collides them)."""

import math

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

import difik  # noqa: E402
from difik import collision, mjcf_collision  # noqa: E402
from difik.errors import InvalidArgumentError  # noqa: E402

if not hasattr(mujoco, "mj_geomDistance"):  # mujoco < 3.2
    pytest.skip("mujoco.mj_geomDistance needs mujoco >= 3.2", allow_module_level=True)

# A 4-hinge arm with every geom type difik reads: a box on the base, a cylinder, a capsule, a
# welded box (link2_cover: one rigid group with link2), an ellipsoid, a mesh given inline (a wedge
# with an interior vertex, which MuJoCo's hull drops) and a sphere; a plane on the world (skipped)
# and visual geoms (contype = conaffinity = 0, ignored). Filters: link1's cylinder collides with
# nothing by contype/conaffinity (4/4 against 1/1 and 2/3) but an explicit <pair> joins it to
# link3's ellipsoid; base-link3 is excluded.
ARM = """
<mujoco model="mjcf_collision_arm">
  <compiler angle="radian"/>
  <asset>
    <mesh name="wedge" vertex="0 -.04 -.03  .1 -.04 -.03  0 .04 -.03  .1 .04 -.03  0 -.04 .03
                               0 .04 .03  .03 0 0"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 .1"/>
    <body name="base">
      <geom name="base_box" type="box" size=".1 .1 .05" pos="0 0 .05"/>
      <geom name="base_vis" type="sphere" size=".3" contype="0" conaffinity="0"/>
      <body name="link1" pos="0 0 .1">
        <joint name="j1" axis="0 0 1" range="-3 3"/>
        <geom name="l1_cyl" type="cylinder" size=".04 .1" pos="0 0 .1" contype="4"
              conaffinity="4"/>
        <body name="link2" pos="0 0 .2">
          <joint name="j2" axis="0 1 0" range="-2 2"/>
          <geom name="l2_cap" type="capsule" fromto="0 0 0 .3 0 0" size=".03"/>
          <geom name="l2_vis" type="box" size=".2 .2 .2" contype="0" conaffinity="0" group="1"/>
          <body name="link2_cover" pos=".15 0 .04">
            <geom name="l2c_box" type="box" size=".06 .02 .01" euler=".2 0 .3"/>
          </body>
          <body name="link3" pos=".3 0 0">
            <joint name="j3" axis="0 1 0" range="-2.6 2.6"/>
            <geom name="l3_ell" type="ellipsoid" size=".12 .04 .03" pos=".12 0 0"
                  euler="0 .3 0"/>
            <body name="link4" pos=".25 0 0" euler=".4 0 0">
              <joint name="j4" axis="1 0 0" range="-3 3"/>
              <geom name="l4_mesh" type="mesh" mesh="wedge" pos=".02 0 0" contype="2"
                    conaffinity="3"/>
              <geom name="l4_ball" type="sphere" size=".03" pos=".14 0 0" contype="2"
                    conaffinity="3"/>
              <site name="tip" pos=".17 0 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="base" body2="link3"/>
    <pair geom1="l1_cyl" geom2="l3_ell"/>
  </contact>
</mujoco>
"""

# Obstacles, as static geoms of a second model (MuJoCo's reference) and as a difik.World.
OBSTACLES = """
    <geom name="ob_box" type="box" pos=".42 .05 .3" size=".08 .12 .1" euler=".3 .2 .5"/>
    <geom name="ob_ball" type="sphere" pos="-.1 .4 .45" size=".1"/>
"""
N_CONFIGS = 200
DISTMAX = 10.0


@pytest.fixture(scope="module")
def arm():
    return difik.load(ARM, ee="tip")


@pytest.fixture(scope="module")
def reference(arm):
    """MuJoCo's model with the obstacles, the difik.World of the same obstacles, and geom ids by
    name."""
    m = mujoco.MjModel.from_xml_string(ARM.replace("</worldbody>", OBSTACLES + "</worldbody>"))
    ids = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(m.ngeom)}
    w = difik.World()
    g = ids["ob_box"]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[g])
    w.add_box("ob_box", center=m.geom_pos[g], size=2 * m.geom_size[g], rotation=R.reshape(3, 3))
    g = ids["ob_ball"]
    w.add_sphere("ob_ball", center=m.geom_pos[g], radius=m.geom_size[g][0])
    return m, w, ids


@pytest.fixture(scope="module")
def configs(arm):
    return arm.sample(N_CONFIGS, generator=torch.Generator().manual_seed(3))


def _names(model, geoms):
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms]


def _mujoco_distances(m, ids, arm, configs, pairs):
    """``(N, P)`` MuJoCo's least signed distance over the geom pairs of each named pair
    (a link's collision geoms, or an obstacle geom), at each configuration."""
    geoms = mjcf_collision.collision_geoms(arm)
    robot_model = mjcf_collision._compiled(arm)[0]
    by_name = {k: [ids[n] for n in _names(robot_model, v)] for k, v in geoms.items()}
    by_name.update({n: [ids[n]] for n in ("ob_box", "ob_ball")})
    d = mujoco.MjData(m)
    out = np.empty((len(configs), len(pairs)))
    for i, q in enumerate(configs.numpy()):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for k, (a, b) in enumerate(pairs):
            out[i, k] = min(mujoco.mj_geomDistance(m, d, ga, gb, DISTMAX, None)
                            for ga in by_name[a] for gb in by_name[b])
    return out


# --------------------------------------------------------------------------------------------
# The geometry read
# --------------------------------------------------------------------------------------------


def test_shapes_map_mujoco_geoms(arm):
    shapes = mjcf_collision.collision_shapes(arm)
    kinds = {k: [(s.kind, s.params if s.kind != "trimesh" else None) for s in v]
             for k, v in shapes.items()}
    assert kinds == {
        "base": [("box", (0.2, 0.2, 0.1))],  # full sides from MuJoCo's half sizes
        "link1": [("cylinder", (0.04, 0.2))],  # (radius, full length)
        "link2": [("capsule", (0.03, 0.3))],  # from fromto
        "link2_cover": [("box", (0.12, 0.04, 0.02))],
        "link3": [("ellipsoid", (0.12, 0.04, 0.03))],
        "link4": [("trimesh", None), ("sphere", (0.03,))],
    }  # no plane, no visual geoms
    model = mjcf_collision._compiled(arm)[0]
    geoms = mjcf_collision.collision_geoms(arm)
    assert _names(model, geoms["base"]) == ["base_box"]
    mesh = shapes["link4"][0]
    # the hull drops the interior vertex: 6 hull vertices, 8 triangles (2 ends, 3 quads)
    assert len(np.unique(mesh.data.reshape(-1, 3), axis=0)) == 6 and len(mesh.data) == 8
    # origins are T_body_geom (MuJoCo's geom_pos / geom_quat, here: the capsule's fromto)
    T = shapes["link2"][0].origin
    assert np.allclose(T[:3, 3], [0.15, 0, 0]) and np.allclose(np.abs(T[:3, 2]), [1, 0, 0])
    assert all(len({s.key() for s in v}) == len(v) for v in shapes.values())  # hashable keys


def test_placements_groups_and_pairs(arm):
    place = collision.placements(arm)
    assert place["world"].anchor == "world" and not place["world"].moving
    assert not place["base"].moving and place["link4"].moving
    assert all(np.allclose(p.T_anchor_link, np.eye(4)) for p in place.values())
    groups = collision.rigid_groups(arm)
    assert groups["world"] == groups["base"]  # welded
    assert groups["link2"] == groups["link2_cover"]
    assert len({groups[k] for k in ("base", "link1", "link2", "link3", "link4")}) == 5
    adjacent = collision._adjacent_groups(arm, groups)
    assert (min(groups["link1"], groups["link2"]), max(groups["link1"], groups["link2"])) \
        in adjacent
    assert len(adjacent) == 4
    disabled = set(mjcf_collision.disabled_pairs(arm))
    # excluded; incompatible contype/conaffinity (link1's 4/4 against everything); the explicit
    # <pair> keeps link1-link3
    assert ("base", "link3") in disabled and ("link1", "link4") in disabled
    assert ("link1", "link2_cover") in disabled and ("link1", "link3") not in disabled
    assert ("link2", "link4") not in disabled and ("base", "link4") not in disabled
    sp = collision.self_pairs(arm)
    assert sp.srdf == "<mjcf>"
    assert set(sp.disabled) == {("base", "link3"), ("link1", "link4")}
    assert not set(map(frozenset, sp.pairs)) & set(map(frozenset, disabled))
    assert not set(map(frozenset, sp.pairs)) & set(map(frozenset, sp.adjacent))
    assert ("link1", "link3") in sp.pairs or ("link1", "link3") in sp.out_of_reach + sp.always
    assert sp.pairs  # something is checked


def test_errors_say_what_is_right(arm):
    with pytest.raises(InvalidArgumentError, match="not loaded from an MJCF"):
        mjcf_collision.collision_shapes(_urdf_robot())
    bare = difik.load(mujoco.MjModel.from_xml_string(ARM), ee="tip")
    copy = bare.to(torch.float32)  # robot.to() drops the compiled model
    with pytest.raises(InvalidArgumentError, match="compiled mujoco.MjModel"):
        mjcf_collision.collision_shapes(copy)
    assert mjcf_collision.collision_shapes(bare)  # the loaded robot itself reads it
    assert mjcf_collision.collision_shapes(bare.to(torch.float32))  # and then its copies


def _urdf_robot():
    from urdfgen import random_urdf  # tests/urdfgen.py

    return difik.load(random_urdf(0, 3))


# --------------------------------------------------------------------------------------------
# Against MuJoCo
# --------------------------------------------------------------------------------------------


def test_spheres_are_conservative_against_mujoco(arm, reference, configs):
    m, w, ids = reference
    model = arm.collision
    groups = collision.rigid_groups(arm)
    pairs = [(a, b) for i, a in enumerate(model.links) for b in model.links[i + 1:]
             if groups[a] != groups[b]]  # every pair of distinct rigid groups, checked or not
    with torch.no_grad():
        res = collision.distances(arm, configs, world=w, self_collision=pairs)
    ref = _mujoco_distances(m, ids, arm, configs, res.pairs)
    d = res.values.numpy()
    # never above MuJoCo's where MuJoCo finds them apart; overlapping wherever MuJoCo's touch
    assert (d <= np.maximum(ref, 0.0) + 1e-9).all(), float((d - np.maximum(ref, 0)).max())
    apart = ref > 0
    gap = (ref - d)[apart]
    assert np.median(gap) < 0.02 and gap.max() < 0.08  # tight: median 12 mm, max 52 mm
    is_world = res.is_world.numpy()
    assert (ref[:, is_world] < 0).any() and (ref[:, ~is_world] < 0).any()  # contacts happen


def test_narrow_phase_matches_mujoco(arm, reference, configs):
    m, w, ids = reference
    sp = collision.self_pairs(arm)
    pairs = list(sp.pairs) + [(n, o) for o in w.names for n in arm.collision.links
                              if arm.collision.moving[n]]
    ref = _mujoco_distances(m, ids, arm, configs, pairs).min(1)
    d = collision.min_distance(arm, configs, world=w, hulls_below=1.0).numpy()
    apart = ref > 0
    assert apart.sum() > 20 and (~apart).sum() > 20
    # convex primitives and MuJoCo's own mesh hull: coal's hulls are MuJoCo's shapes
    assert np.abs(d - ref)[apart].max() < 5e-6, float(np.abs(d - ref)[apart].max())  # 9e-7
    assert (d[~apart] < 1e-6).all()  # every contact MuJoCo finds is flagged
    assert (d <= np.maximum(ref, 0) + 1e-6).all()


# --------------------------------------------------------------------------------------------
# The solvers on an MJCF robot
# --------------------------------------------------------------------------------------------


def test_ik_and_tracker_run_on_mjcf(arm, reference):
    _, w, _ = reference
    g = torch.Generator().manual_seed(5)
    q = arm.sample(8, generator=g)
    targets = arm.fk(q)[..., :3, 3]
    res = difik.ik.solve(arm, targets, world=w, self_collision=True, kind="position",
                         generator=g)
    ok = res.success
    assert ok.any()
    d = collision.min_distance(arm, res.q[ok], world=w, hulls_below=0.0)
    assert (d >= 0).all(), d
    clear = res.q[ok][0]
    tracker = difik.ik.Tracker(arm, clear, dt=0.01, world=w)
    goal = targets[int(np.flatnonzero(ok.numpy())[-1])]
    for _ in range(20):
        out = tracker.step(goal)
    assert torch.isfinite(out.q).all()
    d = collision.min_distance(arm, out.q, world=w, self_collision=False, hulls_below=0.0)
    assert float(d) >= 0 or not bool(out.success)


# --------------------------------------------------------------------------------------------
# From the wild
# --------------------------------------------------------------------------------------------


def _gym(name):
    import os

    gym = pytest.importorskip("gymnasium")
    path = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", name)
    if not os.path.isfile(path):
        pytest.skip("gymnasium ships no MuJoCo assets")
    return path


def test_gymnasium_pusher_arm():
    robot = difik.load(_gym("pusher.xml"), ee="tips_arm")
    model = robot.collision
    shapes = model.shapes
    assert set(shapes) == {"r_wrist_roll_link", "object"}  # the table is a plane: skipped
    # pusher's default class makes most geoms visual (contype = conaffinity = 0): only the
    # wrist's three capsules and the object (a prop on slide joints, held at qpos0) collide
    mj = mjcf_collision._compiled(robot)[0]
    for name, geoms in mjcf_collision.collision_geoms(robot).items():
        assert all(mj.geom_contype[g] | mj.geom_conaffinity[g] for g in geoms), name
    assert [s.kind for s in shapes["r_wrist_roll_link"]] == ["capsule"] * 3
    assert model.moving["r_wrist_roll_link"] and not model.moving["object"]
    w = difik.World().add_box("table", center=(0.5, -0.3, -0.35), size=(1, 1, 0.05))
    q = robot.sample(16, generator=torch.Generator().manual_seed(0))
    d = collision.min_distance(robot, q, world=w)
    assert torch.isfinite(d).all()
    assert math.isfinite(float(collision.min_distance(robot, q[0], world=w, hulls_below=0.0)))


def test_floating_mjcf_robot_solves_and_tracks_with_a_world():
    # gymnasium's humanoid on its free joint: the lifted robot the solvers see takes its fixed
    # robot's geoms (every body moved by the six base coordinates), so solve(world=) and the
    # Tracker(world=) work, and their clearance is the floating robot's own min_distance.
    import os

    gym = pytest.importorskip("gymnasium")
    path = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", "humanoid.xml")
    h = difik.load(path)
    assert h.floating
    q0 = h.neutral()
    frames = ["right_foot", "left_foot", "left_lower_arm"]
    P = h.fk(q0, frame=frames)
    floor = difik.World().add_halfspace("floor", (0, 0, 1), float(P[:2, 2, 3].min()) - 0.2)
    tgt = {frames[0]: P[0], frames[1]: P[1],
           frames[2]: P[2, :3, 3] + torch.tensor([0.05, 0.0, -0.1], dtype=torch.float64)}
    res = difik.ik.solve(h, tgt, q0=q0, world=floor, margin=0.01)
    assert bool(res.success)
    d = collision.min_distance(h, res.q, world=floor, self_collision=False, hulls_below=0.01)
    assert float(res.min_distance) == pytest.approx(float(d), abs=1e-9) and float(d) >= 0.01
    tr = difik.ik.Tracker(h, q0=q0, dt=0.01, world=floor, margin=0.01)
    for k in range(10):
        r = tr.step({**tgt, frames[2]: P[2, :3, 3] + 0.01 * k * torch.tensor(
            [0.05, 0.0, -0.1], dtype=torch.float64)})
        assert bool(r.success), k
    assert float(r.min_distance) == pytest.approx(float(collision.min_distance(
        h, r.q, world=floor, self_collision=False, hulls_below=0.01)), abs=1e-9)


def test_a_float32_floating_mjcf_robot_collides_through_its_copies():
    # robot.to() copies of the lifted robot (the solvers' float64 copy of a float32 robot) still
    # find their MuJoCo bodies: the lifted tree is recognised from the model itself
    import os

    gym = pytest.importorskip("gymnasium")
    path = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets", "humanoid.xml")
    h = difik.load(path, dtype=torch.float32)
    q0 = h.neutral()
    P = h.fk(q0, frame=["right_foot", "left_foot", "left_lower_arm"])
    floor = difik.World().add_halfspace("floor", (0, 0, 1), float(P[:2, 2, 3].min()) - 0.2)
    res = difik.ik.solve(h, {"right_foot": P[0], "left_foot": P[1],
                             "left_lower_arm": P[2, :3, 3]}, q0=q0, world=floor, margin=0.01)
    assert bool(res.success) and res.q.dtype == torch.float32
    d = collision.min_distance(h.to(torch.float64), res.q.double(), world=floor,
                               self_collision=False, hulls_below=0.01)
    assert float(res.min_distance) == pytest.approx(float(d), abs=1e-5)
