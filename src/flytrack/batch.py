"""Many recordings at once on dask.distributed (``flytrack batch REC... -o OUT``).

Each recording is one task on a worker process: load, track, write. Its outputs are
written into a temporary folder beside ``OUT/<name>`` and renamed when complete, so a
result folder is whole or absent: killing a batch leaves no truncated output, and a re-run
skips the recordings whose folder exists and does the others (left-over temporary folders
are removed). A recording that fails (bad input, a corrupt frame) fails alone: its error is
in the summary, what it tracked before failing is kept in ``OUT/<name>.failed`` and it is
tried again on the next run. ``OUT/batch_summary.csv`` lists every recording.
"""

from __future__ import annotations

import os
import shutil
import time
from collections import Counter
from pathlib import Path

from .errors import InputError

__all__ = ["SUMMARY_COLUMNS", "output_names", "run_batch", "track_one"]

SUMMARY_COLUMNS = ("recording", "frames", "status", "mean_residual_px", "seconds", "output",
                   "message")
_PARTIAL = ".partial-"
_PRIORS: dict = {}


def output_names(recordings: list[Path]) -> list[str]:
    """A distinct output folder name per recording (its folder's name, numbered if taken)."""
    names, seen = [], Counter()
    for r in recordings:
        r = Path(r)
        base = (r.parent.name if r.is_file() else r.name) or "recording"
        seen[base] += 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def _single_threaded() -> None:
    """One core per task: workers run side by side (the batch's parallelism is theirs)."""
    import cv2

    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - numpy's BLAS then uses its own default
        pass


def track_one(recording: str, out_dir: str, options: dict) -> dict:
    """Track one recording into ``out_dir`` (atomically); a summary row, never an exception."""
    import numpy as np

    from .analysis import recording_checksums
    from .errors import FlytrackError
    from .io import load_recording
    from .prior import MotionDatabase, default_database, read_pose_csv
    from .track import TrackConfig, track_recording
    from .track_output import write_track

    _single_threaded()
    t0 = time.perf_counter()
    out = Path(out_dir)
    row = {"recording": recording, "frames": 0, "status": "failed", "mean_residual_px": None,
           "seconds": 0.0, "output": "", "message": ""}
    tmp = out.parent / f"{_PARTIAL}{out.name}-{os.getpid()}"
    try:
        rec = load_recording(recording)
        key = ("none",) if options.get("no_prior") else tuple(options.get("prior") or ())
        if key not in _PRIORS:  # built once per worker process, reused by its next tasks
            if key == ("none",):
                _PRIORS[key] = None
            elif key:
                _PRIORS[key] = MotionDatabase([read_pose_csv(p) for p in key])
            else:
                _PRIORS[key] = default_database()
        # frames are read in the tracking thread: a worker uses one core, the cluster the rest
        result = track_recording(rec, prior=_PRIORS[key], config=TrackConfig(read_workers=0))
        if tmp.exists():
            shutil.rmtree(tmp)
        write_track(result, tmp, up=rec.up, options={"batch": True, **options,
                                                     "recording": str(rec.path.resolve())},
                    inputs=recording_checksums(rec.path))
        row["frames"] = result.n
        res = np.asarray(result.residual_px, float)
        row["mean_residual_px"] = float(np.nanmean(res)) if np.isfinite(res).any() else None
        counts = Counter(result.status)
        if result.message:
            row["message"] = result.message
            final = out.with_name(out.name + ".failed")
        else:
            row["status"] = "ok" if counts.get("ok", 0) == result.n else ", ".join(
                f"{k} {v}" for k, v in sorted(counts.items()))
            final = out
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        row["output"] = str(final)
    except (FlytrackError, OSError, ValueError, RuntimeError) as exc:
        row["message"] = str(exc) or type(exc).__name__
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    row["seconds"] = time.perf_counter() - t0
    return row


def _write_summary(path: Path, rows: list[dict]) -> None:
    import csv
    import io

    from .io import atomic_path

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r[k] is None else r[k]) for k in SUMMARY_COLUMNS})
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


def run_batch(recordings, out: str | Path, *, scheduler: str | None = None,
              workers: int | None = None, options: dict | None = None, progress=None,
              redo: bool = False) -> list[dict]:
    """Track ``recordings`` into ``out/<name>`` on a Dask cluster; return the summary rows.

    ``scheduler``: address of a running scheduler; else an embedded LocalCluster with
    ``workers`` single-threaded worker processes (default: one per core, at most one per
    recording). ``progress`` is called with each finished row. ``redo`` tracks finished
    recordings again (their old result is replaced only when the new one is complete).
    """
    from dask.distributed import Client, LocalCluster, as_completed

    recordings = [Path(r) for r in recordings]
    if not recordings:
        raise InputError("Expected one or more recordings, got none")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for left in [*out.glob(f"{_PARTIAL}*"), *out.glob(".*.tmp*")]:  # of a killed batch
        if left.is_dir():
            shutil.rmtree(left, ignore_errors=True)
        else:
            left.unlink(missing_ok=True)
    names = output_names(recordings)
    rows: dict[int, dict] = {}
    todo = []
    for i, (rec, name) in enumerate(zip(recordings, names, strict=True)):
        if (out / name).is_dir() and not redo:
            rows[i] = {"recording": str(rec), "frames": None, "status": "done before",
                       "mean_residual_px": None, "seconds": 0.0, "output": str(out / name),
                       "message": "skipped: finished in an earlier run"}
            if progress:
                progress(rows[i])
        else:
            todo.append(i)
    if todo:
        cluster = None
        if scheduler:
            client = Client(scheduler)
        else:
            n = workers or min(os.cpu_count() or 1, len(todo))
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=40)
            client = Client(cluster)
        try:
            futures = {client.submit(track_one, str(recordings[i]), str(out / names[i]),
                                     options or {}, pure=False, key=f"track-{names[i]}-{i}"): i
                       for i in todo}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    rows[i] = fut.result()
                except Exception as exc:  # a worker died: that recording fails alone
                    rows[i] = {"recording": str(recordings[i]), "frames": 0,
                               "status": "failed", "mean_residual_px": None, "seconds": 0.0,
                               "output": "", "message": f"worker failed: {exc}"}
                if progress:
                    progress(rows[i])
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[i] for i in range(len(recordings))]
    _write_summary(out / "batch_summary.csv", ordered)
    return ordered
