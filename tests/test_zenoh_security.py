"""Zenoh's own security through the rig's configuration path (docs/security.md): the example's
user-password authentication and access control, with real sessions on 127.0.0.1 only.

The controller here is a session with the controller's command queryable, opened the rig's
way (`open_session(..., config_file=...)`) with the example's controller file; the others
open the link to it, as the example's topology has it."""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from rig import channels, launcher, shell
from rig.runtime.telemetry import Telemetry
from rig.zenoh_session import TELEMETRY_ENV, Keys, config, endpoints, open_session
from tests.procs import free_port

ROOT = Path(__file__).resolve().parent.parent
EX = ROOT / "examples" / "zenoh-security"
KEYS = Keys("rig")
STATUS, SAMPLE = KEYS.of(channels.CONTROLLER_STATUS), KEYS.of(channels.CONTROLLER_SAMPLE)


@pytest.fixture(autouse=True)
def at_root(monkeypatch: pytest.MonkeyPatch) -> None:
    # the example's dictionary_file is relative to the repository's root, as Zenoh reads it
    monkeypatch.chdir(ROOT)


#: this process's loopback ports, one per hub number, picked when first asked for
_HUBS: dict[int, int] = {}


def hub(n: int) -> str:
    """The n-th loopback endpoint of this run."""
    return f"tcp/127.0.0.1:{_HUBS.setdefault(n, free_port())}"


class Closing:
    """Sessions closed at the end of a test, however it ends."""

    def __init__(self) -> None:
        self.sessions: list[zenoh.Session] = []

    def __call__(self, s: zenoh.Session) -> zenoh.Session:
        self.sessions.append(s)
        return s


@pytest.fixture
def closing() -> Iterator[Closing]:
    c = Closing()
    yield c
    for s in reversed(c.sessions):
        s.close()


def controller(closing: Closing, n: int) -> zenoh.Session:
    """The controller's side: its file, listening on hub(n), its command queryable answering "ok"."""
    s = closing(open_session([hub(n)], config_file=EX / "controller.json5"))
    s.declare_queryable(KEYS.controller_cmd, lambda q: q.reply(q.key_expr, b"ok"))
    return s


def command(session: zenoh.Session, wait: float = 3.0) -> tuple[bool, list[bytes]]:
    """(whether the session saw the controller's queryable within `wait` s, the replies to one
    query): seen but unanswered is a query the controller refused."""
    querier = session.declare_querier(KEYS.controller_cmd, timeout=1.0)
    deadline = time.monotonic() + wait
    while not querier.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    seen = querier.matching_status.matching
    replies = [r.ok.payload.to_bytes() for r in querier.get() if r.ok is not None]
    querier.undeclare()
    return seen, replies


def test_a_peer_without_the_credentials_cannot_join_or_command(closing):
    ctl = controller(closing, 1)
    intruder = closing(open_session(connect=[hub(1)]))  # the rig's defaults, no file
    seen, replies = command(intruder, wait=1.0)
    assert (seen, replies) == (False, [])
    assert list(intruder.info.peers_zid()) == [] and list(ctl.info.peers_zid()) == []
    # the same way in with the supervisor's file: it joins and is answered
    sup = closing(open_session(connect=[hub(1)], config_file=EX / "supervisor.json5"))
    assert command(sup) == (True, [b"ok"])
    assert [str(z) for z in ctl.info.peers_zid()] == [str(sup.info.zid())]


def test_the_acl_lets_only_the_supervisors_username_command(closing):
    ctl = controller(closing, 2)
    emulator = closing(open_session(connect=[hub(2)], config_file=EX / "emulator.json5"))
    seen, replies = command(emulator)
    assert seen, "the emulator's session never saw the controller's queryable: it did not join"
    assert replies == []  # its query reached the controller, whose ACL dropped it
    sup = closing(open_session(connect=[hub(2)], config_file=EX / "supervisor.json5"))
    assert command(sup) == (True, [b"ok"])
    assert len(list(ctl.info.peers_zid())) == 2


def test_the_acl_lets_telemetry_and_liveliness_through(closing):
    ctl = controller(closing, 3)
    token = ctl.liveliness().declare_token(KEYS.alive("controller"))
    sup = closing(open_session(connect=[hub(3)], config_file=EX / "supervisor.json5"))
    got: queue.SimpleQueue[str] = queue.SimpleQueue()
    sup.declare_subscriber("rig/rig/**", lambda s: got.put(s.payload.to_string()))
    alive = [str(r.ok.key_expr) for r in sup.liveliness().get(KEYS.alive_all, timeout=2.0) if r.ok]
    assert alive == [KEYS.alive("controller")]
    pub = ctl.declare_publisher(STATUS)
    deadline = time.monotonic() + 3.0
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    pub.put("status")
    assert got.get(timeout=2.0) == "status"
    token.undeclare()


def test_the_telemetry_publisher_process_joins_with_its_parents_file(closing, monkeypatch):
    """Its parent's file is its way in: refused without the credentials, it would deliver nothing."""
    controller(closing, 4)
    sup = closing(open_session(connect=[hub(4)], config_file=EX / "supervisor.json5"))
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    sup.declare_subscriber(SAMPLE, lambda s: got.put(s.payload.to_bytes()))
    hand = {"config_file": str(EX / "controller.json5"), "listen": ["tcp/127.0.0.1:0"]}
    monkeypatch.setenv(TELEMETRY_ENV, json.dumps(hand))
    t = Telemetry([SAMPLE], [hub(4)])
    try:
        # a stream, as telemetry is: what is put before the supervisor has reached the new
        # process is lost, so put until the first arrives (bounded)
        deadline = time.monotonic() + 8.0
        first = None
        while first is None and time.monotonic() < deadline:
            t.put(SAMPLE, b"sample")
            with contextlib.suppress(queue.Empty):
                first = got.get(timeout=0.05)
        assert first == b"sample"
    finally:
        t.close()


def test_rig_ups_file_lets_its_three_in_with_one_identity(closing):
    ctl = closing(open_session([hub(5)], config_file=EX / "rig-up.json5"))
    ctl.declare_queryable(KEYS.controller_cmd, lambda q: q.reply(q.key_expr, b"ok"))
    sup = closing(open_session(connect=[hub(5)], config_file=EX / "rig-up.json5"))
    assert command(sup) == (True, [b"ok"])
    assert json.loads(zenoh.Config.from_file(EX / "rig-up.json5").get_json("access_control/enabled")) is False


def test_the_file_is_the_base_and_the_rig_sets_what_it_must(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(
        '{mode: "router", scouting: {multicast: {enabled: true}}, listen: {endpoints: ["tcp/127.0.0.1:17999"]},'
        ' transport: {auth: {usrpwd: {user: "u", password: "p"}}}}'
    )
    c = config(config_file=f)
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is True
    assert json.loads(c.get_json("transport/auth/usrpwd/user")) == "u"
    assert endpoints(c) == (["tcp/127.0.0.1:17999"], [])  # the file's, where none are given
    assert endpoints(config([hub(6)], [hub(7)], config_file=f)) == ([hub(6)], [hub(7)])
    # the command line's parsing: a file that names endpoints takes the place of the rig's defaults
    args = argparse.Namespace(zenoh_listen=None, zenoh_connect=None, zenoh_config=f)
    assert shell.zenoh_endpoints(args) == ([], [])
    assert shell.zenoh_endpoints(
        argparse.Namespace(zenoh_listen=None, zenoh_connect=None, zenoh_config=EX / "supervisor.json5")
    ) == ([], ["tcp/127.0.0.1:7447"])
    # without a file, the rig's own: loopback only
    assert endpoints(config()) == (["tcp/127.0.0.1:0"], [])


def test_the_example_files_share_one_acl():
    acl = {
        n: zenoh.Config.from_file(EX / f"{n}.json5").get_json("access_control")
        for n in ("supervisor", "controller", "emulator")
    }
    assert acl["supervisor"] == acl["controller"] == acl["emulator"]
    assert json.loads(acl["controller"])["enabled"] is True


def test_rig_up_hands_the_file_to_all_three():
    args = launcher_args(zenoh_config=Path("z.json5"))
    for name, cmd in launcher.commands(args, "loopback", hub(8), Path("run.mcap")).items():
        assert cmd[cmd.index("--zenoh-config") + 1] == "z.json5", name
    args = launcher_args(zenoh_config=None)
    assert all(
        "--zenoh-config" not in c for c in launcher.commands(args, "loopback", hub(8), Path("r")).values()
    )


def launcher_args(**kw: object) -> argparse.Namespace:
    from rig.cli import build_parser

    return argparse.Namespace(**{**vars(build_parser().parse_args(["up"])), **kw})


def run_rig(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, timeout=60, cwd=ROOT
    )


def one_line_error(r: subprocess.CompletedProcess[str], needle: str) -> None:
    assert r.returncode == 1, r
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert needle in r.stderr, r.stderr


def test_a_missing_config_file_is_one_line():
    one_line_error(
        run_rig("supervisor", "--zenoh-config", "/nonexistent.json5"),
        "--zenoh-config /nonexistent.json5: No such file or directory",
    )


def test_an_invalid_config_file_is_one_line_before_rig_up_starts_anything(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    r = run_rig("up", "--zenoh-config", str(bad))
    one_line_error(r, f"--zenoh-config {bad}: ")
    assert "rig up: CAN" not in r.stdout  # nothing was started


def test_a_config_file_zenoh_will_not_open_with_is_one_line(tmp_path):
    f = tmp_path / "nodict.json5"
    f.write_text('{transport: {auth: {usrpwd: {user: "u", password: "p", dictionary_file: "/nonexistent"}}}}')
    one_line_error(
        run_rig("controller", "--can", "virtual:zsec", "--zenoh-connect", hub(9), "--zenoh-config", str(f)),
        f"Zenoh would not open with --zenoh-config {f}: UsrPwd",
    )


def test_rig_ups_own_identity_takes_each_process_messages_from_it_alone(closing, tmp_path):
    """rig up's per-run identity (rig.runtime.identity), through the rig's session code: the files
    are the user's alone; a peer without the credentials does not join; at the supervisor, Zenoh's
    access control takes the controller's publications, queryable replies and token from the
    username `controller` only: the emulator's credentials publish nothing on its keys."""
    from rig.runtime.identity import RunIdentity

    rid = "idtest"
    ident = RunIdentity.create(rid)
    try:
        modes = {p.name: p.stat().st_mode & 0o777 for p in ident.folder.iterdir()}
        assert ident.folder.stat().st_mode & 0o777 == 0o700 and set(modes.values()) == {0o600}, modes
        sup = closing(open_session([hub(0)], config_file=ident.config("supervisor")))
        ctl = closing(open_session(connect=[hub(0)], config_file=ident.config("controller")))
        emu = closing(open_session(connect=[hub(0)], config_file=ident.config("emulator")))
        intruder = closing(open_session(connect=[hub(0)]))
        got: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        sup.declare_subscriber(f"rig/{rid}/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
        ctl.declare_queryable(f"rig/{rid}/controller/cmd", lambda q: q.reply(q.key_expr, b"controller"))
        emu.declare_queryable(f"rig/{rid}/controller/cmd", lambda q: q.reply(q.key_expr, b"emulator"))
        sample = f"rig/{rid}/controller/sample"
        pubs = {who: s.declare_publisher(sample) for who, s in (("controller", ctl), ("emulator", emu))}
        deadline = time.monotonic() + 5.0
        while not pubs["controller"].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        pubs["emulator"].put(b"from the emulator")
        emu.put(f"rig/{rid}/emulator/truth", b"the emulator's own")
        intruder.put(sample, b"from a stranger")
        pubs["controller"].put(b"from the controller")
        heard = []
        with contextlib.suppress(queue.Empty):
            while len(heard) < 4:
                heard.append(got.get(timeout=2.0))
        replies = [
            r.ok.payload.to_bytes()
            for r in sup.get(
                f"rig/{rid}/controller/cmd",
                timeout=2.0,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            if r.ok
        ]
        assert sorted(heard) == [
            (sample, b"from the controller"),
            (f"rig/{rid}/emulator/truth", b"the emulator's own"),
        ]
        assert replies == [b"controller"]
        assert list(intruder.info.peers_zid()) == []
    finally:
        ident.remove()
    assert not ident.folder.exists()
