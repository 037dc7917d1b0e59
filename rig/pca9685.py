"""PCA9685 16-channel 12-bit PWM driver on an smbus2-like bus (the bus handle is passed in).

Registers are declared once, by address, in the chip's own vocabulary (NXP PCA9685 datasheet).
A channel's duty is a count ``0..4096`` of 1/4096 of the PWM period: ``0`` is *full off* (bit 4 of
``LEDn_OFF_H``), ``4096`` is *full on* (bit 4 of ``LEDn_ON_H``) and ``1..4095`` turn the output on
at count 0 and off at that count. All 16 channels of a chip are written in ONE ``i2c_rdwr``
transaction (register pointer + 64 bytes = 65 bytes; SMBus block writes cap at 32 bytes) and read
back for verification.

The driver knows nothing about what the outputs drive: the counts written at initialisation
(``initial_counts``) are chosen by the caller (:mod:`metatwin.rig.actuator` passes the safe state).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Protocol

from smbus2 import i2c_msg

from metatwin.core.errors import ConfigError, DeviceError

# ----- registers (datasheet table 4) ---------------------------------------------------------
MODE1 = 0x00
MODE2 = 0x01
SUBADR1 = 0x02
SUBADR2 = 0x03
SUBADR3 = 0x04
ALLCALLADR = 0x05
LED0_ON_L = 0x06  # LEDn_ON_L = 0x06 + 4n, then LEDn_ON_H, LEDn_OFF_L, LEDn_OFF_H
ALL_LED_ON_L = 0xFA
ALL_LED_ON_H = 0xFB
ALL_LED_OFF_L = 0xFC
ALL_LED_OFF_H = 0xFD
PRE_SCALE = 0xFE  # writable only while MODE1.SLEEP is set
TESTMODE = 0xFF

# MODE1 bits
RESTART = 0x80
EXTCLK = 0x40
AI = 0x20
SLEEP = 0x10
SUB1 = 0x08
SUB2 = 0x04
SUB3 = 0x02
ALLCALL = 0x01
# MODE2 bits
INVRT = 0x10
OCH = 0x08
OUTDRV = 0x04
# LEDn_ON_H / LEDn_OFF_H
FULL_BIT = 0x10  # bit 4: full on (ON_H) / full off (OFF_H); full off wins

N_CHANNELS = 16
FULL_COUNT = 4096  # counts per PWM period; a duty of 4096 counts is "full on"
OSC_HZ = 25_000_000.0  # internal oscillator
RESTART_DELAY_S = 500e-6  # SLEEP must be 0 for 500 us before RESTART may be written


def led_on_l(channel: int) -> int:
    """Address of ``LEDn_ON_L`` of channel ``n`` (0..15)."""
    if not 0 <= channel < N_CHANNELS:
        raise ConfigError(f"pca9685 channel must be in 0..{N_CHANNELS - 1}, got {channel}")
    return LED0_ON_L + 4 * channel


def prescale_for(frequency_hz: float, osc_hz: float = OSC_HZ) -> int:
    """``PRE_SCALE`` value for a PWM frequency: ``round(osc / (4096 f)) - 1`` (5 for 1000 Hz)."""
    if not frequency_hz > 0:
        raise ConfigError(f"pca9685 frequency_hz must be positive, got {frequency_hz!r}")
    value = round(osc_hz / (FULL_COUNT * frequency_hz)) - 1
    if not 3 <= value <= 255:
        lo = osc_hz / (FULL_COUNT * 256.5)
        hi = osc_hz / (FULL_COUNT * 3.5)
        raise ConfigError(
            f"pca9685 frequency_hz must be in about [{lo:.0f}, {hi:.0f}] Hz, got {frequency_hz!r}"
        )
    return value


def actual_frequency_hz(prescale: int, osc_hz: float = OSC_HZ) -> float:
    """PWM frequency produced by a ``PRE_SCALE`` value (1017.3 Hz for 5)."""
    return osc_hz / (FULL_COUNT * (prescale + 1))


def encode_count(count: int) -> bytes:
    """The four channel bytes (ON_L, ON_H, OFF_L, OFF_H) for a duty of ``count`` in ``0..4096``."""
    if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= FULL_COUNT:
        raise ConfigError(f"pca9685 count must be an int in 0..{FULL_COUNT}, got {count!r}")
    if count == 0:
        on, off = 0, FULL_BIT << 8
    elif count == FULL_COUNT:
        on, off = FULL_BIT << 8, 0
    else:
        on, off = 0, count
    return bytes((on & 0xFF, on >> 8, off & 0xFF, off >> 8))


def decode_count(regs: bytes) -> int:
    """Duty count (0..4096) of one channel's four register bytes; full off wins over full on.

    A general ON/OFF pair gives the high time ``(OFF - ON) mod 4096`` (an equal pair is off)."""
    on_l, on_h, off_l, off_h = regs
    if off_h & FULL_BIT:
        return 0
    if on_h & FULL_BIT:
        return FULL_COUNT
    on = ((on_h & 0x0F) << 8) | on_l
    off = ((off_h & 0x0F) << 8) | off_l
    return (off - on) % FULL_COUNT


class I2CBus(Protocol):
    """The part of :class:`smbus2.SMBus` the driver uses."""

    def i2c_rdwr(self, *i2c_msgs: i2c_msg) -> None: ...


class PCA9685:
    """One PCA9685 at ``address`` on ``bus``, initialised on construction.

    Initialisation: MODE2 (totem-pole output, ``INVRT`` as asked, outputs change on STOP); MODE1
    with auto-increment, ALLCALL off, sleep state kept; all 16 channels set to ``initial_counts``
    (default: full off, the chip's reset value) in one transaction; if ``PRE_SCALE`` differs from
    the requested frequency: sleep, write ``PRE_SCALE``; wake, wait 500 us, restart if the chip
    asks for it; finally verify MODE1, MODE2, PRE_SCALE and the channels by reading back. A chip
    that already runs at the right frequency is not put to sleep (sleep forces every output low).

    ``sleep`` is the pause function (seconds), passed in for tests.
    """

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x40,
        frequency_hz: float = 1000.0,
        *,
        initial_counts: Sequence[int] | None = None,
        invert: bool = False,
        osc_hz: float = OSC_HZ,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not 0x03 <= address <= 0x77:
            raise ConfigError(f"pca9685 address must be a 7-bit address in 0x03..0x77, got {address!r}")
        self._bus = bus
        self.address = address
        self.prescale = prescale_for(frequency_hz, osc_hz)
        self.frequency_hz = actual_frequency_hz(self.prescale, osc_hz)
        self._mode2 = OUTDRV | (INVRT if invert else 0)
        self._sleep = sleep
        counts = [0] * N_CHANNELS if initial_counts is None else list(initial_counts)
        self._init(self._pack(counts))

    # ----- low level ----------------------------------------------------------------------
    def _read(self, register: int, length: int) -> bytes:
        out = i2c_msg.write(self.address, [register])
        back = i2c_msg.read(self.address, length)
        try:
            self._bus.i2c_rdwr(out, back)
        except OSError as exc:
            raise DeviceError(f"pca9685 0x{self.address:02x}: read of register 0x{register:02x} failed: "
                              f"{exc}") from exc
        return bytes(back)

    def _write(self, register: int, data: bytes) -> None:
        try:
            self._bus.i2c_rdwr(i2c_msg.write(self.address, bytes((register,)) + data))
        except OSError as exc:
            raise DeviceError(f"pca9685 0x{self.address:02x}: write to register 0x{register:02x} "
                              f"failed: {exc}") from exc

    def read_register(self, register: int) -> int:
        """One register byte."""
        return self._read(register, 1)[0]

    def write_register(self, register: int, value: int) -> None:
        """One register byte."""
        self._write(register, bytes((value & 0xFF,)))

    @staticmethod
    def _pack(counts: Sequence[int]) -> bytes:
        if len(counts) != N_CHANNELS:
            raise ConfigError(f"pca9685 write: expected {N_CHANNELS} counts, got {len(counts)}")
        return b"".join(encode_count(c) for c in counts)

    # ----- initialisation -----------------------------------------------------------------
    def _init(self, channel_bytes: bytes) -> None:
        self.write_register(MODE2, self._mode2)
        mode1 = self.read_register(MODE1)
        asleep = mode1 & SLEEP
        # auto-increment on, ALLCALL/SUBn off (several chips on one bus), keep the sleep state,
        # and never write 1 to RESTART here (it would resume stale PWM values)
        self.write_register(MODE1, AI | asleep)
        self._write_channels(channel_bytes)
        if self.read_register(PRE_SCALE) != self.prescale:
            self.write_register(MODE1, AI | SLEEP)
            self.write_register(PRE_SCALE, self.prescale)
            asleep = SLEEP
        if asleep:
            self.write_register(MODE1, AI)
            self._sleep(RESTART_DELAY_S)
        if self.read_register(MODE1) & RESTART:
            self.write_register(MODE1, AI | RESTART)
        self._verify_config()
        self._verify_channels(channel_bytes)

    def _verify_config(self) -> None:
        got = (self.read_register(MODE1), self.read_register(MODE2), self.read_register(PRE_SCALE))
        want = (AI, self._mode2, self.prescale)
        if got != want:
            names = ("MODE1", "MODE2", "PRE_SCALE")
            bad = next(i for i in range(3) if got[i] != want[i])
            raise DeviceError(
                f"pca9685 0x{self.address:02x}: {names[bad]} reads 0x{got[bad]:02x} after "
                f"initialisation, expected 0x{want[bad]:02x}"
            )

    # ----- channels -----------------------------------------------------------------------
    def _write_channels(self, channel_bytes: bytes) -> None:
        self._write(LED0_ON_L, channel_bytes)  # 1 + 64 bytes, one transaction

    def _verify_channels(self, channel_bytes: bytes) -> None:
        back = self._read(LED0_ON_L, 4 * N_CHANNELS)
        if back != channel_bytes:
            bad = next(i for i in range(len(back)) if back[i] != channel_bytes[i]) // 4
            raise DeviceError(
                f"pca9685 0x{self.address:02x}: channel {bad} reads back "
                f"{back[4 * bad:4 * bad + 4].hex()}, wrote {channel_bytes[4 * bad:4 * bad + 4].hex()}"
            )

    def write(self, counts: Sequence[int]) -> None:
        """Set all 16 channels (ints ``0..4096``) in one transaction, then verify by read-back.

        Raises :class:`ConfigError` (nothing written) for a bad count and :class:`DeviceError`
        if the bus fails or the read-back differs."""
        channel_bytes = self._pack(counts)
        self._write_channels(channel_bytes)
        self._verify_channels(channel_bytes)

    def read(self) -> list[int]:
        """The 16 channel counts as the registers hold them (one read transaction)."""
        back = self._read(LED0_ON_L, 4 * N_CHANNELS)
        return [decode_count(back[4 * i:4 * i + 4]) for i in range(N_CHANNELS)]


class PCA9685Array:
    """Several PCA9685 chips on one bus, channels numbered chip by chip (chip k has channels
    ``16k .. 16k+15``). ``write(counts)`` takes ``16 * len(addresses)`` counts and writes each chip
    in one transaction; it validates every count before anything is written."""

    def __init__(
        self,
        bus: I2CBus,
        addresses: Sequence[int] = (0x40,),
        frequency_hz: float = 1000.0,
        *,
        initial_counts: Sequence[int] | None = None,
        invert: bool = False,
        osc_hz: float = OSC_HZ,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not addresses:
            raise ConfigError("pca9685 addresses: expected at least one chip address")
        if len(set(addresses)) != len(addresses):
            raise ConfigError(f"pca9685 addresses must be distinct, got {[hex(a) for a in addresses]}")
        n = N_CHANNELS * len(addresses)
        counts = [0] * n if initial_counts is None else list(initial_counts)
        if len(counts) != n:
            raise ConfigError(f"pca9685 initial_counts: expected {n} counts, got {len(counts)}")
        for c in counts:
            encode_count(c)
        self.chips = tuple(
            PCA9685(bus, a, frequency_hz, initial_counts=counts[N_CHANNELS * k:N_CHANNELS * (k + 1)],
                    invert=invert, osc_hz=osc_hz, sleep=sleep)
            for k, a in enumerate(addresses)
        )

    @property
    def n_channels(self) -> int:
        return N_CHANNELS * len(self.chips)

    def write(self, counts: Sequence[int]) -> None:
        """Set every channel (``n_channels`` ints in ``0..4096``)."""
        if len(counts) != self.n_channels:
            raise ConfigError(f"pca9685 write: expected {self.n_channels} counts, got {len(counts)}")
        for c in counts:
            encode_count(c)
        for k, chip in enumerate(self.chips):
            chip.write(counts[N_CHANNELS * k:N_CHANNELS * (k + 1)])

    def read(self) -> list[int]:
        """Every channel's count as the registers hold them."""
        return [c for chip in self.chips for c in chip.read()]
