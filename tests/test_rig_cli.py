"""``metatwin rig serve|status|calibration``: the command line a lab uses."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import pytest

from metatwin.control.cli import main

CLI = [sys.executable, "-c", "import sys; from metatwin.control.cli import main; sys.exit(main())"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)


def test_serve_status_and_sigterm_through_the_metatwin_command(tmp_path, capsys):
    state, key, other = tmp_path / "state.json", tmp_path / "rig.key", tmp_path / "other.key"
    assert main(["rig", "keygen", str(key)]) == 0 and main(["rig", "keygen", str(other)]) == 0
    proc = subprocess.Popen([*CLI, "rig", "serve", "--bind", "127.0.0.1:0", "--emulate", "--watchdog-ms", "500",
                             "--state-file", str(state), "--key", str(key)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        m = re.search(r"listening on (127\.0\.0\.1):(\d+) \(4x4, emulated PCA9685, watchdog 500 ms; key required\)",
                      line)
        assert m, line
        address = f"{m.group(1)}:{m.group(2)}"
        capsys.readouterr()
        assert main(["rig", "status", "--rig", address, "--rig-key", str(key), "--json"]) == 0
        st = json.loads(capsys.readouterr().out)
        assert st["welcome"]["sample"] == "4x4" and st["status"]["safe"] and st["status"]["counts"] == [4096] * 16
        assert main(["rig", "status", "--rig", address, "--rig-key", str(key)]) == 0
        text = capsys.readouterr().out
        assert "SAFE" in text and "W0  count 4096  0.0000 V" in text
        for args, message in (([ "--rig-key", str(other)], f"rig link: {address} refused the connection: "
                                                           "authentication failed"),
                              ([], f"rig link: {address} requires the rig key: pass --rig-key FILE")):
            assert main(["rig", "status", "--rig", address, *args]) == 2
            out = capsys.readouterr()
            lines = out.err.strip().splitlines()
            assert out.out == "" and len(lines) == 1 and lines[0].startswith(f"metatwin: error: {message}"), out.err
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert proc.stderr is not None
        log = proc.stderr.read()
        assert "safe state: count 4096 on every channel -> 0.000..0.000 V" in log
        assert "safe state (server exit)" in log
        assert re.search(r"monitor 127\.0\.0\.1:\d+ connected at \d{4}-\d\d-\d\dT[\d:]{8}Z .*key proven", log), log
        assert re.search(r"refused 127\.0\.0\.1:\d+ at \d{4}-\d\d-\d\dT[\d:]{8}Z: wrong proof", log), log
        assert "controller" not in log  # nobody ever drove it
        assert json.loads(state.read_text())["outputs"] == [4096] * 16
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["rig", "serve", "--emulate", "--watchdog-ms", "0"], "--watchdog-ms must be positive, got 0.0"),
        (["rig", "serve", "--emulate", "--bind", "localhost"], "address 'localhost': expected HOST:PORT"),
        (["rig", "serve", "--state-file", "x.json"], None),  # hardware path: no /dev/i2c-1 here, or --emulate
        (["rig", "status", "--rig", "127.0.0.1:1"], "rig link: cannot connect to 127.0.0.1:1"),
        (["rig", "serve", "--emulate", "--bind", "0.0.0.0:0"],
         "--bind 0.0.0.0:0 listens beyond this machine without a key: make one with `metatwin rig keygen FILE` "
         "and pass --key FILE (or --insecure)"),
        (["rig", "serve", "--emulate", "--bind", "[::]:0"], "without a key"),
        (["rig", "serve", "--emulate", "--key", "/nonexistent/rig.key"], "rig key /nonexistent/rig.key: no such file"),
        (["rig", "serve", "--emulate", "--insecure", "--key", "k"], "--insecure and --key"),
        (["rig", "status", "--rig", "127.0.0.1:1", "--rig-ca", "/nonexistent/ca.pem"],
         "--rig-ca /nonexistent/ca.pem: no such file"),
        (["bench", "rig", "--rig-key", "k"], "--rig-key/--rig-ca need --rig HOST:PORT"),
        (["bench", "rig", "--n", "3"], "--n must be at least 20, got 3"),
    ],
)
def test_errors_are_one_line_and_exit_code_2(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metatwin: error: "), err
    if message is not None:
        assert message in lines[0]


def test_calibration_check(tmp_path, capsys):
    assert main(["rig", "calibration", "--sample", "8x8", "--json"]) == 0
    ports = json.loads(capsys.readouterr().out)["ports"]
    assert len(ports) == 32 and ports[16]["chip"] == "0x41" and ports[16]["output"] == 0
    assert all(p["safe_volts"] == 0.0 and p["safe_count"] == 4096 for p in ports)
    bad = tmp_path / "lab.toml"
    bad.write_text("[pca9685]\naddresses = [0x40]\nfrequency_hz = 1000\n[amplifier]\nsupply_volts = 6.0\n"
                   "[safe]\ncount = 0\nmax_volts = 0.05\n[default]\ncounts = [0, 4096]\nvolts = [6.0, 0.0]\n")
    assert main(["rig", "calibration", str(bad)]) == 2
    assert f"{bad}: safe.count = 0 gives 6 V on channel 0; expected at most safe.max_volts" in capsys.readouterr().err
