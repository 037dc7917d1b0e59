"""The rig client: timeouts, reconnect with backoff, resend by sequence number, limits before sending."""

from __future__ import annotations

import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from metatwin.core.backend import Limits
from metatwin.core.errors import DeviceError, LimitError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig import auth, protocol
from metatwin.rig.client import ClientOptions, RigClient
from metatwin.rig.spawn import start_server

MATRIX = build_network(get_sample("4x4")).current_matrix
WELCOME = {"type": "welcome", "version": protocol.VERSION, "role": "controller", "sample": "4x4", "n_ports": 16,
           "port_names": [], "volts_min": [0.0] * 16, "volts_max": [6.0] * 16, "limits": {},
           "watchdog_ms": 1000, "emulated": True, "last_seq": None}


def challenge(auth_name: str = "none") -> dict:
    return {"type": "challenge", "version": protocol.VERSION, "auth": auth_name, "nonce": "ab" * 32}


class FakeServer:
    """A scripted server in a thread: it opens each connection with ``opening`` (a keyless
    challenge by default), then ``script(connection_index, message)`` returns the reply, or
    ``None`` to stay silent. Records every message per connection."""

    def __init__(self, script, opening: dict | None = None) -> None:
        self.script = script
        self.opening = opening or challenge()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.received: list[list[dict]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.listener.settimeout(0.05)
        while not self._stop:
            try:
                conn, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            index = len(self.received)
            self.received.append([])
            threading.Thread(target=self._serve, args=(conn, index), daemon=True).start()

    def _serve(self, conn: socket.socket, index: int) -> None:
        conn.settimeout(5.0)
        with conn:
            try:
                protocol.send_message(conn, self.opening)
                while True:
                    msg = protocol.recv_message(conn)
                    self.received[index].append(msg)
                    reply = self.script(index, msg)
                    if reply is not None:
                        protocol.send_message(conn, reply)
            except (DeviceError, OSError):
                return

    def close(self) -> None:
        self._stop = True
        self.listener.close()
        self._thread.join(2)


class Sleeps(list):
    def __call__(self, dt: float) -> None:
        self.append(dt)


def make_client(port: int, sleeps: Sleeps, **opts) -> RigClient:
    options = ClientOptions(**{"connect_timeout_s": 0.5, "timeout_s": 0.1, "retries": 3, "backoff_s": 0.01,
                               "backoff_max_s": 0.025, **opts})
    return RigClient("127.0.0.1", port, MATRIX, Limits(), options=options, sleep=sleeps)


def test_a_silent_server_times_out_with_backoff():
    fake = FakeServer(lambda i, m: None)
    sleeps = Sleeps()
    t0 = time.monotonic()
    try:
        with pytest.raises(DeviceError, match=r"cannot connect .* after 4 attempts \(timed out\)"):
            make_client(fake.port, sleeps)
    finally:
        fake.close()
    assert sleeps == [0.01, 0.02, 0.025]  # doubling, capped at backoff_max_s
    assert len(fake.received) == 4 and all(r and r[0]["type"] == "hello" for r in fake.received)
    assert time.monotonic() - t0 < 2.0


def test_a_lost_reply_is_resent_with_the_same_seq_on_a_new_connection():
    def script(i: int, m: dict) -> dict | None:
        if m["type"] == "hello":
            return WELCOME
        if m["type"] == "set" and i < 2:
            return None  # the first two connections never answer the set
        return {"type": "ack", "seq": m["seq"], "volts": m["volts"], "counts": [0] * 16, "outputs": None,
                "repeat": i > 0}

    fake = FakeServer(script)
    sleeps = Sleeps()
    try:
        ctl = make_client(fake.port, sleeps)
        ack = ctl.set_volts(np.full(16, 0.5))
    finally:
        fake.close()
    sets = [[m for m in conv if m["type"] == "set"] for conv in fake.received]
    assert [len(s) for s in sets] == [1, 1, 1]
    assert len({s[0]["seq"] for s in sets}) == 1 and ack.seq == sets[0][0]["seq"] and ack.repeat
    assert all(conv[0]["session"] == ctl.session for conv in fake.received)  # same session: resend is a repeat
    assert ctl.reconnects == 2 and sleeps == [0.01, 0.02]


def test_an_incompatible_server_is_not_retried():
    fake = FakeServer(lambda i, m: {**WELCOME, "n_ports": 32, "sample": "8x8"})
    try:
        with pytest.raises(DeviceError, match=r"server drives 32 ports \(8x8\), this controller expects 16"):
            make_client(fake.port, Sleeps())
        assert len(fake.received) == 1
        refusal = {"type": "refused", "seq": None, "code": "protocol", "reason": "protocol version 1 not supported"}
        fake.script = lambda i, m: refusal
        with pytest.raises(DeviceError, match="server refused hello: protocol version 1 not supported"):
            make_client(fake.port, Sleeps())
        assert len(fake.received) == 2
    finally:
        fake.close()


def test_an_ack_outside_the_limits_is_an_error_and_asks_for_the_safe_state():
    def script(i: int, m: dict) -> dict | None:
        if m["type"] == "hello":
            return WELCOME
        volts = [5.0] * 16 if m["type"] == "set" else [0.0] * 16  # a broken server claims 5 V
        return {"type": "ack", "seq": m["seq"], "volts": volts, "counts": [0] * 16, "outputs": None, "repeat": False}

    fake = FakeServer(script)
    try:
        ctl = make_client(fake.port, Sleeps())
        with pytest.raises(DeviceError, match=r"outside the limits .* safe state requested"):
            ctl.set_volts(np.full(16, 0.5))
    finally:
        fake.close()
    assert [m["type"] for m in fake.received[0]] == ["hello", "set", "safe"]


def test_limits_are_checked_before_sending():
    fake = FakeServer(lambda i, m: WELCOME if m["type"] == "hello" else None)
    try:
        ctl = make_client(fake.port, Sleeps())
        over = np.zeros(16)
        over[3] = 4.0  # 28.1 mA in a beam next to port 3
        with pytest.raises(LimitError, match=r"beam \d+ would carry 28\.07 mA, above the 27\.5 mA limit"):
            ctl.set_volts(over)
        ctl.welcome = {**ctl.welcome, "volts_min": [0.5] * 16}  # a calibration that cannot reach 0 V
        for bad, msg in [(np.full(16, 4.01), "outside the allowed range"),
                         (np.full(16, 0.2), r"port 0 = 0\.2 V is outside the rig's calibrated range \[0\.5, 6\]"),
                         ([float("nan")] * 16, "finite"), (np.ones(3), "expected 16 port voltages")]:
            with pytest.raises(LimitError, match=msg):
                ctl.set_volts(bad)
        time.sleep(0.05)
    finally:
        fake.close()
    assert [m["type"] for m in fake.received[0]] == ["hello"]  # nothing was sent


# ----- against the real server, through a proxy that cuts the link --------------------------------
class CuttingProxy:
    """Forwards TCP to ``upstream``; with ``cut_next_reply`` set, the next server->client data is
    dropped and both sides are closed (the command reached the server, its ack is lost)."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.cut_next_reply = False
        self.cuts = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                down, _ = self.listener.accept()
            except OSError:
                return
            up = socket.create_connection(self.upstream)
            threading.Thread(target=self._pump, args=(down, up, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(up, down, True), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, replies: bool) -> None:
        try:
            while data := src.recv(65536):
                if replies and self.cut_next_reply:
                    self.cut_next_reply = False
                    self.cuts += 1
                    break
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self.listener.close()


def test_reconnect_and_resend_against_the_server(tmp_path):
    with start_server("4x4", watchdog_ms=5000, state_file=tmp_path / "s.json", stderr=subprocess.DEVNULL) as srv:
        proxy = CuttingProxy((srv.host, srv.port))
        sleeps = Sleeps()
        try:
            ctl = RigClient("127.0.0.1", proxy.port, MATRIX, Limits(), sleep=sleeps, key=srv.key,
                            options=ClientOptions(timeout_s=2.0, backoff_s=0.05))
            first = ctl.set_volts(np.full(16, 0.4))
            proxy.cut_next_reply = True
            ack = ctl.set_volts(np.full(16, 0.9))  # applied, ack lost, link closed -> server went safe
            assert proxy.cuts == 1 and ctl.reconnects == 1 and sleeps == [0.05]
            assert ack.seq == first.seq + 1 and ack.repeat  # the server saw the same seq again
            assert srv.state()["outputs"] == list(ack.counts)  # and wrote it again after going safe
            assert np.allclose(ack.volts, 0.9, atol=6 / 4096)
            assert ctl.holding()
            ctl.close()
        finally:
            proxy.close()


# ----- the client checks the server too -----------------------------------------------------------
KEY = bytes(range(32))


def test_a_server_that_cannot_prove_the_key_is_refused_and_not_retried():
    # a server that asks for a proof but answers with a welcome whose own proof is wrong (a fake
    # rig that accepts anything): the client sends nothing after the hello
    fake = FakeServer(lambda i, m: {**WELCOME, "proof": "00" * 32} if m["type"] == "hello" else None,
                      opening=challenge("hmac-sha256"))
    try:
        with pytest.raises(DeviceError, match=r"did not prove it holds the rig key .* nothing was sent"):
            RigClient("127.0.0.1", fake.port, MATRIX, Limits(), key=KEY, options=ClientOptions(timeout_s=0.5))
        assert [[m["type"] for m in conv] for conv in fake.received] == [["hello"]]
        hello = fake.received[0][0]
        assert hello["proof"] == auth.proof(KEY, "client", protocol.VERSION, bytes.fromhex("ab" * 32),
                                            bytes.fromhex(hello["nonce"]), "controller", hello["session"])
        # a server without a key cannot prove anything either: a client holding a key refuses it
        fake.opening = challenge("none")
        with pytest.raises(DeviceError, match=r"has no key \(started without --key\)"):
            RigClient("127.0.0.1", fake.port, MATRIX, Limits(), key=KEY, options=ClientOptions(timeout_s=0.5))
        assert len(fake.received) == 2 and fake.received[1] == []  # no hello was sent
    finally:
        fake.close()


def test_a_client_without_the_key_stops_at_the_challenge():
    fake = FakeServer(lambda i, m: WELCOME, opening=challenge("hmac-sha256"))
    try:
        with pytest.raises(DeviceError, match=r"requires the rig key: pass --rig-key FILE"):
            make_client(fake.port, Sleeps())
        assert fake.received == [[]]
    finally:
        fake.close()
