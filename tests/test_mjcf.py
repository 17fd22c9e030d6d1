"""MJCF through MuJoCo's compiler: every body and site against ``mj_kinematics``, ``mj_jacBody``
and ``mj_jacSite`` (float64, 1e-12), on gymnasium's MJCF robots and on a small MJCF written here
(a body with several joints, sites, slide joints, ``ref``, limits, a coupled joint, unnamed
bodies and sites)."""

import math
import os
import sys

import numpy as np
import pytest
import torch

mujoco = pytest.importorskip("mujoco")

import difik  # noqa: E402
from difik import mjcf  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::difik.mjcf.MuJoCoWarning")

TOL = 1e-12
N = 20


def _gym_dir():
    gym = pytest.importorskip("gymnasium")
    d = os.path.join(os.path.dirname(gym.__file__), "envs", "mujoco", "assets")
    if not os.path.isdir(d):
        pytest.skip("gymnasium ships no MuJoCo assets")
    return d


def gym(name):
    return os.path.join(_gym_dir(), name)


def compiled(path):
    """MuJoCo's model of a file (through difik.mjcf, whose warning handler keeps MuJoCo from
    writing MUJOCO_LOG.TXT into the current folder)."""
    return mjcf.compile_source(path).model


ARM = """
<mujoco model="testarm">
  <compiler angle="radian"/>
  <worldbody>
    <site name="world_mark" pos="0.1 0.2 0" euler="0.3 0 0"/>
    <body name="base" pos="0 0 0.1" euler="0.1 0.2 0.3">
      <joint name="rail" type="slide" axis="1 1 0" range="-0.5 0.5" ref="0.1"/>
      <geom type="box" size=".05 .05 .05" mass="2"/>
      <body name="link1" pos="0.1 0 0.2" quat="0.9 0.1 0.2 0.3">
        <joint name="j1a" type="hinge" axis="0 0 1" pos="0.01 0.02 0.03" range="-2 2"/>
        <joint name="j1b" type="hinge" axis="0.3 1 0.2" pos="-0.02 0.05 0" range="-1 1" ref="0.3"/>
        <joint name="j1c" type="slide" axis="0 0.2 1" pos="0.5 0.5 0.5" range="0 0.2"/>
        <inertial pos="0.15 0.01 -0.02" mass="1.5" diaginertia="0.01 0.02 0.03"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="1"/>
        <site name="tool" pos="0.3 0 0" axisangle="0 1 0 0.5"/>
        <site pos="0.1 0 0"/>
        <body pos="0.3 0 0">
          <joint name="spin" axis="1 0 0"/>
          <joint axis="0 1 0" pos="0.02 0 0" range="-0.5 0.7"/>
          <geom type="sphere" size="0.03" mass="0.5" pos="0.05 0 0"/>
          <body name="tip" pos="0.1 0 0" euler="0 0.4 0">
            <geom type="sphere" size="0.01" mass="0.05"/>
            <site name="tip" pos="0.01 0 0"/>
          </body>
        </body>
      </body>
      <body name="finger_a" pos="0 0.1 0">
        <joint name="fa" type="slide" axis="0 1 0" range="0 0.04" ref="0.01"/>
        <geom type="sphere" size="0.01" mass="0.1"/>
      </body>
      <body name="finger_b" pos="0 -0.1 0">
        <joint name="fb" type="slide" axis="0 -1 0" range="0 0.04"/>
        <geom type="sphere" size="0.01" mass="0.1"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="fb" joint2="fa" polycoef="0.001 2 0 0 0"/>
  </equality>
</mujoco>
"""


@pytest.fixture(scope="module")
def arm():
    return difik.load(ARM)


def _close(err, tol=TOL):
    assert max(err.values()) < tol, err


# ------------------------------------------------------------------ the small MJCF


def test_small_mjcf_structure(arm):
    assert arm.source_format == "mjcf" and not arm.floating
    assert arm.base == "world"
    # bodies and sites are frames; unnamed ones by id; a site named like a body gets _site
    assert arm.frames[:3] == ["world", "world_mark", "base"]
    assert {"link1", "tool", "site2", "body3", "tip", "tip_site", "finger_a"} <= set(arm.frames)
    assert arm.frames.index("tool") < arm.frames.index("body3")  # a body's sites, then children
    # several joints in one body, each its own coordinate; joint order = MuJoCo's; fb is coupled
    assert arm.joint_names == ["rail", "j1a", "j1b", "j1c", "spin", "joint5", "fa"]
    assert arm.joint_types == ["prismatic", "revolute", "revolute", "prismatic", "continuous",
                               "revolute", "prismatic"]
    assert [(m.joint, m.master, m.multiplier) for m in arm.mimic] == [("fb", "fa", 2.0)]
    assert arm.mimic[0].offset == pytest.approx(0.001 - 2 * 0.01)
    np.testing.assert_allclose(arm.lower.numpy(), [-0.5, -2, -1, 0, -math.pi, -0.5, 0])
    np.testing.assert_allclose(arm.upper.numpy(), [0.5, 2, 1, 0.2, math.pi, 0.7, 0.04])
    assert torch.isinf(arm.velocity_limits).all()
    # inertials: body_mass and body_ipos; sites weigh nothing
    t = arm.tree
    i = arm.frames.index("link1")
    assert t.frame_mass[i] == 1.5
    np.testing.assert_array_equal(t.frame_com[i], [0.15, 0.01, -0.02])
    assert t.frame_mass[arm.frames.index("tool")] == 0


def test_small_mjcf_matches_mujoco(arm):
    _close(mjcf.check_against_mujoco(arm, N))


def test_small_mjcf_large_batch_matches_mujoco(arm):
    """Large batches take the kernel's other paths (structure of arrays): same numbers."""
    ref = mjcf.MuJoCoReference(arm)
    q = arm.sample(300, torch.Generator().manual_seed(3))
    T = arm.frame_poses(q).contiguous().numpy()
    J = arm.jacobian(q, frame=["tool", "tip_site", "finger_b"]).contiguous().numpy()
    cols = [arm.frames.index(f) for f in ["tool", "tip_site", "finger_b"]]
    for k in range(0, 300, 15):
        Tm, Jm = ref.kinematics(q[k].numpy())
        assert np.abs(T[k] - Tm).max() < TOL
        assert np.abs(J[k] - Jm[cols]).max() < TOL


def test_q_is_qpos(arm):
    """A fixed-base robot's q is MuJoCo's qpos (the coupled joint set from its master)."""
    m = mujoco.MjModel.from_xml_string(ARM)
    d = mujoco.MjData(m)
    q = arm.sample(1, torch.Generator().manual_seed(1))[0]
    qpos = np.zeros(m.nq)
    qpos[:7] = q.numpy()  # fb is the last joint
    qpos[7] = 0.001 + 2 * (q[6].item() - 0.01)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "finger_b")
    T = arm.fk(q, frame="finger_b").numpy()
    np.testing.assert_allclose(T[:3, 3], d.xpos[bid], atol=TOL, rtol=0)
    np.testing.assert_allclose(T[:3, :3], d.xmat[bid].reshape(3, 3), atol=TOL, rtol=0)


def test_small_mjcf_com(arm):
    m = mujoco.MjModel.from_xml_string(ARM)
    d = mujoco.MjData(m)
    ref = mjcf.MuJoCoReference(arm)
    for q in arm.sample(5, torch.Generator().manual_seed(2)):
        d.qpos[:] = ref.qpos(q.numpy())
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        c = (m.body_mass[:, None] * d.xipos).sum(0) / m.body_mass.sum()
        np.testing.assert_allclose(d.subtree_com[0], c, atol=1e-14)
        if hasattr(arm, "com"):
            np.testing.assert_allclose(arm.com(q).numpy(), c, atol=TOL, rtol=0)
        # the frame masses posed by difik give the same centre of mass
        T = arm.frame_poses(q).numpy()
        t = arm.tree
        p = np.einsum("fij,fj->fi", T[:, :3, :3], t.frame_com) + T[:, :3, 3]
        np.testing.assert_allclose((t.frame_mass[:, None] * p).sum(0) / t.frame_mass.sum(), c,
                                   atol=TOL, rtol=0)


def test_ee_chain(arm):
    r = difik.load(ARM, ee="tip_site")
    assert r.is_chain and r.ee == "tip_site"
    assert r.joint_names == ["rail", "j1a", "j1b", "j1c", "spin", "joint5"]
    assert "finger_a" not in r.frames and r.link_names[0] == "world"
    assert r.link_names[-1] == "tip_site"
    q = r.sample(4, torch.Generator().manual_seed(0))
    qa = torch.cat([q, torch.full((4, 1), 0.02, dtype=q.dtype)], -1)
    torch.testing.assert_close(r.fk(q), arm.fk(qa, frame="tip_site"), atol=1e-15, rtol=0)
    torch.testing.assert_close(r.link_poses(q)[:, -1], r.fk(q), atol=1e-15, rtol=0)
    _close(mjcf.check_against_mujoco(r, N))


def test_fixed_base_at_a_body(arm):
    r = difik.load(ARM, base="link1")
    assert r.base == "link1" and r.joint_names == ["spin", "joint5"]
    _close(mjcf.check_against_mujoco(r, N))


def test_float32(arm):
    r = arm.to(dtype=torch.float32)
    q = arm.sample(50, torch.Generator().manual_seed(4))
    T64 = arm.frame_poses(q)
    T32 = r.frame_poses(q.float())
    assert T32.dtype == torch.float32
    assert (T32.double() - T64).abs().max() < 1e-5
    _close(mjcf.check_against_mujoco(r, 5))  # the check itself runs in float64


def test_unlimited_slide():
    xml = ("<mujoco><worldbody><body><joint name='s' type='slide' ref='0.25' limited='false'/>"
           "<geom size='.1' mass='1'/></body></worldbody></mujoco>")
    r = difik.load(xml)
    np.testing.assert_allclose([r.lower.item(), r.upper.item()], [0.25 - 1, 0.25 + 1])
    r2 = mjcf.load(xml, unlimited_slide=0.1)
    assert r2.upper.item() == pytest.approx(0.35)
    with pytest.raises(difik.errors.MJCFError, match="'s'.*no range"):
        mjcf.load(xml, unlimited_slide=None)


def test_sources(tmp_path):
    p = tmp_path / "arm.xml"
    p.write_text(ARM)
    for src in (str(p), p, mujoco.MjModel.from_xml_string(ARM)):
        r = difik.load(src)
        assert r.source_format == "mjcf" and r.dof == 7
    r = difik.load(str(p))
    assert r.name == "arm" and r.urdf_path == str(p) and r.urdf == ARM
    r = difik.load(mujoco.MjModel.from_xml_string(ARM))
    assert r.urdf == "" and r.name == "testarm"
    _close(mjcf.check_against_mujoco(r, 5))
    # a URDF saved as .xml still goes to the URDF parser
    urdf = difik.load("planar_3link").urdf
    u = tmp_path / "planar.xml"
    u.write_text(urdf)
    assert difik.load(str(u)).source_format == "urdf"


def test_mjcf_never_reaches_the_urdf_parser(tmp_path):
    p = tmp_path / "broken.xml"
    p.write_text("<mujoco><worldbody><body><joint type='hinge'/><geom size='x'/></body>"
                 "</worldbody></mujoco>")
    with pytest.raises(difik.errors.MJCFError) as e:
        difik.load(str(p))
    msg = str(e.value)
    assert "broken.xml" in msg and "MuJoCo could not compile" in msg
    assert "<link>" not in msg and "URDF" not in msg
    assert isinstance(e.value, difik.URDFParseError) and isinstance(e.value, ValueError)
    with pytest.raises(difik.errors.MJCFError, match="unrecognized|Error|error"):
        difik.load("<mujoco><worldbody><body><nosuchelement/></body></worldbody></mujoco>")


def test_ball_joint_is_refused():
    xml = ("<mujoco><worldbody><body name='b'><joint name='shoulder' type='ball'/>"
           "<geom size='.1' mass='1'/></body></worldbody></mujoco>")
    with pytest.raises(difik.UnsupportedJointError, match="'shoulder'.*ball") as e:
        difik.load(xml)
    assert e.value.joint == "shoulder" and e.value.joint_type == "ball"


def test_free_joint_errors():
    two = ("<mujoco><worldbody>"
           "<body name='a'><freejoint name='fa'/><geom size='.1' mass='1'/></body>"
           "<body name='b'><freejoint name='fb'/><geom size='.1' mass='1'/></body>"
           "</worldbody></mujoco>")
    with pytest.raises(difik.errors.MJCFError, match="2 free joints.*'fa'.*'fb'"):
        difik.load(two)
    nested = ("<mujoco><worldbody><body name='a'><joint name='h'/><geom size='.1' mass='1'/>"
              "<body name='b'><freejoint name='loose'/><geom size='.1' mass='1'/></body>"
              "</body></worldbody></mujoco>")
    # MuJoCo's compiler refuses it itself ("free joint can only be used on top level"); difik
    # checks too, for compilers that accept it
    with pytest.raises(difik.errors.MJCFError,
                       match="free joint.*top level|'loose'.*not on a body"):
        difik.load(nested)


def test_scene_with_a_free_prop_at_the_world():
    """base='world' on a model with free bodies: they are props, left out of the robot."""
    xml = ("<mujoco><worldbody>"
           "<body name='arm'><joint name='h'/><geom size='.1' mass='1'/></body>"
           "<body name='cube' pos='1 0 0'><freejoint/><geom size='.1' mass='1'/></body>"
           "</worldbody></mujoco>")
    r = difik.load(xml, base="world")
    assert not r.floating and r.frames == ["world", "arm"] and r.joint_names == ["h"]
    _close(mjcf.check_against_mujoco(r, 5))


def test_mujoco_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(ImportError, match=r'pip install "difik\[mjcf\]"') as e:
        difik.load(ARM)
    assert isinstance(e.value, difik.DifikError)


def test_menagerie_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("MUJOCO_MENAGERIE_PATH", str(tmp_path))
    monkeypatch.setenv("ROBOT_DESCRIPTIONS_CACHE", str(tmp_path / "none"))
    with pytest.raises(FileNotFoundError, match="MUJOCO_MENAGERIE_PATH"):
        difik.load("menagerie:no_such_robot")


def test_menagerie_layout(monkeypatch, tmp_path):
    """A checkout's NAME/NAME.xml (the layout of MuJoCo Menagerie)."""
    (tmp_path / "toy").mkdir()
    (tmp_path / "toy" / "toy.xml").write_text(ARM)
    monkeypatch.setenv("MUJOCO_MENAGERIE_PATH", str(tmp_path))
    r = difik.load("menagerie:toy")
    assert r.name == "toy" and r.dof == 7


def test_menagerie_robot():
    root = os.environ.get("MUJOCO_MENAGERIE_PATH")
    if not root or not os.path.isdir(os.path.join(root, "franka_emika_panda")):
        pytest.skip("no MuJoCo Menagerie checkout (set MUJOCO_MENAGERIE_PATH)")
    r = difik.load("menagerie:franka_emika_panda")
    _close(mjcf.check_against_mujoco(r, 5))


def test_cli_check(tmp_path, capsys):
    from difik.cli import main

    p = tmp_path / "arm.xml"
    p.write_text(ARM)
    assert main(["check", str(p), "--n", "10"]) == 0
    out = capsys.readouterr().out
    assert "MuJoCo" in out and "Jacobian" in out


# ------------------------------------------------------------------ gymnasium's robots


@pytest.mark.parametrize("name", ["reacher.xml", "pusher.xml", "half_cheetah.xml", "hopper.xml"])
def test_gymnasium_fixed_base(name):
    r = difik.load(gym(name))
    assert not r.floating and r.base == "world"
    m = compiled(gym(name))
    assert r.dof == m.nq  # every hinge and slide joint, q = qpos
    _close(mjcf.check_against_mujoco(r, N))


def test_pusher_chain():
    r = difik.load(gym("pusher.xml"), ee="tips_arm")
    assert r.is_chain and r.dof == 7 and r.ee == "tips_arm"
    assert not {"object", "goal"} & set(r.frames)
    _close(mjcf.check_against_mujoco(r, N))
    T = r.fk(r.sample(8, torch.Generator().manual_seed(0)))
    sol = difik.ik.solve(r, T)
    assert bool(sol.success.all())


def test_runs_on_the_tree_kernel():
    from difik.kinematics import TreeKernel

    r = difik.load(gym("pusher.xml"))
    assert isinstance(r._tree_kernel, TreeKernel)
    q = r.sample(2048, torch.Generator().manual_seed(0))
    assert r.frame_poses(q).shape == (2048, len(r.frames), 4, 4)


# ------------------------------------------------------------------ floating bases


def _free_qpos(q):
    """difik's q = [x y z qx qy qz qw, joints] -> MuJoCo's qpos = [x y z qw qx qy qz, joints]."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[:3], q[6:7], q[3:6], q[7:]])


def _random_floating(r, n, seed):
    g = torch.Generator().manual_seed(seed)
    q = r.sample(n, generator=g)
    q[:, :3] = torch.rand(n, 3, generator=g, dtype=q.dtype) * 2 - 1
    quat = torch.randn(n, 4, generator=g, dtype=q.dtype)
    q[:, 3:7] = quat / quat.norm(dim=-1, keepdim=True)
    return q


@pytest.mark.parametrize("name", ["humanoid.xml", "ant.xml"])
def test_gymnasium_floating(name):
    r = difik.load(gym(name))
    m = compiled(gym(name))
    assert r.floating and r.base == "torso"
    assert r.nq == m.nq and r.nv == m.nv  # one free joint and hinges: same widths
    assert r.joint_names[7:] == [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
                                 for j in range(1, m.njnt)]
    _close(mjcf.check_against_mujoco(r, N))


@pytest.mark.parametrize("name", ["humanoid.xml", "ant.xml"])
def test_floating_conventions_against_mujoco(name):
    """Written out without difik.mjcf's reference: qpos w-first, MuJoCo's free-joint velocity
    (world linear, local angular) against difik's (local, local)."""
    r = difik.load(gym(name))
    m = compiled(gym(name))
    d = mujoco.MjData(m)
    bodies = list(mjcf.model_names(m).body[1:])  # unnamed ones: body<ID>
    assert set(bodies) <= set(r.frames)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    rng = np.random.default_rng(0)
    for q in _random_floating(r, N, 7):
        d.qpos[:] = _free_qpos(q.numpy())
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R_base = d.xmat[1].reshape(3, 3)
        v = rng.standard_normal(m.nv)  # difik's velocity [v_base, w_base (base frame), joints]
        qvel = np.concatenate([R_base @ v[:3], v[3:6], v[6:]])  # MuJoCo's
        for b, name_b in enumerate(bodies, start=1):
            T, J = (x.numpy() for x in r.fk_and_jacobian(q, frame=name_b))
            np.testing.assert_allclose(T[:3, 3], d.xpos[b], atol=TOL, rtol=0)
            np.testing.assert_allclose(T[:3, :3], d.xmat[b].reshape(3, 3), atol=TOL, rtol=0)
            mujoco.mj_jacBody(m, d, jacp, jacr, b)
            np.testing.assert_allclose(J @ v, np.concatenate([jacp @ qvel, jacr @ qvel]),
                                       atol=1e-11, rtol=0)
        if hasattr(r, "com"):
            c = (m.body_mass[:, None] * d.xipos).sum(0) / m.body_mass.sum()
            np.testing.assert_allclose(r.com(q).numpy(), c, atol=TOL, rtol=0)
            np.testing.assert_allclose(d.subtree_com[1], c, atol=1e-14)


def test_floating_false_fixes_the_free_body():
    r = difik.load(gym("ant.xml"), floating=False)
    assert not r.floating and r.base == "torso" and r.dof == 8
    _close(mjcf.check_against_mujoco(r, N))


def test_floating_model_leaves_other_top_level_bodies_out():
    xml = ("<mujoco><worldbody><site name='marker'/>"
           "<body name='table' pos='1 0 0'><geom size='.1' mass='1'/></body>"
           "<body name='bot'><freejoint/><geom size='.1' mass='1'/>"
           "<body name='leg' pos='0 0 -.2'><joint name='knee' range='-1 1'/>"
           "<geom size='.05' mass='.5'/><site name='foot'/></body></body>"
           "</worldbody></mujoco>")
    r = difik.load(xml)
    assert r.floating and r.frames == ["bot", "leg", "foot"] and r.nq == 8
    _close(mjcf.check_against_mujoco(r, N))
