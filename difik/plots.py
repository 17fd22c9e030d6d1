"""Plots: loss curves, IK predictions and arm drawings.

matplotlib is optional (``pip install difik[plots]``) and imported only inside these functions.
They draw on a ``matplotlib.figure.Figure`` (no pyplot, no GUI backend needed), save it when a
``path`` is given, and return it.
"""

from __future__ import annotations

import os

import torch

from .errors import InvalidArgumentError, ShapeError

INSTALL_HINT = ("difik.plots needs matplotlib: pip install difik[plots]  "
                "(or: pip install matplotlib)")


def _figure(ax=None, figsize=(6.0, 4.0)):
    """``(fig, ax)``: a new Figure with one axes, or ``ax``'s own figure."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(INSTALL_HINT) from exc
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _save(fig, path):
    if path is not None:
        path = os.fspath(path)
        parent = os.path.dirname(path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        fig.savefig(path, dpi=120)


def plot_losses(history, path=None, ax=None, title: str | None = None, log: bool = True):
    """Training and validation loss per epoch.

    Args:
        history: a :class:`difik.learn.History` (or a dict with ``train_loss`` and ``val_loss``).
        path: save the figure there (PNG, PDF, ... by extension); None: only return it.
        ax: draw into an existing matplotlib axes instead of a new figure.
        title: the axes title. log: logarithmic loss axis.

    Returns:
        the matplotlib ``Figure``.
    """
    train = history["train_loss"] if isinstance(history, dict) else history.train_loss
    val = history["val_loss"] if isinstance(history, dict) else history.val_loss
    if len(train) == 0:
        raise InvalidArgumentError("the history is empty: nothing to plot")
    fig, ax = _figure(ax)
    epochs = range(1, len(train) + 1)
    ax.plot(epochs, train, label="training")
    if len(val) and any(v == v for v in val):  # not all NaN
        ax.plot(range(1, len(val) + 1), val, label="validation")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss [m$^2$]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    _save(fig, path)
    return fig


def plot_arm(robot, q, path=None, ax=None, target=None, plane: str = "xy", title=None,
             color=None, label=None):
    """Draw the chain's links at ``q`` projected onto a base-frame plane.

    Args:
        robot: a :class:`difik.Robot`.
        q: ``(dof,)`` one configuration or ``(n, dof)`` several (drawn over each other).
        path: save the figure there; ax: draw into this axes.
        target: optional ``(3,)`` / ``(n, 3)`` positions or ``(4, 4)`` / ``(n, 4, 4)`` poses,
            drawn as crosses.
        plane: ``"xy"``, ``"xz"`` or ``"yz"``.
        title, color, label: passed to matplotlib.

    The drawing joins the origins of ``robot.link_poses(q)`` (base to end effector); joints are
    dots, the end effector a square.
    """
    axes = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
    if plane not in axes:
        raise InvalidArgumentError(f"plane must be one of {', '.join(axes)}, got {plane!r}")
    i, j = axes[plane]
    q = robot.as_q(q)
    qs = q.reshape(-1, robot.dof)
    with torch.no_grad():
        pts = robot.link_poses(qs)[..., :3, 3].double().cpu()  # (n, links, 3)
    fig, ax = _figure(ax, figsize=(5.0, 5.0))
    for k in range(pts.shape[0]):
        x, y = pts[k, :, i].numpy(), pts[k, :, j].numpy()
        line, = ax.plot(x, y, "-o", color=color, ms=4, lw=2,
                        label=label if k == 0 else None)
        ax.plot(x[-1:], y[-1:], "s", color=line.get_color(), ms=6)
    if target is not None:
        t = torch.as_tensor(target).double().cpu()
        if t.dim() >= 2 and t.shape[-2:] == (4, 4):
            t = t[..., :3, 3]
        if t.shape[-1] != 3:
            raise ShapeError("target", tuple(t.shape), "(*batch, 3) positions or (*batch, 4, 4)")
        t = t.reshape(-1, 3)
        ax.plot(t[:, i].numpy(), t[:, j].numpy(), "x", color="red", ms=10, mew=2,
                label="target")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    if label is not None or target is not None:
        ax.legend()
    _save(fig, path)
    return fig


def plot_ik_predictions(robot, model, targets, path=None, ax=None, plane: str = "xy",
                        title=None):
    """Targets as open circles and FK of ``model(targets)`` as red dots, the MSE written on the
    plot (the planar study's prediction plot). ``targets``: ``(n, 3)`` positions or ``(n, 4, 4)``.

    Returns the ``Figure``; ``fig.difik_mse`` holds the MSE [m^2] over the plane's coordinates.
    """
    axes = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
    if plane not in axes:
        raise InvalidArgumentError(f"plane must be one of {', '.join(axes)}, got {plane!r}")
    i, j = axes[plane]
    t = torch.as_tensor(targets)
    with torch.no_grad():
        q = model(t)
        p = robot.fk(q.to(dtype=robot.dtype, device=robot.device))[..., :3, 3].double().cpu()
    tp = (t[..., :3, 3] if t.dim() >= 2 and t.shape[-2:] == (4, 4) else t).double().cpu()
    d = (p - tp)[..., [i, j]]
    mse = float((d * d).mean())
    fig, ax = _figure(ax, figsize=(5.0, 5.0))
    ax.plot(tp[:, i].numpy(), tp[:, j].numpy(), "o", mfc="none", color="C0", label="target")
    ax.plot(p[:, i].numpy(), p[:, j].numpy(), ".", color="red", label="FK(model(target))")
    ax.text(0.02, 0.98, f"MSE = {mse:.3g} m$^2$", transform=ax.transAxes, va="top")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    _save(fig, path)
    fig.difik_mse = mse
    return fig
