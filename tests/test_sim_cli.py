"""`giveway sim` as a user runs it: the verdict of `giveway accept`, one-line errors, and no
silent overwrite of an earlier run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from test_scenario_checks import relay_with

REPO = Path(__file__).resolve().parent.parent


def _sim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", "sim", *args,
                           "--vehicle-model", "kinematic"], capture_output=True, text=True,
                          cwd=REPO, timeout=300)


def _short_relay(tmp_path: Path, *edit: str) -> Path:
    """The relay cut to 16 s (to its first swerve), with one more edit if given."""
    path = relay_with(tmp_path, "duration_s = 60.0", "duration_s = 16.0", "short.toml")
    if edit:
        text = path.read_text()
        assert text.count(edit[0]) == 1
        path.write_text(text.replace(edit[0], edit[1]))
    return path


def test_sim_prints_the_accept_verdict_and_exits_1_on_fail(tmp_path):
    # s_max 6 m with the agents starting 6.52 m apart: the run breaks (1.2) from t = 0.
    scenario = _short_relay(tmp_path, "s_max_m = 13.0", "s_max_m = 6.0")
    res = _sim(str(scenario), "--out", str(tmp_path / "run"))
    assert res.returncode == 1, res.stdout + res.stderr
    verdict = res.stdout.strip().splitlines()[-1]
    assert verdict.startswith("verdict: FAIL: s_max_kept ("), verdict
    # The same folder, judged by `giveway accept`, fails the same way.
    acc = subprocess.run([sys.executable, "-m", "offboard.cli", "accept",
                          str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO,
                         timeout=120)
    assert acc.returncode == 1 and "s_max_kept               NO" in acc.stdout, acc.stdout


def test_sim_passes_a_run_that_keeps_the_band(tmp_path):
    res = _sim(str(_short_relay(tmp_path)), "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stdout + res.stderr
    summary, end = json.JSONDecoder().raw_decode(res.stdout)
    assert summary["violations_min"] == summary["violations_max"] == 0
    assert res.stdout[end:].strip().splitlines()[-1] == "verdict: PASS"


def test_sim_refuses_an_out_that_holds_a_run_unless_forced(tmp_path):
    scenario = _short_relay(tmp_path)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "summary.json").write_text('{"a 60-s run": true}')
    res = _sim(str(scenario), "--out", str(run_dir))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"giveway sim: --out {run_dir}: already holds a run (summary.json); choose a new "
        f"folder or pass --force to overwrite it"]
    assert (run_dir / "summary.json").read_text() == '{"a 60-s run": true}'
    res = _sim(str(scenario), "--out", str(run_dir), "--force")
    assert res.returncode == 0, res.stdout + res.stderr
    assert json.loads((run_dir / "summary.json").read_text())["scenario"] == "relay"


def test_sim_bad_seed_is_one_line(tmp_path):
    res = _sim("relay", "--out", str(tmp_path / "run"), "--seed", "-1")
    assert res.returncode == 2
    assert res.stderr.strip() == "giveway sim: --seed must be in [0, 2^63), got -1"
    assert not (tmp_path / "run").exists()
