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


def plot_robot_3d(robot, q, path=None, ax=None, title=None, axes_every: int = 1,
                  highlight=None, elev: float = 20.0, azim: float = -60.0, color=None,
                  axis_length: float | None = None):
    """A 3D skeleton of a whole robot from ``robot.frame_poses(q)``: each link is a segment from
    its parent frame's origin, each frame a small RGB triad (x, y, z).

    Args:
        q: ``(dof,)`` one configuration or ``(n, dof)`` several, drawn over each other.
        path: save the figure there; ax: a 3D axes to draw into.
        axes_every: draw the triad of every k-th frame (0: none).
        highlight: frame names drawn as large dots (fingertips, grippers).
        elev, azim: the view [deg]. axis_length: of the triads [m] (default: 4% of the size).

    Returns the ``Figure``.
    """
    q = robot.as_q(q)
    qs = q.reshape(-1, robot.dof)
    with torch.no_grad():
        P = robot.frame_poses(qs).double().cpu()  # (n, F, 4, 4)
    parent = robot.tree.frame_parent
    if ax is None:
        fig, _ = _figure(figsize=(6.0, 6.0))
        fig.clf()
        ax = fig.add_subplot(projection="3d")
    else:
        fig = ax.figure
    o = P[..., :3, 3]
    span = float((o.reshape(-1, 3).amax(0) - o.reshape(-1, 3).amin(0)).max().clamp_min(1e-3))
    L = axis_length if axis_length is not None else 0.04 * span
    names = robot.frames
    hl = [names.index(h) for h in (highlight or [])]
    branch = _branch_colors(robot)
    for k in range(P.shape[0]):
        c = color or (f"C{k % 10}" if P.shape[0] > 1 else None)
        for f in range(1, len(names)):
            a, b = o[k, parent[f]], o[k, f]
            ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], "-", color=c or branch[f], lw=1.8)
        if axes_every:
            for f in range(0, len(names), axes_every):
                for i, rgb in enumerate(("r", "g", "b")):
                    e = o[k, f] + L * P[k, f, :3, i]
                    ax.plot([o[k, f, 0], e[0]], [o[k, f, 1], e[1]], [o[k, f, 2], e[2]], "-",
                            color=rgb, lw=0.8)
        if hl:
            h = o[k, hl]
            ax.scatter(h[:, 0], h[:, 1], h[:, 2], s=30, color=c or [branch[i] for i in hl],
                       edgecolor="k", depthshade=False)
    lo, hi = o.reshape(-1, 3).amin(0), o.reshape(-1, 3).amax(0)
    mid, half = (lo + hi) / 2, span / 2 * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.view_init(elev=elev, azim=azim)
    if title:
        ax.set_title(title)
    _save(fig, path)
    return fig


def _branch_colors(robot) -> list:
    """A color per frame: a new one where the tree branches into subtrees that move (the fingers
    of a hand, the arms of a bimanual robot), the parent's otherwise."""
    t = robot.tree
    F = len(t.frame_names)
    moves = [False] * F  # the frame's subtree holds a movable joint
    for f in range(F - 1, 0, -1):
        if t.frame_joint[f] != t.frame_joint[t.frame_parent[f]]:
            moves[f] = True
        if moves[f]:
            moves[t.frame_parent[f]] = True
    kids = [[] for _ in range(F)]
    for f in range(1, F):
        kids[t.frame_parent[f]].append(f)
    color, n = ["0.35"] * F, 0
    for f in range(1, F):
        p = t.frame_parent[f]
        if moves[f] and sum(moves[c] for c in kids[p]) > 1:
            color[f] = f"C{n % 10}"
            n += 1
        else:
            color[f] = color[p]
    return color
