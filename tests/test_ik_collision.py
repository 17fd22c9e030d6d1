"""Collision-aware IK: difik.ik.solve and difik.ik.Tracker with world= and self_collision=True,
checked by the sphere model and by coal's exact mesh distances."""

import pytest
import torch

import difik
from difik import ik
from difik.errors import InputTypeError, InvalidArgumentError

POS_TOL, ROT_TOL = 1e-5, 1e-4


def gen(seed):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


def _benchmark():
    """benchmarks/collision.py: its scene and its coal reference."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import collision

    return collision


@pytest.fixture(scope="module")
def world():
    return _benchmark().table_world()


@pytest.fixture(scope="module")
def cases(panda, world):
    """Targets of configurations the sphere model finds clear by 2 cm (so a clear answer exists)
    whose plain IK answer is in collision by the same model."""
    q = panda.sample(600, gen(1))
    d = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    q = q[d > 0.02][:120]
    T = panda.fk(q)
    plain = ik.solve(panda, T, generator=gen(2))
    dp = difik.collision.min_distance(panda, plain.q, world=world, self_collision=True)
    hit = dp < 0
    assert int(hit.sum()) >= 3, "the scene should put some plain answers in collision"
    return T[hit][:8], plain


def coal_clearance(robot, world, q):
    """Exact mesh distances (coal) between the moving links and the obstacles of ``world``,
    and of the SRDF's self pairs, for configurations ``q (N, dof)``."""
    ref = _benchmark().Coal(robot, world)
    return ref.world_distance(q), ref.self_distance(q)


def test_answers_keep_clear_and_say_so(panda, world, cases):
    T, _ = cases
    res = ik.solve(panda, T, world=world, self_collision=True, generator=gen(3))
    assert res.min_distance is not None and res.min_distance.shape == T.shape[:1]
    # the flags recomputed from the returned q
    d = difik.collision.min_distance(panda, res.q, world=world, self_collision=True)
    torch.testing.assert_close(res.min_distance, d, rtol=0, atol=1e-12)
    Tq = panda.fk(res.q)
    pos = (Tq[:, :3, 3] - T[:, :3, 3]).norm(dim=-1)
    assert bool((res.success == ((pos <= POS_TOL) & (res.rot_err <= ROT_TOL) & (d >= 0)
                                 & panda.within_limits(res.q))).all())
    assert float(res.success.double().mean()) >= 0.75
    # conservative: what the spheres call clear, coal's exact meshes find clear
    cw, cs = coal_clearance(panda, world, res.q[res.success].numpy())
    assert (cw > 0).all() and (cs > 0).all()


def test_margin_is_kept(panda, world, cases):
    T, _ = cases
    res = ik.solve(panda, T[:3], world=world, self_collision=True, margin=0.01,
                   generator=gen(4))
    assert bool((res.min_distance[res.success] >= 0.01).all())
    assert bool(res.success.any())


def test_single_call_and_no_collision_fast_path(panda, world, cases):
    T, _ = cases
    one = ik.solve(panda, T[0], world=world, self_collision=True, generator=gen(5))
    assert one.q.shape == (7,) and one.min_distance.shape == ()
    # a target whose plain answer is clear: the same answer as without collisions
    q = panda.sample(50, gen(6))
    d = difik.collision.min_distance(panda, q, world=world, self_collision=True)
    qf = q[d > 0.1][0]
    plain = ik.solve(panda, panda.fk(qf), q0=qf)
    safe = ik.solve(panda, panda.fk(qf), q0=qf, world=world, self_collision=True)
    if float(difik.collision.min_distance(panda, plain.q, world=world,
                                          self_collision=True)) > 0:
        torch.testing.assert_close(safe.q, plain.q, rtol=0, atol=0)


def test_bad_collision_arguments(panda, world):
    T = panda.fk(panda.sample(1, gen(7)))[0]
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve(panda, T, world=world, margin=-0.01)
    with pytest.raises(InvalidArgumentError, match="margin"):
        ik.solve(panda, T, margin=0.01)
    with pytest.raises(InputTypeError, match="World"):
        ik.solve(panda, T, world=[("box", 1)])
    Tg = T.clone().requires_grad_(True)
    with pytest.raises(InvalidArgumentError, match="gradients"):
        ik.solve(panda, Tg, world=world)


def test_tracker_moves_the_elbow_out_of_an_obstacle_in_the_null_space(panda):
    """A ball where the Panda's self-motion would take the elbow: from a start inside it, the
    tracker holds the hand's pose and moves the elbow out through the null space (the
    clearance push), within the velocity limits, and says success only once clear."""
    q0 = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    J = panda.jacobian(q0)
    n = torch.linalg.svd(J).Vh[-1]  # the self-motion direction
    v = panda.jacobian(q0, frame="panda_link4")[:3] @ n
    c = panda.fk(q0, frame="panda_link4")[:3, 3] - 0.12 * v / v.norm()
    w = difik.World().add_sphere("ball", center=tuple(c.tolist()), radius=0.05)
    assert float(difik.collision.min_distance(panda, q0, world=w, self_collision=False)) < 0
    T = panda.fk(q0)
    tr = ik.Tracker(panda, q0=q0, dt=0.01, world=w)
    q_prev, vmax = q0, panda.velocity_limits * 0.01
    for k in range(80):
        res = tr.step(T)
        assert bool(((res.q - q_prev).abs() <= vmax + 1e-12).all())
        d = float(difik.collision.min_distance(panda, res.q, world=w, self_collision=False))
        assert float(res.min_distance) == pytest.approx(d, abs=1e-12)
        assert not bool(res.success) or d >= 0
        q_prev = res.q
    assert bool(res.success) and float(res.min_distance) > 0.01
    assert float(res.pos_err) <= POS_TOL and float(res.rot_err) <= ROT_TOL
