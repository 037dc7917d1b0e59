"""PCA9685 driver against the emulated chip, through the real smbus2 code path."""

from __future__ import annotations

import importlib
import sys
import types

import pytest
from smbus2 import i2c_msg

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.rig import pca9685 as reg
from metatwin.rig.emulator import EmulatedI2C, Pca9685Model
from metatwin.rig.pca9685 import PCA9685, PCA9685Array, decode_count, encode_count, prescale_for


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def emu(clock):
    with EmulatedI2C([0x40, 0x41], clock=clock) as e:
        bus = e.smbus()
        e.bus = bus
        yield e
        bus.close()


COUNTS = [0, 1, 2, 100, 1024, 2047, 2048, 3000, 4094, 4095, 4096, 4096, 0, 7, 1365, 2731]


def channel_bytes(model: Pca9685Model) -> bytes:
    return bytes(model.regs[reg.LED0_ON_L:reg.LED0_ON_L + 64])


def test_prescale_and_encoding():
    assert prescale_for(1000) == 5
    assert reg.actual_frequency_hz(5) == pytest.approx(1017.25, abs=0.01)
    assert prescale_for(200) == 0x1E
    with pytest.raises(ConfigError, match="frequency_hz must be in about"):
        prescale_for(5000)
    assert encode_count(0) == bytes((0, 0, 0, 0x10))
    assert encode_count(4096) == bytes((0, 0x10, 0, 0))
    assert encode_count(1234) == bytes((0, 0, 1234 & 0xFF, 1234 >> 8))
    for c in (0, 1, 2048, 4095, 4096):
        assert decode_count(encode_count(c)) == c
    assert decode_count(bytes((0, 0x10, 0, 0x10))) == 0  # full off wins over full on
    assert decode_count(bytes((0x00, 0x01, 0x00, 0x02))) == 256  # on at 256, off at 512
    for bad in (-1, 4097, 1.5, True):
        with pytest.raises(ConfigError, match=r"count must be an int in 0\.\.4096"):
            encode_count(bad)  # type: ignore[arg-type]


def test_power_on_state_of_the_model(emu):
    m = emu.chips[0x40]
    assert m.regs[reg.MODE1] == reg.SLEEP | reg.ALLCALL
    assert m.regs[reg.MODE2] == reg.OUTDRV
    assert m.regs[reg.PRE_SCALE] == 0x1E
    assert m.channel_counts() == [0] * 16
    assert m.output_counts() == [0] * 16  # asleep: outputs low


def test_register_state_after_init_and_update(emu, clock):
    chip = PCA9685(emu.bus, 0x40, 1000, initial_counts=[4096] * 16, sleep=clock.sleep)
    m = emu.chips[0x40]
    assert m.regs[reg.MODE1] == reg.AI  # awake, auto-increment, ALLCALL off, no restart pending
    assert m.regs[reg.MODE2] == reg.OUTDRV
    assert m.regs[reg.PRE_SCALE] == 5
    assert channel_bytes(m) == bytes((0, 0x10, 0, 0)) * 16
    assert m.running and m.output_counts() == [4096] * 16
    assert chip.frequency_hz == pytest.approx(1017.25, abs=0.01)
    assert emu.chips[0x41].regs[reg.MODE1] == reg.SLEEP | reg.ALLCALL  # the other chip untouched

    before = m.transactions
    m.write_log.clear()
    chip.write(COUNTS)
    assert channel_bytes(m) == b"".join(encode_count(c) for c in COUNTS)
    assert m.output_counts() == COUNTS
    assert chip.read() == COUNTS
    # one 65-byte write message, then the read-back (pointer write + 64-byte read)
    assert [len(w) for w in m.write_log][:1] == [65] and m.write_log[0][0] == reg.LED0_ON_L
    assert m.transactions - before == 3 + 2  # write, verify (2 messages), read (2 messages)


def test_init_does_not_sleep_a_chip_already_at_the_frequency(emu, clock):
    PCA9685(emu.bus, 0x40, 1000, initial_counts=[4096] * 16, sleep=clock.sleep)
    m = emu.chips[0x40]
    m.write_log.clear()
    PCA9685(emu.bus, 0x40, 1000, initial_counts=[2048] * 16, sleep=clock.sleep)
    mode1_writes = [w[1] for w in m.write_log if w[0] == reg.MODE1 and len(w) == 2]
    assert mode1_writes and not any(v & reg.SLEEP for v in mode1_writes)
    assert m.running and m.output_counts() == [2048] * 16


def test_init_of_a_running_chip_at_another_frequency_restarts_it(emu, clock):
    PCA9685(emu.bus, 0x40, 200, initial_counts=[1000] * 16, sleep=clock.sleep)
    m = emu.chips[0x40]
    assert m.regs[reg.PRE_SCALE] == 0x1E and m.running
    PCA9685(emu.bus, 0x40, 1000, initial_counts=[3000] * 16, sleep=clock.sleep)
    assert m.regs[reg.PRE_SCALE] == 5 and m.regs[reg.MODE1] == reg.AI
    assert m.running and m.output_counts() == [3000] * 16


def test_prescale_is_locked_while_awake(emu, clock):
    PCA9685(emu.bus, 0x40, 1000, sleep=clock.sleep)
    bus, m = emu.bus, emu.chips[0x40]
    bus.write_byte_data(0x40, reg.PRE_SCALE, 0x30)
    assert m.regs[reg.PRE_SCALE] == 5
    bus.write_byte_data(0x40, reg.MODE1, reg.AI | reg.SLEEP)
    bus.write_byte_data(0x40, reg.PRE_SCALE, 0x30)
    assert bus.read_byte_data(0x40, reg.PRE_SCALE) == 0x30
    bus.write_byte_data(0x40, reg.PRE_SCALE, 0x01)
    assert m.regs[reg.PRE_SCALE] == 3  # the chip enforces a minimum of 3


def test_auto_increment_and_its_wrap(emu):
    bus, m = emu.bus, emu.chips[0x40]
    # power-on: AI off -> several bytes land in the same register
    bus.i2c_rdwr(i2c_msg.write(0x40, [reg.LED0_ON_L, 1, 2, 3]))
    assert m.regs[reg.LED0_ON_L] == 3 and m.regs[reg.LED0_ON_L + 1] == 0
    bus.write_byte_data(0x40, reg.MODE1, reg.SLEEP | reg.AI)
    bus.i2c_rdwr(i2c_msg.write(0x40, [reg.LED0_ON_L, 1, 2, 3]))
    assert bytes(m.regs[6:9]) == bytes((1, 2, 3))
    out, back = i2c_msg.write(0x40, [0x45]), i2c_msg.read(0x40, 3)
    bus.i2c_rdwr(out, back)
    assert list(back) == [m.regs[0x45], m.regs[reg.MODE1], m.regs[reg.MODE2]]  # 0x45 -> 0x00
    out, back = i2c_msg.write(0x40, [reg.ALL_LED_ON_L]), i2c_msg.read(0x40, 6)
    bus.i2c_rdwr(out, back)
    assert list(back) == [0, 0, 0, 0, m.regs[reg.PRE_SCALE], m.regs[reg.MODE1]]  # ALL_LED read 0; 0xFE -> 0


def test_all_led_and_full_on_full_off(emu, clock):
    chip = PCA9685(emu.bus, 0x40, 1000, initial_counts=COUNTS, sleep=clock.sleep)
    bus, m = emu.bus, emu.chips[0x40]
    bus.i2c_rdwr(i2c_msg.write(0x40, [reg.ALL_LED_ON_L, 0, 0x10, 0, 0]))  # all full on
    assert m.output_counts() == [4096] * 16 and chip.read() == [4096] * 16
    bus.write_byte_data(0x40, reg.ALL_LED_OFF_H, 0x10)  # full off too: full off wins
    assert m.output_counts() == [0] * 16
    assert all(m.regs[reg.led_on_l(c) + 1] == 0x10 for c in range(16))  # full-on bits still set
    bus.i2c_rdwr(i2c_msg.write(0x40, [reg.ALL_LED_ON_L, 0, 0, 0x00, 0x08]))  # 50 %
    assert m.output_counts() == [2048] * 16


def test_invert_and_sleep_force_outputs(emu, clock):
    PCA9685(emu.bus, 0x40, 1000, initial_counts=COUNTS, invert=True, sleep=clock.sleep)
    m = emu.chips[0x40]
    assert m.regs[reg.MODE2] == reg.OUTDRV | reg.INVRT
    assert m.output_counts() == [4096 - c for c in COUNTS]
    emu.bus.write_byte_data(0x40, reg.MODE2, reg.OUTDRV)
    emu.bus.write_byte_data(0x40, reg.MODE1, reg.AI | reg.SLEEP)
    assert m.output_counts() == [0] * 16  # asleep: output low (full voltage after our inverting stage!)


def test_restart_after_sleep_needs_500us(emu, clock):
    PCA9685(emu.bus, 0x40, 1000, initial_counts=COUNTS, sleep=clock.sleep)
    bus, m = emu.bus, emu.chips[0x40]
    bus.write_byte_data(0x40, reg.MODE1, reg.AI | reg.SLEEP)
    assert m.regs[reg.MODE1] & reg.RESTART  # slept while running: restart pending
    bus.write_byte_data(0x40, reg.MODE1, reg.AI)
    assert m.output_counts() == [0] * 16  # awake, but PWM waits for the restart
    clock.t += 100e-6
    bus.write_byte_data(0x40, reg.MODE1, reg.AI | reg.RESTART)
    assert m.regs[reg.MODE1] & reg.RESTART and m.output_counts() == [0] * 16  # too early: ignored
    clock.t += 500e-6
    bus.write_byte_data(0x40, reg.MODE1, reg.AI | reg.RESTART)
    assert m.regs[reg.MODE1] == reg.AI and m.output_counts() == COUNTS


def test_software_reset_and_missing_chip(emu, clock):
    PCA9685(emu.bus, 0x40, 1000, initial_counts=COUNTS, sleep=clock.sleep)
    emu.bus.i2c_rdwr(i2c_msg.write(0x00, [0x06]))  # SWRST on the general-call address
    assert emu.chips[0x40].regs[reg.MODE1] == reg.SLEEP | reg.ALLCALL
    with pytest.raises(DeviceError, match=r"pca9685 0x42: .*failed"):
        PCA9685(emu.bus, 0x42, 1000, sleep=clock.sleep)


def test_read_back_mismatch_is_a_device_error(emu, clock, monkeypatch):
    chip = PCA9685(emu.bus, 0x40, 1000, sleep=clock.sleep)
    m = emu.chips[0x40]
    real = m._write_register

    def stuck_channel_3(address: int, value: int) -> bool:
        if reg.led_on_l(3) <= address < reg.led_on_l(4):
            return True
        return real(address, value)

    monkeypatch.setattr(m, "_write_register", stuck_channel_3)
    with pytest.raises(DeviceError, match="channel 3 reads back"):
        chip.write([2048] * 16)


def test_restart_too_early_is_detected_at_init(emu):
    PCA9685(emu.bus, 0x40, 200, initial_counts=[10] * 16, sleep=lambda s: None, osc_hz=25e6)
    # running at another frequency; a driver that does not wait 500 us cannot restart the chip
    with pytest.raises(DeviceError, match="MODE1 reads 0xa0"):
        PCA9685(emu.bus, 0x40, 1000, sleep=lambda s: None)


def test_array_of_two_chips(emu, clock):
    counts = list(range(0, 4096, 128))
    arr = PCA9685Array(emu.bus, [0x40, 0x41], 1000, initial_counts=[4096] * 32, sleep=clock.sleep)
    assert arr.n_channels == 32 and emu.output_counts() == [4096] * 32
    arr.write(counts)
    assert emu.chips[0x40].output_counts() == counts[:16]
    assert emu.chips[0x41].output_counts() == counts[16:]
    assert arr.read() == counts
    with pytest.raises(ConfigError, match="expected 32 counts, got 16"):
        arr.write(counts[:16])
    before = emu.output_counts()
    with pytest.raises(ConfigError, match="count must be an int"):
        arr.write([*counts[:31], 5000])  # bad count on the second chip: the first is not written
    assert emu.output_counts() == before
    with pytest.raises(ConfigError, match="distinct"):
        PCA9685Array(emu.bus, [0x40, 0x40])


# ----- the Adafruit CircuitPython driver writing the same duties ------------------------------
def _import_adafruit():
    try:
        return importlib.import_module("adafruit_pca9685")
    except ImportError:
        raise
    except Exception:  # Blinka's busio refuses an unknown board: stub only what is imported
        stub = types.ModuleType("busio")
        stub.I2C = object  # type: ignore[attr-defined]
        sys.modules["busio"] = stub
        return importlib.import_module("adafruit_pca9685")


class DuckI2C:
    """The busio.I2C API the Adafruit driver uses, on top of an smbus2 SMBus."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.locked = False

    def try_lock(self) -> bool:
        if self.locked:
            return False
        self.locked = True
        return True

    def unlock(self) -> None:
        self.locked = False

    def writeto(self, address, buffer, *, start=0, end=None) -> None:
        self.bus.i2c_rdwr(i2c_msg.write(address, bytes(buffer[start:end])))

    def readfrom_into(self, address, buffer, *, start=0, end=None) -> None:
        end = len(buffer) if end is None else end
        msg = i2c_msg.read(address, end - start)
        self.bus.i2c_rdwr(msg)
        buffer[start:end] = bytes(msg)

    def writeto_then_readfrom(self, address, out_buffer, in_buffer, *, out_start=0, out_end=None,
                              in_start=0, in_end=None) -> None:
        in_end = len(in_buffer) if in_end is None else in_end
        out = i2c_msg.write(address, bytes(out_buffer[out_start:out_end]))
        back = i2c_msg.read(address, in_end - in_start)
        self.bus.i2c_rdwr(out, back)
        in_buffer[in_start:in_end] = bytes(back)


def adafruit_duty(count: int) -> int:
    """Our count (0..4096) as the Adafruit driver's 16-bit duty_cycle."""
    return 0 if count == 0 else 0xFFFF if count == 4096 else count << 4


def test_adafruit_driver_gives_the_same_register_state():
    adafruit_pca9685 = _import_adafruit()
    with EmulatedI2C([0x40, 0x41]) as emu:
        bus = emu.smbus()
        PCA9685(bus, 0x40, 1000, initial_counts=COUNTS)
        pca = adafruit_pca9685.PCA9685(DuckI2C(bus), address=0x41)
        pca.frequency = 1000
        for ch, c in enumerate(COUNTS):
            pca.channels[ch].duty_cycle = adafruit_duty(c)
        ours, theirs = emu.chips[0x40], emu.chips[0x41]
        assert theirs.regs[reg.PRE_SCALE] == 5
        for r in [*range(0x00, 0x46), reg.PRE_SCALE]:
            assert ours.regs[r] == theirs.regs[r], f"register 0x{r:02x}"
        assert ours.output_counts() == theirs.output_counts() == COUNTS
        assert [pca.channels[ch].duty_cycle >> 4 for ch in range(16)][3:9] == COUNTS[3:9]
        bus.close()


def test_two_chips_for_32_ports_match_the_adafruit_driver_after_every_update():
    """8x8: 32 ports on chips 0x40 and 0x41; our array on one emulated bus, the Adafruit driver
    (one object per chip) on another; registers compared after init and after each update."""
    adafruit_pca9685 = _import_adafruit()
    rng = __import__("random").Random(3)
    updates = [[4096] * 32, list(range(0, 4096, 128)), [rng.choice([0, 1, 4095, 4096, rng.randrange(4097)])
                                                        for _ in range(32)], [0] * 32]
    with EmulatedI2C([0x40, 0x41]) as mine, EmulatedI2C([0x40, 0x41]) as theirs:
        bus_a, bus_b = mine.smbus(), theirs.smbus()
        arr = PCA9685Array(bus_a, [0x40, 0x41], 1000, initial_counts=updates[0])
        chips = []
        for a in (0x40, 0x41):
            pca = adafruit_pca9685.PCA9685(DuckI2C(bus_b), address=a)
            pca.frequency = 1000
            chips.append(pca)
        for k, counts in enumerate(updates):
            if k:
                arr.write(counts)
            for ch, c in enumerate(counts):
                chips[ch // 16].channels[ch % 16].duty_cycle = adafruit_duty(c)
            for a in (0x40, 0x41):
                ra, rb = mine.chips[a].regs, theirs.chips[a].regs
                diff = [f"0x{r:02x}" for r in [*range(0x00, 0x46), reg.PRE_SCALE] if ra[r] != rb[r]]
                assert not diff, f"update {k}, chip 0x{a:02x}: registers {diff} differ"
            assert mine.output_counts() == theirs.output_counts() == counts
            assert arr.read() == counts
        # one 65-byte transaction per chip and update (theirs: one 5-byte write per channel)
        writes = [w for w in mine.chips[0x41].write_log if w[0] == reg.LED0_ON_L and len(w) > 1]  # not read-backs
        assert [len(w) for w in writes] == [65] * len(updates)
        bus_a.close()
        bus_b.close()
