"""Regression corpus of the hardening pass: every way found to lose, corrupt or fool a result.

Each test names the defect it holds fixed. Sweeps here are tiny (0.2 s horizons, a few draws):
what is tested is the bookkeeping, not the physics.
"""

import errno
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from qjax import config, xla
from qjax.cli import main
from qjax.config import ConfigError
from qjax.study import report, sampling, stats, storage, sweep

BASE = os.path.abspath("configs/paper.toml")
SWEEP = """
n = 6
horizon = 0.2
chunk_size = 2
keep_traces = 0
[axes."wind.force"]
dist = "horizontal"
magnitude = { dist = "uniform", low = 0.0, high = 1.5 }
[axes."vehicle.com"]
dist = "disk"
radius = 0.05
"""


def sweep_file(tmp_path, body=SWEEP, name="s.toml", base=BASE):
    path = tmp_path / name
    path.write_text(f'base = "{base}"\n' + textwrap.dedent(body))
    return path


def one_line_exit_2(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err.startswith("qjax: error: ") and "\n" not in err and "Traceback" not in err
    return err


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A complete sweep folder and the uninterrupted in-memory table of the same sweep."""
    tmp = tmp_path_factory.mktemp("done")
    path = sweep_file(tmp)
    out = tmp / "out"
    res = sweep.run(sampling.load(path), out, quiet=True)
    return path, out, res.table, sweep.run(sampling.load(path), quiet=True).table


def copy_folder(src, dst):
    subprocess.run(["cp", "-a", str(src), str(dst)], check=True)
    (dst / ".lock").unlink(missing_ok=True)
    return dst


# ----------------------------------------------------------------------------- resume


def test_resume_of_a_complete_folder_leaves_it_alone(done, tmp_path, capsys):
    path, src, table, _ = done
    out = copy_folder(src, tmp_path / "c")
    before = (out / "manifest.json").read_bytes()
    res = sweep.run(sampling.load(path), out, resume=True)
    assert "already complete" in capsys.readouterr().err
    assert (out / "manifest.json").read_bytes() == before
    pd.testing.assert_frame_equal(res.table, table)
    man = json.loads(before)
    assert man["run_s"] > 0 and man["env_steps_per_s"] > 0


def test_resume_after_a_kill_before_the_merge_keeps_the_timings(done, tmp_path):
    """Killed between the last chunk and results.parquet: resume merges, keeps the chunks'
    timings (stored per chunk), and the report still builds."""
    path, src, table, _ = done
    out = copy_folder(src, tmp_path / "k")
    man = json.loads((out / "manifest.json").read_text())
    (out / "results.parquet").unlink()
    (out / "manifest.json").write_text(json.dumps({**man, "complete": False}))
    res = sweep.run(sampling.load(path), out, resume=True, quiet=True)
    assert res.manifest["new_rollouts"] == 0 and res.manifest["complete"]
    assert res.manifest["run_s"] == pytest.approx(man["run_s"]) and res.manifest["env_steps_per_s"] > 0
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)
    report.build(out)


def test_resume_on_another_vector_isa_says_so(done, tmp_path, capsys):
    """The bits hold per class (qjax.xla: the vector ISA, with or without multi-output fusion):
    the manifest states the class, and a resume on another class says that its values may
    differ in the last bits."""
    path, src, table, _ = done
    out = copy_folder(src, tmp_path / "isa")
    man = json.loads((out / "manifest.json").read_text())
    assert man["isa"] == xla.bits_class()
    (out / "results.parquet").unlink()
    (out / "manifest.json").write_text(json.dumps({**man, "complete": False, "isa": "sse4_2"}))
    sweep.run(sampling.load(path), out, resume=True)
    assert f"its chunks were computed for sse4_2, this process compiles for {xla.bits_class()}" in capsys.readouterr().err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)


def test_report_survives_a_manifest_without_timings(done, tmp_path):
    out = copy_folder(done[1], tmp_path / "t")
    man = json.loads((out / "manifest.json").read_text())
    man.update(run_s=0, env_steps_per_s=None, rollouts_per_s=None)
    (out / "manifest.json").write_text(json.dumps(man))
    assert "not recorded" in report.build(out).read_text()


# ----------------------------------------------------------------------------- chunk integrity


def test_a_chunk_copied_over_another_is_set_aside_and_recomputed(done, tmp_path, capsys):
    path, src, table, _ = done
    out = copy_folder(src, tmp_path / "dup")
    (out / "results.parquet").unlink()
    chunks = out / "chunks"
    (chunks / "chunk-00001.parquet").write_bytes((chunks / "chunk-00000.parquet").read_bytes())
    res = sweep.run(sampling.load(path), out, resume=True)
    assert "chunk-00001.parquet: belongs to another sweep or chunk" in capsys.readouterr().err
    assert res.manifest["new_rollouts"] == 4
    merged = pd.read_parquet(out / "results.parquet")
    assert not merged.duplicated(["controller", "sample"]).any()
    pd.testing.assert_frame_equal(merged, table)
    assert len(list((chunks / "rejected").iterdir())) == 1


def test_a_truncated_chunk_is_set_aside_not_a_traceback(done, tmp_path, capsys):
    path, src, table, _ = done
    out = copy_folder(src, tmp_path / "trunc")
    (out / "results.parquet").unlink()
    c = out / "chunks" / "chunk-00002.parquet"
    c.write_bytes(c.read_bytes()[:100])
    sweep.run(sampling.load(path), out, resume=True)
    assert "chunk-00002.parquet: corrupt" in capsys.readouterr().err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)


def test_without_its_manifest_a_folder_refuses_another_sweeps_chunks(done, tmp_path, capsys):
    path, src, _, _ = done
    out = copy_folder(src, tmp_path / "nomani")
    (out / "manifest.json").unlink()
    (out / "results.parquet").unlink()
    with pytest.raises(ConfigError, match="already holds sweep chunks"):
        sweep.run(sampling.load(path), out, quiet=True)
    other = sweep_file(tmp_path, SWEEP.replace("radius = 0.05", "radius = 0.04"), "other.toml")
    res = sweep.run(sampling.load(other), out, resume=True)
    assert capsys.readouterr().err.count("belongs to another sweep") == 3
    assert res.manifest["new_rollouts"] == 12
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), sweep.run(sampling.load(other), quiet=True).table)


# ----------------------------------------------------------------------------- concurrency


def test_a_second_process_on_the_same_folder_gets_the_holders_pid(done, tmp_path):
    path = done[0]
    out = tmp_path / "locked"
    out.mkdir()
    with storage.FolderLock(out):
        with pytest.raises(storage.FolderBusy, match=rf"in use by another qjax process \(PID {os.getpid()}\)"):
            sweep.run(sampling.load(path), out, quiet=True)
        proc = subprocess.run([sys.executable, "-m", "qjax.cli", "sweep", str(path), "--out", str(out)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and f"PID {os.getpid()}" in proc.stderr and "Traceback" not in proc.stderr
    assert not (out / "manifest.json").exists()
    assert storage.temp_path(out / "x") != storage.temp_path(out / "x")  # unique per call and process


# ----------------------------------------------------------------------------- disk


def test_disk_full_is_one_line_leaves_no_temp_files_and_resume_recovers(done, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    path, _, table, _ = done
    out = tmp_path / "full"
    real = pq.write_table
    calls = {"n": 0}

    def filling(t, where, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # the second chunk hits a full disk half-way
            with open(where, "wb") as f:
                f.write(b"PAR1 partial")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(t, where, **kw)

    monkeypatch.setattr(pq, "write_table", filling)
    with pytest.raises(storage.DiskFull) as e:
        sweep.run(sampling.load(path), out, quiet=True)
    assert str(e.value).startswith(f"{out / 'chunks'}: no space left") and "free" in str(e.value) and "\n" not in str(e.value)
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    monkeypatch.setattr(pq, "write_table", real)
    res = sweep.run(sampling.load(path), out, resume=True, quiet=True)
    assert res.manifest["new_rollouts"] == 8  # chunk 0 was kept
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)


def test_an_out_that_cannot_be_written_fails_before_computing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--out", str(blocker), "--horizon", "0.1"])
    assert "exists and is not a folder" in err
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--out", "/proc/qjax-out", "--horizon", "0.1"])
    assert "/proc/qjax-out: cannot be written" in err


def test_a_sweep_that_cannot_fit_on_disk_is_refused_before_it_runs(tmp_path, capsys):
    path = sweep_file(tmp_path)
    err = one_line_exit_2(capsys, ["sweep", str(path), "--out", str(tmp_path / "big"), "--n", "4294967296"])
    assert "needs about" in err and "free" in err
    assert not (tmp_path / "big" / "chunks").exists()


# ----------------------------------------------------------------------------- paths and axes


def test_relative_base_is_taken_from_the_sweep_file_not_the_cwd(tmp_path, monkeypatch):
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "paper.toml").write_text("[vehicle]\nmass = 2.0\n")  # a decoy in the cwd
    (tmp_path / "sw").mkdir()
    (tmp_path / "sw" / "configs").mkdir()
    (tmp_path / "sw" / "configs" / "paper.toml").write_text("[vehicle]\nmass = 1.7\n")
    path = sweep_file(tmp_path / "sw", "n = 1\n", base="configs/paper.toml")
    monkeypatch.chdir(tmp_path)
    assert sampling.load("sw/s.toml").run.vehicle.mass == 1.7
    monkeypatch.chdir(tmp_path / "sw")
    assert sampling.load(path).run.vehicle.mass == 1.7


def test_heatmap_axes_are_checked_when_the_sweep_is_loaded(tmp_path):
    with pytest.raises(ConfigError, match="heatmap: 'wind.forc' is not a swept column"):
        sampling.load(sweep_file(tmp_path, 'heatmap = ["wind.forc", "vehicle.com"]\n' + SWEEP))
    sw = sampling.load(sweep_file(tmp_path, 'heatmap = ["wind.force", "vehicle.com.x"]\n' + SWEEP, "ok.toml"))
    assert sw.heatmap_columns == ["wind.force.norm", "vehicle.com.x"]


# ----------------------------------------------------------------------------- inputs


@pytest.mark.parametrize(
    "raw, needle",
    [
        (b"n = 4\n\xff\xfe\x00", "not UTF-8 text"),
        ("n = 4\n# caf\u00e9\n".encode("latin-1"), "not UTF-8 text"),
        (b'n = 2\n[axes."vehicle.mass"]\ndist = "normal"\nmean = 1.5\nstd = 0.1\nlow = 2.0\nhigh = 1.0\n', "the truncation needs low < high"),
        (b'n = 2\n[axes."vehicle.mass"]\ndist = "choice"\nvalues = [1.0, 2.0]\nweights = [0.0, 0.0]\n', "weights: at least one weight must be > 0"),
        (b'n = 2\n[axes."vehicle.mass"]\ndist = "choice"\nvalues = [1.0, 2.0]\nweights = [1.0]\n', "weights: needs one weight per value (2), got 1"),
        (b"n = 2\nhorizon = 1e9\n", "horizon: at most 10000000 control periods"),
        (b"n = 2\ncontrollers = ['adaptive', 'adaptive']\n", "controllers: adaptive listed twice"),
        (b"n = 2\ntrace_every = 5000\nkeep_traces = 1\nhorizon = 1.0\n", "trace_every"),
        (b'n = 2\n[axes."vehicle.mass"]\ndist = "normal"\nmean = 0.1\nstd = 1.0\n', "vehicle.mass must be > 0"),
        (b'n = 2\n[axes."vehicle.com"]\ndist = "ball"\nradius = 0.3\n', "the inertia about the centre of mass may not be positive definite"),
        (b'n = 2\n[axes."gains.k_pxy"]\ndist = "uniform"\nlow = -1.0\nhigh = 1.0\n', "controller.gains.k_pxy must be > 0"),
        # each of these four was a traceback, a machine out of memory, or a draw outside its distribution
        (b'n = 2\n[axes."wind.force"]\ndist = "uniform"\nlow = [-1e308, 0.0, 0.0]\nhigh = [1e308, 0.0, 0.0]\n', "high - low must be a finite float64"),
        (b'n = 1\n[axes."gains.k_pxy"]\ndist = "grid"\nlinspace = [1.0, 2.0, 1000000000]\n', "linspace.2: Input should be less than or equal to 1000000"),
        (b'n = 2\n[axes."gains.k_pxy"]\ndist = "normal"\nmean = 1.0\nstd = 0.0\nlow = 2.0\nhigh = 3.0\n',
         "std: 0 puts every draw at the mean, 1.0, outside the truncation [2.0, 3.0]"),
    ],
)
def test_bad_sweep_inputs_are_one_line_and_write_nothing(tmp_path, capsys, raw, needle):
    path = tmp_path / "bad.toml"
    path.write_bytes(f'base = "{BASE}"\n'.encode() + raw)
    out = tmp_path / "out"
    err = one_line_exit_2(capsys, ["sweep", str(path), "--out", str(out)])
    assert needle in err and str(path) in err
    assert not out.exists()


def test_choice_weights_whose_sum_overflows_are_still_probabilities(tmp_path):
    # 1e308 twice summed to inf, every probability was 0, and numpy's choice raised
    body = 'n = 400\n[axes."vehicle.mass"]\ndist = "choice"\nvalues = [1.0, 2.0]\nweights = [1e308, 3e307]\n'
    m = sampling.draw(sampling.load(sweep_file(tmp_path, body)))[0]["vehicle.mass"]
    assert set(np.unique(m)) == {1.0, 2.0} and (m == 2.0).mean() == pytest.approx(3 / 13, abs=0.07)


def test_a_utf8_bom_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + f'base = "{BASE}"\nn = 1\n'.encode())
    assert sampling.load(path).n_samples == 1


def test_run_inputs(tmp_path, capsys):
    out = tmp_path / "o"
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--out", str(out), "--set", "sim.trace_every=0", "--horizon", "0.1"])
    assert "sim.trace_every: qjax run records traces" in err
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--out", str(out), "--set", "sim.trace_every=500", "--horizon", "0.1"])
    assert "trace_every: must be at most the number of steps (100)" in err
    assert not out.exists()
    # a rollout that goes non-finite is a status, not a crash
    assert main(["run", "configs/paper.toml", "--out", str(out), "--set", "wind.force=[1e30,0,0]", "--horizon", "0.2", "--no-figures"]) == 0
    text = capsys.readouterr().out
    assert "status=non_finite" in text and "n/a" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controllers"]["adaptive"]["final_position_error_m"] is None


def test_corrupt_folders_are_one_line_for_report_replay_and_resume(done, tmp_path, capsys):
    path, src, _, _ = done
    out = copy_folder(src, tmp_path / "corrupt")
    (out / "results.parquet").write_bytes(b"not parquet")
    assert "results.parquet: not a readable Parquet file" in one_line_exit_2(capsys, ["report", str(out)])
    (out / "manifest.json").write_text("{ truncated")
    for argv in (["report", str(out)], ["replay", str(out), "--sample", "0"], ["sweep", str(path), "--out", str(out), "--resume"]):
        assert "manifest.json: corrupt" in one_line_exit_2(capsys, argv)
    (out / "manifest.json").write_text('{"sweep": {}}')
    assert "manifest.json" in one_line_exit_2(capsys, ["replay", str(out), "--sample", "0"])


def test_cli_numbers_out_of_range(done, tmp_path, capsys):
    # accepted, 1e39 was simulated in float32 as inf (status non_finite); float64 holds it
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--set", "wind.force=[1e39, 0.0, 0.0]", "--out", str(tmp_path / "r")])
    assert err.endswith('configs/paper.toml --set wind.force=[1e39, 0.0, 0.0]: wind.force: 1e+39 is beyond float32\'s range (0 or 1.175e-38 <= |x| <= 3.403e+38); '
                        'use sim.dtype = "float64"')  # fmt: skip
    assert not (tmp_path / "r").exists()
    config.load("configs/paper.toml", ["sim.dtype='float64'", "wind.force=[1e39, 0.0, 0.0]"])
    assert "--worst: must be >= 0" in one_line_exit_2(capsys, ["report", str(done[1]), "--worst", "-5"])
    assert "--half-width: must be in [1e-6, 0.5]" in one_line_exit_2(capsys, ["plan", "--half-width", "1e-300"])
    assert "--half-width" in one_line_exit_2(capsys, ["plan", "--half-width", "nan"])
    tune = tmp_path / "t.toml"
    tune.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\ngains = []\n')
    assert "gains" in one_line_exit_2(capsys, ["tune", str(tune), "--out", str(tmp_path / "tune")])
    for key in ("n_train", "n_val"):  # each is one batch, run and differentiated at once: unbounded, a large one would exhaust memory
        tune.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\n{key} = 1000000\n')
        assert f"{key}: Input should be less than or equal to 65536" in one_line_exit_2(capsys, ["tune", str(tune), "--out", str(tmp_path / "tune")])
    tune.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\nloss = {{ requirement = "nope" }}\n')  # it named the sweep
    assert one_line_exit_2(capsys, ["tune", str(tune), "--out", str(tmp_path / "tune")]).startswith(f"qjax: error: {tune}: loss.requirement: 'nope'")
    tune.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\nlearning_rate = 1e39\n')  # a float32 tune ran it as inf
    assert "t.toml: learning_rate: 1e+39 is beyond float32's range" in one_line_exit_2(capsys, ["tune", str(tune), "--out", str(tmp_path / "tune")])
    assert not (tmp_path / "tune").exists()


def test_a_seed_past_32_bits_is_refused_everywhere_it_is_given(tmp_path, capsys):
    # a sweep's seed is the first uint32 word of every rollout's noise key: 2**32 passed the
    # sweep's check and overflowed that word while the batch was built (a traceback)
    out = tmp_path / "o"
    sweep_path, big = os.path.abspath("sweeps/wind_com.toml"), str(2**32)
    err = one_line_exit_2(capsys, ["sweep", sweep_path, "--out", str(out), "--seed", big])
    assert err.endswith(f"wind_com.toml (overridden: seed = {big}): seed: Input should be less than {big} (got {big})")
    sweep_file(tmp_path, SWEEP.replace("n = 6", f"n = 6\nseed = {big}"), name="big.toml")
    assert "big.toml: seed: Input should be less than 4294967296" in one_line_exit_2(capsys, ["sweep", str(tmp_path / "big.toml"), "--out", str(out)])
    tune = tmp_path / "t.toml"
    for key in ("seed_train", "seed_val", "holdout_seed"):  # each replaces the sweep's seed for its batch
        tune.write_text(f'sweep = "{sweep_path}"\n{key} = {big}\n')
        assert f"t.toml: {key}: Input should be less than {big}" in one_line_exit_2(capsys, ["tune", str(tune), "--out", str(out)])
    argv = ["reliability", sweep_path, "--out", str(out), "--metric", "final_position_error", "--threshold", "0.1", "--seed", big]
    assert "--seed: must be a whole number in [0, 4294967295], got 4294967296" in one_line_exit_2(capsys, argv)
    assert not out.exists()


def test_the_command_lines_own_refusals_are_one_line_and_a_negative_number_is_a_value(tmp_path, capsys, monkeypatch):
    # argparse printed its usage before the error, and took -1e-3 for an option
    assert one_line_exit_2(capsys, ["plan"]) == "qjax: error: plan: the following arguments are required: --half-width (see qjax plan --help)"
    assert one_line_exit_2(capsys, ["nope"]).startswith("qjax: error: argument command: invalid choice: 'nope'")
    assert "argument --sizes: invalid int value: 'x'" in one_line_exit_2(capsys, ["bench", "--sizes", "x"])
    # an option another verb has was refused by the top-level parser, without naming the verb
    argv = ["reliability", "sweeps/wind_com.toml", "--metric", "ise", "--threshold", "1", "--horizon", "1", "--out", str(tmp_path / "r")]
    assert one_line_exit_2(capsys, argv) == "qjax: error: reliability: unrecognized arguments: --horizon 1 (see qjax reliability --help)"
    # an empty value names nothing: --out "" wrote the sweep's files into the working folder
    tiny = str(sweep_file(tmp_path, SWEEP.replace("n = 6", "n = 2")))
    with monkeypatch.context() as m:
        m.chdir(tmp_path)  # where --out "" wrote
        for what, argv in (("--out", ["sweep", tiny, "--out", "", "--no-report"]), ("config", ["run", " ", "--out", "r"]),
                           ("--set", ["run", BASE, "--set", "", "--out", "r"])):  # fmt: skip
            assert one_line_exit_2(capsys, argv) == f"qjax: error: {argv[0]}: argument {what}: is empty (see qjax {argv[0]} --help)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]
    for value, shown in (("-1e-3", "-0.001"), ("-.5E+1", "-5.0"), ("-inf", "-inf")):
        assert one_line_exit_2(capsys, ["plan", "--half-width", "0.05", "--p", value]) == f"qjax: error: --p: must be in [0, 1], got {shown}"
    argv = ["stress", os.path.abspath("sweeps/wind_com.toml"), "--axis", "wind.force", "--range", "-1e-3", "1", "--out", str(tmp_path / "s")]
    assert "--range: -0.001 to 1 reaches past what wind.force may be" in one_line_exit_2(capsys, argv)
    # qjax worst searched the requirement and ignored --metric, without a word
    argv = ["worst", "sweeps/wind_com.toml", "--requirement", "r", "--metric", "ise", "--out", str(tmp_path / "w")]
    assert one_line_exit_2(capsys, argv) == "qjax: error: --requirement / --metric: give at most one (a [[requirement]] of the sweep to falsify, or a metric to maximise)"
    # --format beside the option that writes no figure was ignored
    argv = ["run", "configs/paper.toml", "--no-figures", "--format", "svg", "--out", str(tmp_path / "f")]
    assert one_line_exit_2(capsys, argv) == "qjax: error: --format: has no effect with --no-figures (no figure is written)"
    argv = ["sweep", "sweeps/wind_com.toml", "--no-report", "--format", "pdf", "--out", str(tmp_path / "f")]
    assert one_line_exit_2(capsys, argv) == "qjax: error: --format: has no effect with --no-report (no figure is written)"
    assert main(["--version"]) == 0 and not any((tmp_path / d).exists() for d in "swf")


def test_tunes_held_out_comparison_is_checked_before_the_tuning(tmp_path, capsys, monkeypatch):
    # it runs after the tuning: 4294967296 draws were refused only then, minutes later
    from qjax.study import storage as st

    monkeypatch.setattr(st, "free_bytes", lambda folder: 10 * 2**20)  # 10 MB free
    tune_file, out = tmp_path / "t.toml", tmp_path / "tune"
    tune_file.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\nholdout_n = 100000\n')
    err = one_line_exit_2(capsys, ["tune", str(tune_file), "--out", str(out)])
    assert "the held-out comparison, tuned and initial gains on 100000 draws x 1 controllers needs about" in err
    tune_file.write_text(f'sweep = "{os.path.abspath("sweeps/wind_com.toml")}"\nholdout_n = {2**32 + 1}\n')
    err = one_line_exit_2(capsys, ["tune", str(tune_file), "--out", str(out)])
    assert err.endswith("n: 4294967297 draws (n = 4294967297, 1 grid cells); at most 2**32 = 4294967296, the range of the sample index in the rollouts' noise keys")
    assert not out.exists()


# ----------------------------------------------------------------------------- drawn values


def test_drawn_values_obey_the_config_constraints(tmp_path):
    body = 'n = 64\nhorizon = 0.05\nkeep_traces = 0\n[axes."vehicle.mass"]\ndist = "normal"\nmean = 0.1\nstd = 1.0\n'
    res = sweep.run(sampling.load(sweep_file(tmp_path, 'on_invalid = "resample"\n' + body, "r.toml")), quiet=True).table
    assert (res["vehicle.mass"] > 0).all() and res.redraws.max() >= 1
    assert set(res.status) <= {"ok", "not_settled"}
    # the resampled draws are the distribution conditioned on validity: mean of a N(0.1, 1) cut at 0
    big = sampling.load(sweep_file(tmp_path, 'on_invalid = "resample"\n' + body.replace("n = 64", "n = 20000"), "big.toml"))
    m = sampling.draw(big)[0]["vehicle.mass"]
    from scipy.stats import truncnorm

    assert m.mean() == pytest.approx(truncnorm(-0.1, np.inf, loc=0.1).mean(), rel=0.03)
    rej = sweep.run(sampling.load(sweep_file(tmp_path, 'on_invalid = "reject"\n' + body, "j.toml")), quiet=True).table
    bad = rej["vehicle.mass"] <= 0
    assert bad.any() and (rej.status[bad] == "rejected").all() and rej.final_position_error_m[bad].isna().all()
    conv = report.convergence(rej)
    assert (conv.n + conv.n_rejected == 64).all() and (conv.n_rejected == bad.sum() // 2).all()


def test_a_number_float32_rounds_to_zero_is_refused_as_one_it_rounds_to_inf(tmp_path, capsys):
    # accepted, a mass or gain of 1e-300 (> 0, as the schema asks) was simulated in float32 as 0
    err = one_line_exit_2(capsys, ["run", "configs/paper.toml", "--set", "gains.k_pxy=1e-300", "--out", str(tmp_path / "r")])
    assert err.endswith("gains.k_pxy: 1e-300 is beyond float32's range (0 or 1.175e-38 <= |x| <= 3.403e+38); use sim.dtype = \"float64\"")
    assert not (tmp_path / "r").exists()
    assert config.load("configs/paper.toml", ["sim.dtype='float64'", "gains.k_pxy=1e-300"]).gains.k_pxy == 1e-300
    body = SWEEP.replace('[axes."vehicle.com"]\ndist = "disk"\nradius = 0.05\n', '[axes."gains.k_pxy"]\ndist = "uniform"\nlow = 1e-300\nhigh = 2e-300\n')
    err = one_line_exit_2(capsys, ["sweep", str(sweep_file(tmp_path, body)), "--out", str(tmp_path / "s")])
    assert "controller.gains.k_pxy must be 0 or at least 1.18e-38 in magnitude in float32" in err
    assert not (tmp_path / "s").exists()


def test_draws_are_a_function_of_the_sample_index_not_of_the_chunk(tmp_path):
    """Draws are made per chunk (memory does not grow with n) from per-block streams."""
    sw = sampling.load(sweep_file(tmp_path, SWEEP.replace("n = 6", f"n = {3 * sampling.BLOCK}")))
    full, _ = sampling.draw(sw)
    for a, b in ((0, 5), (sampling.BLOCK - 3, sampling.BLOCK + 4), (2 * sampling.BLOCK + 7, 3 * sampling.BLOCK)):
        part, _ = sampling.draw(sw, np.arange(a, b))
        for k in full:
            np.testing.assert_array_equal(part[k], full[k][a:b])


# ----------------------------------------------------------------------------- statistics


def _table(rows):
    return pd.DataFrame(rows, columns=["controller", "sample", "status", "final_position_error_m", "settling_time_s", "ise_position"])


def test_paired_rows_use_one_population_and_count_what_they_drop():
    rows = []
    for s in range(10):
        a_status = "ok" if s < 8 else "diverged"
        b_status = "ok" if s < 3 else "not_settled"
        rows.append(("adaptive", s, a_status, np.nan if a_status == "diverged" else 0.01, 2.0 if a_status == "ok" else np.nan, 1.0))
        rows.append(("non_adaptive", s, b_status, 0.2, 3.0 if b_status == "ok" else np.nan, 2.0))
    table = _table(rows)
    table.loc[table.status == "diverged", ["ise_position"]] = np.nan
    pair, test = report.paired(table, "adaptive", "non_adaptive")
    by = pair.set_index("metric")
    assert by.loc["final_position_error_m", "pairs"] == 8 and by.loc["final_position_error_m", "dropped"] == 2
    assert by.loc["settling_time_s", "population"] == "both settled" and by.loc["settling_time_s", "pairs"] == 3
    assert by.loc["settling_time_s", "fraction_adaptive_lower"] == 1.0  # on the same 3 pairs
    assert test["only_a"] == 5 and test["only_b"] == 0 and test["neither"] == 2
    q = report.quantiles(table)
    assert q[(q.controller == "adaptive") & (q.metric == "final_position_error_m")].n.item() == 8


def test_mcnemar_prints_tiny_p_values_instead_of_zero():
    lg = stats.mcnemar_log10(0, 4000)
    assert lg == pytest.approx(np.log10(2) - 4000 * np.log10(2), rel=1e-9)
    assert stats.format_p(lg) == "p < 1e-300 (log10 p = -1203.8)"
    from qjax.study.report import p_html, pvalue_html  # the page: "< 1e-300", the log10 in the title

    assert str(p_html(lg)) == '<span title="log10 p = -1203.8">p &lt; 1e-300</span>'
    assert "&lt; 1e-300" in str(pvalue_html(0.0)) and pvalue_html(0.031) == "0.031"
    assert stats.format_p(stats.mcnemar_log10(10, 2)) == f"p = {stats.mcnemar_exact(10, 2):.3g}"


def test_bad_rows_have_no_metrics_and_the_worst_list_is_per_controller(tmp_path):
    sw = sampling.load(sweep_file(tmp_path, """
        n = 1
        horizon = 1.5
        controllers = ["adaptive", "non_adaptive"]
        [set]
        "sim.diverge_position" = 5.0
        [axes."wind.force"]
        dist = "list"
        values = [[0.5, 0.6, 0.0], [300.0, 0.0, 0.0], [0.0, 0.5, 0.0]]
    """))
    t = sweep.run(sw, quiet=True).table
    bad = t[t.status == "diverged"]
    assert len(bad) == 2 and bad[["ise_position", "peak_tilt_deg", "final_position_error_m", "gamma_x_hat"]].isna().all().all()
    ok = t[t.status != "diverged"]
    assert ok.max_rotor_speed_sq.nunique() == len(ok)  # taken after the initial transient: not one value for all
    w = report.worst(t, {"axes": {}}, tmp_path, k=2)
    assert list(w.controller) == ["adaptive", "adaptive", "non_adaptive", "non_adaptive"] and list(w["rank"]) == [1, 2, 1, 2]
    assert list(w.status[:1]) == ["diverged"]


def test_plan_from_a_sweep_folder_uses_its_rates(done, capsys):
    assert main(["plan", "--half-width", "0.05", "--from", str(done[1])]) == 0
    out = capsys.readouterr().out
    conv = report.convergence(pd.read_parquet(done[1] / "results.parquet"))
    for row in conv.itertuples():
        assert f"{row.controller}: rate {row.rate:.4g} (settled, n = {row.n}) -> {stats.n_for_half_width(0.05, row.rate)} draws" in out
    # --sequential beside --from was ignored: each controller's rate now gets the rule's stop too
    assert main(["plan", "--half-width", "0.05", "--from", str(done[1]), "--sequential"]) == 0
    out = capsys.readouterr().out
    for row in conv.itertuples():
        assert f"--until-half-width 0.05: stops at a median of {stats.sequential_stop_n(0.05, row.rate):.0f} draws at p = {row.rate:g}" in out
