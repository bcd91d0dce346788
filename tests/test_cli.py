"""``qjax run`` end to end, as a user calls it."""

import json
import subprocess
import sys

import pandas as pd

from qjax.cli import main

SUMMARY_KEYS = {
    "final_position_error_m", "final_yaw_error_deg", "settling_time_s", "gamma_z_hat", "gamma_xy_hat",
    "com_hat_m", "peak_tilt_deg", "max_rotor_speed_sq", "clipped_fraction",
}


def test_qjax_run_end_to_end(tmp_path):
    out = tmp_path / "paper"
    cmd = [sys.executable, "-m", "qjax.cli", "run", "configs/paper.toml", "--out", str(out), "--horizon", "3",
           "--set", "vehicle.com=[0.03,0.01,0]"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "adaptive: status=" in proc.stdout
    for name in ("fig4_errors.png", "fig5_attitude.png", "fig6_effort.png", "fig7_estimates.png", "position.png"):
        assert (out / name).stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["horizon_s"] == 3.0
    assert summary["config"]["vehicle"]["com"] == [0.03, 0.01, 0.0]
    for name in ("adaptive", "non_adaptive"):
        assert SUMMARY_KEYS <= set(summary["controllers"][name])
        assert len(summary["controllers"][name]["gamma_xy_hat"]) == 2
    traces = pd.read_csv(out / "traces.csv")
    assert set(traces.controller) == {"adaptive", "non_adaptive"}
    assert len(traces) == 2 * 300  # 3 s at one sample per 10 ms
    assert traces.t.iloc[0] == 0.0 and abs(traces.t.iloc[-1] - 2.99) < 1e-6  # start of each 10 ms block


def test_qjax_run_bad_config_is_one_line(tmp_path, capsys):
    rc = main(["run", "configs/paper.toml", "--out", str(tmp_path), "--set", "vehicle.mass=-1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip() == "qjax: error: configs/paper.toml --set vehicle.mass=-1: vehicle.mass: Input should be greater than 0 (got -1)"
    assert not any(tmp_path.iterdir())  # nothing half-written
    assert main(["run", "configs/paper.toml", "--out", str(tmp_path), "--horizon", "0.0005"]) == 2  # the option that gave it is named
    assert capsys.readouterr().err.startswith("qjax: error: configs/paper.toml --horizon 0.0005: sim.horizon: must be a positive multiple")
    rc = main(["run", str(tmp_path / "missing.toml"), "--out", str(tmp_path)])
    assert rc == 2 and "missing.toml: file not found" in capsys.readouterr().err
