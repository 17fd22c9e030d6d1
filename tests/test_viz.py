"""The browser viewer (difik.viz, `difik view`), checked in a real headless Chromium.

The page is loaded in Chromium (WebGL in software), screenshots are taken over the DevTools
protocol, and the robot counts as drawn when a clear share of the pixels differs from the same
page with the robot hidden. The joint values and the IK status are read back from the page's own
input fields. Set DIFIK_VIZ_SCREENSHOTS=<folder> to keep the screenshots (the README's come from
this test).
"""

import io
import os
import re
import sys
import time

import numpy as np
import pytest
import torch

import difik
from difik.cli import main

viz = pytest.importorskip("difik.viz")
pytest.importorskip("viser", reason='the viz extra is not installed: pip install "difik[viz]"')

from headless_chromium import Chromium, find_chromium  # noqa: E402

WIDTH, HEIGHT = 1000, 640
PANEL_LEFT = WIDTH - 340  # viser's GUI panel is at the top right: judge left of it


@pytest.fixture(scope="module")
def browser():
    if find_chromium() is None:
        pytest.skip("no Chromium: install the Debian package `chromium` (.ci/run does) or set "
                    "DIFIK_CHROMIUM to a Chrome/Chromium executable")
    for attempt in range(3):  # a browser that fails to start once gets two more tries
        try:
            b = Chromium(WIDTH, HEIGHT, timeout=60)
            break
        except (RuntimeError, OSError, TimeoutError):
            if attempt == 2:
                raise
    with b:
        yield b


def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pixels whose colour differs by more than a little (antialiasing, JPEG-free PNG)."""
    return np.abs(a - b).sum(-1) > 40


def _shot(browser, tries: int = 3) -> np.ndarray:
    """A screenshot; a software-rendered frame can take long on a loaded machine, so retry."""
    for k in range(tries):
        try:
            return _image(browser.png())
        except TimeoutError:
            if k == tries - 1:
                raise


def _dismiss_notifications(browser) -> None:
    # "Software WebGL rendering detected": true here, and it covers part of the scene.
    browser.call("Runtime.evaluate", expression=(
        "document.querySelectorAll('.mantine-Notification-closeButton')"
        ".forEach(b => b.click())"))


def _settled(browser, tries: int = 8) -> np.ndarray:
    """A screenshot once two in a row agree (the websocket scene has arrived and rendered)."""
    _dismiss_notifications(browser)
    last = _shot(browser)
    for _ in range(tries):
        time.sleep(0.5)
        _dismiss_notifications(browser)
        img = _shot(browser)
        if _changed(img, last).mean() < 1e-3:
            return img
        last = img
    return last


def _after_change(browser, ref: np.ndarray, least: float = 0.01, tries: int = 10) -> np.ndarray:
    """The first screenshot that differs from ``ref`` in more than ``least`` of the scene's pixels
    (a scene update arrives as one message, so the first changed frame is the whole change)."""
    for _ in range(tries):
        _dismiss_notifications(browser)
        img = _shot(browser)
        if _changed(img, ref)[:, :PANEL_LEFT].mean() > least:
            return img
        time.sleep(0.3)
    return img


def _open(browser, viewer) -> None:
    browser.goto(viewer.url)
    t_end = time.monotonic() + 60
    while not viewer.server.get_clients():
        assert time.monotonic() < t_end, "the page never connected to the viser server"
        time.sleep(0.1)


def _page_inputs(browser) -> list[str]:
    res = browser.call("Runtime.evaluate", returnByValue=True, expression=(
        "Array.from(document.querySelectorAll('input, textarea')).map(i => i.value)"))
    return res["result"]["value"]


def _wait_for_inputs(browser, predicate, timeout: float = 20.0) -> list[str]:
    t_end = time.monotonic() + timeout
    while True:
        vals = _page_inputs(browser)
        if predicate(vals) or time.monotonic() > t_end:
            return vals
        time.sleep(0.2)


def _keep(img: np.ndarray, name: str) -> None:
    folder = os.environ.get("DIFIK_VIZ_SCREENSHOTS")
    if folder:
        from PIL import Image

        os.makedirs(folder, exist_ok=True)
        Image.fromarray(img.astype(np.uint8)).save(os.path.join(folder, name), optimize=True)


def _robot_drawn(browser, viewer, name: str) -> tuple[np.ndarray, dict]:
    """Screenshots with and without the robot (the targets' gizmos hidden in both); the share of
    the scene's pixels that the robot covers and their extent."""
    for t in viewer.targets.values():
        t.control.visible = False
    with_robot = _settled(browser)
    viewer.root.visible = False
    empty = _after_change(browser, with_robot)
    viewer.root.visible = True
    for t in viewer.targets.values():
        t.control.visible = True
    robot = _changed(with_robot, empty)[:, :PANEL_LEFT]
    rows = np.flatnonzero(robot.any(1))
    cols = np.flatnonzero(robot.any(0))
    stats = {"share": float(robot.mean()),
             "height": (rows[-1] - rows[0] + 1) / HEIGHT if len(rows) else 0.0,
             "width": (cols[-1] - cols[0] + 1) / PANEL_LEFT if len(cols) else 0.0}
    print(f"{name}: robot pixels {100 * stats['share']:.1f}% of the scene area, "
          f"spanning {100 * stats['height']:.0f}% of its height and "
          f"{100 * stats['width']:.0f}% of its width")
    return with_robot, stats


def _drag_and_check(browser, viewer, frame: str, dq):
    """Move ``frame``'s target to a reachable pose; check the answer in Python and in the page."""
    chain = viewer.targets[frame].chain
    cols = viewer.targets[frame].columns
    q_before = viewer.q.copy()
    q_goal = torch.as_tensor(q_before[cols]) + torch.as_tensor(dq, dtype=torch.float64)
    q_goal = torch.minimum(torch.maximum(q_goal, chain.lower), chain.upper)
    T = chain.fk(q_goal).numpy()
    res = viewer.move_target(frame, T)
    assert bool(res.success), (float(res.pos_err), float(res.rot_err))
    # The configuration shown moved to the IK answer, whose FK reaches the target.
    assert np.abs(viewer.q - q_before).max() > 0.05
    p = chain.fk(torch.as_tensor(viewer.q[cols]))[:3, 3].numpy()
    assert np.linalg.norm(p - T[:3, 3]) < 1e-5
    assert [s.value for s in viewer.sliders] == pytest.approx(viewer.q.tolist(), abs=1e-9)
    status = viewer.targets[frame].status.value
    assert status.startswith("solved") and f"pos err {float(res.pos_err):.1e} m" in status
    # ... and the page shows the new joint values and the error.
    moved = int(np.argmax(np.abs(viewer.q - q_before)))

    def numbers(vals):
        return [float(x) for x in vals if re.fullmatch(r"-?\d+(\.\d+)?", x)]

    def shows_answer(vals):
        return status in vals and any(abs(x - viewer.q[moved]) < 2e-3 for x in numbers(vals))

    vals = _wait_for_inputs(browser, shows_answer)
    assert shows_answer(vals), (status, viewer.q[moved], vals)
    return res


def test_panda_page_draws_the_robot_framed_and_the_target_moves_it(browser):
    t0 = time.perf_counter()
    with viz.view("panda", port=0) as viewer:
        assert viewer.missing_meshes == [] and viewer.shape_links == []
        _open(browser, viewer)
        img, stats = _robot_drawn(browser, viewer, "panda")
        assert stats["share"] > 0.05  # the robot, not a speck
        assert stats["height"] > 0.4  # framed: the camera fits the robot's bounding box
        # The base turns by -0.6 rad and the shoulder leans: the hand swings away to the left.
        _drag_and_check(browser, viewer, "panda_hand", dq=[-0.6, 0.15, 0, 0, 0, 0, 0])
        moved = _after_change(browser, img)
        _keep(moved, "panda.png")  # the README's picture
        share = float(_changed(moved, img)[:, :PANEL_LEFT].mean())
        print(f"panda: {100 * share:.1f}% of the scene's pixels changed after the target moved")
        assert share > 0.01
    print(f"panda page test: {time.perf_counter() - t0:.1f} s")


def test_tree_page_draws_every_link_and_targets_move_it(browser):
    try:
        robot = difik.load("allegro_right")
    except difik.DifikError as exc:
        pytest.skip(f"whole trees are not loadable here yet (difik.load('allegro_right'): {exc})")
    tips = [f for f in robot.frames if "tip" in f][:2]
    assert len(tips) == 2, robot.frames
    with viz.view(robot, port=0, targets=tips) as viewer:
        assert viewer.frames == list(robot.frames) and viewer.missing_meshes == []
        _open(browser, viewer)
        img, stats = _robot_drawn(browser, viewer, "allegro_right")
        assert stats["share"] > 0.05 and stats["height"] > 0.4
        for tip in tips:
            _drag_and_check(browser, viewer, tip, dq=0.25)
        _keep(_after_change(browser, img), "allegro_right.png")


def test_show_plays_a_trajectory():
    robot = difik.load("panda")
    q = torch.linspace(0, 1, 5)[:, None] * (robot.upper - robot.lower) + robot.lower
    with viz.show(robot, q, port=0) as viewer:
        assert viewer.timeline.max == 4 and viewer.targets == {}
        viewer._playing.value = False
        viewer.timeline.value = 3
        assert viewer.q == pytest.approx(q[3].numpy(), abs=1e-12)
        np.testing.assert_allclose(viewer._frame_handles["panda_hand"].position,
                                   robot.fk(q[3])[:3, 3].numpy(), atol=1e-6)
    with viz.show(robot, q[2], port=0) as viewer:  # one configuration: sliders at it
        assert [s.value for s in viewer.sliders] == pytest.approx(q[2].tolist(), abs=1e-9)
        frames = list(viewer._frame_handles.values())
        assert not any(h.show_axes for h in frames)
        viewer._show_frames.value = True  # the "Show frames" checkbox
        assert all(h.show_axes for h in frames)


def test_cli_serves_the_page_and_prints_its_url(monkeypatch, capsys):
    import urllib.request

    served = []

    def wait(viewer):  # instead of serving until Ctrl-C: fetch the page, then stop
        with urllib.request.urlopen(viewer.url, timeout=30) as r:
            served.append((r.status, b"<html" in r.read(2000).lower()))
        viewer.close()

    monkeypatch.setattr(viz.Viewer, "wait", wait)
    assert main(["view", "planar_3link", "--port", "0"]) == 0
    assert re.search(r"difik view planar_3link: http://127\.0\.0\.1:\d+", capsys.readouterr().out)
    assert served == [(200, True)]


def test_missing_meshes_are_drawn_as_shapes_and_named(capsys):
    robot = difik.load("panda")
    gone = "package://example-robot-data/robots/panda_description/meshes/visual/link3.dae"
    assert gone in robot.urdf
    text = robot.urdf.replace(gone, "package://nowhere/link3.dae")
    with viz.view(text, ee="panda_hand", port=0) as viewer:
        assert viewer.missing_meshes == ["package://nowhere/link3.dae"]
        assert viewer.shape_links == ["panda_link3"]
    with viz.view("planar_3link", port=0) as viewer:  # a URDF without any visual
        assert viewer.missing_meshes == [] and viewer.shape_links == viewer.frames


def test_port_in_use_names_a_free_one(capsys):
    with viz.view("panda", port=0, targets=[]) as viewer:
        port = viewer.server.get_port()
        with pytest.raises(difik.errors.PortInUseError) as info:
            viz.view("panda", port=port)
        free = info.value.free_port
        assert free != port and viz.port_is_free("127.0.0.1", free)
        assert f"--port {free}" in str(info.value)
        assert main(["view", "panda", "--port", str(port)]) == 2
        assert "already in use" in capsys.readouterr().err


def test_cli_unknown_robot_and_target_are_clear(capsys):
    assert main(["view", "no_such_robot", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "unknown robot 'no_such_robot'" in err and "panda" in err
    assert main(["view", "panda", "--port", "0", "--target", "nope"]) == 2
    assert "panda_hand" in capsys.readouterr().err


def test_missing_extra_names_the_install_command(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    with pytest.raises(difik.errors.MissingExtraError, match=r'pip install "difik\[viz\]"'):
        viz.view("panda", port=0)
    assert main(["view", "panda", "--port", "0"]) == 2
    assert 'pip install "difik[viz]"' in capsys.readouterr().err


def test_target_drag_follows_like_a_teleoperated_arm():
    """The target drives a difik.ik.Tracker: nearby targets are reached with small joint motions,
    every move stays within velocity_limits * ik_dt * ik_ticks, a far target is approached at the
    velocity limits (not reached at once), and slider changes restart the tracker from them."""
    robot = difik.load("panda")
    q_start = torch.tensor([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785], dtype=torch.float64)
    vmax = robot.velocity_limits.numpy()
    T0 = robot.fk(q_start).numpy()

    def hand_error(viewer, T):
        return float(np.linalg.norm(robot.fk(torch.as_tensor(viewer.q))[:3, 3].numpy()
                                    - T[:3, 3]))

    with viz.view(robot, port=0, q=q_start) as viewer:
        t = viewer.targets["panda_hand"]
        assert t.tracker.dt == pytest.approx(viewer.ik_dt)
        bound = vmax * viewer.ik_dt * viewer.ik_ticks
        for dx in (0.01, 0.02):  # two nearby targets, 1 cm apart
            T = T0.copy()
            T[0, 3] += dx
            q_before = viewer.q.copy()
            res = viewer.move_target("panda_hand", T)
            dq = np.abs(viewer.q - q_before)
            assert bool(res.success) and t.status.value.startswith("solved")
            assert hand_error(viewer, T) < 1e-5
            assert (dq <= bound).all() and 0 < dq.max() < 0.1, dq  # small: no jump
        # a far target: two steps only, then it is approached, not reached
        viewer.ik_ticks = 2
        T = T0.copy()
        T[1, 3] += 0.3
        T[2, 3] -= 0.2
        q_before = viewer.q.copy()
        res = viewer.move_target("panda_hand", T)
        dq = np.abs(viewer.q - q_before)
        assert not bool(res.success) and res.extra["saturated"]
        assert t.status.value.startswith("NOT solved") and "velocity-limited" in t.status.value
        assert (dq <= vmax * viewer.ik_dt * 2 * (1 + 1e-9)).all()
        assert dq.max() > 0.5 * viewer.ik_dt * 2 * vmax.min()  # at full speed on some joint
        viewer.ik_ticks = 10
        for _ in range(5):  # the same target, moved again (a drag's further updates)
            res = viewer.move_target("panda_hand", T)
            if bool(res.success):
                break
        assert bool(res.success) and hand_error(viewer, T) < 1e-5
        # the sliders move the arm: the next move starts from the configuration shown
        viewer.sliders[0].value = float(viewer.q[0]) + 0.2
        q_slid = viewer.q.copy()
        assert q_slid[0] == pytest.approx(float(viewer.sliders[0].value))
        T_here = robot.fk(torch.as_tensor(q_slid)).numpy()
        T_here[2, 3] += 0.005
        res = viewer.move_target("panda_hand", T_here)
        assert bool(res.success) and np.abs(viewer.q - q_slid).max() < 0.05


def test_a_floating_robot_is_drawn_where_its_base_is():
    """The G1 on a free flyer: the pelvis drawn at q's base pose, sliders for the base's
    position (2 m either way) and every joint; drag targets are refused (the Tracker does not
    take floating robots yet)."""
    g1 = difik.load("g1", floating=True)
    q = g1.neutral().clone()
    q[:3] = torch.tensor([0.4, -0.2, 0.9], dtype=torch.float64)
    with viz.view(g1, q=q, port=0) as viewer:
        assert len(viewer.sliders) == g1.nq and viewer.targets == {}
        np.testing.assert_allclose(viewer._frame_handles["pelvis"].position, [0.4, -0.2, 0.9],
                                   atol=1e-6)
        np.testing.assert_allclose(viewer._frame_handles["left_rubber_hand"].position,
                                   g1.fk(q, frame="left_rubber_hand")[:3, 3].numpy(), atol=1e-6)
    with pytest.raises(difik.InvalidArgumentError, match="floating"):
        viz.view(g1, port=0, targets="left_rubber_hand")
