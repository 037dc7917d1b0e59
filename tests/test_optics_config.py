"""The [optics] table: the shipped configurations, one-line errors for bad optical parameters."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.scenario import load_scenario
from metatwin.core.errors import ConfigError
from metatwin.core.optics import flat_patches, trace_beam

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "scenarios").glob("3x3_optical_*.toml"))


def test_three_configurations_with_distinct_angles() -> None:
    assert [p.stem for p in SHIPPED] == ["3x3_optical_a", "3x3_optical_b", "3x3_optical_c"]
    angles = set()
    for path in SHIPPED:
        scn = load_scenario(path)
        cfg = scn.optics
        assert cfg is not None and scn.sample == "3x3-optical" and cfg.node == "n1_1"
        assert cfg.settings.spots_source == "camera" and cfg.settings.u5_source == "vision"
        red, green = cfg.lasers
        assert red.patch != green.patch and (red.theta_x_deg, red.theta_z_deg) != (green.theta_x_deg, green.theta_z_deg)
        angles.add((red.theta_x_deg, red.theta_z_deg, green.theta_x_deg, green.theta_z_deg))
        # at rest each beam reaches the screen from its own patch
        sample = scn.sample_spec()
        patches = flat_patches(sample.node_xy_mm, sample.sample.patch_mm)
        for b in cfg.lasers:
            tr = trace_beam(b.source_mm(sample), b.direction(), cfg.radius_mm, patches, cfg.screen.rect())
            assert tr.ok and sample.node_names[tr.patch] == b.patch and tr.edge_margin_mm > 0
        # the resolved scenario loads again to the same optics
        again = tmp_json(scn.to_dict())
        assert load_scenario(again).optics == cfg
    assert len(angles) == 3


def tmp_json(d: dict) -> Path:
    import tempfile

    f = Path(tempfile.mkdtemp()) / "scenario.json"
    f.write_text(json.dumps(d))
    return f


@pytest.mark.parametrize(("key", "value", "named"), [
    ("optics.lasers.red.theta_z_deg", "nan", "optics.lasers.red.theta_z_deg"),
    ("optics.lasers.red.theta_x_deg", "inf", "optics.lasers.red.theta_x_deg"),
    ("optics.lasers.green.offset_mm", "[1.5, 0.0]", "optics.lasers.green.offset_mm"),  # misses the sample at rest
    ("optics.screen.centre_mm", "[0.0, 33.0, -5.0]", "optics.screen"),  # behind the patches: beams go up
    ("optics.screen.centre_mm", "[0.0, 0.0, 40.0]", "optics.screen.centre_mm"),  # in the stereo views
    ("optics.screen.facing", "[0.0, 0.0, 1.0]", "optics.screen.facing"),  # reached from its back
    ("optics.lasers.green.patch", '"n0_0"', "optics.lasers.green.patch"),  # both on one patch
    ("optics.lasers.green.color", '"red"', "optics.lasers.green.color"),
    ("optics.lasers.red.distance_mm", "-3.0", "optics.lasers.red.distance_mm"),
    ("optics.beam_radius_mm", "0", "optics.beam_radius_mm"),
    ("optics.node", '"n9_9"', "optics.node"),
    ("optics.u5_source", '"guess"', "optics.u5_source"),
    ("optics.lasers.red.wavelength_nm", "650", "optics.lasers.red.wavelength_nm"),
])
def test_bad_optics_one_line_naming_the_key(key: str, value: str, named: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_scenario(SHIPPED[0], {key: value})
    msg = str(info.value)
    assert "\n" not in msg and named in msg, msg


def test_screen_between_laser_and_sample() -> None:
    """A screen low enough to cut the incoming red beam (the laser stands behind it) is refused."""
    over = {"optics.screen.centre_mm": "[0.0, -20.0, 20.0]", "optics.screen.width_mm": "80.0",
            "optics.screen.height_mm": "70.0"}
    with pytest.raises(ConfigError, match=r"optics\.screen"):
        load_scenario(SHIPPED[0], over)


def test_an_optics_sample_needs_patches() -> None:
    with pytest.raises(ConfigError, match="'sample'"):
        load_scenario(SHIPPED[0], {"sample": '"4x4"'})


def test_cli_exit_2_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from metatwin.control.cli.main import main

    code = main(["run", str(SHIPPED[0]), "--out", str(tmp_path / "run"), "--set", "optics.lasers.red.theta_z_deg=nan"])
    assert code == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(lines) == 1 and "optics.lasers.red.theta_z_deg" in lines[0]
    assert not (tmp_path / "run").exists()


def test_flat_patches_match_the_sample() -> None:
    scn = load_scenario(SHIPPED[0])
    s = scn.sample_spec()
    p = flat_patches(s.node_xy_mm, s.sample.patch_mm)
    assert len(p) == 9 and p[4].half_u_mm == pytest.approx(1.0) and np.allclose(p[4].centre_mm, 0.0)
