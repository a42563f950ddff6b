"""Issue 14's targets as one markdown table, printed from a ``hil bench`` bench.json (NSMPC beside every
baseline): the README's "Controllers" table is this output, nothing typed in.

    .venv/bin/python -m shsts_rt.hil.targets out/bench/bench.json

A figure a bench.json does not hold (a scenario or a run left out) prints ``n/a``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

CONTROLLERS = ("nsmpc", "lmpc", "smith_pi", "pi", "ratio")
NOISY = ("fig10_fuel_step_experiment", "fig11_air_step_experiment", "fig12_coordinated_experiment")

Row = Mapping[str, Any]


def _fmt(v: Any) -> str:
    return "n/a" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))


def targets_table(rows: Sequence[Row], controllers: Sequence[str] = CONTROLLERS) -> str:
    """The markdown table (header, separator, one line per figure)."""

    def row(scenario: str, ctl: str) -> Row:
        return next(r for r in rows if r["scenario"] == scenario and r["controller"] == ctl)

    def run(scenario: str, ctl: str, name: str) -> Row:
        return row(scenario, ctl)["runs"][name]

    def seeds(scenario: str, ctl: str) -> str:
        s = row(scenario, ctl)["seeds"]
        return f"{s['passed']}/{s['runs']}"

    rob = sorted({r["scenario"] for r in rows if not str(r["scenario"]).startswith("fig")})

    def rob_rows(ctl: str) -> list[Row]:
        return [r for r in rows if r["scenario"] in rob and r["controller"] == ctl]

    def fig7(ctl: str) -> Mapping[str, Any]:
        return run("fig7_air_disturbance", ctl, "coordinated")["coordination"]

    def fig7_air(ctl: str) -> Any:
        return run("fig7_air_disturbance", ctl, "coordinated")["channels"]["air"]["disturbance_recovery_s"]

    def rob_seeds(ctl: str) -> str:
        rs = rob_rows(ctl)
        return f"{sum(r['seeds']['passed'] for r in rs)}/{sum(r['seeds']['runs'] for r in rs)}"

    figures: list[tuple[str, str, Callable[[str], str]]] = [
        ("Fig 3 fuel step: IAE / dead-time bound", "<= 1.05",
         lambda c: _fmt(run("fig3_fuel_step", c, "main")["channels"]["fuel"]["iae_over_bound"])),
        ("Fig 3: overshoot %", "<= 1",
         lambda c: _fmt(run("fig3_fuel_step", c, "main")["channels"]["fuel"]["overshoot_pct"])),
        ("Fig 3: 2 % settling s", "",
         lambda c: _fmt(run("fig3_fuel_step", c, "main")["channels"]["fuel"]["settling_time_s"])),
        ("Fig 4 a1 +20 %: overshoot %", "<= 0.5",
         lambda c: _fmt(run("fig4_a1_variation", c, "a1_plus20")["channels"]["fuel"]["overshoot_pct"])),
        ("Fig 4 a1 -20 %: overshoot %", "<= 0.5",
         lambda c: _fmt(run("fig4_a1_variation", c, "a1_minus20")["channels"]["fuel"]["overshoot_pct"])),
        ("Fig 6 65->100 %: peak ratio error %", "<= 2",
         lambda c: _fmt(row("fig6_matched_responses", c)["coordination"]["ratio_error_peak_pct"])),
        ("Fig 6: rich time s", "0",
         lambda c: _fmt(row("fig6_matched_responses", c)["coordination"]["rich_time_s"])),
        ("Fig 7 air upset: air back in band s", "<= 7",
         lambda c: _fmt(fig7_air(c))),
        ("Fig 7: peak ratio error % (floor)", "on the floor",
         lambda c: f"{_fmt(fig7(c)['ratio_error_peak_pct'])} ({_fmt(fig7(c)['ratio_error_floor_pct'])})"),
        ("Fig 7: ratio IAE % s", "", lambda c: _fmt(fig7(c)["ratio_error_iae"])),
        ("Fig 8 fuel upset: ratio IAE % s", "",
         lambda c: _fmt(run("fig8_fuel_disturbance", c, "coordinated")["coordination"]["ratio_error_iae"])),
        *[(f"{s.split('_')[0]} noisy: seeds passed", ">= 9/10", lambda c, s=s: seeds(s, c)) for s in NOISY],
        ("robustness scenarios passed (seed 1)", "",
         lambda c: f"{sum(1 for r in rob_rows(c) if r['passed'])}/{len(rob)}"),
        ("robustness over seeds: runs passed", "",
         rob_seeds),
        ("rich ticks: over the rows, the worst seed's count, summed", "0",
         lambda c: str(sum(int(((r.get("seeds") or {}).get("checks", {}).get("robustness.rich_ticks", {})
                                .get("max")) or 0) for r in rows if r["controller"] == c))),
    ]  # fmt: skip
    lines = ["| figure | target | " + " | ".join(controllers) + " |", "|---|---|" + "---|" * len(controllers)]
    for label, target, value in figures:
        cells = []
        for c in controllers:
            try:
                cells.append(value(c))
            except (StopIteration, KeyError, TypeError):  # not in this bench.json
                cells.append("n/a")
        lines.append(f"| {label} | {target} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m shsts_rt.hil.targets BENCH_JSON", file=sys.stderr)
        return 2
    try:
        rows = json.loads(Path(args[0]).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        print(f"targets: cannot read {args[0]}: {exc}", file=sys.stderr)
        return 2
    if not isinstance(rows, list):
        print(f"targets: {args[0]} is not a hil bench bench.json (a list of rows)", file=sys.stderr)
        return 2
    sys.stdout.write(targets_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
