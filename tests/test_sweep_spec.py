"""The sweep file and its cases: parsing, one-line errors before anything runs, the grid and the
draws, case ids and seeds, and the resolved scenario each worker loads (no twin is opened)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metatwin.control.cli.main import main
from metatwin.control.scenario import load_scenario
from metatwin.control.sweep.cases import NOMINAL_FROM_CASE, build_cases, case_seed, combinations, draw, toml_literal
from metatwin.control.sweep.runner import _manifest, run_sweep
from metatwin.control.sweep.spec import Axis, load_sweep
from metatwin.control.sweep.store import Store
from metatwin.core.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
SWEEPS = ROOT / "scenarios" / "sweeps"
BASE = ROOT / "scenarios" / "2x2_nonlinear.toml"


def write(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    f = tmp_path / name
    f.write_text(f'[sweep]\nscenario = "{BASE}"\n' + body)
    return f


@pytest.mark.parametrize("name", sorted(p.name for p in SWEEPS.glob("*.toml")))
def test_every_shipped_sweep_builds_and_checks_its_cases(name, tmp_path):
    spec = load_sweep(SWEEPS / name)
    cases = build_cases(spec, tmp_path)
    assert cases and len({c.id for c in cases}) == len(cases)
    assert len({c.fingerprint for c in cases}) == len(cases)
    for c in cases:
        assert set(c.params) == {a.key for a in spec.axes}
        d = json.loads(c.scenario_json)
        assert d["seed"] == c.seed == case_seed(spec.seed, c.id)
        if spec.model == "nominal":
            assert d["model"]["file"] == NOMINAL_FROM_CASE


def test_the_smoke_sweep_is_four_cheap_ground_truth_cases(tmp_path):
    spec = load_sweep(SWEEPS / "smoke.toml")
    cases = build_cases(spec, tmp_path)
    assert [c.id for c in cases] == ["c0000", "c0001", "c0002", "c0003"]
    # a 2 x 2 grid, the first axis varying slowest
    assert [tuple(c.params.values()) for c in cases] == [(0.208, 0.0), (0.208, 15.0), (0.24, 0.0), (0.24, 15.0)]
    for c in cases:
        s = c.scenario
        assert s.measurement.source == "truth" and s.broyden.max_evaluations == 2
        assert s.field.tesla == c.params["field.tesla"] and s.field.dtheta_deg == c.params["field.dtheta_deg"]
        assert s.controllers == ("model", "broyden") and s.name == f"smoke-{c.id}"


def test_a_case_scenario_json_loads_again_from_its_case_folder(tmp_path):
    """The worker, and ``metatwin run DIR/cases/<id>/scenario.json``, load the resolved JSON; its
    model.file points at the sweep's nominal model from the case folder."""
    spec = load_sweep(SWEEPS / "smoke.toml")
    case = build_cases(spec, tmp_path)[3]
    folder = tmp_path / "cases" / case.id
    folder.mkdir(parents=True)
    (folder / "scenario.json").write_text(case.scenario_json)
    again = load_scenario(folder / "scenario.json")
    assert Path(again.model.file).resolve() == (tmp_path / "nominal" / "coupling.json").resolve()
    assert again.field == case.scenario.field and again.seed == case.seed and again.sim == case.scenario.sim


def test_grid_axes_list_and_evenly_spaced_values(tmp_path):
    f = write(tmp_path, '[[axis]]\nkey = "field.dx_mm"\nstart = -8\nstop = 8\nnum = 5\n'
                        '[[axis]]\nkey = "perturbation.cut"\nvalues = [[], ["row0.1"], ["row0.1", "col1.2"]]\n')
    spec = load_sweep(f)
    assert spec.axes[0].values == (-8.0, -4.0, 0.0, 4.0, 8.0)
    cases = build_cases(spec, tmp_path)
    assert len(cases) == 15
    assert cases[3].params == {"field.dx_mm": -4.0, "perturbation.cut": []}
    assert cases[5].scenario.perturbation.cut == ("row0.1", "col1.2")


def test_latin_hypercube_puts_one_draw_in_each_stratum_and_is_reproducible():
    axes = (Axis("pi.thickness_um", low=6.75, high=8.25), Axis("pi.young_gpa", low=2.25, high=2.75))
    a = np.array(draw(axes, 16, "lhs", seed=3))
    assert a.shape == (16, 2)
    for j, ax in enumerate(axes):
        strata = np.floor((a[:, j] - ax.low) / (ax.high - ax.low) * 16).astype(int)
        assert sorted(strata) == list(range(16))
    assert np.array_equal(a, np.array(draw(axes, 16, "lhs", seed=3)))
    assert not np.array_equal(a, np.array(draw(axes, 16, "lhs", seed=4)))
    r = np.array(draw(axes, 200, "random", seed=3))
    assert (r[:, 0] >= 6.75).all() and (r[:, 0] <= 8.25).all() and (r[:, 1] >= 2.25).all()


def test_drawn_axes_repeat_the_same_draws_at_every_grid_point(tmp_path):
    f = write(tmp_path, 'samples = 3\nsampling = "random"\n'
                        '[[axis]]\nkey = "field.tesla"\nvalues = [0.2, 0.24]\n'
                        '[[axis]]\nkey = "pi.young_gpa"\nlow = 2.25\nhigh = 2.75\n'
                        '[[axis]]\nkey = "serpentine.n_turns"\nlow = 1\nhigh = 3\ninteger = true\n')
    combos = combinations(load_sweep(f))
    assert len(combos) == 6
    assert [c["pi.young_gpa"] for c in combos[:3]] == [c["pi.young_gpa"] for c in combos[3:]]
    assert all(isinstance(c["serpentine.n_turns"], int) for c in combos)


def test_seeds_derive_from_the_sweep_seed_and_the_case_id_only(tmp_path):
    assert case_seed(0, "c0001") == case_seed(0, "c0001") != case_seed(0, "c0002") != case_seed(1, "c0002")
    f = write(tmp_path, "seed = 5\n[[axis]]\nkey = \"field.tesla\"\nvalues = [0.2, 0.22]\n")
    cases = build_cases(load_sweep(f), tmp_path)
    assert [c.seed for c in cases] == [case_seed(5, "c0000"), case_seed(5, "c0001")]
    # a seed the sweep sets itself (here an axis over the seed) wins
    f2 = write(tmp_path, '[[axis]]\nkey = "seed"\nvalues = [1, 2]\n', "s2.toml")
    assert [c.seed for c in build_cases(load_sweep(f2), tmp_path)] == [1, 2]


def test_toml_literals_read_back_as_the_values():
    import tomllib

    for v in (1, -2.5, 1e-7, True, "row1.2", ["a", "b"], [], {"noise": "off"}, 'quote"d'):
        assert tomllib.loads(f"v = {toml_literal(v)}")["v"] == v


@pytest.mark.parametrize(("body", "words"), [
    ('[[axis]]\nkey = "field.dz_mm"\nvalues = [1.0]\n', ["field.dz_mm"]),
    ('[[axis]]\nkey = "field.dx_mm"\nvalues = []\n', ["field.dx_mm", "empty axis"]),
    ('[[axis]]\nkey = "field.dx_mm"\nstart = 0\nstop = 1\nnum = 0\n', ["field.dx_mm", "empty axis"]),
    ('[[axis]]\nkey = "field.dx_mm"\nvalues = [0.0, 60.0]\n', ["c0001", "field.dx_mm", "60"]),
    ('[[axis]]\nkey = "target.shape"\nvalues = ["dome", "cube"]\n', ["target.shape", "cube"]),
    ('[[axis]]\nkey = "pi.young_gpa"\nvalues = [2.5, -1.0]\n', ["pi.young_gpa"]),
    ('[[axis]]\nkey = "field.dx_mm"\nvalues = [1.0]\nstep = 2\n', ["step"]),
    ('[[axis]]\nkey = "field.dx_mm"\nlow = 2\nhigh = 1\n', ["high"]),
    ('samples = 0\n[[axis]]\nkey = "field.dx_mm"\nlow = 1\nhigh = 2\n', ["sweep.samples"]),
    ('bogus = 1\n', ["sweep.bogus"]),
    ('metrics = ["max_abs_error", "speed"]\n', ["sweep.metrics", "speed"]),
    ('controllers = ["model", "magic"]\n', ["sweep.controllers", "magic"]),
    ('[set]\n"field.tesla" = 0.2\n[[axis]]\nkey = "field.tesla"\nvalues = [0.1]\n', ["field.tesla", "[set]"]),
    ('[set]\n"limits.max_volts" = "high"\n', ["limits.max_volts"]),
])
def test_a_bad_sweep_file_is_one_line_naming_the_key_exit_2_before_anything_runs(tmp_path, capsys, body, words):
    f = write(tmp_path, body)
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("metatwin: error:") and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()


def test_missing_base_scenario_and_bad_toml_are_one_line(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text('[sweep]\nscenario = "nowhere.toml"\n')
    with pytest.raises(ConfigError, match=r"sweep\.scenario"):
        load_sweep(f)
    f.write_text("[sweep\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_sweep(f)


def test_an_existing_folder_needs_resume_and_the_same_sweep(tmp_path):
    f = write(tmp_path, '[[axis]]\nkey = "field.tesla"\nvalues = [0.2, 0.22]\n')
    spec = load_sweep(f)
    out = tmp_path / "out"
    cases = build_cases(spec, out)
    store = Store(out)
    store.write_json(store.manifest, _manifest(spec, cases, cases[0].scenario.controllers, "local", "0", None))
    with pytest.raises(ConfigError, match="--resume"):
        run_sweep(spec, out, progress=None)
    (tmp_path / "v2").mkdir()  # the same sweep (its name is the file's stem) with one value changed
    other = load_sweep(write(tmp_path / "v2", '[[axis]]\nkey = "field.tesla"\nvalues = [0.2, 0.23]\n'))
    with pytest.raises(ConfigError, match="case c0001 differs"):
        run_sweep(other, out, resume=True, progress=None)
    with pytest.raises(ConfigError, match="--engine"):
        run_sweep(spec, tmp_path / "o2", engine="dask", progress=None)
    assert not (tmp_path / "o2").exists()


def test_the_fingerprint_follows_what_the_case_computes_from(tmp_path):
    """A case's text (name, description) or the folder it was read from does not change its
    fingerprint, so --resume finishes it; any value the case computes from does."""
    axis = '[[axis]]\nkey = "field.tesla"\nvalues = [0.2]\n'
    a = build_cases(load_sweep(write(tmp_path, axis)), tmp_path)[0]
    b = build_cases(load_sweep(write(tmp_path, '[set]\ndescription = "another text"\n' + axis, "b.toml")),
                    tmp_path)[0]
    c = build_cases(load_sweep(write(tmp_path, '[set]\n"target.amplitude" = 0.19\n' + axis, "c.toml")),
                    tmp_path)[0]
    assert a.scenario.description != b.scenario.description and a.scenario.name != b.scenario.name
    assert a.fingerprint == b.fingerprint != c.fingerprint
