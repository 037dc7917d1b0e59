"""The authenticated rig link: the key, the challenge-response hello, refusals, the slow-down, TLS.

The server runs in this process on its own event loop thread, over emulated chips, so that a
refusal can be checked on the chip's registers and on every byte written to it.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import re
import shutil
import socket
import stat
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.cli import main
from metatwin.core.backend import Limits
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig import auth, protocol
from metatwin.rig.client import ClientOptions, RigClient
from metatwin.rig.server import RigServer, ServerConfig, access_of

MATRIX = build_network(get_sample("4x4")).current_matrix
KEY = bytes.fromhex("5a" * 32)
OTHER = bytes.fromhex("a5" * 32)
FAST = ClientOptions(connect_timeout_s=1.0, timeout_s=1.0, retries=0)
STAMP = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ"


class ThreadServer:
    """A :class:`RigServer` over an emulated chip, serving on a thread; ``lines``: its log."""

    def __init__(self, key: bytes | None, *, host: str = "127.0.0.1", tls=None,
                 throttle: auth.FailureThrottle | None = None, hello_timeout_s: float = 5.0) -> None:
        from metatwin.rig.actuator import Actuator
        from metatwin.rig.amplifier import load_config
        from metatwin.rig.emulator import EmulatedI2C

        self.emu = EmulatedI2C([0x40])
        self.bus = self.emu.smbus()
        self.actuator = Actuator(self.bus, load_config(), 16, Limits(), MATRIX)
        self.lines: list[str] = []
        self.announced: list[str] = []
        self.server = RigServer(self.actuator, sample_name="4x4", port_names=get_sample("4x4").port_names,
                                watchdog_s=60.0, outputs=self.emu.output_counts, log=self.lines.append, key=key,
                                tls=tls, throttle=throttle or auth.FailureThrottle(base_s=0.01, cap_s=0.02),
                                hello_timeout_s=hello_timeout_s)
        self.key = key
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main(host)), daemon=True)
        self._thread.start()
        assert self._ready.wait(10), "the server did not start"
        self.host, self.port = "127.0.0.1", int(re.search(r"listening on \S+:(\d+)", self.announced[0]).group(1))

    async def _main(self, host: str) -> None:
        self.loop = asyncio.get_running_loop()
        self.stop_event = asyncio.Event()

        def announce(line: str) -> None:
            self.announced.append(line)
            self._ready.set()

        await self.server.serve(host, 0, self.stop_event, announce)

    def chip(self) -> tuple[bytes, int]:
        """The chip's registers and how many writes it has seen."""
        with self.emu.lock:
            model = self.emu.chips[0x40]
            return bytes(model.regs), len(model.write_log)

    def client(self, role: str = "controller", key: bytes | None = None, **kw) -> RigClient:
        return RigClient(self.host, self.port, MATRIX, Limits(), role=role, key=self.key if key is None else key,
                         **{"options": FAST, **kw})

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.stop_event.set)
        self._thread.join(10)
        self.actuator.close()
        self.bus.close()
        self.emu.close()


@pytest.fixture
def keyed():
    srv = ThreadServer(KEY)
    yield srv
    srv.close()


def open_raw(srv: ThreadServer) -> tuple[socket.socket, bytes]:
    sock = socket.create_connection((srv.host, srv.port), timeout=3.0)
    challenge = protocol.recv_message(sock)
    assert challenge["type"] == "challenge" and challenge["version"] == protocol.VERSION
    assert challenge["auth"] == ("hmac-sha256" if srv.key is not None else "none")
    return sock, bytes.fromhex(challenge["nonce"])


def hello(server_nonce: bytes, *, key: bytes = KEY, role: str = "controller", proof_role: str | None = None,
          session: str = "s1", nonce: bytes | None = None) -> dict:
    nonce = nonce or auth.new_nonce()
    proof = auth.proof(key, "client", protocol.VERSION, server_nonce, nonce, proof_role or role, session)
    return {"type": "hello", "version": protocol.VERSION, "role": role, "session": session, "nonce": nonce.hex(),
            "proof": proof}


def until_closed(sock: socket.socket) -> list[dict]:
    out = []
    try:
        while True:
            out.append(protocol.recv_message(sock))
    except (DeviceError, OSError):
        return out


# ----- the key file -----------------------------------------------------------------------------
def test_keygen_writes_a_private_random_key_and_refuses_to_overwrite(tmp_path, capsys):
    path = tmp_path / "rig.key"
    assert main(["rig", "keygen", str(path)]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert re.fullmatch(r"[0-9a-f]{64}\n", text) and auth.load_key(path) == bytes.fromhex(text)
    assert "0600" in capsys.readouterr().out
    assert main(["rig", "keygen", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"metatwin: error: rig key {path}: the file exists; pass --force to replace it"]
    assert path.read_text() == text
    path.chmod(0o644)
    assert main(["rig", "keygen", str(path), "--force"]) == 0
    assert path.read_text() != text and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.key"]  # no temporary left behind


def test_a_key_file_others_can_read_or_a_malformed_one_is_refused(tmp_path):
    path = tmp_path / "k"
    path.write_text("ab" * 32)
    path.chmod(0o640)
    with pytest.raises(ConfigError, match=r"other users may read it \(mode 0640\); expected 0600: chmod 600"):
        auth.load_key(path)
    for text in ("ab" * 31, "xyz" * 30, "", "ab" * 32 + "a"):
        path.write_text(text)
        path.chmod(0o600)
        with pytest.raises(ConfigError, match="expected a rig key of at least 64 hex digits"):
            auth.load_key(path)


def test_the_proofs_bind_the_side_nonces_role_and_session():
    sn, cn = bytes(range(32)), bytes(range(32, 64))
    fields = (b"metatwin-rig", b"client", str(protocol.VERSION).encode(), sn, cn, b"controller", b"s")
    reference = hmac.new(KEY, b"".join(struct.pack(">I", len(f)) + f for f in fields), hashlib.sha256).hexdigest()
    base = auth.proof(KEY, "client", protocol.VERSION, sn, cn, "controller", "s")
    assert base == reference
    variants = [auth.proof(KEY, "server", protocol.VERSION, sn, cn, "controller", "s"),
                auth.proof(KEY, "client", protocol.VERSION, cn, sn, "controller", "s"),
                auth.proof(KEY, "client", protocol.VERSION, sn, cn, "monitor", "s"),
                auth.proof(KEY, "client", protocol.VERSION, sn, cn, "controller", "t"),
                auth.proof(KEY, "client", protocol.VERSION, sn, cn, "controlle", "rs"),  # length prefixes
                auth.proof(OTHER, "client", protocol.VERSION, sn, cn, "controller", "s")]
    assert len({base, *variants}) == 7
    assert auth.proofs_match(base, base) and not auth.proofs_match(base, variants[0])
    assert not auth.proofs_match(base, 12) and not auth.proofs_match(base, "é" * 64)


def test_the_throttle_grows_caps_and_forgets_per_address():
    now = [0.0]
    th = auth.FailureThrottle(base_s=0.25, cap_s=4.0, forget_s=600.0, max_hosts=2, clock=lambda: now[0])
    assert [th.failed("a")[1] for _ in range(7)] == [0.25, 0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert th.failed("b") == (1, 0.25)  # another address starts at the bottom
    now[0] += 601.0
    assert th.failed("a") == (1, 0.25)  # a quiet address is forgiven
    th.failed("c")  # a third address pushes out the oldest (b)
    assert th.failed("b") == (1, 0.25)


# ----- the right key --------------------------------------------------------------------------
def test_the_right_key_opens_controller_and_monitor(keyed):
    with keyed.client() as ctl:
        assert ctl.welcome["proof"]  # checked by the client: the server holds the key too
        ack = ctl.set_volts(np.full(16, 0.5))
        with keyed.client(role="monitor") as mon:
            status = mon.status()
    assert status["counts"] == list(ack.counts) and status["controller"]
    assert any(re.search(rf"controller 127\.0\.0\.1:\d+ connected at {STAMP} .*key proven", x) for x in keyed.lines)
    assert any(re.search(rf"monitor 127\.0\.0\.1:\d+ connected at {STAMP}", x) for x in keyed.lines)
    assert keyed.server.refusals == 0


# ----- refusals: one answer, the connection closed, nothing written to the chip -------------------
def _no_proof(n):
    return {k: v for k, v in hello(n).items() if k not in ("proof", "nonce")}


def _bad_nonce(n):
    return {**hello(n), "nonce": "zz" * 32}


def _bad_proof(n):
    return {**hello(n), "proof": 12345}


def _old_version(n):
    return {**hello(n), "version": 1}


def _set_first(n):
    return {"type": "set", "seq": 1, "volts": [1.0] * 16}


REFUSED_HELLOS = {
    "no proof": _no_proof,
    "wrong key": lambda n: hello(n, key=OTHER),
    "monitor's proof as controller": lambda n: hello(n, role="controller", proof_role="monitor"),
    "another session's proof": lambda n: {**hello(n, session="a"), "session": "b"},
    "proof over another challenge": lambda n: hello(bytes(32)),
    "malformed nonce": _bad_nonce,
    "malformed proof": _bad_proof,
    "old protocol version": _old_version,
    "a set instead of the hello": _set_first,
}


@pytest.mark.parametrize("case", list(REFUSED_HELLOS), ids=list(REFUSED_HELLOS))
def test_a_hello_that_does_not_authenticate_is_refused_and_actuates_nothing(keyed, case):
    before = keyed.chip()
    sock, nonce = open_raw(keyed)
    try:
        protocol.send_message(sock, REFUSED_HELLOS[case](nonce))
        replies = until_closed(sock)
    finally:
        sock.close()
    assert replies == [protocol.AUTH_REFUSAL]  # the same answer whatever was wrong, then the end
    assert keyed.chip() == before and keyed.actuator.is_safe
    assert keyed.server.refusals == 1 and keyed.server.controller is None
    assert any(re.search(rf"refused 127\.0\.0\.1:\d+ at {STAMP}: ", x) for x in keyed.lines), keyed.lines


def test_a_replayed_hello_and_junk_are_refused_alike(keyed):
    sock, nonce = open_raw(keyed)
    recorded = hello(nonce)
    protocol.send_message(sock, recorded)
    assert protocol.recv_message(sock)["type"] == "welcome"
    sock.close()
    deadline = time.monotonic() + 2
    while not any("disconnected" in x for x in keyed.lines) and time.monotonic() < deadline:
        time.sleep(0.005)
    before = keyed.chip()
    sock, _ = open_raw(keyed)
    protocol.send_message(sock, recorded)  # the same bytes on a new connection
    assert until_closed(sock) == [protocol.AUTH_REFUSAL]
    sock.close()
    sock, _ = open_raw(keyed)
    sock.sendall(struct.pack(">I", 5) + b"\xff\x00{[\x01")
    assert until_closed(sock) == [protocol.AUTH_REFUSAL]
    sock.close()
    assert keyed.chip() == before
    assert any("replayed hello" in x for x in keyed.lines)
    # the client's own view: one line, not retried
    with pytest.raises(DeviceError, match=r"^rig link: 127\.0\.0\.1:\d+ refused the connection: authentication "
                                          r"failed \(--rig-key must be the server's --key file\)$"):
        keyed.client(key=OTHER)
    with pytest.raises(DeviceError, match="requires the rig key"):
        RigClient(keyed.host, keyed.port, MATRIX, Limits(), options=FAST)
    assert keyed.chip() == before


def test_a_silent_connection_is_refused_after_the_hello_timeout():
    srv = ThreadServer(KEY, hello_timeout_s=0.2)
    try:
        sock, _ = open_raw(srv)
        t0 = time.monotonic()
        assert until_closed(sock) == [protocol.AUTH_REFUSAL]
        assert 0.15 < time.monotonic() - t0 < 2.0
        sock.close()
        assert any("no hello within 0.2 s" in x for x in srv.lines)
    finally:
        srv.close()


def test_repeated_failures_wait_longer_but_a_valid_proof_is_never_delayed():
    srv = ThreadServer(KEY, throttle=auth.FailureThrottle(base_s=0.15, cap_s=0.6))
    try:
        waits = []
        for _ in range(3):
            sock, nonce = open_raw(srv)
            t0 = time.monotonic()
            protocol.send_message(sock, hello(nonce, key=OTHER))
            assert until_closed(sock) == [protocol.AUTH_REFUSAL]
            waits.append(time.monotonic() - t0)
            sock.close()
        assert 0.14 < waits[0] < 0.45 and 0.29 < waits[1] < 0.6 and 0.59 < waits[2] < 1.2, waits
        # a fourth failure is waiting (0.6 s) while the real controller, from the same address, connects
        sock, nonce = open_raw(srv)
        protocol.send_message(sock, hello(nonce, key=OTHER))
        t0 = time.monotonic()
        with srv.client() as ctl:
            opened = time.monotonic() - t0
            ctl.set_volts(np.full(16, 0.3))
            served = time.monotonic() - t0
        assert opened < 0.3 and served < 0.4, (opened, served)
        assert until_closed(sock) == [protocol.AUTH_REFUSAL]
        assert time.monotonic() - t0 > 0.5  # that refusal still waited its turn
        sock.close()
        logged = [x for x in srv.lines if "refused" in x]
        assert len(logged) == 4 and "failure 4 from 127.0.0.1; the refusal waits 0.60 s" in logged[-1]
    finally:
        srv.close()


# ----- where it listens -------------------------------------------------------------------------
def test_without_a_key_only_loopback_unless_insecure_and_then_it_says_so():
    for host in ("0.0.0.0", "::", "192.168.1.20", "pi.local"):
        with pytest.raises(ConfigError, match="without a key: make one with `metatwin rig keygen FILE` and pass --key"):
            access_of(ServerConfig(bind=f"{host}:8765"), host)
    for host in ("127.0.0.1", "127.0.1.1", "::1", "localhost"):
        assert access_of(ServerConfig(bind=f"{host}:8765"), host) == (None, None)
    assert access_of(ServerConfig(bind="0.0.0.0:0", insecure=True), "0.0.0.0") == (None, None)
    srv = ThreadServer(None, host="0.0.0.0")
    try:
        assert "NO KEY (--insecure): anyone who reaches 0.0.0.0 can drive the bench" in srv.announced[0]
        assert any(x.startswith("metatwin rig: WARNING: NO KEY") for x in srv.lines)
        with srv.client(key=None) as mon:  # no key: plain hello
            assert mon.welcome["proof"] is None
    finally:
        srv.close()


# ----- TLS ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cert_pair(tmp_path_factory) -> tuple[Path, Path]:
    """A self-signed P-256 certificate for localhost/127.0.0.1, made by the openssl tool."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("the openssl command-line tool is not installed (needed to make a test certificate)")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "rig.crt", folder / "rig.pem"
    subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True, timeout=60)
    return cert, key


class Tap:
    """A TCP relay that keeps every byte the server sends."""

    def __init__(self, port: int) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.upstream = port
        self.seen = bytearray()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                down, _ = self.listener.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.upstream))
            threading.Thread(target=self._pump, args=(down, up, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(up, down, True), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, keep: bool) -> None:
        try:
            while data := src.recv(65536):
                if keep:
                    self.seen += data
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


def test_tls_round_trip_hides_the_traffic(cert_pair):
    from metatwin.rig.tls import client_context, server_context

    cert, key = cert_pair
    srv = ThreadServer(KEY, tls=server_context(cert, key))
    tap = Tap(srv.port)
    try:
        assert "key required, TLS" in srv.announced[0]
        ctl = RigClient("127.0.0.1", tap.port, MATRIX, Limits(), options=FAST, key=KEY, tls=client_context(cert))
        with ctl:
            ack = ctl.set_volts(np.full(16, 0.7))
            with srv.client(role="monitor", tls=client_context(cert)) as mon:
                assert mon.status()["counts"] == list(ack.counts)
        assert len(tap.seen) > 500 and b"welcome" not in tap.seen and b"volts" not in tap.seen
        with pytest.raises(DeviceError):  # plain TCP gets no challenge from a TLS server
            srv.client(role="monitor", options=ClientOptions(connect_timeout_s=0.3, timeout_s=0.3, retries=0))
    finally:
        tap.close()
        srv.close()
    plain = ThreadServer(KEY)
    try:
        with pytest.raises(DeviceError, match=r"TLS with 127\.0\.0\.1:\d+ failed .*is the server started with --tls"):
            plain.client(tls=client_context(cert))
    finally:
        plain.close()


def test_a_certificate_that_is_not_the_servers_is_refused(cert_pair, tmp_path):
    from metatwin.rig.tls import client_context, server_context

    cert, key = cert_pair
    srv = ThreadServer(KEY, tls=server_context(cert, key))
    try:
        other = tmp_path / "other.crt"
        subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                        "-nodes", "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost",
                        "-keyout", str(tmp_path / "other.pem"), "-out", str(other)], check=True, capture_output=True,
                       timeout=60)
        before = srv.chip()
        with pytest.raises(DeviceError, match=r"certificate does not check against --rig-ca \(self-signed"):
            srv.client(tls=client_context(other))  # the same name, but not the server's certificate
        assert srv.chip() == before
    finally:
        srv.close()


def test_a_bad_tls_file_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    assert main(["rig", "serve", "--emulate", "--tls", str(junk), str(junk)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"metatwin: error: --tls {junk} {junk}: cannot load"), err


# ----- the command line and the spawned server ------------------------------------------------------
def test_a_spawned_server_gets_a_fresh_key_on_its_stdin():
    from metatwin.rig.spawn import start_server

    with start_server("4x4", stderr=subprocess.DEVNULL) as srv:
        assert srv.key is not None and len(srv.key) == auth.KEY_BYTES
        args = [str(x) for x in srv.proc.args]
        assert args[args.index("--key") + 1] == "-" and srv.key.hex() not in " ".join(args)
        with RigClient(srv.host, srv.port, MATRIX, Limits(), options=FAST, key=srv.key, role="monitor") as mon:
            assert mon.status()["safe"]
        with pytest.raises(DeviceError, match="authentication failed"):
            RigClient(srv.host, srv.port, MATRIX, Limits(), options=FAST, key=auth.new_key(), role="monitor")


def test_run_takes_the_key_as_a_scenario_key(tmp_path):
    from metatwin.control.scenario import load_scenario

    root = Path(__file__).resolve().parents[1]
    scn = load_scenario(root / "scenarios" / "4x4_baseline.toml", {"hil.rig_key": json.dumps("lab/12.key"),
                                                                   "hil.rig_ca": json.dumps("lab/pi.crt")})
    assert dict(scn.hil)["rig_key"] == "lab/12.key" and dict(scn.hil)["rig_ca"] == "lab/pi.crt"
    from metatwin.rig.backend import open_rig

    with pytest.raises(ConfigError, match=r"rig key lab/12\.key: no such file"):
        open_rig("127.0.0.1:1", "4x4", str(tmp_path), **dict(scn.hil))
