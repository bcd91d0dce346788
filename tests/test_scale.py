"""Scale-out: job-array shards, the sequential stopping rule, progress within a chunk."""

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from qjax import cli
from qjax.study import sampling, stats, sweep

PAPER = os.path.abspath("configs/paper.toml")
SWEEP = f"""base = "{PAPER}"
n = 12
seed = 2
horizon = 1.0
chunk_size = 2
controllers = ["adaptive", "pid"]
keep_traces = 2
[axes."wind.force"]
dist = "horizontal"
magnitude = {{ dist = "uniform", low = 0.0, high = 1.5 }}
"""


def _file(tmp_path, text=SWEEP):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def _qjax(*args):
    return subprocess.Popen([sys.executable, "-m", "qjax", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_three_concurrent_shards_then_merge_equal_an_unsharded_run(tmp_path, capsys):
    s = _file(tmp_path, SWEEP.replace('controllers = ["adaptive", "pid"]', 'controllers = ["adaptive"]'))
    procs = [_qjax("sweep", str(s), "--out", str(tmp_path / "sharded"), "--shard", f"{i}/3", "--devices", "1", "--quiet", "--no-report") for i in range(3)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    ref = sweep.run(sampling.load(s), tmp_path / "plain", quiet=True)
    a = pd.read_parquet(tmp_path / "plain" / "results.parquet")
    b = pd.read_parquet(tmp_path / "sharded" / "results.parquet")
    assert ref.manifest["complete"] and len(a) == 12
    cols = [c for c in a.columns]
    pd.testing.assert_frame_equal(a[cols], b[cols])
    # a folder that only one shard has worked on names its missing chunks, and keeps them
    part = tmp_path / "part"
    assert cli.main(["sweep", str(s), "--out", str(part), "--shard", "1/3", "--quiet", "--no-report"]) == 0
    assert sorted(x.name for x in (part / "chunks").glob("chunk-*.parquet")) == ["chunk-00001.parquet", "chunk-00004.parquet"]
    capsys.readouterr()
    assert cli.main(["report", str(part)]) == 2
    err = capsys.readouterr().err
    assert "4 of 6 chunks are missing (0, 2, 3, 5)" in err and "Traceback" not in err


def test_the_sequential_rule_covers_at_its_stop():
    """2000 sequential runs per rate on a Bernoulli simulator, checked after every batch of 64,
    stopped once the confidence sequence's half-width is <= 0.03: the interval at the stop
    must cover the true rate at >= 95 % minus 3 Monte-Carlo standard errors. (A fixed-n Wilson
    interval checked the same way would not be guaranteed to.)"""
    rng = np.random.default_rng(7)
    runs, batch, h, max_n = 2000, 64, 0.03, 20_000
    floor = 0.95 - 3 * np.sqrt(0.95 * 0.05 / runs)
    for p in (0.5, 0.9, 0.98):
        k, n = stats.sequential_runs(h, p, batch, runs, max_n, rng)  # the rule qjax plan --sequential simulates
        lo, hi = stats.confidence_sequence(k, n)
        assert np.mean((lo <= p) & (p <= hi)) >= floor, p
        assert np.all(n < max_n)  # every run stopped by the rule


def test_sequential_stop_n_is_the_rules_stopping_point():
    """At p = 1 (and 0) every run sees k = n: the rule stops at the first multiple of the batch
    where the confidence sequence's half-width is <= H, found here by a direct search; at p = 1/2
    (the widest band) the median stop comes later, and a narrower H stops later still."""
    for h in (0.05, 0.02):
        first = next(m * 64 for m in range(1, 10_000) if stats.cs_half_width(m * 64, m * 64) <= h)
        assert stats.sequential_stop_n(h, 1.0, runs=50) == first
        assert stats.sequential_stop_n(h, 0.0, runs=50) == next(m * 64 for m in range(1, 10_000) if stats.cs_half_width(0, m * 64) <= h)
        half = stats.sequential_stop_n(h, 0.5, runs=200)
        assert half > first and half % 64 == 0
    assert stats.sequential_stop_n(0.02, 0.5, runs=200) > stats.sequential_stop_n(0.05, 0.5, runs=200)


def test_until_half_width_stops_early_and_says_so(tmp_path):
    text = SWEEP.replace("n = 12", "n = 400").replace('controllers = ["adaptive", "pid"]', 'controllers = ["adaptive"]').replace("chunk_size = 2", "chunk_size = 64")
    text = text.replace("horizon = 1.0", "horizon = 0.5\nsettle_tol = 10.0")  # everything converges: the band closes fast
    res = sweep.run(sampling.load(_file(tmp_path, text)), tmp_path / "u", quiet=True, until_half_width=0.05)
    q = res.manifest["sequential"]
    assert q["stopped"] and q["n_used"] < 400 and q["n_used"] % 64 == 0
    t = pd.read_parquet(tmp_path / "u" / "results.parquet")
    assert len(t) == q["n_used"] and q["controllers"]["adaptive"]["interval"][1] - q["controllers"]["adaptive"]["interval"][0] <= 0.1


def test_progress_moves_within_one_chunk(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(sweep.Progress, "within", lambda self, rows, chunk, n: calls.append((rows, chunk)))
    text = SWEEP.replace("chunk_size = 2", "chunk_size = 12").replace("horizon = 1.0", "horizon = 4.0")
    text = text.replace('controllers = ["adaptive", "pid"]', 'controllers = ["adaptive"]').replace("keep_traces = 2", "keep_traces = 0")
    sweep.run(sampling.load(_file(tmp_path, text)), tmp_path / "p", quiet=True)
    assert len({c for _, c in calls}) == 1 and len(calls) >= 4  # several updates inside the single chunk
    rows = [r for r, _ in calls]
    assert rows == sorted(rows) and rows[-1] == pytest.approx(12)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--shard", "3/2"], "--shard: expected I/K with K >= 1 and 0 <= I < K"),
        (["--shard", "0/0"], "--shard: expected I/K"),
        (["--until-half-width", "0"], "--until-half-width: must be in (0, 0.5), got 0.0"),
        (["--until-half-width", "0.5"], "--until-half-width: must be in (0, 0.5), got 0.5"),
        (["--max-n", "100"], "--max-n: only with --until-half-width"),
        (["--metric", "ise_position"], "--metric: only with --until-half-width"),
        (["--until-half-width", "0.1", "--metric", "settling_time_s"], "--metric: 'settling_time_s' is not a metric the rule can follow"),
    ],
)
def test_bad_scale_out_input_is_one_line(tmp_path, capsys, extra, needle):
    code = cli.main(["sweep", str(_file(tmp_path)), "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and "\n" not in err
    assert not (tmp_path / "o" / "chunks").exists()  # validated before computing


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one_and_a_killed_peer_loses_no_chunk(tmp_path):
    """jax.distributed on 127.0.0.1 (CPU, gloo, one device per process): the results equal a
    single process over two devices, row for row. Then one of two processes is killed mid-sweep:
    the other stops with one clear line, the finished chunks stay, and --resume in one process
    finishes the folder with the same rows."""
    import signal
    import time

    s = _file(tmp_path, SWEEP.replace("n = 12", "n = 24").replace('controllers = ["adaptive", "pid"]', 'controllers = ["adaptive"]').replace("keep_traces = 2", "keep_traces = 0"))
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}

    def pair(out, port):
        args = lambda i: [sys.executable, "-m", "qjax", "sweep", str(s), "--out", str(out), "--coordinator", f"127.0.0.1:{port}",  # noqa: E731
                          "--num-processes", "2", "--process-id", str(i), "--quiet", "--no-report"]  # fmt: skip
        return [subprocess.Popen(args(i), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True) for i in range(2)]

    single = tmp_path / "single"
    code = f"import qjax; qjax.use_cpu_devices(2); from qjax.study import sampling, sweep; sweep.run(sampling.load({str(s)!r}), {str(single)!r}, quiet=True)"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300, env=env)
    ref = pd.read_parquet(single / "results.parquet")

    procs = pair(tmp_path / "two", _free_port())
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    pd.testing.assert_frame_equal(ref, pd.read_parquet(tmp_path / "two" / "results.parquet"), check_exact=True)

    killed = tmp_path / "killed"
    p0, p1 = pair(killed, _free_port())
    t0 = time.time()
    while len(list((killed / "chunks").glob("chunk-*.parquet"))) < 3 and time.time() - t0 < 240:
        time.sleep(0.1)
    os.killpg(p1.pid, signal.SIGKILL)
    _, err = p0.communicate(timeout=240)
    kept = sorted((killed / "chunks").glob("chunk-*.parquet"))
    assert p0.returncode == 1 and "another process of this multi-process run stopped" in err and "--resume" in err, err[-2000:]
    assert len(err.strip().splitlines()) == 1 and 3 <= len(kept) < 12
    code = code.replace(repr(str(single)), repr(str(killed)) + ", resume=True")  # one process, two devices
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300, env=env)
    pd.testing.assert_frame_equal(ref, pd.read_parquet(killed / "results.parquet"), check_exact=True)


def test_the_median_band_covers_at_every_n_at_once():
    """The median's confidence sequence (--until-half-width with --metric) must cover the true
    median at n = 25, 100, 400 and 1600 *simultaneously* in >= 95 % (minus 3 standard errors) of
    400 runs of an exponential metric (median log 2)."""
    rng = np.random.default_rng(3)
    runs = 400
    hits = 0
    for _ in range(runs):
        x = rng.exponential(1.0, 1600)
        hits += all(lo <= np.log(2) <= hi for lo, hi in (stats.median_confidence_sequence(x[:n]) for n in (25, 100, 400, 1600)))
    assert hits / runs >= 0.95 - 3 * np.sqrt(0.95 * 0.05 / runs)
    lo, hi = stats.median_confidence_sequence(rng.exponential(1.0, 5))
    assert lo == -np.inf or hi == np.inf  # five values cannot bound the median at 95 %
