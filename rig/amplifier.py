"""Port volts <-> 12-bit PCA9685 counts for the inverting MOSFET stage, from a calibration table.

Each port is driven by one PCA9685 channel feeding one MOSFET stage (IRF510N, V_gs(th) = 4 V,
supply V_ex = 6 V) that inverts linearly: duty count 0 (output low) gives ~6 V on the port, count
4096 (full on) gives ~0 V. The lab measures the port voltage at a few duties per channel and keeps
the table in a TOML file (default: ``rig/calibration.toml``, shipped with the package); between the
measured points the mapping is piecewise linear. Volts outside a channel's measured range are
refused (:class:`LimitError`).

The safe state is explicit: ``[safe] count`` (per channel ``safe_count``) is the count written at
start-up, on disconnect, on watchdog expiry and on exit. Loading checks that the table gives at
most ``[safe] max_volts`` on the port at that count, so a table that puts "output low" at full
voltage can never become the safe state by accident.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, LimitError
from metatwin.rig.pca9685 import FULL_COUNT, N_CHANNELS, prescale_for

DEFAULT_CALIBRATION = "calibration.toml"
_VOLT_EPS = 1e-9


@dataclass(frozen=True)
class ChannelCalibration:
    """Measured port volts at given duty counts: ``counts`` strictly increasing in ``0..4096``,
    ``volts`` strictly monotone (decreasing for the inverting stage)."""

    counts: tuple[int, ...]
    volts: tuple[float, ...]

    @property
    def volts_min(self) -> float:
        return min(self.volts)

    @property
    def volts_max(self) -> float:
        return max(self.volts)

    def volts_at(self, count: int) -> float:
        """Port volts (V) at a duty count inside the table's count range."""
        if not self.counts[0] <= count <= self.counts[-1]:
            raise LimitError(
                f"count {count} is outside the calibrated counts [{self.counts[0]}, {self.counts[-1]}]"
            )
        return float(np.interp(count, self.counts, self.volts))

    def count_for(self, volts: float) -> int:
        """The count whose calibrated volts are nearest ``volts`` (V); LimitError outside range."""
        if not math.isfinite(volts):
            raise LimitError(f"volts must be finite, got {volts!r}")
        lo, hi = self.volts_min, self.volts_max
        if not lo - _VOLT_EPS <= volts <= hi + _VOLT_EPS:
            raise LimitError(f"{volts:.4g} V is outside the calibrated range [{lo:.4g}, {hi:.4g}] V")
        v = np.asarray(self.volts)
        c = np.asarray(self.counts, dtype=float)
        order = np.argsort(v)
        guess = round(float(np.interp(volts, v[order], c[order])))
        candidates = [k for k in (guess - 1, guess, guess + 1) if self.counts[0] <= k <= self.counts[-1]]
        return min(candidates, key=lambda k: (abs(self.volts_at(k) - volts), k))


@dataclass(frozen=True)
class RigConfig:
    """PCA9685 chips and per-channel amplifier calibration, parsed from one TOML file.

    ``addresses``: the chips in channel order (chip k drives channels ``16k..16k+15``; channel p
    drives port p in the sample's port order); ``channels``: one calibration per channel;
    ``safe_counts``: the safe-state count per channel.
    """

    source: str
    addresses: tuple[int, ...]
    frequency_hz: float
    invert: bool
    supply_volts: float
    safe_max_volts: float
    channels: tuple[ChannelCalibration, ...]
    safe_counts: tuple[int, ...]

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def chips_for(self, n_ports: int) -> tuple[int, ...]:
        """Addresses of the chips needed for ``n_ports`` ports."""
        need = -(-n_ports // N_CHANNELS)
        if n_ports < 1 or need > len(self.addresses):
            raise ConfigError(
                f"{self.source}: pca9685.addresses lists {len(self.addresses)} chip(s) "
                f"({len(self.addresses) * N_CHANNELS} channels), {n_ports} ports need {need}"
            )
        return self.addresses[:need]

    def mapping(self, n_ports: int) -> Amplifier:
        """The volts <-> counts mapping of the first ``n_ports`` channels, padded to whole chips."""
        n = N_CHANNELS * len(self.chips_for(n_ports))
        return Amplifier(n_ports, self.channels[:n], self.safe_counts[:n])


@dataclass(frozen=True)
class Amplifier:
    """Volts <-> counts for ``n_ports`` ports on ``len(channels)`` channels (whole chips).

    Channels beyond ``n_ports`` are held at their safe count."""

    n_ports: int
    channels: tuple[ChannelCalibration, ...]
    safe_counts: tuple[int, ...]

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def volts_min(self) -> NDArray[np.float64]:
        """(P,) lowest calibrated port volts (V)."""
        return np.array([c.volts_min for c in self.channels[: self.n_ports]])

    @property
    def volts_max(self) -> NDArray[np.float64]:
        """(P,) highest calibrated port volts (V)."""
        return np.array([c.volts_max for c in self.channels[: self.n_ports]])

    def to_counts(self, volts: Sequence[float] | NDArray[np.float64]) -> list[int]:
        """Counts for every channel (``n_channels``) from ``volts`` (P,) (V); checks every port
        first and raises :class:`LimitError` naming the first bad one."""
        v = np.asarray(volts, dtype=float).reshape(-1)
        if v.shape != (self.n_ports,):
            raise LimitError(f"volts: expected {self.n_ports} port voltages, got {v.size}")
        counts = list(self.safe_counts)
        for p in range(self.n_ports):
            try:
                counts[p] = self.channels[p].count_for(float(v[p]))
            except LimitError as exc:
                raise LimitError(f"volts: port {p}: {exc}") from None
        return counts

    def to_volts(self, counts: Sequence[int]) -> NDArray[np.float64]:
        """(P,) port volts (V) that the first ``n_ports`` channel counts give."""
        if len(counts) < self.n_ports:
            raise LimitError(f"counts: expected at least {self.n_ports}, got {len(counts)}")
        return np.array([self.channels[p].volts_at(int(counts[p])) for p in range(self.n_ports)])

    def quantise(self, volts: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """(P,) the volts that will actually be applied for ``volts`` (P,)."""
        return self.to_volts(self.to_counts(volts))

    def safe_volts(self) -> NDArray[np.float64]:
        """(P,) port volts of the safe state."""
        return self.to_volts(self.safe_counts)


# ----- parsing ------------------------------------------------------------------------------
def _get(table: dict[str, Any], key: str, where: str, expected: str, types: tuple[type, ...]) -> Any:
    if key not in table:
        raise ConfigError(f"{where}.{key} is missing; expected {expected}")
    value = table[key]
    if isinstance(value, bool) and bool not in types:
        raise ConfigError(f"{where}.{key} = {value!r}; expected {expected}")
    if not isinstance(value, types):
        raise ConfigError(f"{where}.{key} = {value!r}; expected {expected}")
    return value


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _table(src: str, where: str, raw: Any, supply: float) -> ChannelCalibration:
    if not isinstance(raw, dict):
        raise ConfigError(f"{src}: [{where}] must be a table with counts and volts")
    counts = _get(raw, "counts", f"{src}: {where}", "a list of duty counts (ints 0..4096)", (list,))
    volts = _get(raw, "volts", f"{src}: {where}", "a list of measured port volts (V)", (list,))
    if len(counts) < 2 or len(counts) != len(volts):
        raise ConfigError(
            f"{src}: {where}.counts and .volts must have the same length >= 2, got {len(counts)} and "
            f"{len(volts)}"
        )
    for c in counts:
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= FULL_COUNT:
            raise ConfigError(f"{src}: {where}.counts has {c!r}; expected ints in 0..{FULL_COUNT}")
    if any(b <= a for a, b in itertools.pairwise(counts)):
        raise ConfigError(f"{src}: {where}.counts must be strictly increasing, got {counts}")
    for v in volts:
        if not _finite(v) or not -0.5 <= v <= supply + 0.5:
            raise ConfigError(
                f"{src}: {where}.volts has {v!r}; expected finite volts in [-0.5, {supply + 0.5}] "
                f"(supply {supply} V)"
            )
    d = np.diff(np.asarray(volts, dtype=float))
    if not (np.all(d < 0) or np.all(d > 0)):
        raise ConfigError(f"{src}: {where}.volts must be strictly monotone in counts, got {volts}")
    return ChannelCalibration(tuple(counts), tuple(float(v) for v in volts))


def parse_config(data: dict[str, Any], source: str) -> RigConfig:
    """A :class:`RigConfig` from parsed TOML ``data``; ``source`` names the file in errors."""
    src = source
    known = {"pca9685", "amplifier", "safe", "default", "channel"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{src}: unknown section [{unknown[0]}]; expected one of "
                          f"{', '.join(sorted(known))}")
    chip = data.get("pca9685", {})
    addresses = _get(chip, "addresses", f"{src}: pca9685",
                     "a list of 7-bit chip addresses, e.g. [0x40, 0x41]", (list,))
    bad_address = any(isinstance(a, bool) or not isinstance(a, int) or not 0x03 <= a <= 0x77
                      for a in addresses)
    if not addresses or bad_address:
        raise ConfigError(f"{src}: pca9685.addresses = {addresses!r}; expected 7-bit addresses in 0x03..0x77")
    if len(set(addresses)) != len(addresses):
        raise ConfigError(f"{src}: pca9685.addresses = {addresses!r}; expected distinct addresses")
    frequency = _get(chip, "frequency_hz", f"{src}: pca9685", "the PWM frequency in Hz", (int, float))
    try:
        prescale_for(float(frequency))
    except ConfigError as exc:
        raise ConfigError(f"{src}: {exc}") from None
    invert = chip.get("invert", False)
    if not isinstance(invert, bool):
        raise ConfigError(f"{src}: pca9685.invert = {invert!r}; expected true or false")
    amp = data.get("amplifier", {})
    supply = _get(amp, "supply_volts", f"{src}: amplifier", "the stage's supply voltage V_ex in V",
                  (int, float))
    if not _finite(supply) or supply <= 0:
        raise ConfigError(f"{src}: amplifier.supply_volts = {supply!r}; expected a positive number of volts")
    safe = data.get("safe", {})
    safe_count = _get(safe, "count", f"{src}: safe", f"the safe-state duty count (int "
                                                     f"0..{FULL_COUNT})", (int,))
    if not 0 <= safe_count <= FULL_COUNT:
        raise ConfigError(f"{src}: safe.count = {safe_count!r}; expected an int in 0..{FULL_COUNT}")
    safe_max = _get(safe, "max_volts", f"{src}: safe", "the most port volts allowed in the safe "
                                                       "state", (int, float))
    if not _finite(safe_max) or safe_max < 0:
        raise ConfigError(f"{src}: safe.max_volts = {safe_max!r}; expected volts >= 0")
    default = _table(src, "default", data.get("default"), float(supply))
    n = N_CHANNELS * len(addresses)
    channels = [default] * n
    safe_counts = [int(safe_count)] * n
    per = data.get("channel", {})
    if not isinstance(per, dict):
        raise ConfigError(f"{src}: [channel] must hold tables [channel.<n>]")
    for key, raw in per.items():
        if not key.isdigit() or not 0 <= int(key) < n:
            raise ConfigError(f"{src}: [channel.{key}]: expected a channel number in 0..{n - 1}")
        ch = int(key)
        channels[ch] = _table(src, f"channel.{key}", raw, float(supply))
        if "safe_count" in raw:
            sc = raw["safe_count"]
            if isinstance(sc, bool) or not isinstance(sc, int) or not 0 <= sc <= FULL_COUNT:
                raise ConfigError(f"{src}: channel.{key}.safe_count = {sc!r}; expected an int in "
                                  f"0..{FULL_COUNT}")
            safe_counts[ch] = sc
        extra = sorted(set(raw) - {"counts", "volts", "safe_count"})
        if extra:
            raise ConfigError(f"{src}: channel.{key}.{extra[0]} is unknown; expected counts, volts, "
                              "safe_count")
    for ch in range(n):
        cal, sc = channels[ch], safe_counts[ch]
        where = f"channel.{ch}.safe_count" if sc != safe_count else "safe.count"
        if not cal.counts[0] <= sc <= cal.counts[-1]:
            raise ConfigError(
                f"{src}: {where} = {sc} is outside channel {ch}'s calibrated counts "
                f"[{cal.counts[0]}, {cal.counts[-1]}]"
            )
        v = cal.volts_at(sc)
        if abs(v) > safe_max + _VOLT_EPS:
            raise ConfigError(
                f"{src}: {where} = {sc} gives {v:.3g} V on channel {ch}; expected at most "
                f"safe.max_volts = {safe_max} V (with the inverting stage the safe count is the one "
                "that gives 0 V)"
            )
    return RigConfig(src, tuple(addresses), float(frequency), invert, float(supply), float(safe_max),
                     tuple(channels), tuple(safe_counts))


def load_config(path: str | Path | None = None) -> RigConfig:
    """Parse a rig calibration file; ``None`` loads the default shipped in ``rig/``."""
    if path is None:
        ref = resources.files("metatwin.rig").joinpath(DEFAULT_CALIBRATION)
        text, source = ref.read_text(encoding="utf-8"), f"rig/{DEFAULT_CALIBRATION}"
    else:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read the rig calibration file ({exc.strerror})") from None
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    return parse_config(data, source)
