"""Targets set by hand in the lab: the ghost plate (its markers projected through the simulated
cameras are the target, checked by the model's IK and coloured), points picked on the camera
frustums' images and snapped to a consistent stereo pair, a workpiece's alignment marks, and
target files. Loopback tests drive a served lab as a browser does (gizmo drags and frustum
clicks are the messages a browser sends); the rest run the lab's loop without a server."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.lab import fitted_lab

from app.headless import run_until
from app.lab import Lab
from app.lab.hand_targets import TargetAction, judge
from app.lab_state import CommandKind, Phase
from projkin.control.targets import epipolar_distances, parse_target, target_to_json


def act(lab: Lab, kind: str, value=None) -> None:
    lab.push(CommandKind.TARGET_TOOL, TargetAction(kind, value))
    lab.tick()
    lab.target_tools.finish()


def projected(lab: Lab, T_world_plate: np.ndarray) -> np.ndarray:
    """(2, M, 2) where the simulated cameras see the markers of a plate at that pose."""
    plate = lab.scene.plate
    return lab.scene.rig.project(plate.points_world(T_world_plate @ np.linalg.inv(plate.T_flange_plate)))


@pytest.fixture(scope="module")
def lab():
    lab = fitted_lab()
    yield lab
    lab.close()


def test_workpiece_alignment_reaches_its_pose(lab: Lab):
    tools = lab.target_tools
    with pytest.raises(ValueError, match="mark 7"):
        act(lab, "workpiece_show", True)
        tools.workpiece.plate_pose(7)
    dist = []
    for k in range(3):
        act(lab, "align", k)
        T = tools.workpiece.plate_pose(k)
        assert np.allclose(tools.T_ghost, T)
        assert np.nanmax(np.abs(lab.state.targets - projected(lab, T))) < 1e-9
        assert tools.verdict.level == "green", tools.verdict.summary()
        lab.push(CommandKind.START_SERVO)
        run_until(lab, {Phase.SERVOING}, 60, "servo")
        assert lab.state.phase == Phase.CONVERGED, lab.state.status
        # Converged on the mean of the settle's measurements, not on one noisy image.
        assert "settled" in lab.state.log.reason[-1] and "settling" in lab.state.log.reason[-2]
        # The simulator's markers against the aligned plate's: at 14–19 mm per px in depth with
        # this rig, 1 mm needs ~0.05 px of true image error, below one image's noise (σ = 0.1 px).
        dist.append(np.linalg.norm(lab.scene.markers_world(lab.state.q) - tools.ghost_markers_world(T), axis=1))
    dist = np.array(dist)
    # Every marker within 1 mm (benchmarks/hand_targets.py, 18 alignments per σ over both robots:
    # worst marker 0.62 mm at σ = 0.1 px, 0.80 mm at 0.2 px; 1.64 mm at 0.1 px without the settle).
    assert dist.max() < 1e-3, dist


def test_target_files_round_trip_and_record(lab: Lab):
    tools = lab.target_tools
    lab.state.q = lab.robot.q_reference.copy()
    lab.state.frame = lab.capture(lab.state.q)
    act(lab, "record")
    assert np.array_equal(lab.state.targets, lab.state.frame.detections)
    assert tools.source.startswith("the current images") and tools.verdict.level == "green"
    act(lab, "workpiece_show", True)
    act(lab, "align", 1)
    lab.push(CommandKind.DOWNLOAD, "target")
    lab.tick()
    (_, name, data), = lab.pop_downloads()
    assert name == "target.json"
    saved = json.loads(data)
    left, right = parse_target(saved, name, lab.scene.n_markers)
    assert np.abs(np.stack([left, right]) - lab.state.targets).max() < 1e-3
    act(lab, "record")
    act(lab, "load", ("mine.json", data))
    assert tools.source == "mine.json" and tools.verdict.level == "green"
    assert np.abs(lab.state.targets - np.stack([left, right])).max() == 0
    # A broken file: refused with its name, the target kept.
    before = lab.state.targets.copy()
    for content, what in ((b"{", "not a JSON"), (b'{"left": []}', "expected 4 markers"),
                          (json.dumps({"left": saved["left"]}).encode(), "right")):
        lab.push(CommandKind.TARGET_TOOL, TargetAction("load", ("bad.json", content)))
        lab.tick()
        assert "bad.json" in lab.state.status and what in lab.state.status, lab.state.status
        assert np.array_equal(lab.state.targets, before)
    with pytest.raises(ValueError, match="at least 3"):
        parse_target(target_to_json(np.full((4, 2), np.nan), right), "t.json", 4)


def test_judge_colours(lab: Lab):
    model = lab.state.model
    T = lab.target_tools.plate_pose(lab.robot.q_reference)
    uv = projected(lab, T)
    assert judge(model, uv).level == "green"
    near = uv.copy()
    near[1, 0] += 6.0  # one point a few px off: seen, nearly reachable
    v = judge(model, near)
    assert v.level == "amber" and not v.reachable and "no configuration" in v.reasons[0]
    far = uv.copy()
    far[1] += [60.0, -40.0]
    assert judge(model, far).level == "red"
    out = np.zeros((2, 4), bool)
    out[0, 2] = True
    v = judge(model, uv, outside=out)
    assert v.level == "red" and "marker 2 is outside the left image" in v.reasons


# --- Loopback: a served lab, driven by the messages a browser sends -------------------------

viser = pytest.importorskip("viser")
pytest.importorskip("websockets.sync.client")

from helpers.lab import open_lab, wait_for
from viser import _messages

from app.ghost import pixel_to_frustum_point
from app.server import LabServer


@pytest.fixture(scope="module")
def served():
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0).start()
    browser, session = open_lab(srv)
    try:
        browser.set_value(session.gui.playback, "as fast as possible")
        browser.click(session.gui.run_trials)
        wait_for(lambda: session.lab.state.phase == Phase.TRIALS_DONE, 60, "trials", srv, session.lab)
        browser.click(session.gui.fit)
        wait_for(lambda: session.lab.state.phase == Phase.FITTED, 60, "fit", srv, session.lab)
        yield srv, browser, session
    finally:
        browser.close()
        srv.stop()


def drag(browser, session, T: np.ndarray) -> None:
    """What the browser sends while the ghost's gizmo is dragged."""
    import viser.transforms as vtf

    browser.send(_messages.TransformControlsUpdateMessage(
        name="/ghost", wxyz=tuple(float(v) for v in vtf.SO3.from_matrix(T[:3, :3]).wxyz),
        position=tuple(float(v) for v in T[:3, 3]), owner=str(session.client_id)))


def test_dragging_the_ghost_sets_projected_targets_and_unreachable_is_refused(served):
    srv, browser, s = served
    lab, gui, st = s.lab, s.gui, s.lab.state
    tools = lab.target_tools
    browser.set_value(gui.hand.ghost, True)
    wait_for(lambda: tools.T_ghost is not None and gui.hand.scene.gizmo.visible, 10, "the ghost", srv, lab)
    T0 = tools.plate_pose(st.q)
    assert np.allclose(tools.T_ghost, T0)
    # Drag it: 4 cm sideways, 3 cm down, turned 10° about its normal.
    c, sn = np.cos(np.radians(10)), np.sin(np.radians(10))
    T1 = T0 @ np.array([[c, -sn, 0, 0], [sn, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    T1[:3, 3] += [0.04, 0.0, -0.03]
    drag(browser, s, T1)
    wait_for(lambda: st.targets is not None and np.abs(st.targets - projected(lab, T1)).max() < 0.1, 10,
             "targets at the dragged ghost's projection", srv, lab)
    wait_for(lambda: tools.verdict.level == "green", 15, "a reachable verdict", srv, lab)
    wait_for(lambda: gui.hand.scene.box.color == (40, 200, 80) and not gui.start.disabled, 5, "green", srv)
    assert "green" in gui.hand.verdict_md.content and "reachable" in gui.hand.verdict_md.content

    # Far out of the arm's reach (and of the cameras' view): red, and Start servo says why.
    T2 = T1.copy()
    T2[:3, 3] += [0.0, 0.0, 1.2]
    drag(browser, s, T2)
    wait_for(lambda: tools.verdict.level == "red", 15, "an unreachable verdict", srv, lab)
    wait_for(lambda: gui.start.disabled and "not reachable" in (gui.start.hint or ""), 5,
             "Start servo disabled with the reason", srv)
    assert gui.hand.scene.box.color == (230, 40, 40)
    assert "outside" in gui.start.hint and "not reachable" in gui.servo_why.content
    lab.push(CommandKind.START_SERVO)  # a scripted client pressing it anyway
    wait_for(lambda: "Start servo refused" in st.status, 5, "the refusal", srv, lab)
    assert st.phase == Phase.FITTED and "outside" in st.status

    # Typed into the pose fields: back within reach, and the servo goes there.
    from app.targets_gui import pose_to_fields

    for h, v in zip(gui.hand.pose, pose_to_fields(T1)):
        browser.set_value(h, round(v, 4))
    wait_for(lambda: tools.verdict.level == "green" and np.allclose(tools.T_ghost[:3, 3], T1[:3, 3], atol=1e-3),
             15, "the typed pose", srv, lab)
    # The gizmo follows typed poses (a drag moves it in the browser itself).
    wait_for(lambda: np.allclose(gui.hand.scene.gizmo.position, tools.T_ghost[:3, 3]), 5, "the gizmo", srv)
    wait_for(lambda: not gui.start.disabled, 5, "Start servo enabled", srv)
    browser.click(gui.start)
    wait_for(lambda: st.phase == Phase.CONVERGED, 30, "convergence", srv, lab)
    d = np.linalg.norm(lab.scene.markers_world(st.q) - tools.ghost_markers_world(), axis=1)
    assert d.max() < 3e-3, d
    assert srv.loop_error is None


def test_clicked_targets_snap_to_a_consistent_pair(served):
    srv, browser, s = served
    lab, gui, st = s.lab, s.gui, s.lab.state
    tools = lab.target_tools
    goal = tools.plate_pose(lab.robot.q_reference)
    goal[:3, 3] += [0.03, -0.02, 0.02]
    truth = projected(lab, goal)
    rng = np.random.default_rng(4)
    picks = truth + rng.uniform(-3.0, 3.0, truth.shape)  # a hand is a few pixels off
    picks[1, 3] = np.nan  # and one marker is not picked on the right
    browser.click(gui.hand.pick)
    wait_for(lambda: tools.pick_camera == 0, 5, "picking", srv, lab)
    scale0 = gui.hand.scene.frustum_scale  # as the lab's scene made them

    def enlarged() -> list[bool]:
        return [float(f.scale) > 2 * s0 for f, s0 in zip(s.scene.frustums, scale0)]

    # Only the image that takes the picks is enlarged (both enlarged, the left one covered the
    # right one), and the browser's view looks down that camera onto it.
    wait_for(lambda: enlarged() == [True, False], 5, "the left frustum's image enlarged for picking", srv)

    def looks_down(c: int) -> bool:
        cam, T = s.api.camera, lab.views[c].T_world_camera
        d = np.asarray(cam.look_at) - np.asarray(cam.position)
        return float(d @ T[:3, 2]) > 0.999 * np.linalg.norm(d)

    wait_for(lambda: looks_down(0), 5, "the view down the left camera", srv)

    def click(c: int, uv) -> None:
        f = s.scene.frustums[c]
        view = lab.views[c]
        p = pixel_to_frustum_point(view.T_world_camera, float(f.fov), float(f.aspect), float(f.scale),
                                   uv, gui.hand.rois_shown[c], lab.image_size)
        d = view.T_world_camera[:3, 2]  # looking along the camera's axis onto its image
        browser.send(_messages.SceneNodeClickMessage(
            name=f"/cameras/{('left', 'right')[c]}", instance_index=None,
            ray_origin=tuple(float(v) for v in p - 0.5 * d), ray_direction=tuple(float(v) for v in d),
            screen_pos=(0.5, 0.5), modifier=None, owner=str(s.client_id)))

    M = truth.shape[1]
    for m in range(M):
        click(0, picks[0, m])
        wait_for(lambda: tools.pick_next == m + 1 or tools.pick_camera == 1, 5, f"left pick {m}", srv, lab)
    assert np.abs(tools.picks[0] - picks[0]).max() < 1.0  # the click lands where it was aimed
    click(0, picks[0, 0])  # the wrong image now: refused, says which one
    wait_for(lambda: "right image" in tools.refused, 5, "the refusal", srv, lab)
    # The guides: marker 0's epipolar line in the right image, drawn in the camera panel.
    wait_for(lambda: "right" in gui.hand.pick_md.content, 5, "the right step", srv)
    wait_for(lambda: enlarged() == [False, True] and looks_down(1), 5, "the view down the right camera", srv)
    for m in range(M - 1):
        click(1, picks[1, m])
        wait_for(lambda: tools.pick_next == m + 1, 5, f"right pick {m}", srv, lab)
    browser.click(gui.hand.snap)
    wait_for(lambda: tools.moved_px is not None and tools.verdict.level == "green", 15, "the snap", srv, lab)
    snapped = st.targets
    assert np.nanmax(epipolar_distances(lab.state.model, snapped[0], snapped[1])) < 0.05
    moved = tools.moved_px
    assert np.isnan(moved[1, 3]) and np.isfinite(moved[0]).all()
    hand = np.linalg.norm(picks - truth, axis=-1)
    assert np.nanmax(np.abs(moved - hand)) < 3.5  # each moved by about the hand's error
    # ... towards the truth: the snap is nearer to it than the picks were.
    assert np.linalg.norm(snapped - truth, axis=-1).mean() < np.nanmean(hand)
    assert "moved" in gui.hand.pick_md.content
    wait_for(lambda: all(abs(float(f.scale) - s0) < 1e-9 for f, s0 in zip(s.scene.frustums, scale0)),
             5, "the frustums back to their size", srv)
    assert srv.loop_error is None


def test_workpiece_and_target_files_from_the_gui(served):
    from fake_browser import upload

    srv, browser, s = served
    lab, gui, st = s.lab, s.gui, s.lab.state
    tools = lab.target_tools
    browser.set_value(gui.hand.workpiece, True)
    wait_for(lambda: gui.hand.scene.wp_nodes and gui.hand.scene.wp_nodes[0].visible, 10, "the workpiece", srv, lab)
    browser.set_value(gui.hand.mark, "B")
    wait_for(lambda: gui.hand.mark.value == "B", 5, "the mark", srv)
    browser.click(gui.hand.align)
    wait_for(lambda: tools.source == "workpiece mark B" and tools.verdict.level != "checking", 15, "the alignment",
             srv, lab)
    T = tools.workpiece.plate_pose(1)
    assert np.allclose(tools.T_ghost, T) and np.abs(st.targets - projected(lab, T)).max() < 1e-9
    wait_for(lambda: np.allclose(gui.hand.scene.gizmo.position, T[:3, 3]), 5, "the gizmo on the mark", srv)

    downloads = []
    s.api.send_file_download = lambda name, data, **kw: downloads.append((name, data))
    browser.click(gui.hand.save)
    wait_for(lambda: downloads, 5, "the target file", srv)
    name, data = downloads[0]
    assert name == "target.json" and set(json.loads(data)) == {"left", "right"}
    browser.click(gui.hand.record)
    wait_for(lambda: tools.source.startswith("the current images"), 5, "Record target", srv, lab)
    assert np.array_equal(st.targets, st.frame.detections)
    upload(browser, gui.hand.load, "aligned.json", data)
    wait_for(lambda: tools.source == "aligned.json" and tools.verdict.level == "green", 15, "the loaded target",
             srv, lab)
    assert np.abs(st.targets - projected(lab, T)).max() < 1e-3
    assert srv.loop_error is None
