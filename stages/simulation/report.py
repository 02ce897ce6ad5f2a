"""`dlpose simulate --report DIR`: what the simulated videos look like and how they move.

- figure_<drive>.png: synthetic frames, plain and with the true keypoints, at the real crop's
  scale (500 px/mm), below real DLPose frames when a reference GIF is given (--reference);
- kinematics_<drive>.md / .csv: the simulated kinematics beside the literature's ranges
  (stages/simulation/kinematics.py);
- nuisances.png, nuisances.md / .csv: one frame per nuisance (each alone at its `hard` value),
  and the `mild` and `hard` levels, beside a real frame, with the classical segmenter's mask
  IoU against the truth on each: how much harder each nuisance makes the frames.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline.errors import InputError
from stages.common.skeleton import HEAD, TAIL, body_mask, contour_from_centerline
from stages.formats.truth import load_truth
from stages.segmentation.classical import classical_mask, mask_iou
from stages.simulation.kinematics import kinematics_table
from stages.simulation.nuisance import LEVELS
from stages.simulation.render import calcium_trace
from stages.simulation.world import Params, larva_motion, video_renderer

#: The nuisances the study turns on one at a time (fields of Nuisances, set to their `hard`
#: value; the debris group sets its companions with it).
STUDY = {
    "uneven light": ("illumination",),
    "agar glow and grain": ("background_field", "agar_texture"),
    "dish rim": ("rim",),
    "debris": ("debris_per_mm2", "debris_radius_um", "debris_brightness", "drifting_share",
               "drift_um_per_s"),
    "food clumps": ("large_debris", "large_debris_drifts", "debris_brightness"),
    "bubbles": ("bubbles",),
    "focus drift": ("focus_drift_um",),
    "motion blur": ("exposure_ms",),
    "dim resting body": ("rest_brightness",),
    "leaving the view": ("leave_view_bl",),
}  # fmt: skip


def write_report(run_dir: Path, report_dir: Path, reference_gif: Path | None) -> list[Path]:
    """The figure, the kinematics table and the nuisance study of a simulated run folder."""
    truths = [load_truth(p) for p in sorted((run_dir / "truth").iterdir()) if p.is_dir()]
    drive = truths[0].drive
    report_dir.mkdir(parents=True, exist_ok=True)
    table = kinematics_table(truths, f"simulated ({drive}, {len(truths)} larvae)")
    csv = report_dir / f"kinematics_{drive}.csv"
    md = report_dir / f"kinematics_{drive}.md"
    table.to_csv(csv, index=False)
    md.write_text(_markdown(table))
    if reference_gif is not None and not Path(reference_gif).is_file():
        raise InputError(reference_gif, "reference GIF not found")
    figure = write_figure(run_dir, report_dir / f"figure_{drive}.png", reference_gif)
    first = truths[0]
    study = nuisance_study((first.width, first.height), first.px_per_mm)
    study_csv, study_md = report_dir / "nuisances.csv", report_dir / "nuisances.md"
    study.table.to_csv(study_csv, index=False)
    study_md.write_text(_markdown(study.table))
    grid = write_nuisance_grid(study, report_dir / "nuisances.png", reference_gif)
    return [csv, md, figure, study_csv, study_md, grid]


# --- the figure of frames ------------------------------------------------------------------
REAL_CROP = (330, 624)  # width, height of the real reference crop, at ~500 px/mm


def upright_crop(frame: np.ndarray, keypoints: np.ndarray, scale: float) -> np.ndarray:
    """A REAL_CROP-sized view of the larva, head up, magnified by `scale` (to 500 px/mm)."""
    center = keypoints.mean(axis=0)
    axis = keypoints[HEAD] - keypoints[TAIL]
    angle = np.degrees(np.arctan2(axis[1], axis[0])) + 90.0  # turn the axis to point up
    m = cv2.getRotationMatrix2D((float(center[0]), float(center[1])), angle, scale)
    m[:, 2] += np.array(REAL_CROP) / 2 - center
    return cv2.warpAffine(frame, m, REAL_CROP, flags=cv2.INTER_LINEAR)


def _read_frame(video: Path, index: int) -> np.ndarray:
    if video.suffix == ".tif":
        import tifffile

        return tifffile.imread(video, key=index)
    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise ValueError(f"cannot read frame {index} of {video}")
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def _real_frames(gif: Path, count: int) -> list[np.ndarray]:
    from PIL import Image, ImageSequence

    with Image.open(gif) as im:
        frames = [np.array(f.convert("L")) for f in ImageSequence.Iterator(im)]
    picks = np.linspace(0, len(frames) - 1, count).astype(int)
    return [frames[i] for i in picks]


def _draw_skeleton(image: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """The authors' overlay style: pairs joined across the body, the outline, head and tail."""
    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    pts = np.round(kp).astype(np.int32)
    cv2.polylines(rgb, [pts], True, (0, 230, 230), 1, cv2.LINE_AA)
    for i in range(1, 11):
        cv2.line(rgb, tuple(pts[i]), tuple(pts[22 - i]), (0, 230, 230), 1, cv2.LINE_AA)
    for i in range(22):
        cv2.circle(rgb, tuple(pts[i]), 3, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.circle(rgb, tuple(pts[HEAD]), 6, (230, 0, 0), -1, cv2.LINE_AA)
    cv2.circle(rgb, tuple(pts[TAIL]), 6, (0, 90, 90), -1, cv2.LINE_AA)
    return rgb


def write_figure(run_dir: Path, out_png: Path, reference_gif: Path | None, n: int = 4) -> Path:
    """Synthetic frames of the first video, plain and with the true keypoints drawn, below real
    reference frames when a reference GIF is given (the real crop carries the authors'
    overlay), all at ~500 px/mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth_dirs = sorted(p for p in (run_dir / "truth").iterdir() if p.is_dir())
    tr = load_truth(truth_dirs[0])
    video = run_dir / "videos" / tr.video_file
    scale = 500.0 / tr.px_per_mm
    # The middle frame of each behaviour present, then evenly spread frames to fill up.
    picks = []
    for name in ("run", "sweep", "turn", "pause", "back", "c_bend", "rear", "roll"):
        idx = np.nonzero(tr.state_mask(name))[0]
        if len(idx) and len(picks) < n:
            picks.append(int(idx[len(idx) // 2]))
    for i in np.linspace(0, len(tr.keypoints) - 1, n + 2)[1:-1].astype(int):
        if len(picks) < n and i not in picks:
            picks.append(int(i))
    picks.sort()
    synthetic, overlaid = [], []
    for i in picks:
        frame = _read_frame(video, i)
        crop = upright_crop(frame, tr.keypoints[i], scale)
        synthetic.append(crop)
        # The keypoints, mapped through the same rotation as the crop.
        center = tr.keypoints[i].mean(axis=0)
        axis = tr.keypoints[i][HEAD] - tr.keypoints[i][TAIL]
        angle = np.degrees(np.arctan2(axis[1], axis[0])) + 90.0
        m = cv2.getRotationMatrix2D((float(center[0]), float(center[1])), angle, scale)
        m[:, 2] += np.array(REAL_CROP) / 2 - center
        kp = np.c_[tr.keypoints[i], np.ones(22)] @ m.T
        overlaid.append(_draw_skeleton(crop, kp))
    rows = [("synthetic", synthetic), ("synthetic + true keypoints", overlaid)]
    if reference_gif is not None:
        rows.insert(0, ("real (DLPose crop, authors' overlay)", _real_frames(reference_gif, n)))
    fig, axes = plt.subplots(len(rows), n, figsize=(2.2 * n, len(rows) * 4.2), dpi=110)
    first_synthetic = len(rows) - 2
    for r, (title, images) in enumerate(rows):
        for c, image in enumerate(images):
            ax = axes[r, c]
            ax.imshow(image, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
            if r >= first_synthetic:
                state = tr.state_names[tr.state[picks[c]]]
                ax.set_title(f"{tr.video_id} t={tr.time_s[picks[c]]:.2f}s {state}", fontsize=7)
    fig.suptitle(
        f"synthetic ({tr.width}x{tr.height} px, {tr.px_per_mm:.0f} px/mm, {tr.drive}) "
        "shown at 500 px/mm",
        fontsize=9,
    )
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def _markdown(table: pd.DataFrame) -> str:
    """A GitHub Markdown table (pandas.to_markdown would need the optional tabulate package)."""
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(False)]
    return "\n".join(lines) + "\n"


# --- the nuisance study -------------------------------------------------------------------
class Study:
    """The classical segmenter's IoU per setting (table) and one example frame per setting."""

    def __init__(self, table: pd.DataFrame, frames: dict[str, np.ndarray]):
        self.table, self.frames = table, frames


def _settings() -> dict[str, dict]:
    """Setting name -> simulate params to change: none, each nuisance alone, mild, hard."""
    hard = LEVELS["hard"]
    out = {"none": {"nuisance": "none"}}
    for name, keys in STUDY.items():
        out[name] = {"nuisance": "none", **{k: getattr(hard, k) for k in keys}}
    out["mild (the demo)"] = {"nuisance": "mild"}
    out["hard"] = {"nuisance": "hard"}
    return out


def nuisance_study(
    size: tuple[int, int], px_per_mm: float, seconds: float = 60.0, larvae: int = 3
) -> Study:
    """Render `larvae` procedural larvae for `seconds` under each setting (the same motion and
    seeds throughout) and score the classical segmenter on every 25th frame."""
    rows, frames = [], {}
    motions = {}  # the motion depends on the settings only through leave_view_bl
    for name, change in _settings().items():
        params = replace(
            Params(larvae=larvae, seconds=seconds, size=size, px_per_mm=px_per_mm), **change
        )
        ious = []
        for index in range(larvae):
            key = (index, params.nuisances.leave_view_bl)
            if key not in motions:
                motion, length, _ = larva_motion(params, index, seed=index)
                kp = contour_from_centerline(motion.nodes, motion.half_widths)
                motions[key] = kp, calcium_trace(motion.shortening, params.fps), length
            kp, calcium, length = motions[key]
            renderer = video_renderer(params, length, index, seed=index)
            # Frames render independently (each gets its pose, the one before for the
            # smear, and the scene at its time), so only the scored ones are drawn.
            for t in range(1, params.n_frames, 25):
                image = renderer.render(kp[t], calcium[t], 1.0, t, kp[t - 1])
                ious.append(mask_iou(classical_mask(image), body_mask(kp[t], *size[::-1])))
                if index == 0 and t == 1 + 25 * (params.n_frames // 50):
                    frames[name] = image
        ious = np.asarray(ious)
        rows.append(
            {
                "setting": name,
                "classical IoU, mean": round(float(ious.mean()), 3),
                "min": round(float(ious.min()), 3),
                "frames below 0.5 (%)": round(100 * float((ious < 0.5).mean()), 1),
            }
        )
    return Study(pd.DataFrame(rows), frames)


def write_nuisance_grid(study: Study, out_png: Path, reference_gif: Path | None) -> Path:
    """One frame per setting with its classical IoU, and a real reference frame first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = []
    if reference_gif is not None:
        panels.append(("real DLPose frame (crop)", _real_frames(reference_gif, 1)[0], ""))
    iou = dict(zip(study.table["setting"], study.table["classical IoU, mean"], strict=True))
    for name, image in study.frames.items():
        panels.append((name, image, f"classical IoU {iou[name]:.2f}"))
    cols = 4
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), dpi=100)
    for ax in np.ravel(axes):
        ax.axis("off")
    for ax, (title, image, note) in zip(np.ravel(axes), panels, strict=False):
        # Brightened 3x (clipped) so the dim nuisances show; the larva saturates.
        ax.imshow(np.clip(image.astype(np.float32) * 3, 0, 255), cmap="gray", vmin=0, vmax=255)
        ax.set_title(title + (f"\n{note}" if note else ""), fontsize=8)
    fig.suptitle(
        "Simulated nuisances (frames shown 3x brighter), classical segmenter's IoU", fontsize=10
    )
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
