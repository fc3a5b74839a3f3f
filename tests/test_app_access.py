"""The lab's trust boundary: a presenter's lab no watcher can touch (the messages are dropped
before Viser applies them, whatever attribute they name), websockets from other pages or without
the access token refused, a connection sending garbage closed after one log line, silent
connections closed, and the warning and addresses of a lab shared on the network."""

from __future__ import annotations

import io

import pytest

pytest.importorskip("viser")
pytest.importorskip("websockets.sync.client")

from fake_browser import FakeBrowser
from helpers.lab import open_lab, wait_for

from app.access import MAX_BAD_MESSAGES, AccessPolicy, access_token, reachable_urls, warn_shared
from app.lab_state import Phase
from app.server import LabServer


def _presenter_lab(**kw) -> LabServer:
    return LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, presenter=True, worker_processes=0, **kw).start()


def test_a_watcher_cannot_touch_the_presenters_lab():
    srv = _presenter_lab()
    try:
        presenter, s = open_lab(srv)
        wait_for(lambda: srv.presenter_id is not None, 5, "a presenter", srv)
        watcher, _ = open_lab(srv)
        silent = FakeBrowser(srv.port, hello=False)  # never finishes Viser's handshake
        gui, st = s.gui, s.lab.state
        run_cbs, fit_props = list(gui.run_trials._impl.update_cb), gui.fit._impl.props
        goal = gui.goal_sliders[0]
        goal0, show0, lesson0 = goal.value, gui.show_frame.value, list(gui.lesson)
        told: list[tuple] = []
        notify = s.lab.notify
        s.lab.notify = lambda cid, title, body: (told.append((cid, title)), notify(cid, title, body))
        before = srv.guard.dropped
        for b in (watcher, silent):
            b.forge(gui.run_trials, update_cb=[])  # would wipe the presenter's button
            b.forge(gui.fit, props=1)  # would leave the lab stuck on "'int' object has no attribute"
            b.forge(gui.reset, removed=True)
            b.set_value(gui.steps, 4)
            b.set_value(goal, goal0 + 0.5)
            b.set_value(gui.show_frame, not show0)
            b.click(gui.lesson_next)
            b.click(gui.lesson_reveal)
            b.click(gui.run_trials)
        wait_for(lambda: srv.guard.dropped - before >= 18, 10, "the forged messages to arrive", srv)
        assert gui.run_trials._impl.update_cb == run_cbs and gui.fit._impl.props is fit_props
        assert not gui.reset._impl.removed
        assert gui.steps.value == 9 and st.settings.n_steps == 9
        assert goal.value == goal0 and gui.show_frame.value == show0 and gui.lesson == lesson0
        assert st.phase == Phase.IDLE
        # The watcher is told it watches, once (not at every message); the silent one is not told.
        assert told == [(max(srv.server.get_clients()), "Read-only")], told
        presenter.click(gui.run_trials)  # the presenter's button still works
        wait_for(lambda: st.phase == Phase.TRIALS, 5, "the presenter's click", srv, s.lab)
        assert srv.loop_error is None
        for b in (presenter, watcher, silent):
            b.close()
    finally:
        srv.stop()


def test_a_browser_only_sets_values_and_garbage_closes_its_connection(server: LabServer):
    srv = server
    logged: list[str] = []
    srv.guard.log = logged.append
    a, sa = open_lab(srv)
    gui = sa.gui
    cbs = list(gui.run_trials._impl.update_cb)
    a.forge(gui.run_trials, update_cb=[])  # even in its own lab: only a value is ever set
    wait_for(lambda: srv.guard.dropped >= 1, 5, "the forged update", srv)
    assert gui.run_trials._impl.update_cb == cbs
    a.click(gui.run_trials)
    wait_for(lambda: sa.lab.state.phase == Phase.TRIALS, 5, "the click", srv, sa.lab)

    b, sb = open_lab(srv)
    for _ in range(3 * MAX_BAD_MESSAGES):  # values no cast takes: Viser's handler raises
        b.set_value(sb.gui.steps, "not a number")
    wait_for(lambda: b.closed, 10, "the garbage sender's connection to close", srv)
    # One line per misbehaving connection, not one per message (nor a traceback).
    assert len(logged) == 2 and "value only" in logged[0] and "ValueError" in logged[1], logged
    assert srv.loop_error is None and not a.closed
    a.close(), b.close()


def test_websockets_from_other_pages_or_without_the_token_are_refused():
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, token="s3cret", worker_processes=0).start()
    try:
        port = srv.port
        assert srv.join_url == f"http://127.0.0.1:{port}/?websocket=ws://127.0.0.1:{port}/s3cret"
        for why, kw in (
            ("token", {}),
            ("token", {"path": "/wrong"}),
            ("origin", {"path": "/s3cret", "origin": "http://evil.example"}),  # another site's page
            ("reached as", {"path": "/s3cret", "host": "rebound.example"}),  # DNS rebinding onto the loopback lab
        ):
            b = FakeBrowser(port, hello=False, **kw)  # closed at opening: nothing to say hello on
            wait_for(lambda b=b: b.closed, 5, f"{kw} to be refused", srv)
            assert why in (b.close_reason or ""), (kw, b.close_reason)
            b.close()
        assert srv.refused_connections == 4 and not srv.sessions()
        ok, s = open_lab_at(srv, path="/s3cret", origin=f"http://127.0.0.1:{port}")
        ok2, _ = open_lab_at(srv, path="/?token=s3cret")
        assert len(srv.sessions()) == 2 and not ok.closed
        ok.close(), ok2.close()
    finally:
        srv.stop()


def open_lab_at(srv: LabServer, **kw):
    before = set(srv.server.get_clients())
    b = FakeBrowser(srv.port, **kw)
    wait_for(lambda: set(srv.server.get_clients()) - before, 10, "the browser to register", srv)
    (cid,) = set(srv.server.get_clients()) - before
    wait_for(lambda: srv.session_of(cid) is not None and srv.session_of(cid).gui is not None, 20, "its lab", srv)
    return b, srv.session_of(cid)


def test_silent_connections_are_closed_after_the_handshake_timeout_and_hold_no_lab():
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, handshake_timeout_s=0.5, worker_processes=0)
    try:
        silent = FakeBrowser(srv.port, hello=False)
        mute = FakeBrowser(srv.port, answers=False)  # registers, never answers localStorage
        talker = FakeBrowser(srv.port)
        wait_for(lambda: silent.closed and mute.closed, 5, "the silent connections to close", srv)
        assert not talker.closed
        assert [s.client_id for s in srv.sessions()] == [max(srv.server.get_clients())]  # only the talker's lab
        silent.close(), mute.close(), talker.close()
    finally:
        srv.stop()


def test_a_flood_of_mute_connections_neither_delays_a_lab_nor_takes_its_slots():
    """200 connections that register and never answer the localStorage request (the one that finds
    a returning browser's lab): a lab already open still answers its buttons while all of them wait,
    they hold no lab, and a browser arriving after them still gets one (--max-labs 3)."""
    srv = LabServer(port=0, verbose=False, animate=0, rate_hz=60.0, handshake_timeout_s=30.0, max_labs=3,
                    worker_processes=0).start()
    mutes: list[FakeBrowser] = []
    try:
        talker, s = open_lab(srv)
        for _ in range(200):
            mutes.append(FakeBrowser(srv.port, answers=False))
        wait_for(lambda: len(srv.server.get_clients()) >= 201, 30, "the mute connections to register", srv)
        talker.click(s.gui.run_trials)
        wait_for(lambda: s.lab.state.phase == Phase.TRIALS, 20, "the open lab's click", srv, s.lab)
        # Its press was handled while every mute connection still waited for its answer (30 s): no
        # thread is held by a read that is not answered (a blocking read held Viser's pool for all).
        assert not any(m.closed for m in mutes)
        assert len(srv.sessions()) == 1
        late, _ = open_lab(srv)  # a lab slot is still free for a real browser
        assert len(srv.sessions()) == 2
        assert srv.loop_error is None
        late.close(), talker.close()
    finally:
        for m in mutes:
            m.close()
        srv.stop()


def test_access_policy_and_the_shared_lab_warning():
    p = AccessPolicy("0.0.0.0", "tok")
    ok = {"Host": "10.0.0.5:8080", "Origin": "http://10.0.0.5:8080"}
    assert p.refusal("/tok", ok) is None and p.refusal("/?token=tok", ok) is None
    assert "token" in (p.refusal("/", ok) or "") and "token" in (p.refusal("/tokx", ok) or "")
    assert "origin" in (p.refusal("/tok", {**ok, "Origin": "http://evil.example"}) or "")
    assert p.refusal("/tok", {"Host": "10.0.0.5:8080"}) is None  # a script: no Origin
    proxied = AccessPolicy("0.0.0.0", None, frozenset({"https://lab.example.org"}))
    assert proxied.refusal("/", {**ok, "Origin": "https://lab.example.org"}) is None
    assert "reached as" in (AccessPolicy("127.0.0.1").refusal("/", {"Host": "evil.example:80"}) or "")
    assert AccessPolicy("127.0.0.1").refusal("/", {"Host": "localhost:8080", "Origin": "http://localhost:8080"}) is None

    assert access_token("127.0.0.1", None) is None and access_token("localhost", "w0rd") == "w0rd"
    shared = access_token("0.0.0.0", None)
    assert shared is not None and len(shared) >= 20 and access_token("0.0.0.0", None) != shared  # fresh
    assert access_token("0.0.0.0", "none") is None
    with pytest.raises(ValueError, match="--token"):
        access_token("0.0.0.0", " ")

    urls = reachable_urls(8080)
    assert urls[-1] == "http://127.0.0.1:8080" and all(u.startswith("http://") for u in urls)
    out = io.StringIO()
    warn_shared("0.0.0.0", 8080, p.join_url, True, out)
    text = out.getvalue()
    assert text.startswith("warning:") and "/?websocket=ws://127.0.0.1:8080/tok" in text
    out = io.StringIO()
    warn_shared("127.0.0.1", 8080, p.join_url, False, out)
    assert out.getvalue() == ""


def _upload_states(srv: LabServer, session) -> int:
    """Uploads Viser holds parts of (the shared GUI's and the browser's own)."""
    return sum(len(api.gui._current_file_upload_states) for api in (srv.server, session.api))


def test_uploads_are_counted_by_the_bytes_received_and_refused_as_they_pass_the_limit(server: LabServer):
    import uuid

    from viser import _messages

    from app.lab.transfer import MAX_UPLOAD_BYTES

    srv = server
    a, sa = open_lab(srv)
    gui = sa.gui

    def start(handle, name, size, parts):
        tid = uuid.uuid4().hex
        a.send(_messages.FileTransferStartUpload(source_component_uuid=handle._impl.uuid, transfer_uuid=tid,
                                                 filename=name, mime_type="application/json", part_count=parts,
                                                 size_bytes=size))
        return tid

    def part(handle, tid, i, data):
        a.send(_messages.FileTransferPart(source_component_uuid=handle._impl.uuid, transfer_uuid=tid,
                                          part_index=i, content=data))

    # Declares 1 KB, sends 1 MB parts: refused at the first part past 1 KB, nothing kept.
    tid = start(gui.upload, "liar.json", 1024, 300)
    for i in range(5):
        part(gui.upload, tid, i, b"x" * 2**20)
    wait_for(lambda: "more bytes than it declared" in gui.refused, 10, "the lying upload to be refused", srv)
    wait_for(lambda: _upload_states(srv, sa) == 0, 5, "Viser's parts to be dropped", srv)
    # The target file's upload button too: refused when announced over the limit.
    tid = start(gui.hand.load, "target.json", 3 * MAX_UPLOAD_BYTES, 60)
    part(gui.hand.load, tid, 0, b"x" * 2**20)
    wait_for(lambda: "target.json" in gui.refused and "upload limit" in gui.refused, 10, "the big target file", srv)
    assert _upload_states(srv, sa) == 0
    # Uploads in flight together count together.
    half = MAX_UPLOAD_BYTES // 2 + 1
    start(gui.upload, "one.json", half, 10)
    start(gui.upload, "two.json", half, 10)
    wait_for(lambda: "two.json" in gui.refused and "other uploads" in gui.refused, 10, "the second upload", srv)
    assert _upload_states(srv, sa) == 1 and not a.closed
    a.close()


def test_undecodable_bytes_close_the_connection_with_one_line(server: LabServer, caplog, capfd):
    srv = server
    logged: list[str] = []
    srv.guard.log = logged.append
    a, _ = open_lab(srv)
    b, _ = open_lab(srv)
    b.ws.send(b"\x00\xff not msgpack")
    wait_for(lambda: b.closed, 10, "the connection to close", srv)
    assert logged == ["lab: a connection sent bytes that are no Viser message (DecodeError); closed"], logged
    assert "Traceback" not in caplog.text + capfd.readouterr().err  # Viser's handler left no traceback
    assert not a.closed
    a.close(), b.close()
