"""The rig server as a separate process on loopback: safe state, watchdog, one controller, refusals.

Actuation is checked on the emulated chips' registers and output pins, through the state file the
server process rewrites after every I2C write and through a monitor's ``status`` read-back.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from metatwin.core.backend import Limits
from metatwin.core.errors import DeviceError, LimitError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig import auth, protocol
from metatwin.rig import pca9685 as reg
from metatwin.rig.client import ClientOptions, RigClient
from metatwin.rig.spawn import start_server

MATRIX = build_network(get_sample("4x4")).current_matrix
SAFE = [4096] * 16
STEP_V = 6.0 / 4096
FAST = ClientOptions(connect_timeout_s=1.0, timeout_s=1.0, retries=0)


def client(srv, role: str = "controller", options: ClientOptions = FAST, **kw) -> RigClient:
    return RigClient(srv.host, srv.port, MATRIX, Limits(), role=role, options=options, key=srv.key, **kw)


def wait_for(predicate, timeout_s: float, poll_s: float = 0.002) -> float:
    """Seconds until ``predicate()`` holds (poll), or fail."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - t0


@pytest.fixture
def srv(tmp_path):
    with start_server("4x4", watchdog_ms=300, state_file=tmp_path / "state.json",
                      stderr=subprocess.DEVNULL) as s:
        yield s


def test_start_up_writes_the_safe_state_and_initialises_the_chip(srv):
    st = srv.state()
    assert st["channels"] == SAFE and st["outputs"] == SAFE
    chip = st["chips"]["0x40"]
    assert chip == {"mode1": reg.AI, "mode2": reg.OUTDRV, "prescale": 5, "running": True}
    with client(srv, role="monitor") as mon:
        assert mon.welcome["emulated"] and mon.welcome["n_ports"] == 16
        status = mon.status()
    assert status["safe"] and status["counts"] == SAFE and status["volts"] == [0.0] * 16
    assert not status["controller"]


def test_set_is_acknowledged_with_what_was_applied(srv):
    v = np.linspace(0.0, 1.5, 16)
    with client(srv) as ctl:
        ack = ctl.set_volts(v)
        assert np.max(np.abs(ack.volts - v)) <= STEP_V / 2 + 1e-12
        assert np.allclose(ack.volts / STEP_V, np.round(ack.volts / STEP_V))  # on the 12-bit grid
        assert list(ack.outputs) == list(ack.counts) == srv.state()["outputs"]
        with client(srv, role="monitor") as mon:
            status = mon.status()
        assert status["counts"] == list(ack.counts) and not status["safe"] and status["controller"]
        assert status["seq"] == ack.seq
        with client(srv, role="monitor") as mon, pytest.raises(DeviceError, match="only the controller may actuate"):
            mon._request({"type": "set", "seq": 99, "volts": [0.0] * 16})
        assert srv.state()["outputs"] == list(ack.counts)
    wait_for(lambda: srv.state()["outputs"] == SAFE, 1.0)  # closing the controller: safe at once


def test_repeated_and_stale_sequence_numbers(srv):
    with client(srv) as ctl:
        ack = ctl.set_volts(np.full(16, 0.5))
        again = ctl.resend()
        assert again.repeat and again.seq == ack.seq and again.counts == ack.counts
        other = {"type": "set", "seq": ack.seq, "volts": [0.7] * 16}
        with pytest.raises(DeviceError, match="already used for a different command"):
            ctl._request(other)
        with pytest.raises(DeviceError, match="older than the last command"):
            ctl._request({**other, "seq": ack.seq - 1})
        assert srv.state()["outputs"] == list(ack.counts)


def test_watchdog_drives_the_safe_state_within_1_5_periods(srv):
    period = 0.3
    with client(srv) as ctl:
        for _ in range(8):  # pinging faster than the period keeps the command
            ctl.ping()
            time.sleep(period / 3)
        ack = ctl.set_volts(np.full(16, 1.0))
        t_ack = time.monotonic()
        for _ in range(6):
            time.sleep(period / 3)
            assert ctl.holding(), "the watchdog tripped although the controller kept talking"
        t_last = time.monotonic()
        assert srv.state()["outputs"] == list(ack.counts)
        dt = wait_for(lambda: srv.state()["outputs"] == SAFE, 2 * period)
        assert t_last - t_ack > 2 * period
        assert 0.8 * period <= dt <= 1.5 * period, f"safe after {dt * 1e3:.0f} ms, watchdog {period * 1e3:.0f} ms"
        assert not ctl.holding()
        with client(srv, role="monitor") as mon:
            assert mon.status()["watchdog_trips"] == 1
        again = ctl.resend()  # the same command by its seq brings the state back
        assert again.repeat and srv.state()["outputs"] == list(ack.counts)


def test_killing_the_client_drives_the_safe_state_at_once(tmp_path):
    script = textwrap.dedent("""
        import sys, time
        import numpy as np
        from metatwin.core.backend import Limits
        from metatwin.rig.client import RigClient
        from metatwin.core.network import build_network
        from metatwin.core.samples import get_sample
        m = build_network(get_sample("4x4")).current_matrix
        c = RigClient("127.0.0.1", int(sys.argv[1]), m, Limits(), key=bytes.fromhex(sys.stdin.readline()))
        c.set_volts(np.full(16, 1.2))
        print("applied", flush=True)
        time.sleep(60)
    """)
    with start_server("4x4", watchdog_ms=20_000, state_file=tmp_path / "s.json",
                      stderr=subprocess.DEVNULL) as srv:
        proc = subprocess.Popen([sys.executable, "-c", script, str(srv.port)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdin is not None
            proc.stdin.write(srv.key.hex() + "\n")
            proc.stdin.close()
            assert proc.stdout is not None and proc.stdout.readline().strip() == "applied"
            assert srv.state()["outputs"] != SAFE
            os.kill(proc.pid, signal.SIGKILL)
            t0 = time.monotonic()
            proc.wait(5)
            wait_for(lambda: srv.state()["outputs"] == SAFE, 2.0)
            dt = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        assert dt < 0.5, f"safe {dt:.3f} s after the client died (watchdog 20 s)"
        with client(srv) as ctl:  # the slot is free again
            assert ctl.welcome["last_seq"] is None


def test_a_second_controller_is_refused(srv):
    with client(srv) as first:
        ack = first.set_volts(np.full(16, 0.8))
        with pytest.raises(DeviceError, match="another controller is connected"):
            client(srv)
        with client(srv, role="monitor") as mon:
            assert mon.status()["counts"] == list(ack.counts)
        assert first.holding() and srv.state()["outputs"] == list(ack.counts)


def test_the_same_session_takes_over_a_half_open_controller_connection(srv):
    stale = raw_controller(srv, "same-client")
    protocol.send_message(stale, {"type": "set", "seq": 3, "volts": [0.6] * 16})
    ack = protocol.recv_message(stale)
    with pytest.raises(DeviceError, match="another controller"):
        client(srv, session="someone-else")
    fresh = raw_controller(srv, "same-client")  # the old link never closed: the same session takes over
    try:
        assert srv.state()["outputs"] == ack["counts"]  # state kept across the takeover
        protocol.send_message(fresh, {"type": "ping"})
        assert protocol.recv_message(fresh) == {"type": "pong", "seq": 3, "safe": False, "holding": True}
        assert replies_until_close(stale) == []  # the stale connection was closed by the server
    finally:
        stale.close()
        fresh.close()
    wait_for(lambda: srv.state()["outputs"] == SAFE, 1.0)


def test_sigterm_writes_the_safe_state_and_exits_cleanly(srv):
    ctl = client(srv)
    ctl.set_volts(np.full(16, 2.0))
    assert srv.state()["outputs"] != SAFE
    assert srv.stop() == 0
    st = srv.state()
    assert st["outputs"] == SAFE and st["channels"] == SAFE and st["chips"]["0x40"]["running"]
    ctl.close()


def test_bind_failure_is_one_line_and_leaves_the_safe_state(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        state = tmp_path / "s.json"
        cmd = [sys.executable, "-m", "metatwin.rig.server", "--bind", f"127.0.0.1:{port}", "--emulate",
               "--state-file", str(state)]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert f"metatwin: error: cannot listen on 127.0.0.1:{port}" in out.stderr
    assert "Traceback" not in out.stderr
    assert json.loads(state.read_text())["outputs"] == SAFE


def test_client_side_limits_stop_a_command_before_it_is_sent(srv):
    with client(srv) as ctl:
        ack = ctl.set_volts(np.full(16, 0.3))
        over = np.zeros(16)
        over[0] = 4.0  # one port alone at 4 V pushes its beams above 27.5 mA
        for bad, msg in [(over, "above the 27.5 mA limit"), (np.full(16, 4.2), "outside the allowed range"),
                         (np.full(15, 1.0), "expected 16 port voltages")]:
            with pytest.raises(LimitError, match=msg):
                ctl.set_volts(bad)
        pong = ctl.ping()
        assert pong["seq"] == ack.seq and pong["holding"]  # nothing reached the server
        # the server checks again on its own: the same command sent raw is refused as a limit
        with pytest.raises(LimitError, match=r"rig refused the command: .*27\.5 mA"):
            ctl._request({"type": "set", "seq": ack.seq + 10, "volts": over.tolist()})
        assert srv.state()["outputs"] == list(ack.counts)


# ----- malformed frames: refusals or a closed connection, never actuation, never a crash --------
def raw_controller(srv, session: str) -> socket.socket:
    """A controller connection opened by hand: the challenge, a hello with its proof, the welcome."""
    sock = socket.create_connection((srv.host, srv.port), timeout=2.0)
    challenge = protocol.recv_message(sock)
    assert challenge["type"] == "challenge" and challenge["auth"] == "hmac-sha256"
    nonce = auth.new_nonce()
    proof = auth.proof(srv.key, "client", protocol.VERSION, bytes.fromhex(challenge["nonce"]), nonce,
                       "controller", session)
    protocol.send_message(sock, {"type": "hello", "version": protocol.VERSION, "role": "controller",
                                 "session": session, "nonce": nonce.hex(), "proof": proof})
    assert protocol.recv_message(sock)["type"] == "welcome"
    return sock


def frame(body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + body


def replies_until_close(sock: socket.socket) -> list[dict]:
    out = []
    try:
        while True:
            out.append(protocol.recv_message(sock))
    except (DeviceError, OSError):
        return out


GOOD = [0.25] * 16
BAD_BODIES = [
    b'{"type":"set","seq":7,"volts":[NaN' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[Infinity' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[1' + b"0" * 400 + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[1e400' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[4.5' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[-0.5' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":["1"' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[true' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[null' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[[1]' + b",0.25" * 15 + b"]}",
    b'{"type":"set","seq":7,"volts":[0.25,0.25]}',
    b'{"type":"set","seq":7,"volts":[' + b",".join([b"0.25"] * 17) + b"]}",
    b'{"type":"set","seq":7,"volts":"0.25"}',
    b'{"type":"set","seq":7}',
    b'{"type":"set","seq":-1,"volts":[' + b",".join([b"0.25"] * 16) + b"]}",
    b'{"type":"set","seq":7.5,"volts":[' + b",".join([b"0.25"] * 16) + b"]}",
    b'{"type":"set","seq":"7","volts":[' + b",".join([b"0.25"] * 16) + b"]}",
    b'{"type":"set","seq":true,"volts":[' + b",".join([b"0.25"] * 16) + b"]}",
    b'{"type":"set","seq":18446744073709551616,"volts":[' + b",".join([b"0.25"] * 16) + b"]}",
    b'{"type":"set","seq":7,"volts":[4.0' + b",0.0" * 15 + b"]}",  # within 0..4 V, above 27.5 mA
    b'{"type":"safe"}',
    b'{"type":"launch","seq":7}',
    b'{"type":7}',
    b'{"seq":7}',
    b'{"type":"hello","version":1,"role":"controller"}',
    b"[1,2,3]",
    b'"set"',
    b"42",
    b"{",
    b"\xff\xfe\x00\x01",
    b"[" * 100_00 + b"]" * 100_00,
    b" ",
]


@pytest.fixture(scope="module")
def fuzz_srv(tmp_path_factory):
    state = tmp_path_factory.mktemp("fuzz") / "state.json"
    with start_server("4x4", watchdog_ms=60_000, state_file=state, stderr=subprocess.DEVNULL) as s:
        yield s


def check_held(srv, sock: socket.socket, seq: int, counts: list[int]) -> None:
    """The connection still answers, and the server holds exactly command ``seq``."""
    protocol.send_message(sock, {"type": "ping"})
    pong = protocol.recv_message(sock)
    assert pong == {"type": "pong", "seq": seq, "safe": False, "holding": True}
    assert srv.state()["outputs"] == counts


@pytest.mark.parametrize("body", BAD_BODIES, ids=range(len(BAD_BODIES)))
def test_malformed_messages_are_refused_and_actuate_nothing(fuzz_srv, body):
    sock = raw_controller(fuzz_srv, "bodies")
    try:
        protocol.send_message(sock, {"type": "set", "seq": 5, "volts": GOOD})
        ack = protocol.recv_message(sock)
        assert ack["type"] == "ack"
        sock.sendall(frame(body))
        reply = protocol.recv_message(sock)
        assert reply["type"] == "refused" and reply["code"] in ("protocol", "limit", "state"), reply
        assert isinstance(reply["reason"], str) and reply["reason"]
        check_held(fuzz_srv, sock, 5, ack["counts"])
    finally:
        sock.close()


@pytest.mark.parametrize("header", [0, protocol.MAX_FRAME_BYTES + 1, 2**31, 2**32 - 1])
def test_bad_frame_lengths_are_refused_and_the_connection_closed(fuzz_srv, header):
    sock = raw_controller(fuzz_srv, "lengths")
    try:
        protocol.send_message(sock, {"type": "set", "seq": 5, "volts": GOOD})
        assert protocol.recv_message(sock)["type"] == "ack"
        sock.sendall(struct.pack(">I", header) + b"x" * 10)
        replies = replies_until_close(sock)
        assert [r["type"] for r in replies] == ["refused"] and "frame length" in replies[0]["reason"]
    finally:
        sock.close()
    wait_for(lambda: fuzz_srv.state()["outputs"] == SAFE, 1.0)  # the controller is gone: safe
    with client(fuzz_srv, role="monitor") as mon:
        assert mon.status()["seq"] == 5  # and no other command was ever accepted


def test_a_frame_cut_short_drives_safe_without_applying_it(fuzz_srv):
    sock = raw_controller(fuzz_srv, "short")
    protocol.send_message(sock, {"type": "set", "seq": 5, "volts": GOOD})
    assert protocol.recv_message(sock)["type"] == "ack"
    whole = protocol.encode({"type": "set", "seq": 6, "volts": [1.0] * 16})
    sock.sendall(whole[:-3])
    sock.shutdown(socket.SHUT_WR)
    replies = replies_until_close(sock)
    sock.close()
    assert [r["type"] for r in replies] == ["refused"]
    wait_for(lambda: fuzz_srv.state()["outputs"] == SAFE, 1.0)
    with client(fuzz_srv, role="monitor") as mon:
        assert mon.status()["seq"] == 5


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
# outside 0..4 V by more than the limit check's 1e-12 V tolerance
BAD_VOLT = (st.floats(allow_nan=False).filter(lambda x: not -1e-9 <= x <= 4.0 + 1e-9) | st.text(max_size=4) | st.none()
            | st.booleans() | st.lists(st.floats(0, 1), max_size=2) | st.integers().filter(lambda x: not 0 <= x <= 4))


@st.composite
def bad_set(draw):
    """A ``set`` that is wrong in at least one way (a bad volt, a wrong length, a bad seq)."""
    n = draw(st.integers(0, 40).filter(lambda k: k != 16)) if draw(st.booleans()) else 16
    volts = draw(st.lists(st.floats(0.0, 0.2), min_size=n, max_size=n))
    if n == 16:
        volts[draw(st.integers(0, 15))] = draw(BAD_VOLT)
    msg = {"type": "set", "seq": draw(st.integers(6, 1000)), "volts": volts}
    if draw(st.booleans()):
        msg["seq"] = draw(st.none() | st.text(max_size=3) | st.floats() | st.integers(max_value=-1) | st.booleans())
    extra = draw(st.dictionaries(st.text(max_size=5).filter(lambda k: k not in msg), JSON, max_size=2))
    return {**msg, **extra}


ACCEPTED = ("set", "safe", "ping", "status")  # types that may legitimately succeed: never drawn whole
messages = (bad_set() | st.dictionaries(st.text(max_size=6), JSON, max_size=5).filter(
                lambda d: d.get("type") not in ACCEPTED)
            | st.builds(lambda t, rest: {"type": t, **rest}, st.text(max_size=8).filter(
                lambda t: t not in ACCEPTED), st.dictionaries(st.text(max_size=5), JSON,
                                                                                        max_size=3)))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(msg=messages)
def test_fuzzed_messages_never_actuate(fuzz_srv, msg):
    sock = raw_controller(fuzz_srv, "fuzz-json")
    try:
        protocol.send_message(sock, {"type": "set", "seq": 5, "volts": GOOD})
        ack = protocol.recv_message(sock)
        sock.sendall(frame(json.dumps(msg).encode()))
        reply = protocol.recv_message(sock)
        assert reply["type"] == "refused", (msg, reply)
        check_held(fuzz_srv, sock, 5, ack["counts"])
    finally:
        sock.close()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(min_size=1, max_size=300))
def test_random_bytes_never_actuate_or_crash(fuzz_srv, junk):
    sock = raw_controller(fuzz_srv, "fuzz-bytes")
    try:
        protocol.send_message(sock, {"type": "set", "seq": 5, "volts": GOOD})
        assert protocol.recv_message(sock)["type"] == "ack"
        sock.sendall(junk)
        sock.shutdown(socket.SHUT_WR)
        replies = replies_until_close(sock)
    finally:
        sock.close()
    assert all(r["type"] == "refused" for r in replies), replies
    with client(fuzz_srv, role="monitor", options=ClientOptions(timeout_s=2.0, retries=3)) as mon:
        status = mon.status()  # the server is alive and accepted no command but seq 5
    assert status["seq"] == 5
    wait_for(lambda: fuzz_srv.state()["outputs"] == SAFE, 1.0)


# ----- exceptions inside the server: the safe state, and the server keeps serving ------------------
HELLO = {"type": "hello", "version": protocol.VERSION, "role": "controller", "session": "x"}


def in_process(emu, act, log, *conversations):
    """Run an in-process RigServer (no key) on loopback; each conversation is a list of messages sent
    on its own connection after the server's challenge (one reply read after each); returns the
    replies and the outputs after each."""
    import asyncio

    from metatwin.rig.server import RigServer

    server = RigServer(act, sample_name="4x4", port_names=get_sample("4x4").port_names, watchdog_s=60.0,
                       outputs=emu.output_counts, log=log)

    async def talk(port: int, messages: list[dict]) -> list[dict]:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        challenge = protocol.decode(await protocol.read_frame(reader))
        assert challenge["type"] == "challenge" and challenge["auth"] == "none"
        out = []
        for m in messages:
            writer.write(protocol.encode(m))
            body = await protocol.read_frame(reader)
            if body is None:
                break
            out.append(protocol.decode(body))
        writer.close()
        await writer.wait_closed()
        await asyncio.sleep(0.05)  # let the server handle the disconnect
        return out

    async def main() -> list[tuple[list[dict], list[int]]]:
        srv = await asyncio.start_server(server.handle, "127.0.0.1", 0)
        port = srv.sockets[0].getsockname()[1]
        results = []
        for conv in conversations:
            replies = await talk(port, conv)
            results.append((replies, emu.output_counts()))
        srv.close()
        await srv.wait_closed()
        return results

    return asyncio.run(main())


@pytest.fixture
def emu_actuator():
    from metatwin.rig.actuator import Actuator
    from metatwin.rig.amplifier import load_config
    from metatwin.rig.emulator import EmulatedI2C

    with EmulatedI2C([0x40]) as emu:
        bus = emu.smbus()
        yield emu, Actuator(bus, load_config(), 16, Limits(), MATRIX)
        bus.close()


def test_an_exception_while_actuating_drives_the_safe_state(emu_actuator, monkeypatch):
    emu, act = emu_actuator
    real_write = act.chips.write
    faults = []

    def write(counts):
        real_write(counts)  # the bad write lands on the chip first: the worst case
        if list(counts) != SAFE and not faults:
            faults.append(counts)
            raise RuntimeError("bus driver bug")

    monkeypatch.setattr(act.chips, "write", write)
    lines: list[str] = []
    (first, after_fault), (second, after_second) = in_process(
        emu, act, lines.append,
        [HELLO, {"type": "set", "seq": 1, "volts": [1.0] * 16}],
        [HELLO, {"type": "set", "seq": 2, "volts": [1.0] * 16}, {"type": "ping"}])
    assert faults and [m["type"] for m in first] == ["welcome"]  # the failing set closed the connection
    assert after_fault == SAFE
    assert any("RuntimeError: bus driver bug" in line for line in lines)
    assert any("safe state (exception)" in line for line in lines)
    assert [m["type"] for m in second] == ["welcome", "ack", "pong"]  # still serving
    assert after_second == SAFE  # that controller left too


def test_a_read_back_failure_is_refused_as_a_device_error_and_goes_safe(emu_actuator):
    emu, act = emu_actuator
    chip = emu.chips[0x40]
    real = chip._write_register
    stuck = reg.led_on_l(3) + 3  # channel 3's OFF_H ignores writes (stays 0x00, as the safe state has it)
    lines: list[str] = []
    (replies, outputs), = in_process(
        emu, act, lines.append,
        [HELLO, {"type": "set", "seq": 1, "volts": [0.5] * 16}, {"type": "ping"},
         {"type": "set", "seq": 2, "volts": [1.0] * 16},
         {"type": "status"}])
    assert [m["type"] for m in replies] == ["welcome", "ack", "pong", "ack", "status"]  # sanity: works unpatched
    chip._write_register = lambda a, v: True if a == stuck else real(a, v)
    (replies, outputs), = in_process(
        emu, act, lines.append, [HELLO, {"type": "set", "seq": 1, "volts": [0.5] * 16}, {"type": "ping"}])
    assert replies[1]["type"] == "refused" and replies[1]["code"] == "device"
    assert "channel 3 reads back" in replies[1]["reason"]
    assert replies[2] == {"type": "pong", "seq": None, "safe": True, "holding": False}
    assert any(line.startswith("metatwin rig: safe state (device error") for line in lines)
    assert outputs == SAFE and emu.chips[0x40].channel_counts() == SAFE


def test_a_failed_safe_write_is_not_reported_safe(emu_actuator):
    emu, act = emu_actuator
    act.apply(np.full(16, 0.5))
    chip = emu.chips[0x40]
    real = chip._write_register
    chip._write_register = lambda a, v: True if a == reg.led_on_l(5) + 1 else real(a, v)  # ON_H stuck
    with pytest.raises(DeviceError, match="channel 5 reads back"):
        act.safe()
    assert not act.is_safe  # so the watchdog and the next disconnect try again
    chip._write_register = real
    act.safe()
    assert act.is_safe and emu.output_counts() == SAFE
