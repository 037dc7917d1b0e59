"""The sweep's driver: check every case, then run the missing ones on an engine, writing each
finished case at once, and at the end the summary, the plots and the recording.

Order of :func:`run_sweep`:

1. Build and check every case (:func:`~metatwin.control.sweep.spec.build_cases`): any error is one
   line, nothing is written.
2. The folder: a new one gets ``sweep.json``; an existing one is refused unless ``resume``, and
   then only if it holds the same cases (ids and fingerprints).
3. In the nominal mode, the nominal model ``nominal/coupling.json``: identified once on the
   nominal scenario's reference twin (the base with ``[set]``, no axis value), or copied from its
   ``model.file``; a resumed sweep keeps the one it has.
4. The cases without a row (and those whose worker died every attempt) run on the engine; each
   outcome is written as it comes: the case folder, then the row
   (:class:`~metatwin.control.sweep.store.Store`).
5. ``summary.json``, ``plots/*.png`` and ``sweep.rrd`` from every row.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from metatwin.control.sweep.cases import Case, base_overrides, build_cases
from metatwin.control.sweep.engines import ENGINES, Outcome, run_local, run_ray
from metatwin.control.sweep.progress import ProgressBar
from metatwin.control.sweep.provenance import git_commit, metatwin_version
from metatwin.control.sweep.spec import SweepSpec
from metatwin.control.sweep.store import INT_METRICS, Store, param_value, row_schema
from metatwin.control.sweep.worker import CaseTask
from metatwin.core.errors import ConfigError

__all__ = ["SweepResult", "case_entries", "run_sweep"]

MANIFEST_VERSION = 1


@dataclass(frozen=True)
class SweepResult:
    """Every case's row (case order), and how many ran now, were found finished, failed."""

    folder: Path
    cases: list[Case]
    rows: dict[str, dict[str, Any]]
    ran: int
    skipped: int
    failed: int
    controllers: tuple[str, ...]
    metrics: tuple[str, ...]
    plots: list[Path]
    rrd: Path | None


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _manifest(spec: SweepSpec, cases: list[Case], controllers: tuple[str, ...], engine: str,
              version: str, commit: str | None) -> dict[str, Any]:
    return {
        "format": MANIFEST_VERSION, "name": spec.name, "description": spec.description,
        "sweep_file": str(spec.path.resolve()), "sweep_text": spec.text, "set": spec.overrides,
        "scenario": str(spec.scenario), "model": spec.model, "seed": spec.seed, "controllers": list(controllers),
        "metrics": list(spec.metrics), "axes": [{"key": a.key, "label": a.label, "values": list(a.values),
                                                   "low": a.low, "high": a.high} for a in spec.axes],
        "metatwin_version": version, "git_commit": commit, "created_utc": _now(),
        "sessions": [{"started_utc": _now(), "engine": engine, "metatwin_version": version, "git_commit": commit}],
        "cases": [{"id": c.id, "params": c.params, "seed": c.seed, "fingerprint": c.fingerprint} for c in cases],
    }


def _check_same(store: Store, old: dict[str, Any], cases: list[Case]) -> None:
    old_cases = {c["id"]: c for c in old.get("cases", [])}
    if len(old_cases) != len(cases):
        raise ConfigError(f"{store.manifest}: that sweep has {len(old_cases)} cases, this one {len(cases)}; "
                          "--resume finishes the same sweep (choose another --out for a new one)")
    for c in cases:
        o = old_cases.get(c.id)
        if o is None or o.get("fingerprint") != c.fingerprint:
            raise ConfigError(f"{store.manifest}: case {c.id} differs from this sweep's "
                              f"({', '.join(f'{k} = {v!r}' for k, v in c.params.items()) or 'the base scenario'}); "
                              "--resume finishes the same sweep (choose another --out for a new one)")


def nominal_model(spec: SweepSpec, store: Store) -> str:
    """The nominal model's file text: kept from an earlier session, copied from the nominal
    scenario's ``model.file``, or identified on its reference twin (unperturbed, the sample as
    the base scenario makes it), as ``metatwin run`` identifies it."""
    if store.nominal.is_file():
        return store.nominal.read_text()
    import numpy as np

    from metatwin.control.coupling import load_model, save_model
    from metatwin.control.plants import calibration_for, make_measure, open_twin_for, scenario_feasible_set
    from metatwin.control.run import get_model
    from metatwin.control.scenario import load_scenario
    from metatwin.core.samples import get_sample

    try:
        scn = load_scenario(spec.scenario, base_overrides(spec))
    except ConfigError as exc:
        raise ConfigError(f"{spec.path}: the nominal scenario: {exc}") from None
    store.nominal.parent.mkdir(parents=True, exist_ok=True)
    sample = get_sample(scn.sample)
    tmp = store.nominal.parent / f".coupling.json.tmp-{os.getpid()}"
    if scn.model.file:
        model = load_model(scn.model.file, sample.name)
    else:
        (store.nominal.parent / "scenario.json").write_text(json.dumps(scn.to_dict(), indent=1))
        reference = open_twin_for(scn, perturbed=False)
        try:
            cal = calibration_for(scn, "twin", store.nominal.parent) if scn.model.source == "vision" else None
            measure = make_measure(scn.model.source, scn, reference, cal)
            model = get_model(scn, reference, measure, scenario_feasible_set(scn), sample,
                              np.random.default_rng(scn.seed))
        finally:
            reference.close()
    save_model(model, tmp)
    os.replace(tmp, store.nominal)
    return store.nominal.read_text()


def _finished(row: dict[str, Any] | None, case: Case) -> bool:
    """A row that stands: done, or failed by the case itself (a worker's death runs again)."""
    return bool(row and row.get("fingerprint") == case.fingerprint
                and (row.get("status") == "done" or row.get("failure") == "error"))


def _row(case: Case, out: Outcome, engine: str, version: str, commit: str | None, controllers: tuple[str, ...],
         metrics: tuple[str, ...], kinds: dict[str, Any]) -> dict[str, Any]:
    res = out.result
    status = res.status if res is not None else "failed"
    error = res.error if res is not None else out.error
    failure = None if status == "done" else ("error" if res is not None else out.failure or "worker")
    row: dict[str, Any] = {
        "id": case.id, "index": case.index, "status": status, "error": error, "failure": failure,
        "attempts": out.attempts, "seed": case.seed, "fingerprint": case.fingerprint,
        "wall_s": res.wall_s if res is not None else None, "finished_utc": _now(), "engine": engine,
        "host": res.host if res is not None else None, "pid": res.pid if res is not None else None,
        "metatwin_version": version, "worker_version": res.version if res is not None else None,
        "git_commit": commit, "scenario": case.scenario_json,
    }
    for k, v in case.params.items():
        row[f"params.{k}"] = param_value(v, kinds[k])
    got = res.metrics if res is not None and res.metrics is not None else {}
    for c in controllers:
        for m in metrics:
            v = got.get(c, {}).get(m)
            row[f"metrics.{c}.{m}"] = None if v is None else (int(v) if m in INT_METRICS else float(v))
    return row


def _case_message(case: Case, row: dict[str, Any], controllers: tuple[str, ...]) -> str:
    params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in case.params.items())
    if row["status"] != "done":
        return f"case {case.id} ({params}) failed: {row['error']}"
    errs = ", ".join(f"{c} {100 * row[f'metrics.{c}.max_abs_error']:.2f}%" for c in controllers
                     if row.get(f"metrics.{c}.max_abs_error") is not None)
    return f"case {case.id} ({params}) done in {row['wall_s']:.0f} s" + (f": max |e| {errs} of L" if errs else "")


def case_entries(result: SweepResult) -> list[dict[str, Any]]:
    """``[{id, params, status, error, metrics}]`` of every case (``--json``); ``metrics``:
    controller -> metric -> value for a done case, None for a failed one."""
    out = []
    for c in result.cases:
        row = result.rows.get(c.id, {})
        done = row.get("status") == "done"
        metrics = {ctl: {m: row.get(f"metrics.{ctl}.{m}") for m in result.metrics}
                   for ctl in result.controllers} if done else None
        out.append({"id": c.id, "params": c.params, "status": row.get("status", "missing"),
                    "error": row.get("error"), "metrics": metrics})
    return out


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, engine: str = "local", workers: int | None = None,
              address: str = "", resume: bool = False, progress: TextIO | None = sys.stderr) -> SweepResult:
    """Run the sweep ``spec`` into ``out_dir`` (see the module doc)."""
    if engine not in ENGINES:
        raise ConfigError(f"--engine: unknown '{engine}'; choose one of: {', '.join(ENGINES)}")
    if address and engine != "ray":
        raise ConfigError("--address names a Ray cluster; allowed with --engine ray")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    store = Store(out_dir)
    cases = build_cases(spec, store.root)
    if not cases:
        raise ConfigError(f"{spec.path}: no cases")
    # a cluster schedules every case over its CPUs unless --workers caps the cases in flight
    n_workers = workers if workers is not None else (len(cases) if address else (os.cpu_count() or 1))
    controllers = cases[0].scenario.controllers
    if cases[0].scenario.sequence is not None:
        raise ConfigError(f"{spec.path}: the base scenario is a [sequence]; a sweep runs static scenarios")
    old = store.read_manifest()
    rows = store.rows()
    if (old is not None or rows) and not resume:
        raise ConfigError(f"{store.root}: holds a sweep already ({len(rows)} finished cases); --resume finishes "
                          "it, or choose another --out")
    version, commit = metatwin_version(), git_commit()
    if old is not None:
        _check_same(store, old, cases)
        store.clean()
        old.setdefault("sessions", []).append({"started_utc": _now(), "engine": engine,
                                               "metatwin_version": version, "git_commit": commit})
        store.write_json(store.manifest, old)
    else:
        store.write_json(store.manifest, _manifest(spec, cases, controllers, engine, version, commit))
    schema = row_schema({k: [c.params[k] for c in cases] for k in cases[0].params}, controllers, spec.metrics)
    kinds = {k: schema.field(f"params.{k}").type for k in cases[0].params}
    todo = [c for c in cases if not _finished(rows.get(c.id), c)]
    skipped = len(cases) - len(todo)
    bar = ProgressBar(progress, spec.name, len(cases), skipped)
    if progress is not None and skipped:
        progress.write(f"sweep {spec.name}: {skipped} of {len(cases)} cases found finished in {store.root}\n")
    ran = 0
    if todo:
        nominal = nominal_model(spec, store) if spec.model == "nominal" else None
        tasks = [CaseTask(c.id, c.scenario_json, spec.metrics, nominal) for c in todo]
        by_id = {c.id: c for c in todo}
        outcomes = (run_ray(tasks, n_workers, spec.retries, address) if engine == "ray"
                    else run_local(tasks, n_workers, spec.retries))
        bar.running = min(n_workers, len(todo))
        bar.show()
        try:
            for out in outcomes:
                case = by_id[out.task.id]
                row = _row(case, out, engine, version, commit, controllers, spec.metrics, kinds)
                if out.result is not None:
                    store.write_case(case.id, out.result.files)
                store.write_row(row, schema)
                rows[case.id] = row
                ran += 1
                bar.running = min(n_workers, len(todo) - ran)
                bar.case(_case_message(case, row, controllers), row["status"] != "done")
        except KeyboardInterrupt:
            if progress is not None:
                progress.write(f"\nsweep {spec.name}: interrupted; {bar.done} of {len(cases)} cases are written in "
                               f"{store.root} (--resume runs the rest)\n")
            raise
        finally:
            close = getattr(outcomes, "close", None)
            if close is not None:
                close()
    bar.close()
    rows = store.rows()
    failed = sum(1 for c in cases if rows.get(c.id, {}).get("status") != "done")
    from metatwin.control.sweep.report import write_report

    plots, rrd = write_report(store, spec, cases, rows, controllers)
    result = SweepResult(store.root, cases, rows, ran, skipped, failed, controllers, spec.metrics, plots, rrd)
    store.write_json(store.root / "summary.json", {"name": spec.name, "cases": case_entries(result), "ran": ran,
                                                   "skipped": skipped, "failed": failed,
                                                   "plots": [str(p) for p in plots],
                                                   "rrd": str(rrd) if rrd else None})
    return result
