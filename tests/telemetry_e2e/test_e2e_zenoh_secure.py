"""Security: the shipped TLS + access-control Zenoh configs, on loopback.

``configs/zenoh/secure/controller.json5`` (the controller) and ``telemetry.json5`` (a viewer) are
used as shipped; only the port (and, for the misbehaving peers built here, the certificate or
ACL switch) is overridden. A throwaway CA and certificates are made per test with
``tools/make_test_certs.py``; certificate paths in the configs are relative, so every process
runs in the directory holding ``certs/``.

Negative checks ("X gets nothing") are anchored on traffic, not on a sleep: they are judged once
an authorized peer, connected at the same time, has received its messages.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest

pytest.importorskip("cryptography", reason="needs the 'cryptography' package (test extras) to make certificates")
import zenoh  # noqa: E402

from spray_hil.runtime.rig import Child, free_port, last_json, wait_until

from e2e_rig import CLI, LongRun, ROOT, listening_sockets, lockstep_drives, run_argv
from spray_hil.schemas import load_schema  # noqa: E402
from spray_hil.state import from_json_dict  # noqa: E402

SECURE = ROOT / "configs" / "zenoh" / "secure"
STATE = "spray_hil/asr-01/state"
STATUS = "spray_hil/asr-01/status"
ENOUGH = 20  # messages an authorized peer receives before a negative check is judged


@pytest.fixture
def certs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    made = subprocess.run([sys.executable, str(ROOT / "tools" / "make_test_certs.py"), str(tmp_path / "certs")],
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    monkeypatch.chdir(tmp_path)  # the configs' relative certificate paths resolve here
    return tmp_path


def open_secure(name: str, endpoint: str, **overrides: Any) -> zenoh.Session:
    """A session on a shipped secure config; the endpoint and ``overrides`` set on top."""
    config = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
    config.insert_json5("listen/endpoints" if name == "controller" else "connect/endpoints",
                        json.dumps([endpoint] if isinstance(endpoint, str) else endpoint))
    for key, value in overrides.items():
        config.insert_json5(key.replace(".", "/"), json.dumps(value))
    return zenoh.open(config)


def as_cert(stem: str) -> dict[str, Any]:
    """Overrides that make a viewer present ``certs/<stem>.pem`` (and no ACL of its own)."""
    return {"transport.link.tls.connect_certificate": f"certs/{stem}.pem",
            "transport.link.tls.connect_private_key": f"certs/{stem}.key",
            "access_control.enabled": False}


class Inbox:
    """Payloads a subscriber received."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[bytes] = []
        self._sub = session.declare_subscriber(key, lambda s: self.items.append(s.payload.to_bytes()))


@pytest.fixture
def controller(certs: Path) -> Iterator[tuple[str, zenoh.Session]]:
    """The shipped controller config, publishing a numbered state every 10 ms; answers status."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    session = open_secure("controller", endpoint)
    session.declare_queryable(STATUS, lambda q: q.reply(STATUS, b'{"ok":true}'))
    publisher = session.declare_publisher(STATE)
    stop = threading.Event()

    def publish() -> None:
        n = 0
        while not stop.wait(0.01):
            publisher.put(f"controller {n}".encode())
            n += 1

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        yield endpoint, session
    finally:
        stop.set()
        thread.join(5)
        session.close()


def authorized(endpoint: str) -> tuple[zenoh.Session, Inbox]:
    session = open_secure("telemetry", endpoint)
    return session, Inbox(session, "spray_hil/*/state")


def test_without_a_valid_certificate_a_viewer_cannot_connect(controller: tuple[str, zenoh.Session]) -> None:
    endpoint, ctrl = controller
    tcp_endpoint = endpoint.replace("tls/", "tcp/")
    bad = {
        "certificate from another CA": open_secure("telemetry", endpoint, **as_cert("rogue")),
        "no client certificate": open_secure("telemetry", endpoint, **{
            "transport.link.tls.connect_certificate": None, "transport.link.tls.connect_private_key": None}),
        "plain tcp": open_secure("telemetry", tcp_endpoint, **{"transport.link.protocols": None,
                                                              "access_control.enabled": False}),
    }
    inboxes = {what: Inbox(s, "spray_hil/**") for what, s in bad.items()}
    good, good_inbox = authorized(endpoint)
    try:
        wait_until(lambda: len(good_inbox.items) >= ENOUGH, 60, "the authorized viewer's states")
        for what, session in bad.items():
            assert list(session.info.peers_zid()) == [], what
            assert inboxes[what].items == [], what
        assert [str(z) for z in ctrl.info.peers_zid()] == [str(good.info.zid())]
    finally:
        for session in (*bad.values(), good):
            session.close()


def test_default_deny_a_certified_stranger_gets_nothing(controller: tuple[str, zenoh.Session]) -> None:
    endpoint, _ = controller
    stranger = open_secure("telemetry", endpoint, **as_cert("stranger"))  # valid CA, no ACL role
    inbox = Inbox(stranger, "spray_hil/**")
    good, good_inbox = authorized(endpoint)
    try:
        wait_until(lambda: len(good_inbox.items) >= ENOUGH, 60, "the authorized viewer's states")
        assert len(list(stranger.info.peers_zid())) == 1  # TLS accepted it ...
        assert inbox.items == []  # ... the access control gives it nothing
        assert [r.ok for r in stranger.get(STATUS, timeout=2.0) if r.ok is not None] == []
        answers = [r.ok.payload.to_bytes() for r in good.get(STATUS, timeout=10.0) if r.ok is not None]
        assert answers == [b'{"ok":true}']
    finally:
        stranger.close()
        good.close()


def pump(publisher: zenoh.Publisher, inbox: Inbox, count: int) -> None:
    """Publish anchors until ``inbox`` holds ``count`` items (the first may precede the route)."""
    def sent() -> bool:
        publisher.put(b"anchor")
        return len(inbox.items) >= count
    wait_until(sent, 60, "anchors to reach the authorized viewer", poll_s=0.01)


def _puts_reach(ctrl_endpoint: str, viewer: dict[str, Any], ctrl_overrides: dict[str, Any]) -> list[bytes]:
    """What a viewer's puts deliver to a subscriber in a controller session (plus an anchor)."""
    ctrl = open_secure("controller", ctrl_endpoint, **ctrl_overrides)
    got = Inbox(ctrl, "spray_hil/**")
    anchor_pub = ctrl.declare_publisher(STATE)
    peer = open_secure("telemetry", ctrl_endpoint, **viewer)
    good, good_inbox = authorized(ctrl_endpoint)
    try:
        wait_until(lambda: ctrl.info.peers_zid() and len(list(ctrl.info.peers_zid())) == 2, 60, "both viewers")
        for n in range(ENOUGH):
            peer.put(STATE, b"viewer-state")
            peer.put("spray_hil/asr-01/cmd/stop", b"viewer-command")
            if ctrl_overrides and b"viewer-state" in got.items:
                break
            pump(anchor_pub, good_inbox, n + 1)
        return [item for item in got.items if item != b"anchor"]
    finally:
        for session in (peer, good, ctrl):
            session.close()


def test_the_telemetry_role_cannot_put_anything(certs: Path) -> None:
    # a peer holding the telemetry certificate but no ACL of its own: the controller refuses it
    misbehaving = {"access_control.enabled": False}
    assert _puts_reach(f"tls/127.0.0.1:{free_port()}", misbehaving, {}) == []
    # the shipped viewer config also refuses to send puts itself, even to an open controller
    assert _puts_reach(f"tls/127.0.0.1:{free_port()}", {}, {"access_control.enabled": False}) == []
    # control experiment: the same puts do arrive when neither side has access control
    arrived = _puts_reach(f"tls/127.0.0.1:{free_port()}", misbehaving, {"access_control.enabled": False})
    assert b"viewer-state" in arrived


def _impostor_reaches(viewer_overrides: dict[str, Any]) -> bool:
    """Does a CA-signed peer that is not the controller get its state to a viewer?"""
    real_ep, fake_ep = (f"tls/127.0.0.1:{free_port()}" for _ in range(2))
    real = open_secure("controller", real_ep)
    impostor = open_secure("controller", fake_ep, **{
        "transport.link.tls.listen_certificate": "certs/stranger.pem",
        "transport.link.tls.listen_private_key": "certs/stranger.key", "access_control.enabled": False})
    viewer = open_secure("telemetry", [real_ep, fake_ep], **viewer_overrides)
    inbox = Inbox(viewer, "spray_hil/*/state")
    try:
        wait_until(lambda: len(list(viewer.info.peers_zid())) == 2, 60, "the viewer to reach both")
        real_pub, fake_pub = real.declare_publisher(STATE), impostor.declare_publisher(STATE)
        for n in range(ENOUGH):
            fake_pub.put(b"impostor")
            pump(real_pub, inbox, n + 1 + inbox.items.count(b"impostor"))
            if b"impostor" in inbox.items:
                return True
        return False
    finally:
        for session in (viewer, impostor, real):
            session.close()


def test_the_viewer_takes_state_only_from_the_controller_certificate(certs: Path) -> None:
    assert not _impostor_reaches({})  # the shipped viewer config: controller role by certificate
    assert _impostor_reaches({"access_control.enabled": False})  # control: without it, it would


def test_real_run_publishes_over_mutual_tls_to_an_authorized_viewer(
    hub: tuple[Child, int], children: list[Child], certs: Path,
) -> None:
    _, port = hub
    zport = free_port()
    endpoint = f"tls/127.0.0.1:{zport}"
    cfg = lockstep_drives(port, children, certs, telemetry={
        "zenoh_config_file": str(SECURE / "controller.json5"), "zenoh_overrides": {"listen/endpoints": [endpoint]}})
    viewer = [*CLI, "telemetry", "--zenoh-config", str(SECURE / "telemetry.json5"), "--connect", endpoint,
              "--timeout", "60"]
    with LongRun(run_argv(cfg, port, "lockstep", 600, "--no-log"), cwd=certs) as run:
        run.wait_listening()
        assert listening_sockets(run.proc.pid) == [("tcp", "127.0.0.1", zport)]  # TLS over loopback TCP only
        sub = subprocess.run([*viewer, "--json", "--count", "5"], capture_output=True, text=True,
                             timeout=120, cwd=certs)
        status = subprocess.run([*viewer, "--query", "status"], capture_output=True, text=True,
                                timeout=120, cwd=certs)
        plain = subprocess.run([*CLI, "telemetry", "--json", "--count", "1", "--timeout", "3",
                                "--connect", f"tcp/127.0.0.1:{zport}"], capture_output=True, text=True,
                               timeout=120, cwd=certs)
        code, out, err = run.finish()
    assert sub.returncode == 0, sub.stderr
    validator = jsonschema.Draft202012Validator(load_schema("loop_state"))
    for line in sub.stdout.splitlines():
        validator.validate(json.loads(line))
        assert from_json_dict(json.loads(line)).robot == "asr-01"
    assert len(sub.stdout.splitlines()) == 5
    assert status.returncode == 0 and json.loads(status.stdout.splitlines()[0])["value"]["robot"] == "asr-01"
    assert plain.returncode == 2  # a plain-TCP viewer without certificates gets nothing
    assert code == 0, err[-2000:]
    assert last_json(out)["fault"] == ""
