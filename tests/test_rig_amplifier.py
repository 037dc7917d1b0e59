"""Amplifier calibration: parsing, volts <-> counts, limits, the safe state, the actuator."""

from __future__ import annotations

import numpy as np
import pytest

from metatwin.core.backend import Limits
from metatwin.core.errors import ConfigError, LimitError
from metatwin.core.network import build_network
from metatwin.core.samples import get_sample
from metatwin.rig.actuator import Actuator, fit_counts
from metatwin.rig.amplifier import ChannelCalibration, load_config, parse_config
from metatwin.rig.emulator import EmulatedI2C

STEP_V = 6.0 / 4096


def base(**over):
    data = {
        "pca9685": {"addresses": [0x40, 0x41], "frequency_hz": 1000},
        "amplifier": {"supply_volts": 6.0},
        "safe": {"count": 4096, "max_volts": 0.05},
        "default": {"counts": [0, 4096], "volts": [6.0, 0.0]},
    }
    for key, value in over.items():
        section, _, field = key.partition("__")
        if value is None:
            del data[section][field]
        else:
            data.setdefault(section, {})[field] = value
    return data


def test_shipped_calibration_is_the_ideal_inversion():
    config = load_config()
    assert config.source == "rig/calibration.toml"
    assert config.addresses == (0x40, 0x41) and config.frequency_hz == 1000
    assert config.chips_for(16) == (0x40,) and config.chips_for(32) == (0x40, 0x41)
    amp = config.mapping(16)
    assert amp.n_channels == 16
    counts = np.arange(0, 4097, 97)
    ideal = 6.0 * (1 - counts / 4096)
    assert np.allclose([amp.channels[0].volts_at(int(c)) for c in counts], ideal)
    assert np.all(amp.safe_volts() == 0.0) and amp.safe_counts == (4096,) * 16


def test_volts_to_counts_round_trip_within_half_a_step():
    amp = load_config().mapping(16)
    rng = np.random.default_rng(1)
    for _ in range(20):
        v = rng.uniform(0, 6, 16)
        q = amp.quantise(v)
        assert np.max(np.abs(q - v)) <= STEP_V / 2 + 1e-12
        assert amp.to_volts(amp.to_counts(q)).tolist() == q.tolist()  # idempotent
    assert amp.to_counts([0.0] * 16) == [4096] * 16
    assert amp.to_counts([6.0] * 16) == [0] * 16


def test_nonlinear_channel_table():
    cal = ChannelCalibration((0, 1000, 3000, 4096), (5.9, 5.0, 1.0, 0.01))
    assert cal.volts_at(2000) == pytest.approx(3.0)
    assert cal.count_for(3.0) == 2000
    assert cal.count_for(5.45) == 500
    with pytest.raises(LimitError, match=r"0\.005 V is outside the calibrated range \[0\.01, 5\.9\] V"):
        cal.count_for(0.005)
    with pytest.raises(LimitError, match="finite"):
        cal.count_for(float("nan"))


def test_out_of_range_and_wrong_length_are_refused():
    amp = load_config().mapping(16)
    with pytest.raises(LimitError, match=r"volts: port 5: 6\.1 V is outside the calibrated range"):
        amp.to_counts([1.0] * 5 + [6.1] + [1.0] * 10)
    with pytest.raises(LimitError, match="expected 16 port voltages, got 3"):
        amp.to_counts([1.0, 2.0, 3.0])


def test_per_channel_table_and_safe_count():
    data = base()
    data["channel"] = {"3": {"counts": [0, 2048, 4000], "volts": [5.8, 3.0, 0.02], "safe_count": 4000}}
    config = parse_config(data, "lab.toml")
    amp = config.mapping(16)
    assert amp.safe_counts[3] == 4000 and amp.safe_counts[2] == 4096
    assert amp.volts_max[3] == 5.8 and amp.volts_min[3] == 0.02
    assert amp.safe_volts()[3] == pytest.approx(0.02)
    with pytest.raises(LimitError, match=r"port 3: 0\.01 V is outside"):
        amp.to_counts([0.01] * 16)


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"safe__count": 0}, "lab.toml: safe.count = 0 gives 6 V on channel 0; expected at most safe.max_volts"),
        ({"safe__count": None}, "lab.toml: safe.count is missing; expected the safe-state duty count"),
        ({"safe__count": 5000}, r"lab.toml: safe.count = 5000; expected an int in 0\.\.4096"),
        ({"pca9685__addresses": [0x40, 0x40]}, "expected distinct addresses"),
        ({"pca9685__addresses": [0x80]}, r"lab.toml: pca9685.addresses = \[128\]; expected 7-bit addresses"),
        ({"pca9685__frequency_hz": "fast"}, "lab.toml: pca9685.frequency_hz = 'fast'; expected the PWM frequency"),
        ({"pca9685__frequency_hz": 9000}, "lab.toml: pca9685 frequency_hz must be in about"),
        ({"default__volts": [6.0]}, "default.counts and .volts must have the same length >= 2, got 2 and 1"),
        ({"default__volts": [6.0, 6.0]}, "default.volts must be strictly monotone"),
        ({"default__counts": [4096, 0]}, "default.counts must be strictly increasing"),
        ({"default__counts": [0, 5000]}, r"default.counts has 5000; expected ints in 0\.\.4096"),
        ({"default__volts": [6.0, "x"]}, "default.volts has 'x'; expected finite volts"),
        ({"amplifier__supply_volts": -1}, "amplifier.supply_volts = -1; expected a positive number"),
        ({"bogus__x": 1}, r"unknown section \[bogus\]"),
    ],
)
def test_config_errors_name_file_key_and_expectation(over, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(base(**over), "lab.toml")


def test_channel_section_errors(tmp_path):
    data = base()
    data["channel"] = {"40": {"counts": [0, 4096], "volts": [6, 0]}}
    with pytest.raises(ConfigError, match=r"\[channel.40\]: expected a channel number in 0\.\.31"):
        parse_config(data, "lab.toml")
    data["channel"] = {"2": {"counts": [0, 4096], "volts": [6, 0], "gain": 2}}
    with pytest.raises(ConfigError, match=r"channel\.2\.gain is unknown"):
        parse_config(data, "lab.toml")
    bad = tmp_path / "cal.toml"
    bad.write_text("[pca9685\naddresses = 1\n")
    with pytest.raises(ConfigError, match=f"{bad}: not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read the rig calibration file"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"2 chip.* 48 ports need 3"):
        load_config().chips_for(48)


# ----- the actuator: limits before anything is written ----------------------------------------
@pytest.fixture
def actuator():
    sample = get_sample("4x4")
    matrix = build_network(sample).current_matrix
    with EmulatedI2C([0x40]) as emu:
        bus = emu.smbus()
        with Actuator(bus, load_config(), 16, Limits(), matrix) as act:
            act.emu = emu
            yield act
        assert emu.output_counts() == [4096] * 16  # leaving the context: safe state
        bus.close()


def test_actuator_starts_safe_applies_and_refuses(actuator):
    emu = actuator.emu
    assert emu.output_counts() == [4096] * 16 and actuator.is_safe
    applied = actuator.apply(np.full(16, 1.0))
    assert np.allclose(applied, 1.0, atol=STEP_V / 2)
    assert emu.output_counts() == actuator.counts and not actuator.is_safe
    before = emu.output_counts()
    for bad, msg in [(np.full(16, 4.5), "outside the allowed range"),
                     (np.full(15, 1.0), "expected 16 port voltages"),
                     ([float("nan")] + [1.0] * 15, "finite"),
                     (np.r_[4.0, np.zeros(15)], "mA, above the 27.5 mA limit")]:
        with pytest.raises(LimitError, match=msg):
            actuator.apply(bad)
        assert emu.output_counts() == before
    actuator.safe()
    assert emu.output_counts() == [4096] * 16


def test_quantisation_never_rounds_outside_the_limits():
    sample = get_sample("4x4")
    matrix = build_network(sample).current_matrix
    amp = load_config().mapping(16)
    limits = Limits()
    # 4.0 V is count 1365.33: the nearest count (1365) gives 4.0005 V, above the limit
    counts = fit_counts(amp, amp.to_counts(np.full(16, 4.0)), limits, np.zeros((1, 16)))
    assert np.all(amp.to_volts(counts) <= 4.0) and np.all(amp.to_volts(counts) > 4.0 - STEP_V)
    # a command exactly at the current limit stays at or below it after quantisation
    v = np.zeros(16)
    v[0] = 1.0
    v *= limits.max_current_ma / np.max(np.abs(matrix @ v))
    assert np.max(np.abs(matrix @ amp.quantise(v))) > limits.max_current_ma  # plain rounding crosses it
    counts = fit_counts(amp, amp.to_counts(v), limits, matrix)
    q = amp.to_volts(counts)
    assert np.max(np.abs(matrix @ q)) <= limits.max_current_ma * (1 + 1e-9)
    assert np.max(np.abs(q - v)) <= 2 * STEP_V
