"""``shsts-rt hil campaign SPEC --out DIR``: a Monte Carlo of scenarios × controllers × plant draws × seeds.

Every run is one HIL scenario (its runs and checks, :mod:`shsts_rt.hil.runner`) executed in-process with
the draw's plant parameters written into the scenario's ``plant:`` overrides and the run's seed as the
scenario's noise seed. The checks are the scenario's own, so a campaign over ``hil/scenarios/robustness``
scores exactly what the robustness rows of ``hil bench`` score, on plants drawn from the ranges.

Spec (YAML, validated with :mod:`shsts_rt.configutil`: every problem listed with its key path)::

    name: robustness                  # default: the file stem
    title: "..."
    scenarios: [robustness/nominal]   # scenario files: relative to the spec's folder, else to
                                      # hil/scenarios; ".yaml" optional
    controllers: [nsmpc, pi]
    draws: 200                        # plant draws (each one used with every scenario x controller x seed)
    draw_seed: 2026                   # the draws' random stream: draw i is the same in a 50- or 200-draw
                                      # campaign (numpy Generator seeded [draw_seed, i, crc32(key)])
    seeds: [1]                        # plant noise seeds (the scenario's `seed` is replaced)
    seed_per_draw: false              # true: draw i runs seed s as noise seed s * 100000 + i (its own
                                      # noise), not the one realisation every draw shares
    ranges:                           # uniform draws, low <= high
      fuel.gain_scale: {low: 0.7, high: 1.5}          # a plant parameter (dotted, config/plant.yaml)
      noise_scale: {low: 1.0, high: 2.0,              # a factor on plant parameters (their value in the
                    scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}   # scenario)
    min_pass_rate: {nsmpc: 0.97}      # optional targets: exit 1 when a controller's pass rate is below

Draws go into the scenario's ``plant`` overrides (replacing the scenario's own value of that key); a
run's own ``plant`` overrides (Fig. 4's a1 variants) are applied on top and still win.

Outputs in DIR: ``runs/<scenario>--<controller>--d<draw>--s<seed>.json`` (one per run, written as it
completes; a rerun with the same DIR skips every run whose file exists with the same draw, so an
interrupted campaign resumes), ``campaign.json`` (the spec, every run's draw, pass/fail, checks and
figures, the timing of this invocation), ``campaign.md`` (pass rate per controller and scenario, pass
rate and worst run per check, quantiles of every checked figure, parameter influence) and
``failures.png`` (pass/fail over the two parameters most correlated with failing).

Execution: in a process pool (``--workers N``, default the CPU count; 1 runs inline), or on a Dask
cluster with ``--scheduler ADDRESS`` (``pip install '.[campaign]'``); both go through :func:`run_tasks`.

Exit code: 0 when every run completed and every ``min_pass_rate`` target is met, 1 otherwise, 2 on a bad
spec (nothing run).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import configutil
from ..configutil import ConfigError, Problem, rng
from . import outputs
from .scenario import DEFAULT_SCENARIO_DIR, Scenario, load_scenario

DEFAULT_CAMPAIGN_DIR = DEFAULT_SCENARIO_DIR.parent / "campaigns"

Progress = Callable[[int, int], None]


# --- spec -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamRange:
    """A uniform draw in [low, high]: the value of a plant parameter, or (``scales``) a factor on the
    scenario's value of each listed plant parameter."""

    low: float
    high: float
    scales: tuple[str, ...] = ()

    def check(self) -> list[tuple[str, str]]:
        return [("high", f"must be >= low ({self.low:g})")] if self.high < self.low else []


SEED_STRIDE = 100_000  # seed_per_draw: draw i of seed s runs noise seed s * SEED_STRIDE + i


@dataclass(frozen=True)
class CampaignSpec:
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...] = ("nsmpc",)
    draws: int = field(default=200, metadata=rng(ge=1, le=1_000_000))
    seeds: tuple[int, ...] = (1,)
    draw_seed: int = field(default=0, metadata=rng(ge=0))
    # Decision, measured (docs/control.md "The noise seed is common to every draw"): with one seed every
    # plant sees the same normalised noise sequence, so the noise at the rich upset's critical ticks is one
    # sample for the whole campaign (robustness.yaml, PI rich-tick failures: 8 of 200 with seed 1, 27 with
    # seed 2); per draw, each plant gets its own
    seed_per_draw: bool = False
    ranges: dict[str, ParamRange] = field(default_factory=dict)
    min_pass_rate: dict[str, float] = field(default_factory=dict)
    name: str = ""
    title: str = ""

    def check(self) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        for key in ("scenarios", "controllers", "seeds"):
            values = getattr(self, key)
            if not values:
                out.append((key, "must have at least one entry"))
            for i, v in enumerate(values):
                if values.index(v) != i:
                    out.append((f"{key}[{i}]", f"duplicate entry {v!r}"))
        if self.seed_per_draw and self.draws > SEED_STRIDE:
            out.append(("draws", f"must be <= {SEED_STRIDE} with seed_per_draw (one noise seed per draw)"))
        for c, rate in self.min_pass_rate.items():
            if c not in self.controllers:
                out.append((f"min_pass_rate.{c}", "is not one of the campaign's controllers"))
            if not 0.0 <= rate <= 1.0:
                out.append((f"min_pass_rate.{c}", f"must be a fraction in [0, 1], got {rate!r}"))
        return out


@dataclass(frozen=True)
class Campaign:
    """A validated spec with its scenarios resolved and loaded."""

    spec: CampaignSpec
    scenarios: tuple[Scenario, ...]
    source: str


def resolve_scenario(entry: str, spec_dir: Path) -> Path | None:
    """A spec's scenario entry as a file: relative to the spec's folder, then to hil/scenarios."""
    names = [entry] if entry.endswith((".yaml", ".yml")) else [entry + ".yaml", entry]
    for base in (spec_dir, DEFAULT_SCENARIO_DIR):
        for n in names:
            p = Path(n) if Path(n).is_absolute() else base / n
            if p.is_file():
                return p
    return None


def load_campaign(path: str | Path) -> Campaign:
    """Load and validate a campaign spec; raise :class:`ConfigError` listing every problem at once, each
    with its key path (``draws: must be >= 1``, ``ranges.fuel.gain_scal: no numeric plant parameter``,
    ``scenarios[1]: no such scenario``, ``controllers[0]: unknown controller``)."""
    p = Path(path)
    data = configutil.load_yaml(p)
    raw = {} if data is None else data
    problems: list[Problem] = []
    spec: CampaignSpec | None = None
    try:
        spec = configutil.build(CampaignSpec, raw, source=str(p))
    except ConfigError as exc:
        problems += exc.problems
    scenarios, more = _cross_problems(raw if isinstance(raw, dict) else {}, p.parent)
    problems += more
    if problems or spec is None:
        raise ConfigError(problems, str(p))
    spec = dataclasses.replace(spec, name=spec.name or p.stem)
    return Campaign(spec=spec, scenarios=tuple(scenarios), source=str(p))


def _str_list(v: Any) -> list[tuple[int, str]]:
    return [(i, x) for i, x in enumerate(v) if isinstance(x, str)] if isinstance(v, list) else []


def _cross_problems(raw: dict[str, Any], spec_dir: Path) -> tuple[list[Scenario], list[Problem]]:
    """What the dataclass cannot see: controller names, the scenario files, the plant parameters the
    ranges name (checked on the raw mapping, so they are listed together with the field problems)."""
    from ..control.config import CONTROLLER_NAMES
    from ..sim.plant.config import load_plant_config

    problems: list[Problem] = []
    for i, c in _str_list(raw.get("controllers")):
        if c not in CONTROLLER_NAMES:
            problems.append(
                Problem(
                    f"controllers[{i}]", f"unknown controller {c!r} (known: {', '.join(CONTROLLER_NAMES)})"
                )
            )
    scenarios: list[Scenario] = []
    for i, entry in _str_list(raw.get("scenarios")):
        sp = resolve_scenario(entry, spec_dir)
        if sp is None:
            problems.append(
                Problem(
                    f"scenarios[{i}]",
                    f"no such scenario {entry!r} (looked in {spec_dir} and {DEFAULT_SCENARIO_DIR})",
                )
            )
            continue
        try:
            sc = load_scenario(sp)
        except ConfigError as exc:
            problems += [Problem(f"scenarios[{i}]", f"{sp}: {x}") for x in exc.problems]
            continue
        if sc.faults:
            problems.append(Problem(f"scenarios[{i}]", f"{sc.name} has faults: campaigns run in-process"))
        if sc.name in [s.name for s in scenarios]:
            problems.append(Problem(f"scenarios[{i}]", f"a second scenario named {sc.name!r}"))
        scenarios.append(sc)
    base = load_plant_config()
    ranges = raw.get("ranges")
    for key, r in ranges.items() if isinstance(ranges, dict) else []:
        where = f"ranges.{key}"
        if not isinstance(r, dict):
            continue  # reported by the dataclass
        if r.get("scales"):
            for j, target in _str_list(r.get("scales")):
                v = _get_path(base, target)
                if not isinstance(v, int | float) or isinstance(v, bool):
                    problems.append(Problem(f"{where}.scales[{j}]", f"no numeric plant parameter {target!r}"))
            continue
        v = _get_path(base, str(key))
        if not isinstance(v, int | float) or isinstance(v, bool):
            problems.append(
                Problem(where, f"no numeric plant parameter {key!r} (give `scales:` for a derived factor)")
            )
            continue
        for bound in ("low", "high"):
            value = r.get(bound)
            if not isinstance(value, int | float) or isinstance(value, bool):
                continue  # reported by the dataclass
            try:
                configutil.replace_path(base, str(key), value)
            except ConfigError as exc:
                problems += [Problem(f"{where}.{bound}", x.message) for x in exc.problems]
    return scenarios, problems


_MISSING = object()


def _get_path(obj: Any, dotted: str) -> Any:
    for k in dotted.split("."):
        if not dataclasses.is_dataclass(obj) or not hasattr(obj, k):
            return _MISSING
        obj = getattr(obj, k)
    return obj


# --- draws and tasks ------------------------------------------------------------------------------------
def draw_params(spec: CampaignSpec, index: int) -> dict[str, float]:
    """Draw ``index``: every range drawn from its own stream (adding a range leaves the others alone,
    and draw i is the same whatever the number of draws)."""
    out = {}
    for key in sorted(spec.ranges):
        r = spec.ranges[key]
        g = np.random.default_rng([spec.draw_seed, index, zlib.crc32(key.encode())])
        out[key] = float(g.uniform(r.low, r.high))
    return out


def plant_overrides(spec: CampaignSpec, sc: Scenario, params: Mapping[str, float]) -> dict[str, Any]:
    """The draw as dotted plant overrides of ``sc`` (a ``scales`` range multiplies the scenario's value)."""
    out: dict[str, Any] = {}
    scaled = [k for k in params if spec.ranges[k].scales]
    base = None
    if scaled:
        from . import build

        base = build.plant_config_for(sc, dataclasses.replace(sc.runs[0], plant={}))
    for key, value in params.items():
        r = spec.ranges[key]
        if r.scales:
            for target in r.scales:
                out[target] = float(_get_path(base, target)) * value
        else:
            out[key] = value
    return out


def run_id(scenario: str, controller: str, draw: int | None, seed: int) -> str:
    d = "nominal" if draw is None else f"d{draw:04d}"
    return f"{scenario}--{controller}--{d}--s{seed}"


def make_task(
    sc: Scenario,
    controller: str,
    seed: int,
    *,
    draw: int | None = None,
    params: Mapping[str, float] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One run as a plain (picklable) dict: the scenario file, the controller, the seed, the draw."""
    return {
        "id": run_id(sc.name, controller, draw, seed),
        "scenario": sc.name,
        "scenario_path": sc.source,
        "controller": controller,
        "draw": draw,
        "seed": seed,
        "params": dict(params or {}),
        "overrides": dict(overrides or {}),
    }


def noise_seed(spec: CampaignSpec, seed: int, draw: int) -> int:
    """The run's noise seed: the spec's seed, or with ``seed_per_draw`` one of its own per draw."""
    return seed * SEED_STRIDE + draw if spec.seed_per_draw else seed


def campaign_tasks(c: Campaign) -> list[dict[str, Any]]:
    spec = c.spec
    tasks = []
    for i in range(spec.draws):
        params = draw_params(spec, i)
        for sc in c.scenarios:
            ov = plant_overrides(spec, sc, params)
            for ctl in spec.controllers:
                for seed in spec.seeds:
                    s = noise_seed(spec, seed, i)
                    tasks.append(make_task(sc, ctl, s, draw=i, params=params, overrides=ov))
    return tasks


@functools.lru_cache(maxsize=64)
def _scenario(path: str) -> Scenario:
    return load_scenario(path, validate_overrides=False)


def scenario_for(task: Mapping[str, Any]) -> Scenario:
    """The task's scenario with its seed and the draw's plant overrides applied."""
    sc = _scenario(task["scenario_path"])
    out = dataclasses.replace(sc, seed=int(task["seed"]), plant={**sc.plant, **task["overrides"]})
    object.__setattr__(out, "source", sc.source)
    return out


def execute(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one task in-process (a pool worker, a Dask worker or inline); never raises: a run that could
    not be run is a record with ``error`` and ``passed: false``."""
    from . import runner

    t0 = time.perf_counter()
    rec: dict[str, Any] = {k: task[k] for k in ("id", "scenario", "controller", "draw", "seed", "params")}
    rec["overrides"] = task["overrides"]
    try:
        res = runner.run_scenario(scenario_for(task), task["controller"], inprocess=True)
    except Exception as exc:  # a refused setpoint, a bad override value, a controller crash
        rec.update(passed=False, error=f"{type(exc).__name__}: {exc}", checks=[], figures={}, ticks=0)
    else:
        rec.update(
            passed=res.passed,
            error=None,
            checks=res.checks,
            figures={
                r.run.name: {
                    "controller": r.controller,
                    "channels": r.figures["channels"],
                    "coordination": r.figures["coordination"],
                    "robustness": r.figures.get("robustness"),
                    "events": len(r.events),
                }
                for r in res.runs
            },
            ticks=res.ticks,
        )
    rec["wall_s"] = time.perf_counter() - t0
    return outputs.clean(rec)  # type: ignore[no-any-return]


def parse_controllers(text: str) -> tuple[tuple[str, ...], str | None]:
    """``--controllers a,b`` -> (the names, None), or ((), what is wrong) for an unknown name or none."""
    from ..control.config import CONTROLLER_NAMES

    names = tuple(x.strip() for x in text.split(",") if x.strip())
    unknown = [n for n in names if n not in CONTROLLER_NAMES]
    if unknown or not names:
        given = ", ".join(unknown) or "(none given)"
        return (), f"unknown controller(s) {given} (known: {', '.join(CONTROLLER_NAMES)})"
    return names, None


def run_tasks(
    tasks: Sequence[Mapping[str, Any]],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    fn: Callable[[Mapping[str, Any]], dict[str, Any]] | None = None,
) -> Iterator[dict[str, Any]]:
    """Execute tasks and yield their records as they complete: inline (workers 1), in a process pool,
    or on the Dask cluster at ``scheduler`` (an address, e.g. tcp://host:8786, or a LocalCluster's).
    ``fn`` (a module-level function, default :func:`execute`) runs one task (``hil pulses`` has its own)."""
    execute_one = execute if fn is None else fn
    if not tasks:
        return
    if scheduler is not None:
        try:
            from distributed import Client
            from distributed import as_completed as dask_completed
        except ImportError as exc:
            raise RuntimeError("--scheduler needs dask.distributed: pip install '.[campaign]'") from exc
        with Client(scheduler) as client:
            futures = client.map(execute_one, list(tasks), pure=False)
            for f in dask_completed(futures):
                yield f.result()
        return
    if workers <= 1:
        for t in tasks:
            yield execute_one(t)
        return
    import concurrent.futures as cf

    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        futs = [pool.submit(execute_one, t) for t in tasks]
        for f in cf.as_completed(futs):
            yield f.result()


# --- running a campaign ---------------------------------------------------------------------------------
def _run_file(out: Path, task_id: str) -> Path:
    return out / "runs" / f"{task_id}.json"


def _existing(out: Path, task: Mapping[str, Any]) -> dict[str, Any] | None:
    """The run's record from an earlier invocation, when it is there, readable and of the same draw."""
    p = _run_file(out, task["id"])
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    same = (
        isinstance(rec, dict)
        and rec.get("params") == outputs.clean(task["params"])
        and rec.get("overrides") == outputs.clean(task["overrides"])
        and rec.get("seed") == task["seed"]
    )
    return rec if same else None


def execute_all(
    tasks: Sequence[Mapping[str, Any]],
    out: Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: Progress | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every task not already in ``out/runs``; write each record as it completes. Returns all
    records (in task order) and the timing of what ran now."""
    records: dict[str, dict[str, Any]] = {}
    todo = []
    for t in tasks:
        rec = _existing(out, t)
        if rec is not None:
            records[t["id"]] = rec
        else:
            todo.append(t)
    total = len(tasks)
    done = len(records)
    if progress is not None:
        progress(done, total)
    t0 = time.perf_counter()
    for rec in run_tasks(todo, workers=workers, scheduler=scheduler):
        outputs.write_json(_run_file(out, rec["id"]), rec)
        records[rec["id"]] = rec
        done += 1
        if progress is not None:
            progress(done, total)
    wall = time.perf_counter() - t0
    timing = {
        "workers": workers if scheduler is None else None,
        "scheduler": scheduler,
        "runs_total": total,
        "runs_executed": len(todo),
        "runs_skipped": total - len(todo),
        "wall_s": wall,
        "runs_per_s": len(todo) / wall if todo and wall > 0 else None,
    }
    return [records[t["id"]] for t in tasks], timing


def run_campaign(
    c: Campaign,
    out_dir: str | Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    plots_on: bool = True,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run (or resume) a campaign and write campaign.json, campaign.md and failures.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = campaign_tasks(c)
    records, timing = execute_all(tasks, out, workers=workers, scheduler=scheduler, progress=progress)
    summary = summarise(records, c.spec)
    doc = {
        "generated_by": "shsts-rt hil campaign",
        "spec": configutil.to_dict(c.spec),
        "spec_file": c.source,
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "timing": timing,
        "summary": summary,
        "runs": records,
    }
    outputs.write_json(out / "campaign.json", doc)
    png = None
    if plots_on:
        png = plot_failures(records, c.spec, out / "failures.png", summary["influence"])
    (out / "campaign.md").write_text(campaign_markdown(doc, png), encoding="utf-8")
    return doc


# --- summaries ------------------------------------------------------------------------------------------
QUANTILES = (0.0, 0.05, 0.5, 0.95, 1.0)


def _margin(check: Mapping[str, Any]) -> float:
    """How far a check's value is on the failing side of its limit, as a fraction of the limit (absolute
    for a zero limit; positive: failed; an undefined value: +inf). The worst run of a check has the
    largest margin."""
    v = check.get("value")
    if v is None:
        return math.inf
    m = -math.inf
    for lim, sign in ((check.get("limit"), 1.0), (check.get("min_limit"), -1.0)):
        if lim is not None:
            lim = float(lim)
            # relative to the limit where it has a size (a limit taken from another run varies per run)
            m = max(m, sign * (float(v) - lim) / (abs(lim) if lim != 0 else 1.0))
    return m


def spread(values: Iterable[float | None]) -> dict[str, float | int | None]:
    """min / median / max (and p5, p95, the number undefined) of a figure over runs."""
    items = list(values)
    vals = [float(v) for v in items if v is not None and math.isfinite(float(v))]
    n_none = len(items) - len(vals)
    if not vals:
        return {
            "n": 0,
            "undefined": n_none,
            "min": None,
            "p5": None,
            "median": None,
            "p95": None,
            "max": None,
        }
    q = np.quantile(np.array(vals), QUANTILES)
    return {
        "n": len(vals),
        "undefined": n_none,
        "min": float(q[0]),
        "p5": float(q[1]),
        "median": float(q[2]),
        "p95": float(q[3]),
        "max": float(q[4]),
    }


def check_stats(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per check name: pass rate, the worst run, the spread of its value (records of one controller)."""
    by_name: dict[str, list[tuple[Mapping[str, Any], Mapping[str, Any]]]] = {}
    # in run-id order, not completion order: among runs with the same margin the worst is then always the
    # first id (the bench's seed runs finish in pool order; a tie otherwise named a different seed per run)
    for rec in sorted(records, key=lambda r: str(r.get("id"))):
        for ch in rec.get("checks") or []:
            by_name.setdefault(ch["name"], []).append((rec, ch))
    out = {}
    for name, items in by_name.items():
        worst_rec, worst = max(items, key=lambda rc: _margin(rc[1]))
        out[name] = {
            "runs": len(items),
            "passed": sum(1 for _, ch in items if ch["passed"]),
            "pass_rate": sum(1 for _, ch in items if ch["passed"]) / len(items),
            "worst": {
                "id": worst_rec["id"],
                "value": worst.get("value"),
                "limit": worst.get("limit"),
                "min_limit": worst.get("min_limit"),
                "passed": worst["passed"],
                "params": worst_rec.get("params", {}),
            },
            "spread": spread([ch.get("value") for _, ch in items]),
        }
    return out


def influence(records: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> dict[str, float | None]:
    """|Spearman rank correlation| between each drawn parameter and the number of failed checks of a run
    (None where either is constant: nothing to tell)."""
    from scipy.stats import spearmanr

    if len(records) < 3:
        return {k: None for k in keys}
    sev = np.array([_severity(r) for r in records], dtype=float)
    out: dict[str, float | None] = {}
    for k in keys:
        x = np.array([float(r["params"].get(k, math.nan)) for r in records])
        if np.ptp(sev) == 0 or not np.all(np.isfinite(x)) or np.ptp(x) == 0:
            out[k] = None
            continue
        rho = spearmanr(x, sev).statistic
        out[k] = None if not math.isfinite(float(rho)) else abs(float(rho))
    return out


def _severity(rec: Mapping[str, Any]) -> int:
    if rec.get("error"):
        return 1 + len(rec.get("checks") or []) + 1
    return sum(1 for ch in rec.get("checks") or [] if not ch["passed"])


def top_two(infl: Mapping[str, float | None], keys: Sequence[str]) -> list[str]:
    ranked = sorted(keys, key=lambda k: -(infl.get(k) or 0.0))
    return ranked[:2]


def summarise(records: Sequence[Mapping[str, Any]], spec: CampaignSpec) -> dict[str, Any]:
    keys = sorted(spec.ranges)
    per_controller: dict[str, Any] = {}
    for ctl in spec.controllers:
        recs = [r for r in records if r["controller"] == ctl]
        per_scenario = {}
        for name in sorted({r["scenario"] for r in recs}):
            rs = [r for r in recs if r["scenario"] == name]
            per_scenario[name] = {
                "runs": len(rs),
                "passed": sum(1 for r in rs if r["passed"]),
                "pass_rate": sum(1 for r in rs if r["passed"]) / len(rs),
            }
        n = len(recs)
        ok = sum(1 for r in recs if r["passed"])
        per_controller[ctl] = {
            "runs": n,
            "passed": ok,
            "pass_rate": ok / n if n else None,
            "errors": sum(1 for r in recs if r.get("error")),
            "scenarios": per_scenario,
            "checks": check_stats(recs),
            "influence": influence(recs, keys),
            "target": spec.min_pass_rate.get(ctl),
            "target_met": None
            if ctl not in spec.min_pass_rate or not n
            else ok / n >= spec.min_pass_rate[ctl],
        }
    pooled = influence(records, keys)
    return {"controllers": per_controller, "influence": pooled, "parameters": keys}


# --- outputs --------------------------------------------------------------------------------------------
def _f(v: Any) -> str:
    if v is None:
        return "–"
    v = float(v)
    if v == 0:
        return "0"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _params_text(params: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} {float(v):.3g}" for k, v in sorted(params.items()))


def campaign_markdown(doc: Mapping[str, Any], png: Path | None) -> str:
    spec = doc["spec"]
    summ = doc["summary"]
    tm = doc["timing"]
    lines = [
        f"# HIL campaign `{spec['name']}`" + (f": {spec['title']}" if spec.get("title") else ""),
        "",
        f"Generated by `shsts-rt hil campaign {doc['spec_file']}` "
        f"(Python {doc['python']}, {doc['machine']}). "
        f"{spec['draws']} plant draws (draw seed {spec['draw_seed']}) × scenarios "
        f"{', '.join('`' + s + '`' for s in spec['scenarios'])} "
        f"× controllers {', '.join(spec['controllers'])} "
        f"× seeds {', '.join(str(s) for s in spec['seeds'])}"
        f"{f' (per draw: noise seed s × {SEED_STRIDE} + draw)' if spec.get('seed_per_draw') else ''}"
        f": {tm['runs_total']} runs, in-process lockstep. "
        "Every figure below is computed from the runs' records (`campaign.json`, `runs/*.json`).",
        "",
        "Ranges (uniform):",
        "",
        "| parameter | low | high | scales |",
        "|---|---|---|---|",
    ]
    for k, r in sorted(spec["ranges"].items()):
        lines.append(f"| `{k}` | {r['low']:g} | {r['high']:g} | {', '.join(r['scales']) or '–'} |")
    lines += [
        "",
        "## Pass rate per controller",
        "",
        "| controller | runs | passed | pass rate | errors | target |",
        "|---|---|---|---|---|---|",
    ]
    for ctl, s in summ["controllers"].items():
        rate = "–" if s["pass_rate"] is None else f"{100 * s['pass_rate']:.1f} %"
        target = (
            "–"
            if s["target"] is None
            else f"≥ {100 * s['target']:.0f} %: {'met' if s['target_met'] else '**missed**'}"
        )
        lines.append(f"| {ctl} | {s['runs']} | {s['passed']} | {rate} | {s['errors']} | {target} |")
    scen = sorted({n for s in summ["controllers"].values() for n in s["scenarios"]})
    if len(scen) > 1:
        ctls = list(summ["controllers"])
        lines += [
            "",
            "Per scenario:",
            "",
            "| scenario | " + " | ".join(ctls) + " |",
            "|---|" + "---|" * len(ctls),
        ]
        for n in scen:
            cells = []
            for c in ctls:
                x = summ["controllers"][c]["scenarios"].get(n)
                cells.append("–" if x is None else f"{x['passed']}/{x['runs']}")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    for ctl, s in summ["controllers"].items():
        lines += [
            "",
            f"## {ctl}: checks, worst run, quantiles",
            "",
            "| check | pass rate | min | p5 | median | p95 | max | undefined | worst run "
            "| its value (limit) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, cs in s["checks"].items():
            sp = cs["spread"]
            w = cs["worst"]
            lim = []
            if w.get("min_limit") is not None:
                lim.append(f"≥ {_f(w['min_limit'])}")
            if w.get("limit") is not None:
                lim.append(f"≤ {_f(w['limit'])}")
            lines.append(
                f"| {name} | {100 * cs['pass_rate']:.1f} % | {_f(sp['min'])} | {_f(sp['p5'])} | "
                f"{_f(sp['median'])} | {_f(sp['p95'])} | {_f(sp['max'])} | {sp['undefined'] or 0} | "
                f"`{w['id']}` ({_params_text(w['params'])}) | {_f(w['value'])} ({' and '.join(lim) or '–'}) |"
            )
        infl = s["influence"]
        if infl:
            ranked = sorted(infl.items(), key=lambda kv: -(kv[1] or 0.0))
            lines += [
                "",
                "Parameter influence (|Spearman ρ| between the parameter and the number of failed checks): "
                + ", ".join(f"`{k}` {_f(v)}" for k, v in ranked),
            ]
        errs = [r for r in doc["runs"] if r["controller"] == ctl and r.get("error")]
        if errs:
            lines += [
                "",
                f"Runs that could not be run ({len(errs)}): "
                + "; ".join(f"`{r['id']}`: {r['error']}" for r in errs[:10]),
            ]
    lines += ["", "## Failures over the two most influential parameters", ""]
    if png is not None:
        lines.append(f"![failures]({png.name})")
    else:
        lines.append("(no plot: matplotlib is not installed, or --no-plots)")
    rps = tm.get("runs_per_s")
    lines += [
        "",
        "## Timing (this invocation)",
        "",
        f"{tm['runs_executed']} runs executed, {tm['runs_skipped']} already in the folder (resumed), "
        f"{tm['wall_s']:.1f} s wall"
        + (f", {rps:.2f} runs/s" if rps else "")
        + (
            f" with {tm['workers']} worker(s)"
            if tm.get("workers")
            else f" on the Dask cluster {tm.get('scheduler')}"
        )
        + ".",
    ]
    return "\n".join(lines) + "\n"


def plot_failures(
    records: Sequence[Mapping[str, Any]], spec: CampaignSpec, path: Path, infl: Mapping[str, float | None]
) -> Path | None:
    """Pass (dot) / fail (cross) of every run over the two parameters most correlated with failing,
    one panel per controller."""
    from . import plots

    keys = sorted(spec.ranges)
    if not plots.available() or not records or not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = top_two(infl, keys)
    ctls = list(spec.controllers)
    fig, axes = plt.subplots(1, len(ctls), figsize=(5.2 * len(ctls), 4.4), squeeze=False)
    for ax, ctl in zip(axes[0], ctls, strict=True):
        recs = [r for r in records if r["controller"] == ctl]
        x = np.array([float(r["params"][xy[0]]) for r in recs])
        y = np.array([float(r["params"][xy[1]]) for r in recs]) if len(xy) > 1 else np.zeros(len(recs))
        fail = np.array([not r["passed"] for r in recs], dtype=bool)
        sev = np.array([_severity(r) for r in recs], dtype=float)
        ax.scatter(x[~fail], y[~fail], s=18, c="tab:green", marker="o", label=f"pass ({int((~fail).sum())})")
        sc_ = ax.scatter(
            x[fail],
            y[fail],
            s=34,
            c=sev[fail],
            cmap="autumn_r",
            vmin=0,
            vmax=max(1.0, float(sev.max())),
            marker="x",
            label=f"fail ({int(fail.sum())})",
        )
        if fail.any():
            fig.colorbar(sc_, ax=ax, label="failed checks")
        for k, set_lim in ((xy[0], ax.set_xlim), (xy[1] if len(xy) > 1 else None, ax.set_ylim)):
            if k is not None:
                r = spec.ranges[k]
                pad = 0.03 * (r.high - r.low) or 0.01
                set_lim(r.low - pad, r.high + pad)  # the whole drawn range, not just where runs fell
        rate = 100.0 * (~fail).sum() / len(recs) if recs else 0.0
        ax.set_title(f"{ctl}: {rate:.0f} % of {len(recs)} runs pass")
        ax.set_xlabel(f"{xy[0]} (|ρ| {_f(infl.get(xy[0]))})")
        ax.set_ylabel(f"{xy[1]} (|ρ| {_f(infl.get(xy[1]))})" if len(xy) > 1 else "")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"campaign {spec.name}: failures over the two most influential parameters", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- CLI ------------------------------------------------------------------------------------------------
def progress_bar(label: str = "campaign", stream: Any = None) -> Progress:
    """A one-line progress bar on a terminal (runs done, runs/s, ETA); a line per 10 % otherwise."""
    out = stream if stream is not None else sys.stderr
    tty = hasattr(out, "isatty") and out.isatty()
    t0 = time.perf_counter()
    first: list[int] = []
    last_decile = [-1]

    def show(done: int, total: int) -> None:
        if not first:
            first.append(done)
        ran = done - first[0]
        el = time.perf_counter() - t0
        rate = ran / el if el > 0 and ran else 0.0
        eta = (total - done) / rate if rate > 0 else math.nan
        if tty:
            width = 30
            filled = int(width * done / total) if total else width
            eta_s = f"ETA {eta:.0f} s" if math.isfinite(eta) else ""
            print(
                f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} runs  "
                f"{rate:.2f} runs/s  {eta_s}   ",
                end="" if done < total else "\n",
                file=out,
                flush=True,
            )
        else:
            dec = int(10 * done / total) if total else 10
            if dec != last_decile[0]:
                last_decile[0] = dec
                print(f"{label}: {done}/{total} runs", file=out, flush=True)

    return show


def _overridden(c: Campaign, draws: int | None, controllers: str | None) -> Campaign | None:
    """``--draws N`` (the first N draws of the spec's stream) and ``--controllers a,b``."""
    spec = c.spec
    if draws is not None:
        spec = dataclasses.replace(spec, draws=draws)
    if controllers is not None:
        names, problem = parse_controllers(controllers)
        if problem is not None:
            print(f"--controllers: {problem}", file=sys.stderr)
            return None
        targets = {k: v for k, v in spec.min_pass_rate.items() if k in names}
        spec = dataclasses.replace(spec, controllers=names, min_pass_rate=targets)
    return dataclasses.replace(c, spec=spec)


def campaign_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil campaign SPEC --out DIR [--workers N] [--scheduler ADDRESS] [--draws N]
    [--controllers a,b] [--no-plots]``."""
    try:
        c = load_campaign(ns.spec)
    except ConfigError as exc:
        return exc.report()
    over = _overridden(c, getattr(ns, "draws", None), getattr(ns, "controllers", None))
    if over is None:
        return 2
    c = over
    workers = ns.workers if ns.workers is not None else (os.cpu_count() or 1)
    try:
        doc = run_campaign(
            c,
            ns.out,
            workers=workers,
            scheduler=ns.scheduler,
            plots_on=not ns.no_plots,
            progress=progress_bar(c.spec.name),
        )
    except RuntimeError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    summ = doc["summary"]["controllers"]
    for ctl, s in summ.items():
        rate = "–" if s["pass_rate"] is None else f"{100 * s['pass_rate']:.1f} %"
        target = (
            ""
            if s["target"] is None
            else f" (target {100 * s['target']:.0f} %: {'met' if s['target_met'] else 'MISSED'})"
        )
        print(f"{ctl:<13} {s['passed']}/{s['runs']} runs passed: {rate}{target}")
    tm = doc["timing"]
    if tm["runs_per_s"]:
        print(
            f"{tm['runs_executed']} runs in {tm['wall_s']:.1f} s ({tm['runs_per_s']:.2f} runs/s), "
            f"{tm['runs_skipped']} resumed"
        )
    print(f"results in {Path(ns.out)}/ (campaign.md, campaign.json, failures.png)")
    errors = any(s["errors"] for s in summ.values())
    missed = any(s["target_met"] is False for s in summ.values())
    return 1 if errors or missed else 0


__all__ = [
    "Campaign",
    "CampaignSpec",
    "ParamRange",
    "campaign_cli",
    "draw_params",
    "execute",
    "load_campaign",
    "make_task",
    "run_campaign",
    "run_tasks",
    "summarise",
]
