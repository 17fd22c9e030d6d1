"""Centre of mass and its Jacobian (``Robot.mass``, ``com``, ``com_jacobian``) against Pinocchio.

Pinocchio's ``centerOfMass`` / ``jacobianCenterOfMass`` on a fixed-base model leave out the
universe body (the root link and the links fixed to it, ``model.inertias[0]``); difik counts every
link, so the reference adds that constant body back: ``c = (M c_pin + m_0 c_0) / (M + m_0)``,
``J = J_pin M / (M + m_0)``. Joints difik does not move (a chain robot's fingers, the other arm, a
joint above the base) are set in Pinocchio to their zero clamped into their limits (mimic joints
from their masters' values), the rule ``Robot.com`` documents."""

import math

import numpy as np
import pytest
import torch

import difik
from difik import kinematics
from difik.reference import Reference
from difik.urdf import example_robot_data_dir, parse_urdf

TOL64 = 1e-12
# chains with links their chain does not move, then whole trees (with mimic joints: baxter's and
# talos' grippers, panda_full's second finger)
CHAINS = ["panda", "baxter_left", "tiago", "so101"]
TREES = ["panda_full", "baxter", "talos", "allegro_right"]


def _held_values(robot) -> dict:
    """Every URDF joint's value where difik holds it: 0 clamped into the limits (continuous: 0),
    mimic joints from their masters' held values (written out here independently of difik)."""
    model = parse_urdf(robot.urdf)
    vals = {}
    for _ in range(3):  # masters may come after their mimic joints
        for j in model.joints:
            if j.type == "fixed":
                continue
            m = j.mimic
            if m is not None and m.joint in vals:
                a = 1.0 if m.multiplier is None else float(m.multiplier)
                b = 0.0 if m.offset is None else float(m.offset)
                vals[j.name] = a * vals[m.joint] + b
                continue
            v = 0.0
            lim = j.limit
            if j.type in ("revolute", "prismatic") and lim is not None and \
                    lim.lower is not None and lim.upper is not None and \
                    not (lim.lower == 0 and lim.upper == 0):
                v = min(max(0.0, float(lim.lower)), float(lim.upper))
            vals[j.name] = v
    inside = set(robot.tree.joint_names)
    return {k: v for k, v in vals.items() if k not in inside}


def pin_com(robot, q):
    """Pinocchio's centre of mass ``(*batch, 3)`` and its Jacobian ``(*batch, 3, dof)`` of the
    whole model in ``robot``'s base frame and coordinates, and the total mass."""
    import pinocchio as pin

    ref = Reference(robot)
    m, d = ref.model, ref.data
    held = _held_values(robot)
    I0 = m.inertias[0]
    q = np.asarray(q.detach().cpu() if isinstance(q, torch.Tensor) else q, dtype=np.float64)
    batch = q.shape[:-1]
    C, J = [], []
    for qb in q.reshape(-1, robot.dof):
        qp = ref.q_pin(qb)
        for name, v in held.items():
            if not m.existJointName(name):
                continue
            jm = m.joints[m.getJointId(name)]
            if jm.nq == 2:
                qp[jm.idx_q], qp[jm.idx_q + 1] = math.cos(v), math.sin(v)
            elif jm.nq == 1:
                qp[jm.idx_q] = v
        Jp = pin.jacobianCenterOfMass(m, d, qp).copy()  # runs centerOfMass too
        c, M = d.com[0].copy(), float(d.mass[0])
        pin.framesForwardKinematics(m, d, qp)
        oMb = d.oMf[ref.base_id]
        total = M + I0.mass
        cw = (M * c + I0.mass * I0.lever) / total
        Jw = Jp * (M / total)
        R = oMb.rotation
        C.append(R.T @ (cw - oMb.translation))
        J.append(ref._coords(np.vstack([R.T @ Jw, np.zeros_like(Jw)]))[:3])
    total = float(sum(inertia.mass for inertia in m.inertias))
    return (np.stack(C).reshape(*batch, 3), np.stack(J).reshape(*batch, 3, robot.dof), total)


def _max_err(robot, q):
    c, Jc = robot.com_and_jacobian(q)
    c_ref, J_ref, _ = pin_com(robot, q)
    return (float(np.abs(c.double().numpy() - c_ref).max()),
            float(np.abs(Jc.double().numpy() - J_ref).max()))


@pytest.fixture(scope="module")
def robots():
    cache = {}

    def get(name, dtype=torch.float64):
        if (name, dtype) not in cache:
            cache[name, dtype] = difik.load(name, dtype=dtype)
        return cache[name, dtype]

    return get


@pytest.mark.parametrize("name", CHAINS + TREES)
def test_com_and_jacobian_match_pinocchio(robots, name):
    robot = robots(name)
    q = robot.sample(6, generator=torch.Generator().manual_seed(0))
    c, Jc = robot.com(q), robot.com_jacobian(q)
    assert c.shape == (6, 3) and Jc.shape == (6, 3, robot.dof)
    assert c.dtype == torch.float64 and Jc.dtype == torch.float64
    c_ref, J_ref, total = pin_com(robot, q)
    np.testing.assert_allclose(c.numpy(), c_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(Jc.numpy(), J_ref, atol=TOL64, rtol=0)
    assert robot.mass == pytest.approx(total, rel=1e-14)
    c2, J2 = robot.com_and_jacobian(q)
    torch.testing.assert_close(c2, c, rtol=0, atol=1e-15)
    torch.testing.assert_close(J2, Jc, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["panda", "talos"])
def test_large_batches_match_small_ones_and_pinocchio(robots, name):
    robot = robots(name)
    n = kinematics.SOA_MIN_BATCH + 5
    q = robot.sample(n, generator=torch.Generator().manual_seed(1))
    c, Jc = robot.com(q), robot.com_jacobian(q)
    rows = slice(0, n, n // 5)
    c_ref, J_ref, _ = pin_com(robot, q[rows])
    np.testing.assert_allclose(c[rows].numpy(), c_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(Jc[rows].numpy(), J_ref, atol=TOL64, rtol=0)
    torch.testing.assert_close(c[:7], robot.com(q[:7]), rtol=0, atol=1e-14)
    torch.testing.assert_close(Jc[:7], robot.com_jacobian(q[:7]), rtol=0, atol=1e-14)


def test_chain_robot_counts_every_link(robots):
    """The 7-joint Panda chain still carries its hand's fingers (held at zero) and its base."""
    chain, full = robots("panda"), robots("panda_full")
    assert chain.mass == pytest.approx(full.mass, rel=1e-15)
    assert "panda_leftfinger" not in chain.frames
    q = chain.sample(4, generator=torch.Generator().manual_seed(2))
    q_full = torch.cat([q, torch.zeros(4, 1, dtype=q.dtype)], 1)  # finger at 0 (its lower limit)
    torch.testing.assert_close(chain.com(q), full.com(q_full), rtol=0, atol=1e-15)
    torch.testing.assert_close(chain.com_jacobian(q), full.com_jacobian(q_full)[..., :7],
                               rtol=0, atol=1e-15)


def test_shapes_unbatched_batched_and_empty(robots):
    robot = robots("panda_full")
    q = robot.sample(6, generator=torch.Generator().manual_seed(3))
    c, Jc = robot.com(q), robot.com_jacobian(q)
    assert robot.com(q[0]).shape == (3,) and robot.com_jacobian(q[0]).shape == (3, robot.dof)
    torch.testing.assert_close(robot.com(q[0]), c[0], rtol=0, atol=1e-15)
    torch.testing.assert_close(robot.com_jacobian(q[0]), Jc[0], rtol=0, atol=1e-15)
    q23 = q.reshape(2, 3, robot.dof)
    torch.testing.assert_close(robot.com(q23), c.reshape(2, 3, 3), rtol=0, atol=1e-15)
    torch.testing.assert_close(robot.com_jacobian(q23), Jc.reshape(2, 3, 3, robot.dof),
                               rtol=0, atol=1e-15)
    assert robot.com(q[:0]).shape == (0, 3)
    assert robot.com_jacobian(q[:0]).shape == (0, 3, robot.dof)
    # lists and numpy arrays work like tensors; the unbound method works for a subclass's use
    torch.testing.assert_close(robot.com(q[0].tolist()), c[0])
    torch.testing.assert_close(difik.Robot.com(robot, q[0].numpy()), c[0])


def test_nan_propagates(robots):
    robot = robots("panda")
    q = robot.sample(3, generator=torch.Generator().manual_seed(4))
    q[1, 2] = float("nan")
    c, Jc = robot.com(q), robot.com_jacobian(q)
    assert torch.isnan(c[1]).all() and torch.isfinite(c[[0, 2]]).all()
    assert torch.isnan(Jc[1]).any() and torch.isfinite(Jc[[0, 2]]).all()


@pytest.mark.parametrize("name", ["panda", "talos"])
def test_float32_path(robots, name):
    r64, r32 = robots(name), robots(name, torch.float32)
    q = r64.sample(20, generator=torch.Generator().manual_seed(5))
    c, Jc = r32.com(q), r32.com_jacobian(q)
    assert c.dtype == torch.float32 and Jc.dtype == torch.float32
    torch.testing.assert_close(c.double(), r64.com(q), rtol=0, atol=1e-5)
    torch.testing.assert_close(Jc.double(), r64.com_jacobian(q), rtol=0, atol=1e-5)
    to32 = r64.to(dtype=torch.float32)
    torch.testing.assert_close(to32.com(q), c, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", ["panda", "baxter", "talos"])
@pytest.mark.parametrize("n", [1, kinematics.SOA_MIN_BATCH + 1])
def test_autograd_gradient_is_the_com_jacobian(robots, name, n):
    robot = robots(name)
    q = robot.sample(n, generator=torch.Generator().manual_seed(6)).requires_grad_(True)
    c = robot.com(q)
    Jc = robot.com_jacobian(q.detach())
    for k in range(3):
        (g,) = torch.autograd.grad(c[:, k].sum(), q, retain_graph=True)
        torch.testing.assert_close(g, Jc[:, k], rtol=0, atol=1e-12)
    # the Jacobian itself is differentiable (second derivatives through autograd)
    Jq = robot.com_jacobian(q)
    (h,) = torch.autograd.grad(Jq.sum(), q)
    assert h.shape == q.shape and torch.isfinite(h).all()


def test_finite_differences(robots):
    robot = robots("baxter")
    q = robot.sample(1, generator=torch.Generator().manual_seed(7))[0]
    Jc = robot.com_jacobian(q)
    eps = 1e-6
    for i in range(robot.dof):
        dq = torch.zeros_like(q)
        dq[i] = eps
        fd = (robot.com(q + dq) - robot.com(q - dq)) / (2 * eps)
        torch.testing.assert_close(fd, Jc[:, i], rtol=0, atol=1e-8)


# A chain (j1, j2) with everything the rule covers: a heavy base link, a link fixed mid-chain,
# inertials with rotations, and links off the chain held at their clamped zero: a revolute joint
# whose limits exclude 0 (held at 0.3), its mimic (2 * 0.3 + 0.1), a prismatic joint (held at its
# lower limit 0.05), a continuous joint (0); the end link carries no inertial.
HELD_URDF = """<robot name="held">
  <link name="root"><inertial><origin xyz="0.1 -0.2 0.05" rpy="0.3 0.2 0.1"/><mass value="5.5"/>
    <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <link name="l1"><inertial><origin xyz="0.02 0.03 0.2"/><mass value="2.25"/>
    <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <link name="l1b"><inertial><origin xyz="-0.05 0.01 0.07" rpy="1 0 0"/><mass value="0.75"/>
    <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.3 0 0.01"/><mass value="1.5"/>
    <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <link name="tip"/>
  <link name="side"><inertial><origin xyz="0 0.1 0.2"/><mass value="0.8"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="side_m"><inertial><origin xyz="0.05 0 0"/><mass value="0.4"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="slide"><inertial><origin xyz="0 0 0.03"/><mass value="0.3"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="spin"><inertial><origin xyz="0.04 0.04 0"/><mass value="0.2"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="root"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0.4"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="fix" type="fixed"><parent link="l1"/><child link="l1b"/>
    <origin xyz="0.1 0 0.1" rpy="0.2 0.1 0"/></joint>
  <joint name="j2" type="revolute"><parent link="l1b"/><child link="l2"/>
    <origin xyz="0 0.1 0.25" rpy="0.5 0 0"/><axis xyz="0 1 1"/>
    <limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="tipj" type="fixed"><parent link="l2"/><child link="tip"/>
    <origin xyz="0.4 0 0"/></joint>
  <joint name="sj" type="revolute"><parent link="l1b"/><child link="side"/>
    <origin xyz="0.05 -0.1 0" rpy="0 0.3 0"/><axis xyz="1 0 0"/>
    <limit lower="0.3" upper="1.0" effort="1" velocity="1"/></joint>
  <joint name="smj" type="revolute"><parent link="side"/><child link="side_m"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 1 0"/><mimic joint="sj" multiplier="2" offset="0.1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="pj" type="prismatic"><parent link="l2"/><child link="slide"/>
    <origin xyz="0.2 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0.05" upper="0.2" effort="1" velocity="1"/></joint>
  <joint name="cj" type="continuous"><parent link="slide"/><child link="spin"/>
    <origin xyz="0 0 0.05" rpy="0.1 0 0"/><axis xyz="0 0 1"/></joint>
</robot>"""


def test_links_off_the_chain_are_held_at_their_clamped_zero():
    robot = difik.load(HELD_URDF, ee="tip")
    assert robot.joint_names == ["j1", "j2"]
    assert not {"side", "side_m", "slide", "spin"} & set(robot.frames)
    assert robot.mass == pytest.approx(5.5 + 2.25 + 0.75 + 1.5 + 0.8 + 0.4 + 0.3 + 0.2, rel=1e-15)
    assert _held_values(robot) == pytest.approx({"sj": 0.3, "smj": 0.7, "pj": 0.05, "cj": 0.0})
    q = robot.sample(8, generator=torch.Generator().manual_seed(8))
    c_err, J_err = _max_err(robot, q)
    assert c_err < TOL64 and J_err < TOL64, (c_err, J_err)
    # the same held links moved by hand: the whole tree at those values gives the same
    whole = difik.load(HELD_URDF, ee=None)
    assert whole.ee is None or set(whole.joint_names) >= {"j1", "j2", "sj", "pj", "cj"}
    held = {"sj": 0.3, "pj": 0.05, "cj": 0.0}
    qw = torch.zeros(8, whole.dof, dtype=torch.float64)
    for i, name in enumerate(whole.joint_names):
        qw[:, i] = q[:, robot.joint_names.index(name)] if name in robot.joint_names else held[name]
    torch.testing.assert_close(robot.com(q), whole.com(qw), rtol=0, atol=1e-15)


def test_base_below_the_root():
    """Links above the base count too, held with the joints above it, in the base frame."""
    robot = difik.load(HELD_URDF, base="l1b", ee="tip")
    assert robot.joint_names == ["j2"] and "root" not in robot.frames
    q = robot.sample(5, generator=torch.Generator().manual_seed(9))
    c_err, J_err = _max_err(robot, q)
    assert c_err < TOL64 and J_err < TOL64, (c_err, J_err)


def test_tree_spec_holds_each_links_inertial(robots):
    robot = robots("panda_full")
    t = robot.tree
    F = len(t.frame_names)
    assert t.frame_mass.shape == (F,) and t.frame_com.shape == (F, 3)
    i = t.frame_names.index("panda_hand")
    assert t.frame_mass[i] == 0.73 and list(t.frame_com[i]) == [-0.01, 0.0, 0.03]
    assert t.frame_mass[t.frame_names.index("panda_link8")] == 0.0  # mass 0 in the URDF
    assert t.frame_mass[t.frame_names.index("panda_hand_tcp")] == 0.0
    i = t.frame_names.index("panda_link0")
    assert t.frame_mass[i] == 0.629769 and list(t.frame_com[i]) == [-0.041018, -0.00014, 0.049974]
    # the chain's TreeSpec holds only its own frames' masses: the fingers are added by com
    chain = robots("panda").tree
    assert "panda_leftfinger" not in chain.frame_names
    assert chain.frame_mass.sum() == pytest.approx(robot.mass - 0.03, rel=1e-14)


def test_urdf_parsed_without_its_non_kinematic_elements_keeps_its_masses():
    """PR2's URDF needs the parser's retry without <inertial> & co.: the masses come from the
    XML text itself."""
    text = (example_robot_data_dir() / "pr2_description/urdf/pr2.urdf").read_text()
    robot = difik.load(text)
    q = robot.sample(2, generator=torch.Generator().manual_seed(10))
    c_ref, J_ref, total = pin_com(robot, q)
    assert robot.mass == pytest.approx(total, rel=1e-14) and total > 200
    np.testing.assert_allclose(robot.com(q).numpy(), c_ref, atol=TOL64, rtol=0)
    np.testing.assert_allclose(robot.com_jacobian(q).numpy(), J_ref, atol=TOL64, rtol=0)


NO_MASS_URDF = """<robot name="massless">
  <link name="a"/><link name="b"/>
  <joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>"""


def test_no_inertial_masses_is_a_clear_error():
    robot = difik.load(NO_MASS_URDF)
    assert robot.mass == 0.0
    assert list(robot.tree.frame_mass) == [0.0, 0.0]
    for fn in (robot.com, robot.com_jacobian, robot.com_and_jacobian):
        with pytest.raises(difik.errors.InvalidArgumentError, match="no <inertial> masses"):
            fn(torch.zeros(1))
    # still a ValueError for callers that catch the built-in one
    with pytest.raises(ValueError):
        robot.com(torch.zeros(1))


def test_negative_mass_is_refused():
    text = NO_MASS_URDF.replace('<link name="b"/>', '<link name="b"><inertial><mass value="-1"/>'
                                '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/>'
                                '</inertial></link>')
    robot = difik.load(text)
    with pytest.raises(difik.errors.InvalidArgumentError, match="negative or not finite"):
        robot.com(torch.zeros(1))


def test_mass_only_on_links_no_joint_moves():
    """Masses only where no coordinate moves them: a constant centre of mass, zero Jacobian."""
    text = NO_MASS_URDF.replace('<link name="a"/>', '<link name="a"><inertial><origin '
                                'xyz="0.1 0.2 0.3"/><mass value="2"/><inertia ixx="1" ixy="0" '
                                'ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>')
    robot = difik.load(text)
    q = torch.tensor([[0.3], [-0.5]], dtype=torch.float64, requires_grad=True)
    c = robot.com(q)
    torch.testing.assert_close(c.detach(), torch.tensor([[0.1, 0.2, 0.3]] * 2, dtype=torch.float64))
    assert robot.com_jacobian(q).shape == (2, 3, 1) and not robot.com_jacobian(q).any()
    c.sum().backward()
    assert q.grad is not None and not q.grad.any()


@pytest.mark.parametrize("name", ["panda", "talos"])
def test_subtree_jacobian_equals_the_sum_of_point_jacobians(robots, name):
    """The per-joint subtree sum and the fallback (each massive frame's point Jacobian, used when
    a joint owns no frame) agree."""
    robot = robots(name)
    k = robot._com_tensors()
    other = robot.to()
    object.__setattr__(other, "_com_t", {**k, "joints": False})
    for n in (3, kinematics.SOA_MIN_BATCH + 2):
        q = robot.sample(n, generator=torch.Generator().manual_seed(11))
        c, Jc = other.com_and_jacobian(q)
        torch.testing.assert_close(c, robot.com(q), rtol=0, atol=1e-15)
        torch.testing.assert_close(Jc, robot.com_jacobian(q), rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", CHAINS + TREES + ["held", "held_tree", "g1_lifted"])
def test_symbolic_com_is_the_torch_com(robots, name):
    """The SX loop's centre of mass (one pass down the tree, the Jacobian from the subtree
    sums) against Robot.com_and_jacobian (itself against Pinocchio above), com and com_xy."""
    from difik.floating import lifted
    from difik.ik import com

    robot = {"held": lambda: difik.load(HELD_URDF, ee="tip"),
             "held_tree": lambda: difik.load(HELD_URDF, ee=None),
             "g1_lifted": lambda: lifted(difik.load("g1", floating=True))}.get(
        name, lambda: robots(name))()
    q = robot.sample(4, generator=torch.Generator().manual_seed(2))
    c, Jc = robot.com_and_jacobian(q)
    for frame in ("com", "com_xy"):
        fn = com.symbolic(robot, frame)
        for i in range(len(q)):
            p, R, J = (np.asarray(v) for v in fn(q[i].numpy()))
            want_c, want_J = c[i].numpy().copy(), Jc[i].numpy().copy()
            if frame == "com_xy":
                want_c[2], want_J[2] = 0.0, 0.0
            np.testing.assert_allclose(p.ravel(), want_c, atol=1e-14, rtol=0)
            np.testing.assert_allclose(J[:3], want_J, atol=1e-14, rtol=0)
            assert (J[3:] == 0).all() and (R == np.eye(3)).all()
