"""The browser viewer: a robot drawn with its URDF meshes in a viser page, posed by difik's FK.

    viewer = difik.viz.view("panda", port=8080)        # sliders, frames, a draggable IK target
    viewer = difik.viz.show(robot, q_traj)             # one configuration, or a trajectory to play
    print(viewer.url); viewer.wait()                   # keep serving until Ctrl-C

Every drawn link is posed by difik itself: :meth:`difik.Robot.frame_poses` where the robot has it
(whole trees), else :meth:`difik.Robot.link_poses` (the chain). A URDF link that difik does not
pose (a finger hanging off a chain robot, a link above the base) is drawn rigidly attached to its
nearest posed ancestor, its own joints at zero. Poses are in the robot's base frame, drawn at the
scene origin with z up; units are meters and radians.

The meshes come from the URDF's ``<visual>`` elements, loaded by yourdfpy and trimesh
(``.dae`` through pycollada); ``package://`` paths are resolved against the installed
example-robot-data and the URDF's own folder. A link whose mesh files cannot be found is drawn
as simple shapes (a ball at its origin, a rod to each child joint) and the missing files are
listed in :attr:`Viewer.missing_meshes`, printed, and shown in the page; a URDF without any
visual (the bundled planar arms) is drawn entirely that way.

A target (viser transform control) on a frame drives the arm like a teleoperated one: each target
keeps a :class:`difik.ik.Tracker` on the chain from the base to its frame (``dt =``
:attr:`Viewer.ik_dt`, about the page's update rate; the posture it relaxes towards is the
configuration shown when the target was made). Every time the target moves, up to
:attr:`Viewer.ik_ticks` tracker steps run towards it, stopping once it is reached; each step moves
every joint by at most its velocity limit times ``dt``, so the arm follows a drag continuously, on
the branch it is on, without jumps to another solution (a target put farther than that many steps
away is approached, not reached: "NOT solved, velocity-limited" until it moves again). The robot
is shown at the last answer, with success (the target reached), the time and the position [m] /
rotation [rad] error. When the configuration changed in between (the sliders, the timeline,
:meth:`Viewer.set_q`, another target moving shared joints), the tracker starts again from the
configuration shown.

viser, yourdfpy and trimesh are the ``viz`` extra: ``pip install "difik[viz]"``; they are imported
only when a viewer is made.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .errors import (
    InvalidArgumentError,
    MissingExtraError,
    PortInUseError,
    ShapeError,
    UnknownLinkError,
)
from .urdf import resolve_mesh_path  # lives in urdf.py (difik.collision uses it too)

INSTALL = 'pip install "difik[viz]"'

#: Colour of the simple shapes drawn for links whose meshes are missing (RGB, 0-255).
FALLBACK_RGB = (230, 140, 40)


def _import_extra():
    """viser, yourdfpy and trimesh, or a :class:`MissingExtraError` naming the install command."""
    try:
        import trimesh
        import viser
        import yourdfpy
    except ImportError as exc:
        raise MissingExtraError("viz", exc.name, INSTALL) from exc
    return viser, yourdfpy, trimesh


# --------------------------------------------------------------------------------------------
# Ports
# --------------------------------------------------------------------------------------------


def port_is_free(host: str, port: int) -> bool:
    """Whether a server could listen on ``host:port`` now (bound and released at once)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # The same option asyncio's servers set, so a port in TIME_WAIT counts as free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1", start: int | None = None, tries: int = 50) -> int:
    """A free port on ``host``: the first free one after ``start``, else one the OS picks."""
    if start is not None:
        for p in range(start + 1, min(start + 1 + tries, 65536)):
            if port_is_free(host, p):
                return p
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _check_port(host: str, port: int) -> None:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise InvalidArgumentError(f"port must be an int in [0, 65535] (0: any free port), "
                                   f"got {port!r}")
    if port and not port_is_free(host, port):
        raise PortInUseError(host, port, free_port(host, port))


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


@dataclass
class _Part:
    """One mesh drawn rigidly with a posed frame: ``T_frame_mesh`` already applied."""

    frame: str
    name: str
    mesh: object  # trimesh.Trimesh in the frame's coordinates


def _drawn_frames(robot) -> list[str]:
    """The links difik poses: ``robot.frames`` (trees) or ``robot.link_names`` (the chain)."""
    frames = getattr(robot, "frames", None)
    return list(frames) if frames is not None else list(robot.link_names)


def frame_poses(robot, q) -> np.ndarray:
    """``q (*batch, dof)`` -> ``(*batch, len(frames), 4, 4)`` float64 poses of the drawn frames in
    the base frame, from difik's FK (``frame_poses`` on trees, ``link_poses`` on chains)."""
    with torch.no_grad():
        fn = getattr(robot, "frame_poses", None) or robot.link_poses
        return fn(robot.as_q(q)).to(torch.float64).cpu().numpy()


def _load_parts(robot, urdf_dir, yourdfpy, trimesh):
    """Every visual mesh of the URDF as a part of a drawn frame, the missing mesh files, and
    the links drawn as simple shapes instead."""
    frames = _drawn_frames(robot)
    drawn = set(frames)
    missing: list[str] = []

    def handler(fname):
        p = resolve_mesh_path(fname, urdf_dir)
        if p is None:
            missing.append(fname)
            return "/nonexistent" + fname  # yourdfpy skips it (and we draw shapes instead)
        return str(p)

    with contextlib.redirect_stdout(io.StringIO()):  # yourdfpy prints each file it cannot find
        model = yourdfpy.URDF.load(io.BytesIO(robot.urdf.encode()), filename_handler=handler,
                                   load_meshes=True, build_scene_graph=True,
                                   load_collision_meshes=False, build_collision_scene_graph=False)
    parent_of = {j.child: j.parent for j in model.robot.joints}

    def anchor(link: str) -> str:
        a = link
        while a not in drawn and a in parent_of:
            a = parent_of[a]
        return a if a in drawn else robot.base

    scene = model.scene
    parts: list[_Part] = []
    links_with_mesh = set()
    for gname, mesh in scene.geometry.items():
        link = scene.graph.transforms.parents[gname]
        a = anchor(link)
        m = mesh.copy()
        m.apply_transform(model.get_transform(gname, a))
        parts.append(_Part(a, f"{link}/{gname}", m))
        links_with_mesh.add(link)

    # Links whose visual meshes are all missing, or every link of a URDF without any visual:
    # a ball at the link's origin and a rod to each child joint, sized to the robot.
    missing_set = set(missing)
    no_visuals = not parts
    shape_links: list[str] = []
    children: dict[str, list[np.ndarray]] = {}
    for j in model.robot.joints:
        xyz = np.zeros(3) if j.origin is None else np.asarray(j.origin)[:3, 3]
        children.setdefault(j.parent, []).append(xyz)
    reach = sum(float(np.linalg.norm(x)) for xs in children.values() for x in xs)
    radius = min(max(reach / 60, 0.004), 0.025)
    for link in model.robot.links:
        files = [v.geometry.mesh.filename for v in link.visuals
                 if v.geometry is not None and v.geometry.mesh is not None]
        if link.name in links_with_mesh or not (
                no_visuals or any(f in missing_set for f in files)):
            continue
        pieces = [trimesh.creation.icosphere(subdivisions=2, radius=radius)]
        for xyz in children.get(link.name, []):
            if np.linalg.norm(xyz) > 1e-6:
                pieces.append(trimesh.creation.cylinder(radius=0.5 * radius,
                                                        segment=[np.zeros(3), xyz]))
        m = trimesh.util.concatenate(pieces)
        m.visual.face_colors = (*FALLBACK_RGB, 255)
        a = anchor(link.name)
        m.apply_transform(model.get_transform(link.name, a))
        parts.append(_Part(a, f"{link.name}/shape", m))
        shape_links.append(link.name)
    return frames, parts, sorted(set(missing)), shape_links


def _wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method, stable everywhere)."""
    m = R
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _matrix(wxyz, position) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = position
    return T


def _node(name: str) -> str:
    return name.replace("/", "_")


# --------------------------------------------------------------------------------------------
# The viewer
# --------------------------------------------------------------------------------------------


@dataclass
class TargetState:
    """One IK target: the frame it drives, the sub-chain solved for it, its GUI."""

    frame: str
    chain: object  # a difik.Robot from the base to `frame`
    columns: list[int]  # the chain's joints as columns of the viewer's q
    control: object  # viser TransformControlsHandle
    status: object  # viser GuiTextHandle
    result: object = None  # the last difik.ik.IKResult
    tracker: object = None  # the difik.ik.Tracker on `chain` that follows the target
    q_tracked: object = None  # (chain dof,) numpy: the tracker's last answer, as shown


class Viewer:
    """A viser server drawing one robot; see the module docstring.

    Attributes:
        robot: the :class:`difik.Robot` drawn.
        server: the ``viser.ViserServer``.
        url: ``http://host:port`` of the page.
        frames: the posed frames (``robot.frames`` or ``robot.link_names``).
        missing_meshes: URDF mesh filenames that could not be found.
        shape_links: the links drawn as simple shapes (mesh files missing, or no visuals at all).
        q: ``(dof,)`` float64 numpy copy of the configuration shown [rad or m].
        sliders: one viser slider per coordinate (``robot.joint_names`` order), or empty.
        targets: frame name -> :class:`TargetState`.
        trajectory: ``(T, dof)`` configurations of the timeline, or None.
        timeline: the timeline's step slider (viser), or None.
        root: the viser frame every link hangs from (``root.visible = False`` hides the robot).
        bounds: ``(2, 3)`` axis-aligned box of the drawn robot at the first configuration [m].
        ik_dt: the control period [s] of the targets' trackers: a step moves every joint by at
            most ``velocity_limits * ik_dt`` (a class attribute, read when the targets are made).
        ik_ticks: the most tracker steps per target move (fewer once the target is reached).
    """

    #: Control period [s] of the targets' :class:`difik.ik.Tracker` (about the page's rate).
    ik_dt: float = 1.0 / 30.0
    #: The most tracker steps run each time a target moves.
    ik_ticks: int = 10

    def __init__(self, robot, q=None, *, host: str = "127.0.0.1", port: int = 8080,
                 sliders: bool = True, targets=None, trajectory=None, fps: float = 10.0,
                 urdf_dir=None, label: str | None = None):
        viser, yourdfpy, trimesh = _import_extra()
        _check_port(host, port)
        self.robot = robot
        self._lock = threading.RLock()
        self._syncing = False
        if trajectory is not None:
            trajectory = robot.as_q(trajectory, "q").detach().to(torch.float64).cpu().numpy()
            if trajectory.ndim != 2 or len(trajectory) == 0:
                raise ShapeError("q", trajectory.shape, f"(dof,) or (T, {robot.dof}) with T >= 1")
            q = trajectory[0]
        self.trajectory = trajectory
        if q is None:  # the middle of the limits (continuous joints: zero)
            q = torch.where(robot.continuous, torch.zeros_like(robot.lower),
                            (robot.lower + robot.upper) / 2)
            if robot.floating:  # the base at its neutral pose (a free flyer has no middle)
                q = torch.cat([robot.neutral()[:7], q[7:]])
        self.q = robot.as_q(q).detach().to(torch.float64).cpu().numpy().copy()
        if self.q.ndim != 1:
            raise ShapeError("q", self.q.shape, f"({robot.dof},) for one configuration")

        self.frames, parts, self.missing_meshes, self.shape_links = _load_parts(
            robot, urdf_dir, yourdfpy, trimesh)
        if targets is None:
            ee = getattr(robot, "ee", None)
            targets = [ee] if ee is not None and trajectory is None and not robot.floating \
                else []
        elif isinstance(targets, str):
            targets = [targets]
        if targets and robot.floating:
            raise InvalidArgumentError(
                "drag targets drive a Tracker, which does not take floating-base robots yet: "
                "view the robot without targets= (its sliders move the base and the joints)")
        chains = {f: self._target_chain(f) for f in targets}  # bad names fail before serving
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print our own URL
            self.server = viser.ViserServer(host=host, port=port, verbose=False,
                                            label=label or f"difik: {robot.name}")
        if port and self.server.get_port() != port:  # taken between the check and the bind
            self._stop_server()
            raise PortInUseError(host, port, free_port(host, port))
        self.url = f"http://{host}:{self.server.get_port()}"
        try:
            self._build(parts, chains, sliders, fps)
        except BaseException:
            self._stop_server()
            raise

    def _build(self, parts, chains, sliders: bool, fps: float) -> None:
        robot = self.robot
        sc = self.server.scene
        sc.set_up_direction("+z")
        # No shadows: a page rendered in software (no GPU) draws several times faster.
        sc.configure_default_lights(cast_shadow=False)

        poses = frame_poses(robot, self.q)
        self.root = sc.add_frame("/robot", show_axes=False)
        self._frame_handles = {}
        for i, f in enumerate(self.frames):
            self._frame_handles[f] = sc.add_frame(
                f"/robot/{_node(f)}", show_axes=False, axes_length=0.08, axes_radius=0.004,
                wxyz=_wxyz(poses[i, :3, :3]), position=poses[i, :3, 3])
        points = [poses[:, :3, 3]]
        for k, part in enumerate(parts):
            sc.add_mesh_trimesh(f"/robot/{_node(part.frame)}/m{k}", part.mesh)
            T = poses[self.frames.index(part.frame)]
            v = np.asarray(part.mesh.vertices)
            v = v[:: max(1, len(v) // 500)]  # a few hundred vertices per mesh frame it well
            points.append(v @ T[:3, :3].T + T[:3, 3])
        self._points = np.concatenate(points)
        self.bounds = np.stack([self._points.min(0), self._points.max(0)])
        size = float(np.linalg.norm(self.bounds[1] - self.bounds[0]))
        sc.add_grid("/grid", width=max(2.0, 2 * size), height=max(2.0, 2 * size),
                    cell_size=0.1, section_size=0.5,
                    position=(0.0, 0.0, min(0.0, float(self.bounds[0, 2]))))
        self.frame_camera()

        gui = self.server.gui
        if self.missing_meshes:
            gui.add_markdown("**Missing mesh files** (drawn as shapes):\n\n" + "\n".join(
                f"- `{f}`" for f in self.missing_meshes))
        self._show_frames = gui.add_checkbox("Show frames", False)
        self._show_frames.on_update(lambda _: self._set_axes(self._show_frames.value))
        self.sliders = []
        if sliders:
            with gui.add_folder("Joints"):
                lo, hi = robot.lower.cpu().numpy(), robot.upper.cpu().numpy()
                # A floating base's position has no limits: a slider 2 m either side of it.
                lo = np.where(np.isfinite(lo), lo, self.q - 2.0)
                hi = np.where(np.isfinite(hi), hi, self.q + 2.0)
                for i, name in enumerate(robot.joint_names):
                    s = gui.add_slider(name, min=float(lo[i]), max=float(hi[i]),
                                       step=float((hi[i] - lo[i]) / 1000),
                                       initial_value=float(self.q[i]))
                    s.on_update(lambda _, i=i: self._slider_moved(i))
                    self.sliders.append(s)
        self.targets: dict[str, TargetState] = {}
        if chains:
            with gui.add_folder("IK targets"):
                for f, (chain, columns) in chains.items():
                    self._add_target(f, chain, columns, poses, size)
        self.timeline = None
        if self.trajectory is not None:
            self._add_timeline(fps)

    # ---------------------------------------------------------------------------- drawing

    def frame_camera(self) -> None:
        """Aim the camera at the robot's bounding box so that it fills most of the view: the
        initial camera of new pages and "reset view", and the camera of pages already open."""
        cam = self.server.initial_camera
        fov = float(cam.fov)  # vertical [rad]; the page's default (75 deg)
        direction = np.array([1.0, 0.85, 0.55])
        direction /= np.linalg.norm(direction)  # from the robot towards the camera
        right = np.cross(-direction, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, -direction)
        # Centre the drawn points across the view, then back off to the nearest distance at
        # which every one of them is inside 80% of the field of view (the page is wider than
        # tall, so the vertical angle is the binding one; horizontally it is used as well).
        p = self._points
        axes = np.stack([right, up, direction])
        coords = p @ axes.T
        center = ((coords.min(0) + coords.max(0)) / 2) @ axes
        rel = p - center
        tan = 0.8 * math.tan(fov / 2)
        dist = float(np.max(rel @ direction + np.maximum(np.abs(rel @ up),
                                                         np.abs(rel @ right)) / tan))
        dist = max(dist, 0.1)
        # Look a little to the right of the robot, so that the GUI panel (top right) covers less.
        radius = float(np.abs(rel @ right).max())
        center = center + 0.3 * radius * right
        position = center + dist * direction
        cam.look_at = tuple(center)
        cam.position = tuple(position)
        cam.up = (0.0, 0.0, 1.0)
        for client in self.server.get_clients().values():
            client.camera.look_at = tuple(center)
            client.camera.position = tuple(position)
        self._camera = (position, center, fov)

    def _set_axes(self, on: bool) -> None:
        for h in self._frame_handles.values():
            h.show_axes = bool(on)

    def set_q(self, q) -> None:
        """Show configuration ``q (dof,)``: links, sliders and targets follow."""
        qn = self.robot.as_q(q).detach().to(torch.float64).cpu().numpy()
        if qn.ndim != 1:
            raise ShapeError("q", qn.shape, f"({self.robot.dof},)")
        with self._lock:
            self.q = qn.copy()
            self._draw(move_targets=True)

    def _draw(self, move_targets: bool, skip_target: str | None = None) -> None:
        poses = frame_poses(self.robot, self.q)
        with self.server.atomic():
            for i, f in enumerate(self.frames):
                h = self._frame_handles[f]
                h.wxyz = _wxyz(poses[i, :3, :3])
                h.position = poses[i, :3, 3]
            self._syncing = True
            try:
                for s, v in zip(self.sliders, self.q):
                    s.value = float(v)
            finally:
                self._syncing = False
            if move_targets:
                for f, t in self.targets.items():
                    if f != skip_target:
                        T = poses[self.frames.index(f)]
                        t.control.wxyz = _wxyz(T[:3, :3])
                        t.control.position = T[:3, 3]

    def _slider_moved(self, i: int) -> None:
        if self._syncing:
            return
        with self._lock:
            self.q[i] = float(self.sliders[i].value)
            self._draw(move_targets=True)

    # ---------------------------------------------------------------------------- IK targets

    def _target_chain(self, frame: str):
        """The chain from the base to ``frame`` (a difik.Robot) and its joints' columns in q."""
        import difik

        if frame not in self.frames:
            raise UnknownLinkError(frame, self.frames, what="target frame")
        r = self.robot
        if frame == getattr(r, "ee", None):
            chain = r
        else:  # the chain from the base to this frame, solved on its own joints
            chain = difik.load(r.urdf, ee=frame, base=r.base, dtype=r.dtype, device=r.device)
        names = r.joint_names
        outside = [n for n in chain.joint_names if n not in names]
        if outside:  # e.g. a mimic joint, folded into its master in the whole robot
            raise InvalidArgumentError(
                f"the chain to target frame {frame!r} moves joints that are not coordinates of "
                f"{r.name!r} ({', '.join(outside)}); choose another frame")
        return chain, [names.index(n) for n in chain.joint_names]

    def _add_target(self, frame: str, chain, columns, poses, size: float) -> None:
        import difik

        T = poses[self.frames.index(frame)]
        control = self.server.scene.add_transform_controls(
            f"/targets/{_node(frame)}", scale=max(0.03, 0.12 * size),
            wxyz=_wxyz(T[:3, :3]), position=T[:3, 3])
        status = self.server.gui.add_text(f"IK {frame}", "drag the target", multiline=True,
                                          disabled=True)
        q0 = self.q[columns].copy()
        tracker = difik.ik.Tracker(chain, q0=q0, dt=self.ik_dt, q_ref=q0)
        # One step now, at the pose shown: the first one builds the tracker's program (~0.2 s).
        tracker.step(torch.as_tensor(T, dtype=chain.dtype, device=chain.device))
        tracker.reset(q0)
        self.targets[frame] = TargetState(frame, chain, columns, control, status,
                                          tracker=tracker)
        control.on_update(lambda _, f=frame: self._target_moved(f))

    def _target_moved(self, frame: str):
        t = self.targets[frame]
        T = _matrix(t.control.wxyz, t.control.position)
        return self._solve(frame, T)

    def move_target(self, frame: str, T_base_frame) -> object:
        """Put the target of ``frame`` at ``T_base_frame (4, 4)`` and follow it, exactly as a drag
        in the page does (up to :attr:`ik_ticks` tracker steps, each within the velocity limits
        times :attr:`ik_dt`); returns the :class:`difik.ik.IKResult` of the last step (its
        ``success``: the target reached)."""
        if frame not in self.targets:
            raise UnknownLinkError(frame, list(self.targets), what="target")
        T = np.asarray(T_base_frame, dtype=np.float64)
        if T.shape != (4, 4):
            raise ShapeError("T_base_frame", T.shape, "(4, 4)")
        t = self.targets[frame]
        t.control.wxyz = _wxyz(T[:3, :3])
        t.control.position = T[:3, 3]
        return self._solve(frame, T)

    def _solve(self, frame: str, T: np.ndarray):
        t = self.targets[frame]
        tr = t.tracker
        with self._lock:
            q_shown = self.q[t.columns]
            if t.q_tracked is None or not np.array_equal(q_shown, t.q_tracked):
                tr.reset(q_shown)  # moved by the sliders (or else) since the last step
            target = torch.as_tensor(T, dtype=t.chain.dtype, device=t.chain.device)
            t0 = time.perf_counter()
            for ticks in range(1, max(1, int(self.ik_ticks)) + 1):
                res = tr.step(target)
                if bool(res.success):
                    break
            ms = 1e3 * (time.perf_counter() - t0)
            t.result = res
            q = res.q.detach().to(torch.float64).cpu().numpy()
            self.q[t.columns] = q
            t.q_tracked = self.q[t.columns].copy()
            self._draw(move_targets=True, skip_target=frame)
            ok = bool(res.success)
            note = ", velocity-limited" if not ok and res.extra.get("saturated") else ""
            t.status.value = (f"{'solved' if ok else 'NOT solved'} in {ms:.1f} ms "
                              f"({ticks} step{'s' * (ticks > 1)}{note})\n"
                              f"pos err {float(res.pos_err):.1e} m\n"
                              f"rot err {float(res.rot_err):.1e} rad")
        return res

    # ---------------------------------------------------------------------------- timeline

    def _add_timeline(self, fps: float) -> None:
        gui = self.server.gui
        n = len(self.trajectory)
        with gui.add_folder("Timeline"):
            self.timeline = gui.add_slider("step", min=0, max=max(n - 1, 1), step=1,
                                           initial_value=0, disabled=n == 1)
            self._playing = gui.add_checkbox("play", n > 1, disabled=n == 1)
            self._fps = gui.add_number("steps per second", float(fps), min=0.1, max=240.0)
        self.timeline.on_update(lambda _: self._step_to(int(self.timeline.value)))
        self._stop = threading.Event()
        if n > 1:
            threading.Thread(target=self._play, daemon=True).start()

    def _step_to(self, k: int) -> None:
        k = min(max(k, 0), len(self.trajectory) - 1)
        with self._lock:
            self.q = self.trajectory[k].copy()
            self._draw(move_targets=True)

    def _play(self) -> None:
        while not self._stop.is_set():
            time.sleep(1.0 / max(float(self._fps.value), 0.1))
            if self._playing.value:
                self.timeline.value = (int(self.timeline.value) + 1) % len(self.trajectory)

    # ---------------------------------------------------------------------------- lifetime

    def wait(self) -> None:
        """Serve until Ctrl-C (or :meth:`close` from another thread)."""
        self._closed = getattr(self, "_closed", threading.Event())
        try:
            while not self._closed.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        """Stop the server (and the timeline's player)."""
        if getattr(self, "_stop", None) is not None:
            self._stop.set()
        closed = getattr(self, "_closed", None)
        if closed is not None:
            closed.set()
        self._stop_server()

    def _stop_server(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
            time.sleep(0.05)  # its thread prints "Server stopped" on the way out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _robot_and_dir(robot, ee=None):
    """A Robot (loaded when given as a source) and the folder of its URDF, if known."""
    import difik
    from .urdf import resolve_source

    if isinstance(robot, difik.Robot):
        try:
            path = resolve_source(robot.name).path
        except Exception:  # a name that is not a source: the URDF's folder is unknown
            path = None
        return robot, (Path(path).parent if path else None)
    src = resolve_source(robot)
    return difik.load(robot, ee=ee), (Path(src.path).parent if src.path else None)


def view(robot, *, host: str = "127.0.0.1", port: int = 8080, q=None, targets=None,
         ee: str | None = None, block: bool = False) -> Viewer:
    """Serve the interactive viewer of ``robot`` (a :class:`difik.Robot` or anything
    :func:`difik.load` takes): meshes, a slider per coordinate, frames on demand, and an IK
    target on each frame of ``targets`` (default: the end effector, when the robot has one).

    Args:
        host, port: where to serve (port 0: any free port). A port in use raises
            :class:`difik.errors.PortInUseError`, which names a free one.
        q: ``(dof,)`` the configuration shown first (default: zeros, clamped to the limits).
        targets: a frame name or a list of them.
        ee: the end effector, when ``robot`` is a source for :func:`difik.load`.
        block: serve until Ctrl-C before returning.

    Returns:
        the :class:`Viewer` (keep it referenced; ``viewer.close()`` stops it).
    """
    robot, urdf_dir = _robot_and_dir(robot, ee)
    v = Viewer(robot, q, host=host, port=port, targets=targets, urdf_dir=urdf_dir)
    if block:
        v.wait()
    return v


def show(robot, q, *, host: str = "127.0.0.1", port: int = 8080, fps: float = 10.0,
         block: bool = False) -> Viewer:
    """Draw one configuration ``q (dof,)`` or a trajectory ``q (T, dof)`` (played on a timeline
    slider at ``fps`` steps per second). Returns the :class:`Viewer`; ``block=True`` serves until
    Ctrl-C first."""
    robot, urdf_dir = _robot_and_dir(robot)
    qt = robot.as_q(q).detach()
    if qt.dim() == 1:
        v = Viewer(robot, qt, host=host, port=port, sliders=True, targets=[], urdf_dir=urdf_dir)
    elif qt.dim() == 2:
        v = Viewer(robot, host=host, port=port, sliders=False, targets=[], trajectory=qt,
                   fps=fps, urdf_dir=urdf_dir)
    else:
        raise ShapeError("q", tuple(qt.shape), f"({robot.dof},) or (T, {robot.dof})")
    if block:
        v.wait()
    return v
