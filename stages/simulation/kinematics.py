"""The simulated kinematics, measured from the ground truth, beside the literature's ranges (a
table of `dlpose simulate --report DIR`, stages/simulation/report.py).

The table measures what the spec (shared/spec/simulator.md) gives literature ranges for, from the
truth, pooled over videos: stride frequency (1 / the median time between contraction peaks of a
mid-abdominal segment within runs, from the truth's per-segment shortening), stride length
(distance run per peak), speed, segment shortening per wave, body-length oscillation, bend
angles, head casts and the share of time per behaviour; shapes come from the keypoints.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.signal import find_peaks

from stages.common.skeleton import body_length, centerline, segment_lengths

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
    """The table's numbers for a list of truth files (stages.formats.truth), pooled over the
    videos."""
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
