"""Stage `simulate`: synthetic GCaMP larva videos with exact ground truth (the demo's data).

One larva per video, as in the paper's recordings. Each video is driven either procedurally
(stages/simulation/behaviour.py: peristaltic strides, casts, turns, backward bouts, pauses, inside
the dish wall, and as shares of the bouts C-bends, rears and rolls) or by playing back a real
larva track from the larvaworld wheel (stages/simulation/playback.py), rendered at 100 FPS
(stages/simulation/render.py).

Artifacts:
- `videos/<video_id>.avi` (MJPG, or raw 8-bit gray frames with codec="raw"), or
  `videos/<video_id>.tif` (a TIFF stack, codec="tiff"): only what a lab's camera gives.
- `truth/<video_id>/truth.npz` (np.savez, no pickle), one row per video frame:
  keypoints (T,22,2) float32 px; frame (T,) int64; time_s (T,) float64; state (T,) int8 and
  state_names (S,) str; box (T,4) float32 x0,y0,x1,y1 of the body outline; shortening (T,11)
  float32 (relative shortening of each segment, tail to head); calcium (T,11) float32 (the GCaMP
  signal in [0, 1] that brightened each segment); scalars fps, width, height, px_per_mm,
  body_length_px (rest length), seed; strings video_file, drive, track (the larvaworld track
  played back, "" for procedural). The body mask is not stored: it is exactly
  stages.common.skeleton.body_mask(keypoints, height, width), the outline the renderer filled.
  `truth/items.json` lists the video ids. During "pause" no keypoint moves, and only then.
  The nuisances (stages/simulation/nuisance.py; `nuisance` names the level) are recorded too:
  blur_sigma_px (T,) and visible_fraction (T,); debris (n, 5), debris_parts (p, 4),
  debris_xy (T, n_drifting, 2), bubbles (m, 3), rim (3,), in pixels (Truth's fields say what
  each holds); classical_iou: the classical segmenter's IoU on every CLASSICAL_EVERY_S-th frame;
  look_core, look_glow, look_band_contrast, look_noise, look_tail_end: the renders' look,
  measured on LOOK_FRAMES frames as real frames' are (stages/common/appearance.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline import registry
from pipeline.command import Command
from pipeline.errors import ConfigError
from pipeline.stage import Context, Stage
from stages.common.appearance import LOOK_FIGURES
from stages.common.skeleton import contour_from_centerline
from stages.formats.truth import TRUTH_FILE
from stages.simulation.render import calcium_trace
from stages.simulation.report import write_report
from stages.simulation.world import (
    CODECS,
    DRIVES,
    RARE_SHARES,
    Params,
    larva_motion,
    simulate,
    video_renderer,
)


def run(ctx: Context) -> None:
    params: Params = ctx.params
    start = time.perf_counter()
    ids = simulate(
        params,
        ctx.seed,
        ctx.outputs["videos"],
        ctx.outputs["truth"],
        progress=lambda it, total, desc: ctx.progress(it, total=total, desc=desc),
        log=ctx.log,
        jobs=ctx.jobs,
    )
    ctx.set_items(ids, artifact="truth")
    ctx.metric("simulate.fps", params.larvae * params.n_frames / (time.perf_counter() - start))
    ious = classical_ious(ctx.outputs["truth"], ids)
    ctx.metric("simulate.classical_iou", float(np.mean(ious)))
    ctx.metric("simulate.classical_iou_min", float(np.min(ious)))
    for name in LOOK_FIGURES:  # the renders' look, to hold against real frames' (real.look.*)
        values = []
        for video_id in ids:
            with np.load(ctx.outputs["truth"] / video_id / TRUTH_FILE, allow_pickle=False) as z:
                values.append(float(z[f"look_{name}"]))
        ctx.metric(f"simulate.look.{name}", float(np.nanmean(values)))


def classical_ious(truth_dir: Path, ids: list[str]) -> np.ndarray:
    """The classical segmenter's mask IoU on the scored frames of every video (see
    CLASSICAL_EVERY_S): how hard the rendered frames are for a plain threshold."""
    scores = []
    for video_id in ids:
        with np.load(truth_dir / video_id / TRUTH_FILE, allow_pickle=False) as z:
            scores.append(z["classical_iou"])
    return np.concatenate(scores)


STAGE = Stage(
    name="simulate",
    run=run,
    inputs=(),
    outputs=("videos", "truth"),
    params=Params,
    scope="once",
    doc="synthetic GCaMP larva videos (100 FPS) with exact ground truth",
)


# --- command --------------------------------------------------------------------------------
def _configure(parser: argparse.ArgumentParser) -> None:
    d = Params()
    parser.add_argument("--out", type=Path, required=True, help="writes OUT/videos and OUT/truth")
    parser.add_argument("--larvae", type=int, default=d.larvae)
    parser.add_argument("--seconds", type=float, default=d.seconds)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=1, help="render larvae in N processes")
    parser.add_argument("--fps", type=float, default=d.fps)
    parser.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=d.size)
    parser.add_argument("--px-per-mm", type=float, default=None, help="default: min(size) / 4 mm")
    parser.add_argument("--drive", default=d.drive, help=f"one of {', '.join(DRIVES)}")
    parser.add_argument("--codec", default=d.codec, help=f"one of {', '.join(CODECS)}")
    parser.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write the figure (synthetic beside real frames) and the "
        "kinematics table (Markdown + CSV) to DIR",
    )
    parser.add_argument(
        "--reference",
        type=Path,
        default=None,
        metavar="GIF",
        help="real reference frames (a GIF, e.g. ../shared/reference/dlpose_real_crop.gif): "
        "adds a row of real frames to the report's figures",
    )
    parser.add_argument(
        "--nuisance", default=d.nuisance, help="none, mild or hard (the demo: mild)"
    )
    for name, what in zip(RARE_SHARES, ("C-bends", "rears", "rolls"), strict=True):
        parser.add_argument(
            f"--{name.replace('_', '-')}", type=float, default=getattr(d, name),
            help=f"share of a free larva's bouts that are {what} (procedural drive)",
        )  # fmt: skip


def _command(args: argparse.Namespace) -> int:
    try:
        params = Params(
            larvae=args.larvae,
            seconds=args.seconds,
            fps=args.fps,
            size=tuple(args.size),
            px_per_mm=args.px_per_mm,
            drive=args.drive,
            codec=args.codec,
            nuisance=args.nuisance,
            **{name: getattr(args, name) for name in RARE_SHARES},
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    log = logging.getLogger("dlpose")
    truth_dir = args.out / "truth"
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {args.jobs}")
    ids = simulate(params, args.seed, args.out / "videos", truth_dir, log=log, jobs=args.jobs)
    (truth_dir / "items.json").write_text(json.dumps(ids, indent=1))
    print(f"wrote {len(ids)} videos to {args.out / 'videos'} and their truth to {truth_dir}")
    if args.report is not None:
        if args.reference is None:
            print("no --reference GIF given: the figures show synthetic frames only")
        for path in write_report(args.out, args.report, args.reference):
            print(f"wrote {path}")
    return 0


COMMAND = Command(
    name="simulate",
    help="render synthetic GCaMP larva videos with ground truth (and optionally a report)",
    configure=_configure,
    run=_command,
)


# --- benchmark ------------------------------------------------------------------------------
def render_fps(params: Params, n_frames: int = 100) -> float:
    """Frames per second of the renderer alone (nuisances included), for a procedural larva at
    params' size."""
    params = replace(params, seconds=n_frames / params.fps, larvae=1)
    motion, length, _ = larva_motion(params, 0, 0)
    keypoints = contour_from_centerline(motion.nodes, motion.half_widths)
    calcium = calcium_trace(motion.shortening, params.fps)
    renderer = video_renderer(params, length, 0, 0)
    renderer.render(keypoints[0], calcium[0], 1.0)  # warm-up
    start = time.perf_counter()
    for t in range(1, n_frames):
        renderer.render(keypoints[t], calcium[t], 1.0, t, keypoints[t - 1])
    return (n_frames - 1) / (time.perf_counter() - start)


def benchmark() -> dict[str, float]:
    """Render speed; `fps_demo_mild` (the demo's nuisances) beside `fps_demo` (none), the goal
    being at most 1.5 x slower (`mild_slowdown`)."""
    demo = replace(
        registry.load(registry.DEFAULT).preset_section("demo", "simulate"), nuisance="none"
    )
    clean = render_fps(demo, 400)
    mild = render_fps(replace(demo, nuisance="mild"), 400)
    return {
        "simulate.fps_demo": clean,
        "simulate.fps_demo_mild": mild,
        "simulate.mild_slowdown": clean / mild,
        "simulate.fps_2000": render_fps(Params(size=(2000, 2000)), 40),
    }
