"""``difik.load(chain)`` for a pytorch-kinematics ``Chain`` / ``SerialChain``: frames and joint names
kept, FK of every frame and the Jacobian equal to pytorch-kinematics' own (float32: to float32
rounding; float64: to float64 rounding against the chain converted to float64, whose offsets are
the float32 parse), limits, the URDF text written for Pinocchio, and what ``difik.load`` refuses."""

import math

import pytest
import torch

import difik
from difik.urdf import quiet

pk = pytest.importorskip("pytorch_kinematics")

TOL64 = 1e-12
TOL32 = 2e-6
N = 300  # above difik.kinematics.SOA_MIN_BATCH: the large-batch passes


def _text(name):
    return difik.load(name).urdf.encode()


def _chain(name, dtype=torch.float32):
    with quiet():
        return pk.build_chain_from_urdf(_text(name)).to(dtype=dtype)


def _serial(name, ee, dtype=torch.float32):
    with quiet():
        return pk.build_serial_chain_from_urdf(_text(name), ee).to(dtype=dtype)


def _q(robot, n=N, seed=0):
    return robot.sample(n, torch.Generator().manual_seed(seed))


def _fk_error(robot, chain, q):
    """Max abs difference of every pytorch-kinematics frame's pose (difik's frame of that name)."""
    P = robot.frame_poses(q)
    if isinstance(chain, pk.SerialChain):
        out = chain.forward_kinematics(q, end_only=False)
    else:
        out = chain.forward_kinematics(q)
    assert set(out) <= set(robot.frames)
    return max(float((P[:, robot.frames.index(k)] - v.get_matrix()).abs().max())
               for k, v in out.items())


def test_serial_chain_keeps_names_and_end_effector():
    chain = _serial("panda", "panda_hand")
    robot = difik.load(chain)
    assert robot.is_chain and robot.ee == "panda_hand" and robot.base == "panda_link0"
    assert robot.joint_names == chain.get_joint_parameter_names()
    assert robot.frames == [f.name for f in chain._serial_frames]
    assert robot.link_names == robot.frames
    lo, hi = chain.get_joint_limits()
    assert robot.lower.tolist() == lo and robot.upper.tolist() == hi


@pytest.mark.parametrize("dtype,tol", [(torch.float32, TOL32), (torch.float64, TOL64)])
def test_serial_chain_fk_and_jacobian_equal_pytorch_kinematics(dtype, tol):
    chain = _serial("panda", "panda_hand", dtype)
    robot = difik.load(chain, dtype=dtype)
    q = _q(robot)
    assert (robot.fk(q) - chain.forward_kinematics(q).get_matrix()).abs().max() < tol
    assert (robot.jacobian(q) - chain.jacobian(q)).abs().max() < tol
    # every frame of the chain too
    assert _fk_error(robot, chain, q) < tol
    # one configuration, unbatched
    assert (robot.fk(q[0]) - chain.forward_kinematics(q[:1]).get_matrix()[0]).abs().max() < tol


@pytest.mark.parametrize("name", ["panda", "baxter", "allegro_right"])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, TOL32), (torch.float64, TOL64)])
def test_whole_chain_every_frame_equals_pytorch_kinematics(name, dtype, tol):
    chain = _chain(name, dtype)
    robot = difik.load(chain, dtype=dtype)
    assert not robot.is_chain
    # the frames are the chain's (for a chain built from a URDF: its link names), the
    # coordinates its joints, in its order, so the same q goes to both
    assert set(robot.frames) == set(chain.get_frame_names(exclude_fixed=False))
    assert robot.frames[0] == chain._root.name
    assert robot.joint_names == chain.get_joint_parameter_names()
    assert _fk_error(robot, chain, _q(robot)) < tol


def test_float64_against_the_chain_converted_to_float64():
    """Built from a float32 chain, difik's float64 robot computes with the chain's own float32
    numbers, exactly: equal to the chain converted to float64, not to the URDF."""
    robot = difik.load(_chain("baxter"))  # float32 chain, float64 robot
    assert _fk_error(robot, _chain("baxter", torch.float64), _q(robot)) < TOL64


@pytest.mark.parametrize("name,frames", [
    ("baxter", ["left_gripper", "right_gripper"]),
    ("allegro_right", ["link_3.0_tip", "link_15.0_tip"]),
])
def test_tree_jacobians_equal_pytorch_kinematics_serial_chains(name, frames):
    robot = difik.load(_chain(name, torch.float64))
    q = _q(robot)
    J = robot.jacobian(q, frame=frames)
    for k, f in enumerate(frames):
        serial = _serial(name, f, torch.float64)
        cols = [robot.joint_names.index(j) for j in serial.get_joint_parameter_names()]
        Jp = serial.jacobian(q[:, cols])
        assert (J[:, k][..., cols] - Jp).abs().max() < TOL64
        others = [i for i in range(robot.dof) if i not in cols]
        assert J[:, k][..., others].abs().max() == 0


def test_ee_and_base_pick_a_chain_of_a_whole_chain():
    chain = _chain("baxter", torch.float64)
    robot = difik.load(chain, ee="left_gripper")
    assert robot.is_chain and robot.ee == "left_gripper"
    serial = _serial("baxter", "left_gripper", torch.float64)
    assert robot.joint_names == serial.get_joint_parameter_names()
    q = _q(robot)
    assert (robot.fk(q) - serial.forward_kinematics(q).get_matrix()).abs().max() < TOL64
    sub = difik.load(chain, base="torso")
    assert sub.base == "torso" and set(sub.frames) < set(robot.frames) | set(chain.get_frame_names(False))


def test_to_and_dtype_device():
    robot = difik.load(_serial("panda", "panda_hand"), dtype=torch.float32)
    assert robot.dtype == torch.float32
    r64 = robot.to(dtype=torch.float64)
    q = _q(r64)
    assert (r64.fk(q) - robot.fk(q).double()).abs().max() < TOL32


def _urdf_with_continuous_and_prismatic(prismatic_limits=True):
    lim = '<limit lower="-0.1" upper="0.2" effort="1" velocity="0.5"/>' if prismatic_limits else ""
    return f"""<robot name="mixed">
  <link name="base"/><link name="a"/><link name="b"/><link name="tip"/>
  <joint name="spin" type="continuous">
    <parent link="base"/><child link="a"/><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/>
    <axis xyz="0 0 1"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="a"/><child link="b"/><origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>{lim}
  </joint>
  <joint name="bend" type="revolute">
    <parent link="b"/><child link="tip"/><origin xyz="0 0.3 0" rpy="0 0.5 0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1.5" effort="1" velocity="2"/>
  </joint>
</robot>"""


def test_limits_continuous_joints_and_velocity():
    with quiet():
        chain = pk.build_serial_chain_from_urdf(_urdf_with_continuous_and_prismatic(), "tip")
    robot = difik.load(chain)
    assert robot.joint_types == ["continuous", "prismatic", "revolute"]
    assert robot.lower.tolist() == [-math.pi, -0.1, -1.0]
    assert robot.upper.tolist() == [math.pi, 0.2, 1.5]
    assert robot.velocity_limits.tolist() == [math.inf, 0.5, 2.0]
    q = _q(robot)
    assert (robot.fk(q) - chain.to(dtype=torch.float64).forward_kinematics(q).get_matrix()
            ).abs().max() < TOL64
    assert (robot.jacobian(q) - chain.jacobian(q)).abs().max() < TOL64


def test_prismatic_joint_without_limits_is_refused():
    with quiet():
        chain = pk.build_serial_chain_from_urdf(
            _urdf_with_continuous_and_prismatic(prismatic_limits=False), "tip")
    with pytest.raises(difik.InvalidArgumentError, match="slide"):
        difik.load(chain)


def test_urdf_text_for_pinocchio_and_reloading():
    """``robot.urdf`` is written from the chain's numbers: Pinocchio and difik's URDF path agree
    with the robot to the chain's float32 rounding."""
    robot = difik.load(_chain("baxter"))
    q = _q(robot, 50)
    err = difik.reference.compare(robot, q)
    assert max(err.values()) < 1e-6
    again = difik.load(robot.urdf)
    assert again.frames == robot.frames and again.joint_names == robot.joint_names
    assert (again.frame_poses(q) - robot.frame_poses(q)).abs().max() < 1e-6


def test_ik_on_a_chain_from_pytorch_kinematics():
    robot = difik.load(_serial("panda", "panda_hand"))
    T = robot.fk(_q(robot, 8, seed=3))
    sol = difik.ik.solve(robot, T)
    assert sol.success.all()


def test_hand_built_chain_with_a_root_offset_gets_a_world_base():
    """A frame tree built by hand: a root that sits at a non-identity pose (as a Chain built
    below a body of an MJCF does), link offsets, unnamed fixed joints (pytorch-kinematics' MJCF
    sites): the root's pose is kept under an added ``world`` base, so every frame's pose equals
    pytorch-kinematics'."""
    from pytorch_kinematics.frame import Frame, Joint, Link

    tf = pk.Transform3d
    quat = torch.tensor([0.9238795, 0.0, 0.3826834, 0.0])
    root = Frame("upper", link=Link("upper", offset=tf(rot=quat, pos=[0.1, 0.2, 0.3])),
                 joint=Joint())
    lower = Frame("lower", link=Link("lower", offset=tf(pos=[0.0, 0.0, -0.3])),
                  joint=Joint("elbow", offset=tf(pos=[0.01, 0.0, 0.0]), joint_type="revolute",
                              axis=[1.0, 0.0, 0.0]))
    hand = Frame("hand", link=Link("hand", offset=tf(rot=quat, pos=[0.0, 0.0, -0.3])))
    lower.children = [hand]
    slide = Frame("slider", link=Link("slider", offset=tf(pos=[0.0, 0.1, 0.0])),
                  joint=Joint("slide", joint_type="prismatic", axis=[0.0, 0.6, 0.8],
                              limits=(-0.1, 0.1)))
    root.children = [lower, slide]
    chain = pk.Chain(root).to(dtype=torch.float64)
    robot = difik.load(chain)
    assert robot.base == "world" and robot.frames[1] == "upper"
    assert robot.joint_names == chain.get_joint_parameter_names() == ["elbow", "slide"]
    assert robot.joint_types == ["continuous", "prismatic"]  # elbow has no limits
    assert set(robot.frames) == {"world", "upper", "lower", "hand", "slider"}
    # the slide's axis (0, 0.6, 0.8) is unit only to float32 rounding in pytorch-kinematics, which
    # moves along it as stored; difik moves along the unit axis: ~1e-8 apart, the rest exact
    q = _q(robot)
    assert _fk_error(robot, chain, q) < 1e-8
    P = robot.frame_poses(q)
    out = chain.forward_kinematics(q)
    for f in ("upper", "lower", "hand"):
        assert (P[:, robot.frames.index(f)] - out[f].get_matrix()).abs().max() < TOL64


@pytest.mark.parametrize("source", [3, 2.5, {"panda": 1}, ["panda"], None, b"<robot/>"])
def test_other_sources_raise_input_type_error(source):
    with pytest.raises(difik.InputTypeError) as info:
        difik.load(source)
    assert isinstance(info.value, TypeError)
    msg = str(info.value)
    for accepted in ("name", "path", "URDF", "MJCF", "Chain", "MjModel"):
        assert accepted in msg
    assert type(source).__name__ in msg
