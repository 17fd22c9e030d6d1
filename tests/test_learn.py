"""Tests of difik.learn: tiny trainings, output bounds, Jacobians, metrics and checkpoints.

Trainings are tiny (a few seconds on one core); each must cut its loss by a stated factor.
Jacobians are checked against finite differences in float64 and against a hand-computed case.
"""

from __future__ import annotations

import math

import pytest
import torch

import difik
from difik import CheckpointError, InvalidArgumentError, ShapeError
from difik.learn import (
    FKConfig,
    FKNet,
    IKConfig,
    IKNet,
    evaluate_fk,
    evaluate_ik,
    jacobian_errors,
    load_model,
    matrix_to_rotation_6d,
    model_jacobian,
    position_errors,
    rotation_6d_to_matrix,
    save,
    train_fk,
    train_ik,
)
from difik.learn.models import joint_bounds


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def r2():
    return difik.load("planar_2r")


@pytest.fixture(scope="module")
def r5():
    return difik.load("spatial_5r")


@pytest.fixture(scope="module")
def panda():
    return difik.load("panda")


@pytest.fixture(scope="module")
def planar3():
    return difik.load("planar_3link")


def _fk_net(robot, output, seed=0, dtype=torch.float64, hidden=(16, 16)):
    torch.manual_seed(seed)
    return FKNet(joint_types=robot.joint_types, lower=robot.lower.tolist(),
                 upper=robot.upper.tolist(), hidden=hidden, output=output,
                 pos_offset=[0.1, -0.2, 0.3], pos_scale=[0.5, 0.4, 0.3]).to(dtype)


# ------------------------------------------------------------------------------ rotation head


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
def test_6d_gives_rotations_and_round_trips(batch):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*batch, 6, generator=g, dtype=torch.float64)
    R = rotation_6d_to_matrix(x)
    eye = torch.eye(3, dtype=torch.float64)
    assert R.shape == (*batch, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(batch, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-12)


def test_6d_shape_error():
    with pytest.raises(ShapeError):
        rotation_6d_to_matrix(torch.zeros(4, 5))


# ------------------------------------------------------------------------------ FK network


@pytest.mark.parametrize("output", ["pose", "position"])
def test_fk_net_shapes(panda, output):
    net = _fk_net(panda, output)
    for batch in [(), (1,), (3, 1, 2)]:
        q = torch.zeros(*batch, 7, dtype=torch.float64)
        out = net(q)
        assert out.shape == ((*batch, 4, 4) if output == "pose" else (*batch, 3))
        J = net.jacobian(q)
        assert J.shape == (*batch, 6 if output == "pose" else 3, 7)
    if output == "pose":
        T = net(panda.sample(5))
        eye = torch.eye(3, dtype=torch.float64)
        assert torch.allclose(T[:, :3, :3].transpose(-1, -2) @ T[:, :3, :3], eye.expand(5, 3, 3),
                              atol=1e-12)
        assert torch.equal(T[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(5, 4))
    with pytest.raises(ShapeError):
        net(torch.zeros(4, 6))


def _fd_jacobian(model, q, h=1e-6):
    """Central differences of the model, in the Jacobian convention (angular rows from dR R^T)."""
    cols = []
    for i in range(q.shape[-1]):
        dq = torch.zeros_like(q)
        dq[..., i] = h
        plus, minus = model(q + dq), model(q - dq)
        d = (plus - minus) / (2 * h)
        if d.shape[-2:] == (4, 4):
            W = d[..., :3, :3] @ model(q)[..., :3, :3].transpose(-1, -2)
            w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)
            cols.append(torch.cat([d[..., :3, 3], w], -1))
        else:
            cols.append(d)
    return torch.stack(cols, -1)


@pytest.mark.parametrize("output", ["pose", "position"])
def test_fk_net_jacobian_matches_finite_differences(panda, output):
    net = _fk_net(panda, output)
    q = panda.sample(6, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        J_fd = _fd_jacobian(net, q)
    J = net.jacobian(q)
    assert torch.allclose(J, J_fd, atol=1e-7, rtol=1e-6)


def test_fk_net_prismatic_encoding_jacobian():
    urdf = """<robot name="rp"><link name="a"/><link name="b"/><link name="c"/>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>
        <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
      <joint name="j2" type="prismatic"><parent link="b"/><child link="c"/>
        <origin xyz="0.1 0 0"/><axis xyz="1 0 0"/>
        <limit lower="0.1" upper="0.5" effort="1" velocity="1"/></joint></robot>"""
    robot = difik.load(urdf)
    net = _fk_net(robot, "position")
    q = robot.sample(4, generator=torch.Generator().manual_seed(2))
    feats = net.encoding(q)
    assert feats.shape == (4, 3)
    assert float(feats[:, 2].abs().max()) <= 1.0
    with torch.no_grad():
        J_fd = _fd_jacobian(net, q)
    assert torch.allclose(net.jacobian(q), J_fd, atol=1e-7, rtol=1e-6)


def test_model_jacobian_is_differentiable_twice(r2):
    """The Sobolev loss trains through the Jacobian: its gradient w.r.t. the weights must be the
    one finite differences of the weights give."""
    net = _fk_net(r2, "position", hidden=(8,))
    q = r2.sample(3, generator=torch.Generator().manual_seed(3))
    W = net.net[0].weight

    def loss():
        return model_jacobian(net, q, create_graph=True).pow(2).sum()

    g = torch.autograd.grad(loss(), W)[0]
    h = 1e-6
    with torch.no_grad():
        W[0, 0] += h
        up = loss()
        W[0, 0] -= 2 * h
        down = loss()
        W[0, 0] += h
    assert float(g[0, 0]) == pytest.approx(float((up - down) / (2 * h)), rel=1e-6, abs=1e-9)


# ------------------------------------------------------------------------------ metrics


def test_jacobian_metric_hand_computed(r2):
    """A linear 'model' p = A q + b has Jacobian A; the planar 2R arm (links 0.1 m) at q = 0 has
    J_v = [[0, 0], [0.2, 0.1], [0, 0]]. So the errors are known in closed form."""

    class Linear(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.A = torch.nn.Parameter(torch.tensor([[0.1, 0.0], [0.2, 0.1], [0.0, 0.05]],
                                                     dtype=torch.float64))

        def forward(self, q):
            return q @ self.A.T + 1.0

    model = Linear()
    q = torch.zeros(2, 2, dtype=torch.float64)
    J = model_jacobian(model, q)
    assert torch.equal(J, model.A.detach().expand(2, 3, 2))
    J_true = r2.jacobian(q)[:, :3]
    assert torch.allclose(J_true[0], torch.tensor([[0.0, 0.0], [0.2, 0.1], [0.0, 0.0]],
                                                  dtype=torch.float64), atol=1e-15)
    err = jacobian_errors(J, J_true)
    # Differences 0.1 at (0, 0) and 0.05 at (2, 1): squared sum 0.0125 over 6 entries;
    # ||J_true||_F^2 = 0.2^2 + 0.1^2 = 0.05, so the relative error is sqrt(0.0125 / 0.05) = 0.5.
    assert err["mse"] == pytest.approx(0.0125 / 6, rel=1e-12)
    assert err["rel_frobenius"] == pytest.approx(0.5, rel=1e-12)
    with pytest.raises(ShapeError):
        jacobian_errors(J, J_true[:, :2])


def test_position_errors_hand_computed():
    p_true = torch.zeros(2, 3, dtype=torch.float64)
    p = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    e = position_errors(p, p_true)
    assert e["mae"] == pytest.approx(3.0)
    assert e["max"] == pytest.approx(5.0)
    assert e["mae_xyz"] == pytest.approx([1.5, 2.0, 0.5])


def test_pose_net_angular_jacobian_of_exact_rotation(panda):
    """A 'model' that returns the robot's own FK has the robot's Jacobian (both rows)."""
    q = panda.sample(4, generator=torch.Generator().manual_seed(4))
    J = model_jacobian(panda.fk, q)
    assert torch.allclose(J, panda.jacobian(q), atol=1e-12)


# ------------------------------------------------------------------------------ training


def test_train_fk_reduces_loss_and_history(r2):
    model, hist = train_fk(r2, n_samples=2000, epochs=15, hidden=(32, 32), batch_size=128,
                           lr=1e-2, gamma=0.9, progress=False)
    assert len(hist) == 15 == len(hist.val_loss) == len(hist.lr) == len(hist.val_metric)
    assert hist.val_loss[-1] < hist.val_loss[0] / 20  # at least 20x
    assert hist.train_loss[-1] < hist.train_loss[0] / 20
    assert hist.lr[1] == pytest.approx(hist.lr[0] * 0.9)
    assert model.output == "position"  # 2 joints: position by default
    assert model.config["axes"] == [0, 1]  # the planar arm's z is constant
    m = evaluate_fk(model, r2, n=500, seed=99)
    assert m.pos_mae < 0.01 and m.jac_rel < 0.3  # links of 0.1 m
    assert hist.to_dict()["config"]["epochs"] == 15


def test_train_fk_pose_panda_smoke(panda):
    # Panda (7 joints): pose by default; the Jacobian-supervised pose path runs and stays finite.
    model, hist = train_fk(panda, n_samples=200, epochs=1, hidden=(16,), jacobian_weight=1.0,
                           progress=False)
    assert model.output == "pose"
    assert math.isfinite(hist.train_loss[0]) and hist.val_loss[0] < hist.initial_val_loss


def test_regression_pose_jacobian_supervision_learns_the_rotation():
    """Matching the Gram-Schmidt rotation's derivative to [w]x R_true froze the rotation at a
    constant (median error ~1 rad on this arm, loss down only 1.2x); the raw-6D objective learns
    it: the loss must fall 100x."""
    planar = difik.load("planar_3r")
    cfg = FKConfig(output="pose", n_samples=2000, epochs=20, hidden=(64, 64), batch_size=100,
                   lr=5e-3, gamma=0.95, jacobian_weight=1.0)
    model, hist = train_fk(planar, cfg, progress=False)
    assert model.output == "pose"
    assert hist.val_loss[-1] < hist.initial_val_loss / 100
    m = evaluate_fk(model, planar, n=500)
    assert m.rot_median < 0.1 and m.jac_rel_angular < 0.2


def test_jacobian_supervision_lowers_jacobian_error(r2):
    common = dict(n_samples=500, epochs=40, hidden=(32, 32), batch_size=100, lr=3e-3,
                  gamma=0.95, progress=False)
    plain, _ = train_fk(r2, **common)
    sob, _ = train_fk(r2, jacobian_weight=1.0, jacobian_fraction=1.0, **common)
    e_plain = evaluate_fk(plain, r2, n=500).jac_rel
    e_sob = evaluate_fk(sob, r2, n=500).jac_rel
    assert e_sob < e_plain


def test_train_fk_noise_and_options(r2):
    model, hist = train_fk(r2, n_samples=500, epochs=2, hidden=(8,), noise_std=0.01,
                           progress=False)
    assert len(hist) == 2
    with pytest.raises(InvalidArgumentError, match="unknown option"):
        train_fk(r2, epoch=3, progress=False)
    with pytest.raises(InvalidArgumentError):
        train_fk(r2, output="orientation", progress=False)
    with pytest.raises(InvalidArgumentError):
        train_fk(r2, activation="sigmoidal", progress=False)


def test_train_ik_reduces_loss_inside_limits(r5):
    model, hist = train_ik(r5, n_samples=3000, epochs=10, hidden=(64, 64), batch_size=256,
                           lr=3e-3, gamma=0.9, progress=False)
    assert model.target == "position"
    assert hist.val_loss[-1] < hist.val_loss[0] / 3
    q = model(difik.learn.ik_targets(r5, 500, seed=7, target="position"))
    assert bool(r5.within_limits(q).all())


def test_ik_outputs_inside_limits_even_for_far_targets(panda):
    torch.manual_seed(0)
    model = IKNet(joint_types=panda.joint_types, lower=panda.lower.tolist(),
                  upper=panda.upper.tolist(), hidden=(16,)).double()
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(50.0)  # saturate the tanh
        T = panda.fk(panda.sample(200))
        T[:, :3, 3] *= 10.0  # unreachable, far outside the training range
        q = model(T)
    assert q.shape == (200, 7)
    assert bool(panda.within_limits(q).all())


def test_ik_max_angle_bounds_every_joint(planar3):
    a = 0.5
    model, _ = train_ik(planar3, n_samples=500, epochs=1, hidden=(8,), max_angle=a,
                        progress=False)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(100.0)
        q = model(difik.learn.ik_targets(planar3, 300, seed=1, target="position"))
    assert float(q.abs().max()) <= a
    assert float(q.abs().max()) > 0.9 * a  # saturated, so the bound is what holds it


def test_ik_max_angle_none_continuous_has_no_activation(planar3):
    lo, hi, bounded = joint_bounds(planar3.joint_types, planar3.lower.tolist(),
                                   planar3.upper.tolist(), None)
    assert bounded == [False, False, False]
    torch.manual_seed(0)
    model = IKNet(joint_types=planar3.joint_types, lower=planar3.lower.tolist(),
                  upper=planar3.upper.tolist(), hidden=(4,), target="position").double()
    x = torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64)
    raw = model.net(model.features(x))
    wrapped = torch.remainder(raw + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(model(x), wrapped)  # identity up to the 2 pi wrap


def test_max_angle_without_range_is_an_error(panda):
    # Panda joint 4 is limited to [-3.07, -0.07] rad: max_angle = 0.05 leaves it nothing.
    with pytest.raises(InvalidArgumentError, match="no range"):
        joint_bounds(panda.joint_types, panda.lower.tolist(), panda.upper.tolist(), 0.05)


def test_train_ik_planar_study_interface(planar3):
    """The planar study's call: given targets, full batch, relu, no output activation."""
    g = torch.linspace(0.2, 1.8, 12)
    X, Y = torch.meshgrid(g, g, indexing="ij")
    targets = torch.stack([X.flatten(), Y.flatten(), torch.zeros(X.numel())], -1)
    model, hist = train_ik(planar3, targets=targets, hidden=[12, 24], activation="relu",
                           max_angle=None, lr=0.01, gamma=0.995, epochs=150, batch_size=None,
                           val_fraction=0.2, progress=False)
    assert model.config["axes"] == [0, 1]
    assert hist.val_loss[-1] < hist.val_loss[0] / 10
    err = evaluate_ik(model, planar3, targets)
    assert err.within_limits == 1.0


def test_multi_hypothesis_head(r5):
    model, hist = train_ik(r5, n_samples=2000, epochs=3, hidden=(32,), n_hypotheses=4,
                           progress=False)
    t = difik.learn.ik_targets(r5, 50, seed=3, target="position")
    hyp = model.hypotheses(t)
    assert hyp.shape == (50, 4, 5)
    best = model(t)
    err_all = (r5.fk(hyp.double())[..., :3, 3] - t[:, None]).norm(dim=-1)
    err_best = (r5.fk(best.double())[..., :3, 3] - t).norm(dim=-1)
    assert torch.allclose(err_best, err_all.min(-1).values, atol=1e-6)
    model.attach(None)
    with pytest.raises(InvalidArgumentError, match="attach"):
        model(t)


# ------------------------------------------------------------------------------ checkpoints


@pytest.mark.parametrize("kind", ["fk", "ik"])
def test_checkpoint_round_trip(tmp_path, r5, kind):
    if kind == "fk":
        model, _ = train_fk(r5, n_samples=300, epochs=1, hidden=(8, 8), progress=False)
        x = r5.sample(5)
    else:
        model, _ = train_ik(r5, IKConfig(n_samples=300, epochs=1, hidden=(8,), n_hypotheses=2),
                            progress=False)
        x = difik.learn.ik_targets(r5, 5, target="position")
    path = tmp_path / f"{kind}.pt"
    save(model, path)
    loaded = load_model(path, r5)
    assert type(loaded) is type(model)
    assert loaded.config == model.config
    with torch.no_grad():
        assert torch.equal(loaded(x), model(x))


def test_checkpoint_refuses_another_robot(tmp_path, r2, r5):
    model, _ = train_fk(r5, n_samples=200, epochs=1, hidden=(8,), progress=False)
    path = tmp_path / "r5.pt"
    save(model, path)
    with pytest.raises(CheckpointError) as info:
        load_model(path, r2)
    msg = str(info.value)
    assert "spatial_5r" in msg and "planar_2r" in msg
    assert r5.fingerprint in msg and r2.fingerprint in msg
    assert info.value.found["fingerprint"] == r5.fingerprint
    assert isinstance(info.value, ValueError)


def test_checkpoint_refuses_corrupt_files(tmp_path, r5):
    model, _ = train_fk(r5, n_samples=200, epochs=1, hidden=(8,), progress=False)
    good = tmp_path / "good.pt"
    save(model, good)
    data = good.read_bytes()
    cases = {"garbage.pt": b"this is not a checkpoint" * 10,
             "truncated.pt": data[: len(data) // 2],
             "empty.pt": b""}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError):
            load_model(tmp_path / name, r5)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a difik.learn checkpoint"):
        load_model(other, r5)
    ckpt = torch.load(good, weights_only=True)
    ckpt["state_dict"] = {k: v[..., :1] for k, v in ckpt["state_dict"].items()}
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(tmp_path / "mismatch.pt", r5)
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt", r5)


# ------------------------------------------------------------------------------ plots


def test_plots_write_files(tmp_path, planar3):
    pytest.importorskip("matplotlib")
    from difik import plots

    model, hist = train_ik(planar3, n_samples=300, epochs=2, hidden=(8,), progress=False)
    plots.plot_losses(hist, tmp_path / "loss.png", title="ik")
    plots.plot_arm(planar3, torch.tensor([0.3, 0.5, -0.2]), tmp_path / "arm.png",
                   target=torch.tensor([1.0, 1.0, 0.0]))
    fig = plots.plot_ik_predictions(planar3, model, torch.tensor([[1.0, 1.0, 0.0]]),
                                    tmp_path / "pred.png")
    assert fig.difik_mse >= 0
    for name in ("loss.png", "arm.png", "pred.png"):
        assert (tmp_path / name).stat().st_size > 1000


# ------------------------------------------------------------------------------ usability


def test_device_argument_progress_bar_and_json_history(r2, capsys):
    import json

    model, hist = train_fk(r2, n_samples=200, epochs=2, hidden=(8,), device="cpu", progress=True)
    assert next(model.parameters()).device.type == "cpu"
    assert "train_fk planar_2r" in capsys.readouterr().err  # the tqdm bar
    json.dumps(hist.to_dict())  # JSON-able as it is
    model, hist = train_ik(r2, n_samples=200, epochs=1, hidden=(8,), device="cpu",
                           progress=False)
    assert capsys.readouterr().err == ""
    assert model.robot is not None and model.robot.device.type == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_trains_on_cuda(r2):
    model, _ = train_fk(r2, n_samples=500, epochs=1, hidden=(8,), device="cuda", progress=False)
    assert next(model.parameters()).is_cuda
    ik, _ = train_ik(r2, n_samples=500, epochs=1, hidden=(8,), device="cuda", progress=False)
    t = difik.learn.ik_targets(r2.to(device="cuda"), 10, target="position")
    assert ik(t).is_cuda and bool(r2.to(device="cuda").within_limits(ik(t).double()).all())


def test_noise_does_not_add_a_constant_coordinate():
    """Regression: noise was added before the task coordinates were chosen, so a planar arm's
    constant z became a learned output."""
    robot = difik.load("planar_2r")
    model, _ = difik.learn.train_fk(robot, output="position", n_samples=500, epochs=1,
                                    hidden=(16,), noise_std=1e-3, progress=False)
    assert model.config["axes"] == [0, 1]
    q = robot.sample(20, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        p = model(q.to(next(model.parameters()).dtype))
    z = p[..., 2, 3] if p.dim() == 3 and p.shape[-1] == 4 else p[..., 2]
    assert float(z.abs().max()) == 0.0
