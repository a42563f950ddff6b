"""Long runs end in a verdict line (PASS/FAIL with counts) and show a progress bar on a terminal only."""

from __future__ import annotations

import io

from shsts_rt import cli
from shsts_rt.progress import ProgressBar


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_on_a_terminal_only():
    tty = _Tty()
    bar = ProgressBar(10, "soak", stream=tty)
    for k in range(1, 11):
        bar.update(k, "ticks", force=True)
    bar.close()
    out = tty.getvalue()
    assert out.startswith("\rsoak [") and "100% 10/10" in out and out.endswith("\n")
    pipe = io.StringIO()
    quiet = ProgressBar(10, "soak", stream=pipe)
    quiet.update(5, force=True)
    quiet.close()
    assert pipe.getvalue() == ""


def test_soak_ends_with_a_verdict_line(tmp_path, capsys):
    assert cli.main(["hil", "soak", "--ticks", "120", "--seed", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("soak: PASS (6/6 criteria met): 120 ticks")


def test_hil_bench_ends_with_a_verdict_line(tmp_path, capsys):
    from shsts_rt.control.config import CONTROLLER_NAMES

    sdir = tmp_path / "scenarios"
    sdir.mkdir()
    (sdir / "figv_short.yaml").write_text(
        "figure: Fig. V\nduration_s: 25\ninitial: {fuel_lpm: 0.0, air_kg_s: 1.0}\n"
        "setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]\n"
        "plot: {layout: flows, channels: [fuel]}\nchecks: [{metric: fuel.overshoot_pct, max: 1.0}]\n"
    )
    code = cli.main(["hil", "bench", "--scenarios", str(sdir), "--out", str(tmp_path / "b"), "--no-plots"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    verdict = "PASS" if code == 0 else "FAIL"
    assert last.startswith(f"hil bench: {verdict}: nsmpc passed {1 if code == 0 else 0}/1 paper scenarios")
    assert last.endswith(f"/{len(CONTROLLER_NAMES)} runs passed")
