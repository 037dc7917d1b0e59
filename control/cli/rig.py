"""``metatwin rig ...``: keygen, serve (on the Pi), status (monitor a server), calibration.

- ``metatwin rig keygen FILE [--force]``: a new random rig key, file mode 0600
- ``metatwin rig serve --bind HOST:PORT [--key FILE] [--tls CERT KEY] [--watchdog-ms N] [--emulate] [--sample S]``
- ``metatwin rig status --rig HOST:PORT [--rig-key FILE] [--rig-ca FILE] [--sample S] [--json]``: a
  monitor's read-back
- ``metatwin rig calibration [FILE] [--sample S] [--json]``: check a calibration file

The rig's benchmark is ``metatwin bench rig`` (:mod:`metatwin.control.bench_rig`).
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add this package's subcommands to the ``metatwin`` parser."""
    from metatwin.rig import server

    rig = sub.add_parser("rig", help="the real rig: Pi server, link status, calibration, benchmark")
    rsub = rig.add_subparsers(dest="rig_command", required=True, parser_class=type(rig))

    keygen = rsub.add_parser("keygen", help="write a new random rig key (256 bits, file mode 0600)")
    keygen.add_argument("file", help="key file to write (refused if it exists)")
    keygen.add_argument("--force", action="store_true", help="replace an existing key file")
    keygen.set_defaults(func=_keygen)

    serve = rsub.add_parser("serve", help="run the rig server (on the Raspberry Pi, or --emulate)")
    server.add_arguments(serve)
    serve.set_defaults(func=_serve)

    status = rsub.add_parser("status", help="read the state of a running rig server (as a monitor)")
    status.add_argument("--rig", required=True, metavar="HOST:PORT", help="address of the rig server")
    add_access_arguments(status)
    status.add_argument("--sample", default="4x4", help="sample preset the server drives (default 4x4)")
    status.add_argument("--json", action="store_true", help="print the status message as JSON")
    status.set_defaults(func=_status)

    cal = rsub.add_parser("calibration", help="check a rig calibration file and print its mapping")
    cal.add_argument("file", nargs="?", default=None, help="calibration TOML (default: the shipped one)")
    cal.add_argument("--sample", default="4x4", help="sample preset (port count; default 4x4)")
    cal.add_argument("--json", action="store_true", help="print as JSON")
    cal.set_defaults(func=_calibration)


def add_access_arguments(parser: argparse.ArgumentParser) -> None:
    """``--rig-key FILE`` and ``--rig-ca FILE``: how a client proves itself to a rig server and checks it."""
    parser.add_argument("--rig-key", default=None, metavar="FILE",
                        help="rig key file (the server's --key; from metatwin rig keygen)")
    parser.add_argument("--rig-ca", default=None, metavar="FILE",
                        help="TLS: the server's certificate (or its authority) to check it with")


def _keygen(args: argparse.Namespace) -> int:
    from metatwin.rig.auth import new_key, write_key

    path = write_key(args.file, new_key(), force=args.force)
    print(f"wrote a new rig key to {path} (mode 0600): give it to `metatwin rig serve --key` on the Pi and "
          "to --rig-key on each controller; anyone who holds it can drive the bench")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from metatwin.rig import server

    return server.serve(server.config_from_args(args))


def _status(args: argparse.Namespace) -> int:
    from metatwin.core.backend import Limits
    from metatwin.core.network import build_network
    from metatwin.core.samples import get_sample
    from metatwin.rig.client import RigClient, link_access
    from metatwin.rig.protocol import parse_host_port

    host, port = parse_host_port(args.rig)
    key, tls = link_access(args.rig_key, args.rig_ca)
    matrix = build_network(get_sample(args.sample)).current_matrix
    with RigClient(host, port, matrix, Limits(), role="monitor", key=key, tls=tls) as client:
        st = client.status()
        welcome = client.welcome
    if args.json:
        print(json.dumps({"welcome": welcome, "status": st}))
        return 0
    n = welcome["n_ports"]
    names = welcome["port_names"]
    print(f"rig {args.rig}: {welcome['sample']}, {n} ports, watchdog {welcome['watchdog_ms']:.0f} ms, "
          f"{'emulated' if welcome['emulated'] else 'hardware'}; controller "
          f"{'connected' if st['controller'] else 'none'}; {'SAFE' if st['safe'] else 'actuated'}; "
          f"last seq {st['seq']}; watchdog trips {st['watchdog_trips']}")
    for p in range(n):
        print(f"  {names[p]:>4}  count {st['counts'][p]:4d}  {st['volts'][p]:.4f} V")
    return 0


def _calibration(args: argparse.Namespace) -> int:
    from metatwin.core.samples import get_sample
    from metatwin.rig.amplifier import load_config

    config = load_config(args.file)
    sample = get_sample(args.sample)
    amp = config.mapping(sample.n_ports)
    rows = [{"port": sample.port_names[p], "channel": p,
             "chip": f"0x{config.addresses[p // 16]:02x}", "output": p % 16,
             "volts_min": amp.channels[p].volts_min, "volts_max": amp.channels[p].volts_max,
             "safe_count": amp.safe_counts[p], "safe_volts": float(amp.safe_volts()[p])}
            for p in range(sample.n_ports)]
    if args.json:
        print(json.dumps({"source": config.source, "frequency_hz": config.frequency_hz, "ports": rows}))
        return 0
    print(f"{config.source}: OK, {len(config.chips_for(sample.n_ports))} chip(s) for {sample.name}, "
          f"{config.frequency_hz:g} Hz")
    for r in rows:
        print(f"  {r['port']:>4} ch {r['channel']:2d} ({r['chip']}/{r['output']:2d}) "
              f"[{r['volts_min']:.3f}, {r['volts_max']:.3f}] V  safe count {r['safe_count']} "
              f"-> {r['safe_volts']:.3f} V")
    return 0
