"""Telemetry out of a realtime process without a second Python thread in it.

Any other Python thread in the loop's process can hold the GIL the loop needs; when that
thread's CPU stalls, the loop stalls with it (measured here: the emulator's loop stopped
for 7-9 ms, its own CPU's canary on time, while its publisher thread sat on the other
CPU). So the loop hands each encoded message to a pipe (a non-blocking write, a few
microseconds) and a publisher *process* puts them on Zenoh, in order:

    record = u32 length, u8 key index, payload

A full pipe never blocks the loop: the message is counted as dropped (the supervisor's
end-to-end count then says so). The publisher's Zenoh id is chosen here (`zid`), and every put
carries Zenoh's source information (that id and a sequence number per key), so that the
supervisor can tell this process's publications from anyone else's on the same keys
(rig.supervisor.intake). The publisher reads in batches every couple of
milliseconds, so the loop's writes wake nobody. It exits when the pipe closes, after
putting everything written: when the loop's process ends, however it ends.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
import select
import struct
import subprocess
import sys
import time

_HEADER = struct.Struct("=IB")
#: messages larger than this are written in one piece only if the pipe has the room (POSIX
#: makes writes up to PIPE_BUF atomic); the rig's are far smaller
PIPE_BUF = 4096
PIPE_SIZE = 8 << 20
#: the publisher's pause between batches
BATCH_S = 0.002
#: the longest a per-cycle message is held before it is written, s
HOLD_S = 0.01
#: how long the publisher waits for a subscriber to be known before its first put, s (then it
#: puts anyway: nobody is listening), and how often it looks
MATCH_WAIT = 30.0
MATCH_POLL = 0.01


def new_zid() -> str:
    """A fresh Zenoh id as Zenoh prints it (32 hex digits, the first not 0)."""
    return secrets.choice("123456789abcdef") + secrets.token_hex(16)[1:]


class Telemetry:
    """The writing end, in the loop's process: `put(key, payload)` never blocks."""

    def __init__(self, keys: list[str], connect: list[str]) -> None:
        self.keys = {k: i for i, k in enumerate(keys)}
        #: the publisher process's Zenoh id: where this process's telemetry comes from
        self.zid = new_zid()
        self.dropped = 0
        self.sent = 0
        r, w = os.pipe()
        for size in (PIPE_SIZE, 1 << 20):  # beyond /proc/sys/fs/pipe-max-size needs root
            with contextlib.suppress(OSError):
                fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, size)
                break
        os.set_blocking(w, False)
        self._w = w
        #: per-cycle messages not yet written (at most PIPE_BUF bytes, for at most HOLD_S)
        self._held = bytearray()
        self._held_count = 0
        self._held_since = 0.0
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rig.runtime.telemetry",
                str(r),
                json.dumps(keys),
                json.dumps(connect),
                self.zid,
            ],
            pass_fds=(r,),
            stdin=subprocess.DEVNULL,
        )
        os.close(r)

    def put(self, key: str, payload: bytes, batch: bool = False) -> bool:
        """Hand one message over; False (and counted) if the pipe is full. batch: a per-cycle
        stream's message, held with the others up to PIPE_BUF bytes or HOLD_S (a write per
        cycle cost the loop a system call each); any other message goes at once, after them."""
        record = _HEADER.pack(len(payload), self.keys[key]) + payload
        if batch:
            if len(self._held) + len(record) > PIPE_BUF:
                self._write_held()  # room for this one (a full pipe drops those held, counted)
            if not self._held:
                self._held_since = time.monotonic()
            self._held += record
            self._held_count += 1
            return self._write_held() if time.monotonic() - self._held_since >= HOLD_S else True
        if self._held:
            self._write_held()
        return self._write(record, 1)

    def _write_held(self) -> bool:
        ok = self._write(bytes(self._held), self._held_count)
        self._held.clear()
        self._held_count = 0
        return ok

    def _write(self, data: bytes, count: int) -> bool:
        try:
            n = os.write(self._w, data)
        except BlockingIOError:
            self.dropped += count
            return False
        if n < len(data):  # only for writes over PIPE_BUF: finish it, the stream must stay whole
            os.set_blocking(self._w, True)
            try:
                os.write(self._w, data[n:])
            finally:
                os.set_blocking(self._w, False)
        self.sent += count
        return True

    def close(self, timeout: float = 5.0) -> None:
        """Close the pipe; the publisher puts what is left and exits."""
        if self._w < 0:
            return
        if self._held:
            self._write_held()
        os.close(self._w)
        self._w = -1
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _matched(publisher: object) -> bool:
    """Whether the publisher's session knows of a subscriber on its key (zenoh-python 1.10 gives
    a MatchingStatus, though its stub says bool)."""
    status = publisher.matching_status  # type: ignore[attr-defined]
    return bool(getattr(status, "matching", status))


def publish(fd: int, keys: list[str], connect: list[str], zid: str | None = None) -> None:
    """The publisher process: read records from the pipe, put each on its key with its source
    information, until EOF. zid: the session's Zenoh id (its parent's choice)."""
    import zenoh

    from rig.zenoh_session import (
        EPHEMERAL,
        RELIABLE_PUBLISHING,
        TELEMETRY_ENV,
        SourcedPublisher,
        open_session,
    )

    # with --zenoh-config, the parent's file (credentials, ACL, TLS) and its listening hosts, on
    # ports of its own (the parent holds the file's)
    hand = json.loads(os.environ.get(TELEMETRY_ENV) or "{}")
    session = open_session(
        hand.get("listen") or [EPHEMERAL], connect, config_file=hand.get("config_file"), zid=zid
    )
    declared = [session.declare_publisher(k, congestion_control=RELIABLE_PUBLISHING) for k in keys]
    pubs = [SourcedPublisher(p) for p in declared]
    # A put before this session knows of a subscriber is dropped at the source (Zenoh filters at
    # the writer). The pipe may already hold what the loop wrote while this process started (in
    # a slow VM, the first trial's samples): until a subscriber is known (bounded), what comes
    # is read and kept, not put into the void.
    buf = bytearray()
    ended = False
    deadline = time.monotonic() + MATCH_WAIT
    while not ended and not any(map(_matched, declared)) and time.monotonic() < deadline:
        if select.select([fd], [], [], MATCH_POLL)[0]:
            chunk = os.read(fd, 1 << 20)
            ended = not chunk
            buf += chunk

    def put_whole_records() -> None:
        at = 0
        while len(buf) - at >= _HEADER.size:
            n, key = _HEADER.unpack_from(buf, at)
            end = at + _HEADER.size + n
            if end > len(buf):
                break
            pubs[key].put(zenoh.ZBytes(bytes(buf[at + _HEADER.size : end])))
            at = end
        del buf[:at]

    try:
        put_whole_records()
        while not ended:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            buf += chunk
            put_whole_records()
            time.sleep(BATCH_S)
    finally:
        for p in pubs:
            with contextlib.suppress(Exception):
                p.undeclare()
        session.close()


if __name__ == "__main__":
    import signal

    from rig.errors import RigError

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # it ends with its pipe, after the last message
    try:
        publish(
            int(sys.argv[1]),
            json.loads(sys.argv[2]),
            json.loads(sys.argv[3]),
            sys.argv[4] if len(sys.argv) > 4 else None,
        )
    except RigError as exc:  # e.g. its run's identity file gone: the run ended while it started
        print(f"rig telemetry publisher: {exc}", file=sys.stderr)
        sys.exit(1)
