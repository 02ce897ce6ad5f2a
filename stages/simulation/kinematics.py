"""The simulator's report: a kinematics table from the ground truth, and a figure of synthetic
frames beside real ones. Written by `dlpose simulate --report DIR`.

The table measures what the spec (shared/spec/simulator.md) gives literature ranges for, from the
truth, pooled over videos: stride frequency (1 / the median time between contraction peaks of a
mid-abdominal segment within runs, from the truth's per-segment shortening), stride length
(distance run per peak), speed, segment shortening per wave, body-length oscillation, bend
angles, head casts and the share of time per behaviour; shapes come from the keypoints.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy.signal import find_peaks

from pipeline.errors import InputError
from stages.skeleton import HEAD, TAIL, body_length, centerline, segment_lengths

# quantity -> literature range (shared/spec/simulator.md)
LITERATURE = {
    "body length (mm)": "0.8-1.2 (L1)",
    "stride frequency (Hz)": "0.4-1.0 (L1 guess; 0.2 in channels, L3 1.42)",
    "stride length (body lengths)": "0.15-0.25",
    "speed during runs (body lengths/s)": "stride length x frequency: 0.06-0.25",
    "speed during runs (mm/s)": "",
    "segment shortening A2-A7 (%)": "about 50",
    "segment shortening T3 (%)": "about 35",
    "body length oscillation p-p during runs (%)": "about 6 (L3 tracks)",
    "bend during runs, median (deg)": "8 (L3 tracks)",
    "bend during runs, 90th pct (deg)": "30 (L3 tracks)",
    "head casts per minute": "about 7.6 (casts > 20 deg)",
    "cast amplitude (head angle), median (deg)": "33 (IQR 25-50)",
    "run duration, median (s)": "3.2 (lognormal, 0.4-114)",
    "pause duration, mean (s)": "about 1.1; plus stills > 2 s",
    "stills > 2 s per minute": "needed to cut clips",
}


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of a boolean array."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True))


def _bend_deg(kp: np.ndarray) -> np.ndarray:
    """Angle between the rear half (tail -> node 6) and the front half (node 6 -> head)."""
    nodes = centerline(kp)
    rear, front = nodes[:, 6] - nodes[:, 0], nodes[:, -1] - nodes[:, 6]
    cross = rear[:, 0] * front[:, 1] - rear[:, 1] * front[:, 0]
    return np.degrees(np.arctan2(cross, (rear * front).sum(axis=1)))


def _head_angle_deg(kp: np.ndarray) -> np.ndarray:
    """Angle of the head (node 9 -> head) against the rear body axis (tail -> node 6)."""
    nodes = centerline(kp)
    rear, head = nodes[:, 6] - nodes[:, 0], nodes[:, -1] - nodes[:, 9]
    cross = rear[:, 0] * head[:, 1] - rear[:, 1] * head[:, 0]
    return np.degrees(np.arctan2(cross, (rear * head).sum(axis=1)))


def kinematics(truths: list) -> dict[str, float]:
    """The table's numbers for a list of stages.simulate.Truth, pooled over the videos."""
    acc: dict[str, list] = {
        k: []
        for k in (
            "run_s",
            "run_dist",
            "strides",
            "short_a",
            "short_t",
            "osc",
            "bend",
            "casts",
            "cast_amp",
            "run_bouts",
            "pauses",
            "stills",
            "minutes",
            "length_mm",
            "periods",
        )
    }
    share = np.zeros(0)
    names: tuple[str, ...] = ()
    for tr in truths:
        kp = tr.keypoints.astype(np.float64)
        fps, length = tr.fps, tr.body_length_px
        names = tr.state_names
        counts = np.bincount(tr.state, minlength=len(names)).astype(float)
        share = counts if share.size == 0 else share + counts
        run = tr.state_mask("run")
        center = centerline(kp).mean(axis=1)
        step = np.r_[0.0, np.linalg.norm(np.diff(center, axis=0), axis=1)]
        seg = segment_lengths(kp)
        rest = np.percentile(seg, 95, axis=0)
        shortening = 1.0 - seg / rest
        acc["length_mm"].append(length / tr.px_per_mm)
        acc["minutes"].append(len(kp) / fps / 60.0)
        for a, b in _intervals(run):
            if b - a < fps:  # too short to hold a stride
                continue
            # Contraction peaks of A4 (segment 5): one per stride (at most 1.4 Hz).
            peaks, _ = find_peaks(
                tr.shortening[a:b, 4], height=0.15, prominence=0.1, distance=int(0.7 * fps)
            )
            acc["strides"].append(len(peaks))
            acc["periods"] += list(np.diff(peaks) / fps)
            acc["run_s"].append((b - a) / fps)
            acc["run_dist"].append(step[a + 1 : b].sum() / length)
            acc["short_a"].append(np.percentile(shortening[a:b, 1:7], 98, axis=0).mean())
            acc["short_t"].append(np.percentile(shortening[a:b, 8], 98))
            bl = body_length(kp[a:b])
            acc["osc"].append((np.percentile(bl, 97.5) - np.percentile(bl, 2.5)) / np.median(bl))
            acc["bend"].append(np.abs(_bend_deg(kp[a:b])))
        acc["run_bouts"] += [(b - a) / fps for a, b in _intervals(run)]
        casts = tr.state_mask("sweep") | tr.state_mask("turn")
        head = np.abs(_head_angle_deg(kp))
        for a, b in _intervals(casts):
            acc["casts"].append(1)
            acc["cast_amp"].append(head[a:b].max())
        pauses = [(b - a) / fps for a, b in _intervals(tr.state_mask("pause"))]
        acc["pauses"] += pauses
        acc["stills"] += [p for p in pauses if p > 2.0]
    minutes = sum(acc["minutes"])
    strides = max(sum(acc["strides"]), 1)
    run_s = max(sum(acc["run_s"]), 1e-9)
    bends = np.concatenate(acc["bend"]) if acc["bend"] else np.array([np.nan])
    speed = sum(acc["run_dist"]) / run_s
    out = {
        "body length (mm)": float(np.mean(acc["length_mm"])),
        "stride frequency (Hz)": 1.0 / float(np.median(acc["periods"] or [np.nan])),
        "stride length (body lengths)": sum(acc["run_dist"]) / strides,
        "speed during runs (body lengths/s)": speed,
        "speed during runs (mm/s)": speed * float(np.mean(acc["length_mm"])),
        "segment shortening A2-A7 (%)": 100 * float(np.mean(acc["short_a"] or [np.nan])),
        "segment shortening T3 (%)": 100 * float(np.mean(acc["short_t"] or [np.nan])),
        "body length oscillation p-p during runs (%)": 100 * float(np.mean(acc["osc"] or [np.nan])),
        "bend during runs, median (deg)": float(np.median(bends)),
        "bend during runs, 90th pct (deg)": float(np.percentile(bends, 90)),
        "head casts per minute": len(acc["casts"]) / minutes,
        "cast amplitude (head angle), median (deg)": float(np.median(acc["cast_amp"] or [np.nan])),
        "run duration, median (s)": float(np.median(acc["run_bouts"] or [np.nan])),
        "pause duration, mean (s)": float(np.mean(acc["pauses"] or [np.nan])),
        "stills > 2 s per minute": len(acc["stills"]) / minutes,
    }
    for name, n in zip(names, share / share.sum(), strict=True):
        out[f"time share: {name} (%)"] = 100 * float(n)
    return out


def kinematics_table(truths: list, label: str) -> pd.DataFrame:
    values = kinematics(truths)
    rows = [
        {"quantity": k, label: round(v, 3), "literature": LITERATURE.get(k, "")}
        for k, v in values.items()
    ]
    rows[-1]["literature"] = ""
    table = pd.DataFrame(rows)
    table.loc[table["quantity"] == "time share: back (%)", "literature"] = "about 2"
    return table


# --- figure -------------------------------------------------------------------------------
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


def write_figure(run_dir: Path, out_png: Path, reference_gif: Path, n: int = 4) -> Path:
    """Real reference frames (top) beside synthetic frames of the first video, plain and with the
    true keypoints drawn (the real crop carries the authors' overlay), all at ~500 px/mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stages.simulate import load_truth

    truth_dirs = sorted(p for p in (run_dir / "truth").iterdir() if p.is_dir())
    tr = load_truth(truth_dirs[0])
    video = run_dir / "videos" / tr.video_file
    scale = 500.0 / tr.px_per_mm
    # The middle frame of each behaviour present, then evenly spread frames to fill up.
    picks = []
    for name in ("run", "sweep", "turn", "pause", "back"):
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
    real = _real_frames(reference_gif, n)
    fig, axes = plt.subplots(3, n, figsize=(2.2 * n, 3 * 4.2), dpi=110)
    rows = [
        ("real (DLPose crop, authors' overlay)", real),
        ("synthetic", synthetic),
        ("synthetic + true keypoints", overlaid),
    ]
    for r, (title, images) in enumerate(rows):
        for c, image in enumerate(images):
            ax = axes[r, c]
            ax.imshow(image, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
            if r > 0:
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


def write_report(run_dir: Path, report_dir: Path, reference_gif: Path) -> list[Path]:
    """The figure and the kinematics table (Markdown + CSV) of a simulated run folder."""
    from stages.simulate import load_truth

    truths = [load_truth(p) for p in sorted((run_dir / "truth").iterdir()) if p.is_dir()]
    drive = truths[0].drive
    report_dir.mkdir(parents=True, exist_ok=True)
    table = kinematics_table(truths, f"simulated ({drive}, {len(truths)} larvae)")
    csv = report_dir / f"kinematics_{drive}.csv"
    md = report_dir / f"kinematics_{drive}.md"
    table.to_csv(csv, index=False)
    md.write_text(_markdown(table))
    if not Path(reference_gif).is_file():
        raise InputError(reference_gif, "reference GIF not found (pass --reference PATH)")
    return [csv, md, write_figure(run_dir, report_dir / f"figure_{drive}.png", reference_gif)]


def _markdown(table: pd.DataFrame) -> str:
    """A GitHub Markdown table (pandas.to_markdown would need the optional tabulate package)."""
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in table.itertuples(False)]
    return "\n".join(lines) + "\n"
