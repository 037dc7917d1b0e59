"""``metatwin bench rig [--json] [--n N] [--twin-n N] [--sample S] [--rig HOST:PORT --rig-key FILE
[--rig-ca FILE]]``: the rig link's benchmark (:mod:`metatwin.rig.bench`: round trips and the opening
of a connection on a loopback server, or on the running server ``--rig``; the HIL path on a
trivial plant) and, with ``twin_n`` > 0, the HIL path's cost on the twin, the real plant."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from metatwin.control.plants import open_twin_for
from metatwin.control.scenario import build_scenario
from metatwin.core.errors import ConfigError
from metatwin.core.samples import get_sample
from metatwin.rig import bench
from metatwin.rig.client import link_access
from metatwin.rig.hil import open_hil
from metatwin.rig.protocol import parse_host_port

__all__ = ["main", "run", "twin_section"]


def twin_section(sample_name: str, n: int, seed: int) -> dict[str, Any]:
    """Direct twin vs HIL twin: two identical twins see the same ``n`` commands (plus 3 warm-up),
    interleaved command by command so that both share the machine's load at each moment."""
    scn = build_scenario({"sample": sample_name, "seed": seed}, "rig bench", Path("rig-bench.toml"))
    rng = np.random.default_rng(seed + 1)
    commands = bench.drive_commands(n + 3, get_sample(sample_name).n_ports, rng)
    direct_s: list[float] = []
    hil_s: list[float] = []
    with open_twin_for(scn, perturbed=False) as direct, open_twin_for(scn, perturbed=False) as plant:
        direct.reset()
        plant.reset()
        with open_hil(plant, sample_name, close_plant=False) as hil:
            for k, v in enumerate(commands):
                for backend, out in ((direct, direct_s), (hil, hil_s)):
                    t0 = time.perf_counter()
                    backend.apply(v)
                    backend.capture()
                    if k >= 3:
                        out.append(time.perf_counter() - t0)
    d, h = bench.stats_ms(direct_s), bench.stats_ms(hil_s)
    paired = bench.stats_ms([b - a for a, b in zip(direct_s, hil_s, strict=True)])
    return {"direct_evaluation": d, "hil_evaluation": h, "hil_minus_direct_paired": paired,
            "hil_added_ms_per_evaluation": paired["median_ms"],
            "hil_over_direct_ratio": h["median_ms"] / d["median_ms"],
            "note": "two identical twins, the same commands, interleaved; HIL volts are 12-bit quantised"}


def run(sample_name: str = "4x4", n: int = 500, twin_n: int = 30, seed: int = 0, *, rig: str = "",
        rig_key: str | None = None, rig_ca: str | None = None) -> dict[str, Any]:
    """The rig bench's result, with the twin section under ``twin`` when ``twin_n`` > 0; ``rig``:
    time the link on that running server (``HOST:PORT``, with the key file ``rig_key`` and the
    TLS certificate ``rig_ca``)."""
    address, key, tls = None, None, None
    if rig:
        address = parse_host_port(rig)
        key, tls = link_access(rig_key, rig_ca)
    elif rig_key or rig_ca:
        raise ConfigError("--rig-key/--rig-ca need --rig HOST:PORT (the loopback server has a key of its own)")
    out = bench.run_bench(sample_name, n=n, seed=seed, address=address, key=key, tls=tls)
    if twin_n > 0:
        out["twin"] = twin_section(sample_name, twin_n, seed)
    return out


def main(json_out: bool = False, *, n: int = 500, twin_n: int = 30, sample_name: str = "4x4", rig: str = "",
         rig_key: str | None = None, rig_ca: str | None = None) -> int:
    """Print the report (or the JSON); exit code 0."""
    result = run(sample_name, n=n, twin_n=twin_n, rig=rig, rig_key=rig_key, rig_ca=rig_ca)
    print(json.dumps(result) if json_out else bench.format_report(result))
    sys.stdout.flush()
    return 0
