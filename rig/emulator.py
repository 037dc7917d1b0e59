"""An emulated PCA9685 behind the real smbus2 code path.

:class:`Pca9685Model` is a register model of the chip (datasheet behaviour, not our driver's
assumptions): power-on values, the register pointer with auto-increment (0x00..0x45 then back to
0x00; 0xFA..0xFE then 0x00), ``PRE_SCALE`` locked while awake, ``ALL_LED`` writes copied to every
channel (and read as 0), full on / full off (full off wins), ``RESTART`` (set when a running chip
is put to sleep; outputs stay off after waking until RESTART is written with 1 at least 500 us
after SLEEP was cleared, or a channel is rewritten), sticky ``EXTCLK``, and ``ALLCALL`` /
software-reset addresses. :meth:`Pca9685Model.output_counts` is what the output pins do.

:class:`EmulatedI2C` puts models at addresses on a bus and hands out :class:`smbus2.SMBus`
objects whose file descriptor is served by the models: only smbus2's ``ioctl`` is replaced (by a
dispatcher that passes every other descriptor to the real :func:`fcntl.ioctl`), so everything
above it - message packing, ``i2c_rdwr``, ``read_byte_data`` - is the library's own code.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import threading
import time
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any

import smbus2
import smbus2.smbus2 as _smbus2_impl

from metatwin.core.errors import ConfigError
from metatwin.rig import pca9685 as reg

GENERAL_CALL = 0x00
SWRST_BYTE = 0x06
_LAST_LED = 0x45
_FUNCS = 0x0EFF0009  # I2C | SMBUS_* (byte, byte data, word, block, i2c block)


class Pca9685Model:
    """Register state of one PCA9685. ``clock`` gives seconds (monotonic), for the restart delay."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.power_on_reset()

    def power_on_reset(self) -> None:
        """Power-on values: asleep, ALLCALL on, OUTDRV, every channel full off, 200 Hz prescale."""
        self.regs = bytearray(256)
        self.regs[reg.MODE1] = reg.SLEEP | reg.ALLCALL
        self.regs[reg.MODE2] = reg.OUTDRV
        self.regs[reg.SUBADR1], self.regs[reg.SUBADR2], self.regs[reg.SUBADR3] = 0xE2, 0xE4, 0xE8
        self.regs[reg.ALLCALLADR] = 0xE0
        for ch in range(reg.N_CHANNELS):
            self.regs[reg.led_on_l(ch) + 3] = reg.FULL_BIT
        self.regs[reg.PRE_SCALE] = 0x1E
        self.pointer = 0
        self.running = False  # the PWM engine runs (awake and not waiting for a restart)
        self.woke_at_s = -1.0
        self.transactions = 0  # I2C messages addressed to this chip (writes and reads)
        self.write_log: list[bytes] = []  # every write message (register pointer + data bytes)

    # ----- bus side -------------------------------------------------------------------------
    def _advance(self) -> None:
        if not self.regs[reg.MODE1] & reg.AI:
            return
        if self.pointer == _LAST_LED or self.pointer == reg.PRE_SCALE:
            self.pointer = 0
        elif self.pointer < _LAST_LED or reg.ALL_LED_ON_L <= self.pointer < reg.PRE_SCALE:
            self.pointer += 1

    def write(self, data: bytes) -> None:
        """One I2C write message: register pointer, then data bytes."""
        self.transactions += 1
        if not data:
            return
        self.pointer = data[0]
        self.write_log.append(bytes(data))
        touched_leds = False
        for byte in data[1:]:
            touched_leds |= self._write_register(self.pointer, byte)
            self._advance()
        if touched_leds and self.regs[reg.MODE1] & reg.RESTART:
            # a PWM write clears a pending restart (MODE2.OCH = 0: at the STOP of this message)
            self.regs[reg.MODE1] &= ~reg.RESTART & 0xFF
            self._wake_engine()

    def read(self, length: int) -> bytes:
        """One I2C read message of ``length`` bytes from the pointer."""
        self.transactions += 1
        out = bytearray()
        for _ in range(length):
            out.append(self._read_register(self.pointer))
            self._advance()
        return bytes(out)

    def _read_register(self, address: int) -> int:
        if reg.ALL_LED_ON_L <= address <= reg.ALL_LED_OFF_H:
            return 0  # write-only, reads zero
        return self.regs[address]

    def _wake_engine(self) -> None:
        if not self.regs[reg.MODE1] & reg.SLEEP:
            self.running = True

    def _write_register(self, address: int, value: int) -> bool:
        """Write one byte; return whether a PWM (LED) register changed."""
        if address == reg.MODE1:
            self._write_mode1(value)
            return False
        if address == reg.PRE_SCALE:
            if self.regs[reg.MODE1] & reg.SLEEP:
                self.regs[reg.PRE_SCALE] = max(value, 3)  # hardware forces a minimum of 3
            return False
        if reg.ALL_LED_ON_L <= address <= reg.ALL_LED_OFF_H:
            offset = address - reg.ALL_LED_ON_L
            for ch in range(reg.N_CHANNELS):
                self.regs[reg.led_on_l(ch) + offset] = value
            return True
        if reg.LED0_ON_L <= address <= _LAST_LED:
            self.regs[address] = value
            return True
        if address in (reg.MODE2, reg.SUBADR1, reg.SUBADR2, reg.SUBADR3, reg.ALLCALLADR):
            self.regs[address] = value
        return False  # reserved and test-mode registers ignore writes

    def _write_mode1(self, value: int) -> None:
        old = self.regs[reg.MODE1]
        new = value & ~reg.RESTART & 0xFF
        new |= old & reg.EXTCLK  # sticky until reset
        restart = old & reg.RESTART
        if (new & reg.SLEEP) and not (old & reg.SLEEP):
            if self.running:
                restart = reg.RESTART
            self.running = False
        if (old & reg.SLEEP) and not (new & reg.SLEEP):
            self.woke_at_s = self._clock()
            if not restart:
                self.running = True
        if (
            value & reg.RESTART
            and restart
            and not (new & reg.SLEEP)
            and self._clock() - self.woke_at_s >= reg.RESTART_DELAY_S
        ):
            restart = 0  # write 1 to clear: the PWM channels resume
            self.running = True
        self.regs[reg.MODE1] = new | restart

    def answers(self, address: int, own: int) -> bool:
        """Whether this chip acknowledges ``address`` (its own, or ALLCALL/SUBn when enabled)."""
        mode1 = self.regs[reg.MODE1]
        if address == own:
            return True
        pairs = ((reg.ALLCALL, reg.ALLCALLADR), (reg.SUB1, reg.SUBADR1), (reg.SUB2, reg.SUBADR2),
                 (reg.SUB3, reg.SUBADR3))
        return any(mode1 & bit and self.regs[r] >> 1 == address for bit, r in pairs)

    # ----- pin side -------------------------------------------------------------------------
    def channel_counts(self) -> list[int]:
        """Each channel's duty as programmed (0..4096), from the registers."""
        return [reg.decode_count(bytes(self.regs[reg.led_on_l(c):reg.led_on_l(c) + 4]))
                for c in range(reg.N_CHANNELS)]

    def output_counts(self) -> list[int]:
        """What each output pin does, as a duty in counts of 4096 (high time per period).

        Asleep, or awake but waiting for a restart, the outputs are off (low); ``INVRT`` inverts."""
        counts = self.channel_counts() if self.running else [0] * reg.N_CHANNELS
        if self.regs[reg.MODE2] & reg.INVRT:
            counts = [reg.FULL_COUNT - c for c in counts]
        return counts

    @property
    def frequency_hz(self) -> float:
        return reg.actual_frequency_hz(self.regs[reg.PRE_SCALE])


class EmulatedI2C:
    """An I2C bus with emulated PCA9685 chips at ``addresses``; a context manager.

    :meth:`smbus` returns a real :class:`smbus2.SMBus` bound to a descriptor served by the
    models (the descriptor is a real open ``/dev/null``, so ``SMBus.close`` works as usual).
    Addresses without a chip NACK (``OSError`` ENXIO), like the real adapter.
    """

    def __init__(
        self, addresses: Iterable[int] = (0x40,), clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.chips: dict[int, Pca9685Model] = {}
        for a in addresses:
            if not 0x03 <= a <= 0x77 or a in self.chips:
                raise ConfigError(f"emulated i2c: chip addresses must be distinct 7-bit addresses, got "
                                  f"0x{a:02x}")
            self.chips[a] = Pca9685Model(clock)
        self.lock = threading.Lock()
        self._fds: dict[int, int | None] = {}  # fd -> address set by I2C_SLAVE
        self.n_transfers = 0  # I2C_RDWR / I2C_SMBUS ioctls served
        self.on_change: Callable[[EmulatedI2C], None] | None = None  # called after each write transfer

    def smbus(self) -> smbus2.SMBus:
        """A new :class:`smbus2.SMBus` on this emulated bus."""
        _install_dispatcher()
        fd = os.open(os.devnull, os.O_RDWR)
        bus = smbus2.SMBus()
        bus.fd = fd
        with _REGISTRY_LOCK:
            _REGISTRY[fd] = self
        self._fds[fd] = None
        bus.funcs = getattr(bus, "_get_funcs")()  # noqa: B009 (as SMBus.open does: the I2C_FUNCS ioctl)
        return bus

    def close(self) -> None:
        """Detach every descriptor handed out (the SMBus objects close their own fds)."""
        with _REGISTRY_LOCK:
            for fd in self._fds:
                if _REGISTRY.get(fd) is self:
                    del _REGISTRY[fd]
        self._fds.clear()

    def __enter__(self) -> EmulatedI2C:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def output_counts(self) -> list[int]:
        """Every chip's output-pin duties, chips in address order as given."""
        with self.lock:
            return [c for chip in self.chips.values() for c in chip.output_counts()]

    # ----- ioctl ----------------------------------------------------------------------------
    def _targets(self, address: int) -> list[Pca9685Model]:
        return [m for a, m in self.chips.items() if m.answers(address, a)]

    def _message(self, address: int, read_length: int | None, data: bytes) -> bytes:
        if address == GENERAL_CALL and read_length is None:
            if data == bytes((SWRST_BYTE,)):
                for m in self.chips.values():
                    m.power_on_reset()
            return b""
        targets = self._targets(address)
        if not targets:
            raise OSError(errno.ENXIO, f"no device at i2c address 0x{address:02x}")
        if read_length is None:
            for m in targets:
                m.write(data)
            return b""
        return targets[0].read(read_length)

    def ioctl(self, fd: int, request: int, arg: Any) -> int:
        with self.lock:
            if request in (_smbus2_impl.I2C_SLAVE, _smbus2_impl.I2C_SLAVE_FORCE):
                self._fds[fd] = int(arg)
                return 0
            if request == _smbus2_impl.I2C_FUNCS:
                arg.value = _FUNCS
                return 0
            if request == _smbus2_impl.I2C_PEC:
                return 0
            if request == _smbus2_impl.I2C_RDWR:
                self.n_transfers += 1
                wrote = False
                for i in range(arg.nmsgs):
                    msg = arg.msgs[i]
                    if msg.flags & _smbus2_impl.I2C_M_RD:
                        out = self._message(msg.addr, msg.len, b"")
                        ctypes.memmove(msg.buf, out, len(out))
                    else:
                        self._message(msg.addr, None, ctypes.string_at(msg.buf, msg.len))
                        wrote = True
            elif request == _smbus2_impl.I2C_SMBUS:
                self.n_transfers += 1
                self._smbus(fd, arg)
                wrote = arg.read_write == _smbus2_impl.I2C_SMBUS_WRITE
            else:
                raise OSError(errno.ENOTTY, f"emulated i2c: unsupported ioctl 0x{request:04x}")
        if wrote and self.on_change is not None:
            self.on_change(self)
        return 0

    def _smbus(self, fd: int, arg: Any) -> int:
        address = self._fds.get(fd)
        if address is None:
            raise OSError(errno.EINVAL, "emulated i2c: I2C_SLAVE not set")
        data: Any = arg.data.contents if arg.data else None
        cmd, size = arg.command, arg.size
        read = arg.read_write == _smbus2_impl.I2C_SMBUS_READ
        if size == _smbus2_impl.I2C_SMBUS_QUICK:
            self._message(address, None, b"")
        elif size == _smbus2_impl.I2C_SMBUS_BYTE:
            if read:
                data.byte = self._message(address, 1, b"")[0]
            else:
                self._message(address, None, bytes((cmd,)))
        elif size == _smbus2_impl.I2C_SMBUS_BYTE_DATA:
            if read:
                self._message(address, None, bytes((cmd,)))
                data.byte = self._message(address, 1, b"")[0]
            else:
                self._message(address, None, bytes((cmd, data.byte)))
        elif size == _smbus2_impl.I2C_SMBUS_WORD_DATA:
            if read:
                self._message(address, None, bytes((cmd,)))
                data.word = int.from_bytes(self._message(address, 2, b""), "little")
            else:
                self._message(address, None, bytes((cmd,)) + int(data.word).to_bytes(2, "little"))
        elif size == _smbus2_impl.I2C_SMBUS_I2C_BLOCK_DATA:
            n = data.block[0]
            if read:
                self._message(address, None, bytes((cmd,)))
                out = self._message(address, n, b"")
                for i, b in enumerate(out):
                    data.block[1 + i] = b
            else:
                self._message(address, None, bytes((cmd,)) + bytes(data.block[1:1 + n]))
        else:
            raise OSError(errno.EOPNOTSUPP, f"emulated i2c: smbus transaction size {size} not supported")
        return 0


# ----- the one patch: smbus2's ioctl, dispatched by descriptor ------------------------------
_REGISTRY: dict[int, EmulatedI2C] = {}
_REGISTRY_LOCK = threading.Lock()
_REAL_IOCTL = fcntl.ioctl


def _dispatch_ioctl(fd: int, request: int, arg: Any = 0, *rest: Any) -> Any:
    with _REGISTRY_LOCK:
        bus = _REGISTRY.get(fd)
    if bus is None:
        return _REAL_IOCTL(fd, request, arg, *rest)
    return bus.ioctl(fd, request, arg)


def _install_dispatcher() -> None:
    """Replace ``smbus2.smbus2.ioctl`` (idempotent); other descriptors reach the real ioctl."""
    if getattr(_smbus2_impl, "ioctl", None) is not _dispatch_ioctl:
        setattr(_smbus2_impl, "ioctl", _dispatch_ioctl)  # noqa: B010 (module attribute, untyped)
