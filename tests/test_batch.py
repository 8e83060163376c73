"""Batch processing on a local Dask cluster: failures isolated, re-runs resume."""

from __future__ import annotations

import csv

import pytest

from flytrack.batch import output_names, run_batch
from flytrack.synth import SynthConfig, synthesize


@pytest.fixture(scope="module")
def three_recordings(tmp_path_factory):
    base = tmp_path_factory.mktemp("batch")
    recs = [synthesize(base / f"take{i}", SynthConfig(fly="model", frames=8, size=192, fly_px=60.0,
                                                      seed=90 + i, masks=False))
            for i in range(3)]
    (recs[2] / "cam2" / "000004.png").write_bytes(b"not a png")  # a corrupt frame file
    return recs


def test_a_failure_stays_alone_and_a_rerun_resumes(three_recordings, tmp_path):
    out = tmp_path / "out"
    seen = []
    rows = run_batch(three_recordings, out, workers=2, progress=seen.append)
    assert len(seen) == 3
    assert [r["status"] for r in rows[:2]] == ["ok", "ok"]
    assert rows[2]["status"] == "failed" and "000004.png" in rows[2]["message"]
    assert rows[2]["frames"] == 4  # what was tracked before the bad frame is kept apart
    assert (out / "take2.failed" / "pose.csv").exists() and not (out / "take2").exists()
    for name in ("take0", "take1"):
        assert {p.name for p in (out / name).iterdir()} >= {"pose.csv", "track.h5",
                                                           "kinematics.csv", "summary.json"}
    with (out / "batch_summary.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [t["status"] for t in table] == ["ok", "ok", "failed"]
    # a killed run leaves a temporary folder at most; a re-run removes it, skips the
    # finished recordings and tries the failed one again
    (out / ".partial-take1-123").mkdir()
    before = (out / "take0" / "pose.csv").stat().st_mtime_ns
    rows2 = run_batch(three_recordings, out, workers=1)
    assert [r["status"] for r in rows2] == ["done before", "done before", "failed"]
    assert (out / "take0" / "pose.csv").stat().st_mtime_ns == before
    assert not list(out.glob(".partial-*"))


def test_output_names_are_distinct(tmp_path):
    assert output_names([tmp_path / "a", tmp_path / "x" / "a", tmp_path / "b"]) == [
        "a", "a-2", "b"]


def test_killing_a_batch_leaves_no_truncated_output(three_recordings, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    recs = [str(r) for r in three_recordings[:2]]
    cmd = [sys.executable, "-m", "flytrack.cli", "batch", *recs, "-o", str(out),
           "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        t0 = time.time()
        while not (out / "take0").is_dir() and time.time() - t0 < 120:
            time.sleep(0.05)
        assert (out / "take0").is_dir(), "the first recording did not finish in time"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = [p for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")]
    for d in done:  # every result folder is whole
        assert {"pose.csv", "track.h5", "kinematics.csv", "strokes.csv",
                "summary.json", "kinematics.h5"} <= {p.name for p in d.iterdir()}
    rows = run_batch(three_recordings[:2], out, workers=1)
    assert rows[0]["status"] == "done before" and rows[1]["status"] == "ok"
    assert not list(out.glob(".partial-*")) and not list(out.rglob("*.tmp*"))
