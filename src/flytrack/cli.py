"""The ``flytrack`` command line: a thin click group whose commands import their workers lazily.

Every :class:`~flytrack.errors.FlytrackError` (and a bad option) becomes one line on stderr
and exit code 2; nothing a user has is overwritten unless ``--overwrite`` is given.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from . import __version__
from .errors import FlytrackError


class _Group(click.Group):
    """A click group that turns flytrack's errors into one line and exit code 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except FlytrackError as exc:
            click.echo(f"flytrack: error: {exc}", err=True)
            sys.exit(2)
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            click.echo(f"flytrack: error: {where}{exc.strerror or exc}", err=True)
            sys.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="flytrack")
def cli():
    """Automated 3D tracking of insect body and wing motion from multi-camera video."""


def _parse_size(value: str | None) -> tuple[int, int] | None:
    """``--size``: ``N`` (square) or ``WxH``."""
    from .errors import InputError

    if value is None:
        return None
    parts = value.lower().split("x")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        nums = []
    if len(nums) not in (1, 2) or min(nums) < 1:
        raise InputError(f"--size: expected N or WxH (pixels), got {value!r}")
    return (nums[0], nums[-1])


def _parse_frames(value: str | None) -> tuple[int | None, tuple[int, int] | None]:
    """``--frames``: ``N`` (a count) or ``A:B`` (rows A to B-1 of a motion)."""
    from .errors import InputError

    if value is None:
        return None, None
    try:
        if ":" in value:
            a, b = (int(v) for v in value.split(":"))
            if a < 0 or b <= a:
                raise ValueError
            return None, (a, b)
        n = int(value)
        if n < 1:
            raise ValueError
        return n, None
    except ValueError:
        raise InputError(f"--frames: expected a count N >= 1 or a range A:B, got "
                         f"{value!r}") from None


def _parse_up(value: str) -> tuple[float, float, float]:
    from .errors import InputError

    try:
        up = tuple(float(v) for v in value.split(","))
    except ValueError:
        up = ()
    if len(up) != 3 or not any(up):
        raise InputError(f"--up: expected three numbers X,Y,Z not all zero, got {value!r}")
    return up


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--scenario", type=click.Choice(["voluntary", "escape", "takeoff"]),
              default="voluntary", show_default=True,
              help="Kind of take-off (takeoff: from folded wings).")
@click.option("--motion", type=click.Path(path_type=Path), default=None,
              help="Draw this motion (a table with pose.csv's columns) instead of a scenario.")
@click.option("--calibration", type=click.Path(path_type=Path), default=None,
              help="With --motion: the rig to see it through (any calibration flytrack reads).")
@click.option("--pixel-origin", type=click.Choice(["top-left", "bottom-left"]),
              default="top-left", show_default=True, help="Pixel origin of a DLT calibration.")
@click.option("--up", "up_spec", default="0,0,1", show_default=True,
              help="With --motion: the world direction opposite gravity, X,Y,Z.")
@click.option("--body-length", type=click.FloatRange(0.1, 100.0), default=None,
              help="With --motion: the fly's body length, head tip to tail tip, mm.")
@click.option("--wing-length", type=click.FloatRange(0.1, 100.0), default=None,
              help="With --motion: the wing's length, hinge to tip, mm.")
@click.option("--frames", "frame_spec", default=None,
              help="Number of frames (default 300), or rows A:B of the motion.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--fps", type=click.FloatRange(min=1.0), default=None,
              help="Frame rate [default: 6000, or the motion's own].")
@click.option("--cameras", type=click.IntRange(2, 4), default=3, show_default=True)
@click.option("--size", "size_spec", default=None,
              help="Image size in pixels, N or WxH [default: 512].")
@click.option("--noise", type=click.FloatRange(0.0, 0.5), default=0.012, show_default=True,
              help="Sensor noise (standard deviation, fraction of white at the background).")
@click.option("--blur/--no-blur", default=True, show_default=True,
              help="Motion blur over the 50 us shutter.")
@click.option("--defocus/--no-defocus", default=True, show_default=True,
              help="Defocus as the fly leaves the focal plane.")
@click.option("--legs/--no-legs", default=True, show_default=True, help="Draw legs.")
@click.option("--pipette/--no-pipette", default=True, show_default=True,
              help="Draw the glass pipette the fly starts from.")
@click.option("--fly", type=click.Choice(["unlike", "model"]), default="unlike",
              show_default=True,
              help="Draw a fly unlike the tracker's model, or the model itself.")
@click.option("--fly-px", type=click.FloatRange(min=5.0), default=90.0, show_default=True,
              help="Length of the fly in the images, pixels.")
@click.option("--scale", "shape_scale", type=click.FloatRange(min=0.1), default=1.0,
              show_default=True, help="Size of the fly relative to the default female.")
@click.option("--proportions", type=click.FloatRange(0.0, 0.49), default=0.0,
              show_default=True, help="Random change of the fly's proportions, +- fraction.")
@click.option("--random-orientation", is_flag=True,
              help="Start from a body orientation uniform over all rotations.")
@click.option("--masks/--no-masks", default=True, show_default=True,
              help="Write the truth masks (truth_masks.h5).")
@click.option("--no-init-points", is_flag=True, help="Do not write init_points.csv.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
def synth(out, scenario, motion, calibration, pixel_origin, up_spec, body_length, wing_length,
          frame_spec, seed, fps, cameras, size_spec, noise, blur, defocus, legs, pipette, fly,
          fly_px, shape_scale, proportions, random_orientation, masks, no_init_points,
          overwrite):
    """Write a synthetic recording with ground truth into folder OUT: a random take-off, or
    a given --motion through a given --calibration."""
    from tqdm import tqdm

    from .errors import InputError
    from .synth import SynthConfig, synthesize

    count, frame_range = _parse_frames(frame_spec)
    size = _parse_size(size_spec)
    if (motion is None) != (calibration is None):
        raise InputError("--motion and --calibration: expected both or neither, got "
                         + ("--motion only" if motion is not None else "--calibration only"))
    if motion is None:
        if frame_range is not None:
            raise InputError(f"--frames: a range A:B applies to --motion, got {frame_spec!r}")
        if size is not None and size[0] != size[1]:
            raise InputError(f"--size: the synthetic rig's images are square, got {size_spec!r}")
        if up_spec != "0,0,1":
            raise InputError(f"--up: applies to --motion (scenarios fly with +z up), got "
                             f"{up_spec!r}")
        for name, v in (("--body-length", body_length), ("--wing-length", wing_length)):
            if v is not None:
                raise InputError(f"{name}: applies to --motion (use --scale), got {v}")
        cfg = SynthConfig(scenario=scenario, frames=count or 300, seed=seed, fps=fps or 6000.0,
                          cameras=cameras, size=size[0] if size else 512, noise=noise,
                          motion_blur=blur, defocus=defocus, fly_px=fly_px,
                          shape_scale=shape_scale, proportions=proportions,
                          orientation="random" if random_orientation else "upright",
                          masks=masks, fly=fly, legs=legs, pipette=pipette,
                          init_points=not no_init_points)
    else:
        if not motion.is_file():
            raise InputError(f"--motion: {motion}: no such file")
        if count is not None:
            frame_range = (0, count)
        cfg = SynthConfig(motion=str(motion), calibration=str(calibration),
                          pixel_origin=pixel_origin, up=_parse_up(up_spec),
                          body_length=body_length, wing_length=wing_length,
                          frame_range=frame_range, seed=seed, fps=fps, image_size=size,
                          noise=noise, motion_blur=blur, defocus=defocus, masks=masks, fly=fly,
                          legs=legs, pipette=pipette, init_points=not no_init_points)
    done = [0]

    def progress(k):
        done[0] += k
        bar.update(k)

    with tqdm(total=cfg.frames if motion is None else None, unit="frame", desc="synth",
              disable=None, leave=False) as bar:
        path = synthesize(out, cfg, overwrite=overwrite, progress=progress)
    n = done[0]
    what = f"{motion.name} through {calibration.name}" if motion is not None else scenario
    click.echo(f"wrote {n} frames ({what}, {fly} fly, seed {seed}) to {path}")


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Folder for masks.h5, segmentation.csv, overlay.png, histogram.png.")
@click.option("--frames", "frame_spec", default=None, help="Frames A:B (B exclusive).")
@click.option("--overlay-frame", type=int, default=None,
              help="Frame shown in overlay.png and histogram.png (default: the middle one).")
@click.option("--estimate-background", is_flag=True,
              help="Ignore the recording's background images and estimate them from frames.")
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
def segment(recording, output, frame_spec, overlay_frame, estimate_background, overwrite):
    """Segment RECORDING into body and appendage masks, for looking at."""
    from tqdm import tqdm

    from .errors import InputError
    from .io import load_recording, parse_frame_range
    from .segment_report import run_segment

    rec = load_recording(recording)
    frames = parse_frame_range(frame_spec, rec.n_frames, first=rec.first_frame)
    if overlay_frame is not None and overlay_frame not in frames:
        raise InputError(f"--overlay-frame: expected a frame in {frames.start}:{frames.stop}, "
                         f"got {overlay_frame}")
    if estimate_background:
        rec.background_files = [None] * len(rec.cameras)
    with tqdm(total=len(frames), unit="frame", desc="segment", disable=None, leave=False) as bar:
        summary = run_segment(rec, output, frames=frames, overlay_frame=overlay_frame,
                              overwrite=overwrite, progress=bar.update)
    st = ", ".join(f"{k} {v}" for k, v in sorted(summary["statuses"].items()))
    click.echo(f"segmented {summary['frames']} frames x {summary['cameras']} cameras "
               f"({st}) into {output}")


def _load_prior(prior_files, no_prior):
    from .prior import MotionDatabase, default_database, read_pose_csv

    if no_prior:
        return None
    if prior_files:
        return MotionDatabase([read_pose_csv(p) for p in prior_files])
    return default_database()


#: what track.h5's options say of the search about the span when it is on
SPAN_SEARCH_SAID = ("wings that fit worse than the median or that two views see along "
                    "their plane, searched until none changes")


#: what track.h5's options say of the prediction by default
OWN_WINGBEATS_SAID = ("the track's own wingbeats before, once it has a wingbeat of them; "
                      "the database before that")


def _run_track(recording, output, frame_spec, prior_files, no_prior, overwrite, *,
               auto_init=False, fit_shape=False, keyframes=None, progress=None,
               keep_turned_over=False, fixed_wings=False, one_way=False, model_axis=False,
               no_span_search=False, database_only=False):
    """Track a recording into ``output``; return (result, paths, seconds).

    ``keyframes``: a keyframes.csv to anchor the track on (keyframes.py); ``progress``
    (done, total) is called as frames are tracked, besides the progress bar."""
    import time

    from tqdm import tqdm

    from .analysis import recording_checksums
    from .io import check_outputs, load_recording, parse_frame_range
    from .track import TrackConfig, track_recording
    from .track_output import OUTPUTS, write_track

    rec = load_recording(recording)
    frames = parse_frame_range(frame_spec, rec.n_frames, first=rec.first_frame)
    check_outputs(Path(output), OUTPUTS, overwrite=overwrite)
    prior = _load_prior(prior_files, no_prior)
    from .span_search import SpanSearchConfig
    from .wingflip import FlipConfig

    config = TrackConfig(auto_init=auto_init, fit_shape=fit_shape, fit_wings=not fixed_wings,
                         flip=FlipConfig(enabled=not keep_turned_over), both_ways=not one_way,
                         span_search=SpanSearchConfig(enabled=not no_span_search),
                         click_axis_max_deg=None if model_axis else
                         TrackConfig.click_axis_max_deg, own_wingbeats=not database_only)
    kfs = None
    if keyframes is not None:
        from .errors import RecordingError
        from .keyframes import keyframe_work, keyframes_shape, read_keyframes

        kfs = read_keyframes(keyframes, n_frames=rec.n_frames, first_frame=rec.first_frame)
        if not kfs:
            raise RecordingError(f"{keyframes}: no keyframes in the file")
    # frames done: forward (and backward, both ways), or forward, then backward from each
    # keyframe to the one before it
    total = len(frames) * (1 if one_way else 2) if kfs is None else keyframe_work(frames, kfs)
    t0 = time.perf_counter()
    with tqdm(total=total, unit="frame", desc="track", disable=None, leave=False) as bar:
        done = [0]

        def step(n):
            bar.update(n)
            done[0] += n
            if progress is not None:
                progress(done[0], total)

        if kfs is None:
            result = track_recording(rec, frames=frames, prior=prior, progress=step,
                                     config=config)
        else:
            from .keyframes import track_with_keyframes

            result = track_with_keyframes(rec, frames, kfs, prior=prior, config=config,
                                          shape=keyframes_shape(keyframes), progress=step)
    seconds = time.perf_counter() - t0
    options = {"frames": f"{frames.start}:{frames.stop}", "prior": [str(p) for p in prior_files]
               or ("none" if no_prior else "default"),
               "init": "auto" if auto_init or rec.init_points is None else "init points",
               "recording": str(rec.path.resolve()),
               "wing_rotation": "as fitted" if keep_turned_over else "leading edge leads",
               "wing_outline": "the model's" if fixed_wings else "chord profile fitted",
               "wings": "forward only" if one_way else "better of forward and backward",
               "span_search": "off" if no_span_search else SPAN_SEARCH_SAID,
               "prediction": ("constant velocity" if no_prior else
                              "the database" if database_only else OWN_WINGBEATS_SAID),
               "body_axis": ("the model's" if not result.shape.axis_pitch_deg else
                             "the clicked head-tail line (the model's outline turned "
                             f"{result.shape.axis_pitch_deg:+.1f} deg about the body y axis)")}
    if keyframes is not None:
        options["keyframes"] = str(Path(keyframes).resolve())
    paths = write_track(result, output, up=rec.up, options=options, overwrite=overwrite,
                        inputs=recording_checksums(rec.path))
    from .analysis import view_notes_lines

    if result.started_at is not None:
        click.echo(f"note: the masks gave no pose before frame {result.started_at}: tracked "
                   f"from there, and backwards to frame {frames.start}", err=True)
    _echo_warnings(view_notes_lines(result.view_notes))
    return result, paths, seconds


def _status_line(result) -> str:
    from collections import Counter

    counts = Counter(result.status)
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Folder for pose.csv, track.h5 and kinematics.csv.")
@click.option("--frames", "frame_spec", default=None, help="Frames A:B (B exclusive).")
@click.option("--prior", "prior_files", multiple=True, type=click.Path(path_type=Path),
              help="pose.csv files of tracked flights for the motion prior (repeatable); "
                   "default: the database flytrack ships.")
@click.option("--no-prior", is_flag=True, help="Predict at constant velocity only.")
@click.option("--auto-init", is_flag=True,
              help="Find the first pose from the images even when there are init points "
                   "(the default without them).")
@click.option("--fit-shape", is_flag=True,
              help="Fit the body's width profile and head to the first frame's masks.")
@click.option("--keyframes", type=click.Path(path_type=Path), default=None,
              help="keyframes.csv of poses set by hand (flytrack review): each is kept and "
                   "the track runs forward and backward from it.")
@click.option("--keep-turned-over", is_flag=True,
              help="Keep each wing's rotation about its span as fitted: do not turn over a "
                   "wing whose trailing edge leads through mid-stroke.")
@click.option("--fixed-wings", is_flag=True,
              help="Keep the model's wing outline (scaled to the fly): do not fit its chord "
                   "profile along the span to the first tracked frames.")
@click.option("--one-way", is_flag=True,
              help="Track forward only (about twice as fast): do not also track the "
                   "recording backwards and take each frame's better-fitting wings.")
@click.option("--no-span-search", is_flag=True,
              help="Do not search each badly fitting wing's rotation about its span again "
                   "once the track is done (faster; the angle of attack less accurate).")
@click.option("--database-only", is_flag=True,
              help="Predict the wings from the database alone, as the paper does: not from "
                   "the track's own wingbeats before.")
@click.option("--model-axis", is_flag=True,
              help="Measure the body's angles about the model's own axis: do not turn the "
                   "body frame to the head-tail line of the clicked init points.")
@click.option("--overwrite", is_flag=True, help="Replace existing outputs.")
def track(recording, output, frame_spec, prior_files, no_prior, auto_init, fit_shape,
          keyframes, keep_turned_over, fixed_wings, one_way, no_span_search, database_only,
          model_axis, overwrite):
    """Track the fly's body and wings in RECORDING."""
    result, paths, seconds = _run_track(recording, output, frame_spec, prior_files, no_prior,
                                        overwrite, auto_init=auto_init, fit_shape=fit_shape,
                                        keyframes=keyframes,
                                        keep_turned_over=keep_turned_over,
                                        fixed_wings=fixed_wings, one_way=one_way,
                                        model_axis=model_axis, no_span_search=no_span_search,
                                        database_only=database_only)
    click.echo(f"tracked {result.n} frames in {seconds:.1f} s ({result.n / seconds:.1f} "
               f"frames/s): {_status_line(result)}")
    if result.message:
        click.echo(f"warning: {result.message}", err=True)
    for p in paths.values():
        click.echo(f"  {p}")


@cli.command()
@click.option("-o", "--output", type=click.Path(path_type=Path), default=Path("flytrack-demo"),
              show_default=True, help="Folder for the synthetic recording and its track.")
@click.option("--frames", type=click.IntRange(20, 5000), default=300, show_default=True)
@click.option("--seed", type=int, default=2009, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace the demo folder if it exists.")
def demo(output, frames, seed, overwrite):
    """Synthesize a voluntary take-off, track it and print the accuracy against its truth."""
    from .evaluate import accuracy_table, evaluate_against_truth
    from .io import prepare_output_dir
    from .synth import SynthConfig, synthesize

    prepare_output_dir(output, overwrite=overwrite)
    rec_dir = output / "recording"
    click.echo(f"synthesizing a voluntary take-off ({frames} frames, 3 cameras) ...")
    synthesize(rec_dir, SynthConfig(frames=frames, seed=seed), overwrite=overwrite)
    click.echo("tracking ...")
    result, paths, seconds = _run_track(rec_dir, output / "track", None, (), False, overwrite)
    click.echo(f"tracked {result.n} frames in {seconds:.1f} s ({result.n / seconds:.1f} "
               f"frames/s): {_status_line(result)}")
    table = evaluate_against_truth(output / "track", rec_dir / "truth.csv")
    click.echo(accuracy_table(table))
    click.echo(f"recording: {rec_dir}")
    for p in paths.values():
        click.echo(f"  {p}")


def _echo_warnings(messages) -> None:
    for m in messages:
        click.echo(f"warning: {m}", err=True)


def _summary_line(summary: dict) -> str:
    def fmt(v, spec, unit):
        return "n/a" if v is None else f"{v:{spec}}{unit}"

    steady = summary["time_to_steady_flight_s"]
    return (f"{summary['strokes_left']} left and {summary['strokes_right']} right strokes, "
            f"wingbeat {fmt(summary['wingbeat_frequency_hz'], '.1f', ' Hz')}, amplitude "
            f"{fmt(summary['stroke_amplitude_deg'], '.1f', ' deg')}, mean body speed "
            f"{fmt(summary['body_speed_mean_mm_s'], '.0f', ' mm/s')}, steady flight after "
            f"{fmt(None if steady is None else 1e3 * steady, '.1f', ' ms')}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--wing-cutoff", type=click.FloatRange(min=0.0, min_open=True), default=1000.0,
              show_default=True, help="Low-pass cut-off for the wings, Hz.")
@click.option("--body-cutoff", type=click.FloatRange(min=0.0, min_open=True), default=250.0,
              show_default=True, help="Low-pass cut-off for body position and orientation, Hz.")
@click.option("--no-smooth", is_flag=True, help="Write the raw angles (no filtering).")
@click.option("--fps", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Frame rate, when OUT has no track.h5 (default: from time_s).")
@click.option("--overwrite", is_flag=True, help="Replace existing kinematics outputs.")
def kinematics(out, wing_cutoff, body_cutoff, no_smooth, fps, overwrite):
    """From OUT/pose.csv to kinematics.csv, strokes.csv and summary.json in OUT."""
    from .analysis import KINEMATICS_OUTPUTS, run_kinematics

    summary = run_kinematics(out, fps=fps, wing_cutoff_hz=wing_cutoff,
                             body_cutoff_hz=body_cutoff, smooth=not no_smooth,
                             overwrite=overwrite)
    _echo_warnings(summary["warnings"])
    click.echo(_summary_line(summary))
    for name in KINEMATICS_OUTPUTS:
        click.echo(f"  {Path(out) / name}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--truth", type=click.Path(path_type=Path), required=True,
              help="truth.csv, a pose.csv (e.g. a manual digitization), a kinematics.csv or "
                   "a DLTdv xyzpts.csv of the six landmarks.")
@click.option("--first-frame", type=int, default=0, show_default=True,
              help="Frame of the first row of an xyzpts file.")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Folder for errors.csv, errors.png, evaluation.json (default: OUT).")
@click.option("--overwrite", is_flag=True, help="Replace existing evaluation outputs.")
def evaluate(out, truth, first_frame, output, overwrite):
    """Errors of the track in OUT against a reference (the paper's Fig. 9D / 11 table)."""
    from .evaluate import EVALUATION_OUTPUTS, accuracy_table, write_evaluation

    table = write_evaluation(out, truth, out=output, first_frame=first_frame,
                             overwrite=overwrite)
    click.echo(f"{int(table['frames'])} frames in common with {truth}; body length "
               f"{table['body_length_mm']:.2f} mm")
    click.echo(accuracy_table(table))
    for name in EVALUATION_OUTPUTS:
        click.echo(f"  {Path(output or out) / name}")


@cli.command()
@click.argument("outs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="File name without suffix (default: OUT/flight for one track, "
                   "./comparison for several).")
@click.option("--strokes", "stroke_list", default=None,
              help="Comma-separated stroke numbers to draw wing chords for (default: the "
                   "first, middle and last).")
@click.option("--overwrite", is_flag=True, help="Replace existing figures.")
def plot(outs, output, stroke_list, overwrite):
    """Figures of tracks: one OUT gives the paper's Fig. 13 layout, several its Fig. 17."""
    from .analysis import read_strokes, read_track
    from .errors import InputError, OutputExistsError
    from .evaluate import read_kinematics
    from .plot import compare_figure, flight_figure, write_figure

    chosen = None
    if stroke_list:
        try:
            chosen = [int(v) for v in stroke_list.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"--strokes: expected comma-separated whole numbers, got "
                             f"{stroke_list!r}") from None
    stem = output or (outs[0] / "flight" if len(outs) == 1 else Path("comparison"))
    for suffix in (".png", ".pdf"):
        p = Path(f"{stem}{suffix}")
        if p.exists() and not overwrite:
            raise OutputExistsError(f"{p}: already exists (pass --overwrite to replace it)")
    flights = []
    for out in outs:
        for name in ("kinematics.csv", "strokes.csv"):
            if not (out / name).exists():
                raise InputError(f"{out}: no {name}; expected a track folder (run "
                                 "'flytrack track' or 'flytrack kinematics' first)")
        flights.append((str(out), read_kinematics(out / "kinematics.csv"),
                        read_strokes(out / "strokes.csv")))
    if len(outs) == 1:
        poses = read_track(outs[0]) if (outs[0] / "pose.csv").exists() else None
        kin = flights[0][1]
        state = None
        if poses is not None:  # the poses on the kinematics' frames (poses are gap-free)
            import numpy as np

            k = kin["frame"].astype(int) - int(poses.frames[0])
            inside = (k >= 0) & (k < len(poses.frames))
            state = np.full((len(k), 15), np.nan)
            state[inside] = poses.state[k[inside]]
        fig = flight_figure(kin, flights[0][2], state, poses.shape if poses else None,
                            chosen_strokes=chosen, title=str(outs[0]))
    else:
        fig, skipped = compare_figure(flights)
        for name in skipped:
            click.echo(f"warning: {name}: fewer than three strokes; left out", err=True)
    for p in write_figure(fig, stem):
        click.echo(f"wrote {p}")


@cli.command()
@click.argument("recordings", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Folder for one result folder per recording and batch_summary.csv.")
@click.option("--scheduler", default=None, help="Address of a running Dask scheduler "
              "(default: an embedded local cluster).")
@click.option("--workers", type=click.IntRange(1, 512), default=None,
              help="Worker processes of the local cluster (default: one per core).")
@click.option("--prior", "prior_files", multiple=True, type=click.Path(path_type=Path),
              help="pose.csv files for the motion prior (repeatable).")
@click.option("--no-prior", is_flag=True, help="Predict at constant velocity only.")
@click.option("--redo", is_flag=True, help="Track recordings finished in an earlier run again.")
def batch(recordings, output, scheduler, workers, prior_files, no_prior, redo):
    """Track many RECORDINGS on Dask; finished ones are skipped when run again."""
    from tqdm import tqdm

    from .batch import run_batch

    with tqdm(total=len(recordings), unit="recording", desc="batch", disable=None) as bar:
        def progress(row):
            bar.update(1)
            if row["status"] == "failed":
                tqdm.write(f"failed: {row['recording']}: {row['message']}", file=sys.stderr)

        rows = run_batch(recordings, output, scheduler=scheduler, workers=workers,
                         options={"prior": [str(p) for p in prior_files], "no_prior": no_prior},
                         progress=progress, redo=redo)
    click.echo(f"{'recording':32s} {'frames':>6s} {'status':>16s} {'residual':>8s} "
               f"{'seconds':>8s}")
    for r in rows:
        res = "" if r["mean_residual_px"] is None else f"{r['mean_residual_px']:.2f}"
        frames = "" if r["frames"] is None else str(r["frames"])
        click.echo(f"{str(r['recording'])[-32:]:32s} {frames:>6s} {r['status'][:16]:>16s} "
                   f"{res:>8s} {r['seconds']:8.1f}")
    failed = sum(r["status"] == "failed" for r in rows)
    click.echo(f"{len(rows) - failed} of {len(rows)} recordings done; summary in "
               f"{output / 'batch_summary.csv'}")
    if failed:
        sys.exit(1)


@cli.group(cls=_Group)
def calib():
    """Convert and check camera calibrations."""


def _parse_sizes(spec):
    from .errors import InputError

    if not spec:
        return None
    try:
        return [tuple(int(v) for v in s.lower().split("x")) for s in spec.split(",")]
    except ValueError:
        raise InputError(f"--sizes: expected WIDTHxHEIGHT,... e.g. 512x512,512x512, got "
                         f"{spec!r}") from None


@calib.command("convert")
@click.argument("source", type=click.Path(path_type=Path))
@click.argument("target", type=click.Path(path_type=Path))
@click.option("--to", "fmt", type=click.Choice(["dlt", "anipose", "flytrack"]), default=None,
              help="Format to write (default: from TARGET's name: .csv DLT, .toml flytrack).")
@click.option("--sizes", default=None,
              help="Image sizes WIDTHxHEIGHT per camera, comma-separated (a DLT file has none).")
@click.option("--pixel-origin", type=click.Choice(["top-left", "bottom-left"]),
              default="top-left", show_default=True,
              help="Pixel origin of a DLT file read or written (DLTdv, easyWand: bottom-left).")
@click.option("--overwrite", is_flag=True, help="Replace TARGET if it exists.")
def calib_convert(source, target, fmt, sizes, pixel_origin, overwrite):
    """Convert calibration SOURCE (DLT CSV, MultiCamSelfCal folder, anipose or flytrack TOML)."""
    from .calibration import detect_format, read_any_calibration, write_any_calibration
    from .errors import OutputExistsError

    if target.exists() and not overwrite:
        raise OutputExistsError(f"{target}: already exists (pass --overwrite to replace it)")
    src_fmt = detect_format(source)
    cams = read_any_calibration(source, sizes=_parse_sizes(sizes),
                                pixel_origin=pixel_origin if src_fmt == "dlt" else "top-left")
    fmt = fmt or ("dlt" if target.suffix.lower() == ".csv" else "flytrack")
    write_any_calibration(target, cams, fmt, pixel_origin=pixel_origin)
    click.echo(f"wrote {len(cams)} cameras from {source} ({src_fmt}) to {target} ({fmt})")


@calib.command("check")
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="PNG picture of the rig (default: RECORDING/rig.png).")
@click.option("--overwrite", is_flag=True, help="Replace the picture if it exists.")
def calib_check(recording, output, overwrite):
    """Reprojection error of the init points per camera, and a picture of the rig."""
    from .calibration_check import check_recording_calibration
    from .errors import OutputExistsError
    from .io import load_recording

    rec = load_recording(recording)
    base = rec.path if rec.path.is_dir() else rec.path.parent
    output = output or base / "rig.png"
    if output.exists() and not overwrite:
        raise OutputExistsError(f"{output}: already exists (pass --overwrite to replace it)")
    report = check_recording_calibration(rec, output)
    for line in report:
        click.echo(line)
    click.echo(f"wrote {output}")


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
def info(recording):
    """Check a recording and print what it holds."""
    from .io import load_recording

    rec = load_recording(recording)
    click.echo(f"{rec.path}: {rec.n_frames} frames at {rec.fps:g} frames/s, "
               f"{len(rec.cameras)} cameras, pixel origin {rec.pixel_origin}")
    for cam, src, bg in zip(rec.cameras, rec.frames, rec.background_files, strict=True):
        extra = ""
        if getattr(src, "effective_bits", None):
            extra += f", {src.effective_bits} effective bits"
        if getattr(src, "fps", None):
            extra += f", recorded at {src.fps:g} frames/s"
        if hasattr(src, "trigger_frames"):
            tf = src.trigger_frames
            extra += f", frames {tf[0]}..{tf[-1]} from the trigger"
        click.echo(f"  {cam!r} frames {src.shape[1]}x{src.shape[0]} {src.dtype}{extra}"
                   f"{'' if bg is None else ', background ' + bg.name}")
    if rec.init_points is not None:
        from .camera import triangulate

        names = list(rec.init_points)
        import numpy as np

        px = np.stack([rec.init_points[n] for n in names], axis=1)
        _, err = triangulate(rec.cameras, px)
        for n, e in zip(names, err, strict=True):
            click.echo(f"  init point {n}: reprojection error {e:.2f} px")


@cli.command()
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="PNG file to write.")
@click.option("--frames", "frame_list", default="0", show_default=True,
              help="Comma-separated frame indices, one row each.")
@click.option("--tile", type=click.IntRange(64, 2048), default=256, show_default=True,
              help="Width of each view in the sheet, pixels.")
@click.option("--overwrite", is_flag=True, help="Replace the PNG if it exists.")
def sheet(recording, output, frame_list, tile, overwrite):
    """Write a contact sheet of every camera's view at a few frames."""
    from .errors import InputError, OutputExistsError
    from .io import load_recording
    from .plot import write_contact_sheet

    try:
        frames = [int(f) for f in frame_list.split(",") if f.strip()]
    except ValueError:
        raise InputError(f"--frames: expected comma-separated whole numbers, got "
                         f"{frame_list!r}") from None
    if output.exists() and not overwrite:
        raise OutputExistsError(f"{output}: already exists (pass --overwrite to replace it)")
    rec = load_recording(recording)
    bad = [f for f in frames if not 0 <= f < rec.n_frames]
    if bad or not frames:
        raise InputError(f"--frames: expected indices from 0 to {rec.n_frames - 1}, got "
                         f"{frame_list!r}")
    write_contact_sheet(rec, frames, output, tile=tile)
    click.echo(f"wrote {output}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--nwb", "nwb_file", type=click.Path(path_type=Path), required=True,
              help="NWB file to write (FILE.nwb).")
@click.option("--recording", type=click.Path(path_type=Path), default=None,
              help="The recording the track was made from [default: the one it names].")
@click.option("--session-description", default=None, help="NWB session description.")
@click.option("--subject-id", default=None, help="NWB subject id of the fly.")
@click.option("--subject-age", default="P0D/", show_default=True,
              help="The fly's age, ISO 8601 (P3D: 3 days; P0D/: unknown).")
@click.option("--subject-sex", type=click.Choice(["F", "M", "U", "O"]), default="U",
              show_default=True, help="The fly's sex (U: unknown).")
@click.option("--species", default="Drosophila melanogaster", show_default=True,
              help="The fly's species (Latin binomial).")
@click.option("--overwrite", is_flag=True, help="Replace the NWB file if it exists.")
def export(out, nwb_file, recording, session_description, subject_id, subject_age, subject_sex,
           species, overwrite):
    """Export the track in folder OUT as a Neurodata Without Borders (NWB) file."""
    from .nwb import export_nwb

    path = export_nwb(out, nwb_file, recording=recording,
                      session_description=session_description, subject_id=subject_id,
                      subject_age=subject_age, subject_sex=subject_sex, species=species,
                      overwrite=overwrite)
    click.echo(f"wrote {path}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="MP4 file (or, with --png, a folder) [default: OUT/overlay.mp4].")
@click.option("--frames", "frame_spec", default=None, help="Frames A:B (B exclusive).")
@click.option("--tile", type=click.IntRange(64, 2048), default=384, show_default=True,
              help="Width of each view, pixels.")
@click.option("--rate", type=click.FloatRange(1.0, 240.0), default=30.0, show_default=True,
              help="Playback rate of the MP4, frames/s.")
@click.option("--png", is_flag=True, help="Write PNG frames into a folder instead.")
@click.option("--recording", type=click.Path(path_type=Path), default=None,
              help="The recording the track was made from [default: the one it names].")
@click.option("--overwrite", is_flag=True, help="Replace the output if it exists.")
def overlay(out, output, frame_spec, tile, rate, png, recording, overwrite):
    """Draw the fitted model on every view of the recording, frame by frame (OUT: a track)."""
    from tqdm import tqdm

    from .io import parse_frame_range
    from .overlay import write_overlay

    output = output or (out / ("overlay" if png else "overlay.mp4"))
    frames = None
    if frame_spec is not None:
        frames = parse_frame_range(frame_spec, 10**9)
    with tqdm(unit="frame", desc="overlay", disable=None, leave=False) as bar:
        path = write_overlay(out, output, recording=recording, frames=frames, tile=tile,
                             png=png, rate=rate, overwrite=overwrite, progress=bar.update)
    click.echo(f"wrote {path}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="Port on 127.0.0.1 (0: any free one).")
@click.option("--no-browser", is_flag=True, help="Do not open a browser.")
@click.option("--recording", type=click.Path(path_type=Path), default=None,
              help="The recording the track was made from [default: the one it names].")
def review(out, port, no_browser, recording):
    """Look at a track on the recording's frames in the browser, and correct it."""
    from .review import serve

    serve(out, port=port, recording=recording, open_browser=not no_browser,
          echo=click.echo)


def main(argv=None):
    """Entry point of the console script."""
    try:
        cli.main(args=argv, prog_name="flytrack", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("flytrack: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(2)
    except SystemExit:
        raise
    return 0


if __name__ == "__main__":  # pragma: no cover
    main()
