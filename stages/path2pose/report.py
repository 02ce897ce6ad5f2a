"""report: one self-contained HTML page of the dataset and the model's evaluation, for a person.

Every figure is embedded (PNG and GIF as data URIs), so `report/index.html` can be mailed or
opened anywhere without its folder. The page is a list of sections; each section is a function
of the stage's input folders that returns its HTML, and names the inputs it needs. A section
whose inputs the stage does not have is left out, so adding an input to the page is: one
artifact in STAGE.inputs and one Section in SECTIONS.

Sections now: overview; the dataset card; Tables 1 and 2 beside the paper's values, and every
model's figures; path and dynamics (after the paper's Fig. 4); morphology (Fig. 5); long
sequences (Fig. 7); animations of real and synthesized sequences side by side; labelled
videos (the keypoints over the kept source frames of a few clips, as DeepLabCut's
create_labeled_video makes them); real frames (score-real's figures beside the simulated test
larva's, when real frames are bound).

A small script at the end of the page checks that every image decoded and says so at the
bottom ("All N figures and animations loaded"); a broken one is also a console error.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: the report is drawn off screen
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from PIL import Image

from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common import drawing
from stages.common.skeleton import HEAD, PAIRS, TAIL, body_length, centerline
from stages.formats import posetable
from stages.path2pose.metrics import travel_distance
from stages.path2pose.paper import LABELS, PAPER, PAPER_LONG_P, TABLE1, TABLE2

PAGE = "index.html"
REAL_COLOUR, SYNTH_COLOUR, GUIDE_COLOUR = "#2e8540", "#2a3ea8", "#d0402b"


@dataclass(frozen=True)
class Params:
    n_labelled: int = 3  # clips shown as labelled videos
    labelled_frames: int = 36  # frames per labelled clip (12 s at 3 FPS)
    labelled_size: int = 220  # px, the side of a labelled video
    animation_size: int = 240  # px, the side of one panel of an animation
    playback: float = 2.0  # animations play this many times faster than real time

    def __post_init__(self):
        if self.labelled_frames < 2:
            raise ValueError(f"labelled_frames must be >= 2, got {self.labelled_frames}")
        for name in ("labelled_size", "animation_size"):
            if getattr(self, name) < 64:
                raise ValueError(f"{name} must be >= 64 px, got {getattr(self, name)}")
        if self.n_labelled < 0:
            raise ValueError(f"n_labelled must be >= 0, got {self.n_labelled}")
        if not self.playback > 0:
            raise ValueError(f"playback must be > 0, got {self.playback}")


@dataclass
class Page:
    """What the sections read: the input folders and the params (files read on demand)."""

    inputs: dict[str, Path]
    params: Params

    def json(self, artifact: str, name: str) -> dict:
        path = Path(self.inputs[artifact]) / name
        if not path.is_file():
            raise InputError(path, f"missing (written by the stage that makes `{artifact}`)")
        return json.loads(path.read_text())

    def csv(self, artifact: str, name: str) -> pd.DataFrame:
        path = Path(self.inputs[artifact]) / name
        if not path.is_file():
            raise InputError(path, f"missing (written by the stage that makes `{artifact}`)")
        return pd.read_csv(path)

    def npz(self, artifact: str, name: str) -> dict[str, np.ndarray]:
        path = Path(self.inputs[artifact]) / name
        if not path.is_file():
            raise InputError(path, f"missing (written by the stage that makes `{artifact}`)")
        with np.load(path, allow_pickle=False) as data:
            return dict(data)

    @property
    def summary(self) -> dict:
        if not hasattr(self, "_summary"):
            self._summary = self.json("evaluation", "summary.json")
        return self._summary

    @property
    def fps(self) -> float:
        return float(self.summary.get("fps") or 3.0)


# ------------------------------------------------------------------------- HTML pieces


def esc(text: object) -> str:
    return html.escape(str(text))


def png_html(fig, alt: str, caption: str) -> str:
    """A matplotlib figure as an embedded PNG with its caption (the figure is closed)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return image_html(buffer.getvalue(), "image/png", alt, caption)


def gif_html(frames: list[Image.Image], fps: float, alt: str, caption: str) -> str:
    buffer = io.BytesIO()
    frames[0].save(
        buffer,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        loop=0,
        optimize=True,
        duration=max(int(round(1000 / fps, -1)), 20),
    )
    return image_html(buffer.getvalue(), "image/gif", alt, caption)


def image_html(data: bytes, mime: str, alt: str, caption: str) -> str:
    encoded = base64.b64encode(data).decode("ascii")
    return (
        f'<figure><img alt="{esc(alt)}" src="data:{mime};base64,{encoded}">'
        f"<figcaption>{caption}</figcaption></figure>"
    )


def table_html(header: list[str], rows: list[list[object]], cls: str = "") -> str:
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def pm(mean: float, sd: float, scale: float = 1.0, digits: int = 2) -> str:
    if not np.isfinite(mean):
        return "n/a"
    return f"{mean * scale:.{digits}f} ± {sd * scale:.{digits}f}"


# ---------------------------------------------------------------------------- sections


def section_overview(page: Page) -> str:
    s = page.summary
    ours = s["models"]["path2pose"]
    long = s["long"]
    items = [
        f"Path2Pose, trained {ours['epochs']} epochs: head path NMPJPE "
        f"{ours['path_nmpjpe']:.4f} and CC {ours['path_cc']:.4f} on {s['windows']} test windows "
        "(paper: 0.0037 and 0.9956).",
        f"Real-vs-synthetic classifier: accuracy {100 * ours['accuracy']:.1f} %, FP rate "
        f"{100 * ours['fp_rate']:.1f} %, FDD {ours['fdd']:.3g} (paper: 74.81 %, 5.97 %, 11.66; "
        "a better generator has lower accuracy and FDD and a higher FP rate).",
    ]
    if long["cases"]:
        items.append(
            f"Long sequences of {long['pieces']} pieces: body length over the real one "
            + ", ".join(f"{v['body_length_ratio']:.2f}" for v in long["per_piece"].values())
            + " by piece; one-way ANOVA of the path error across pieces p = "
            f"{long['anova_p']['path_nmpjpe']:.3g} (paper: 0.9311, no accumulation)."
        )
    return "<ul>" + "".join(f"<li>{esc(i)}</li>" for i in items) + "</ul>"


def section_dataset(page: Page) -> str:
    card = page.json("dataset", "card.json")
    split = card.get("split", {})

    def get(mapping: dict, key: str, show=str) -> str:
        return show(mapping[key]) if key in mapping else "not recorded"

    rows = [
        ["videos (larvae)", get(card, "videos")],
        ["clips", get(card, "clips")],
        ["frames in clips", get(card, "frames_in_clips")],
        ["frames in windows", get(card, "frames")],
        ["duration in windows", get(card, "duration_s", lambda v: f"{v / 60:.1f} min")],
        ["frame rate", get(card, "fps", lambda v: f"{v:.3g} FPS")],
        ["window / step (frames)", f"{get(card, 'window')} / {get(card, 'step')}"],
        [
            "scale (coordinates divided by)",
            f"{get(card, 'scale', '{:.4g}'.format)} {card.get('units', '')}",
        ],
        ["train windows (all quarter turns)", get(split, "train_windows")],
        ["test windows", get(split, "test_windows")],
        ["split by", get(split, "unit")],
        ["test videos", get(split, "test_videos", ", ".join)],
        ["annotated frames per round", get(card, "annotated_frames_per_round")],
        ["pose error (NMPJPE)", get(card, "nmpjpe")],
        ["behaviour mix", get(card, "behaviour_mix")],
        ["clips skipped (shorter than a window)", get(card, "skipped_short_clips", len)],
        ["windows dropped (missing values)", get(card, "dropped_nan_windows")],
    ]
    return (
        f"<p>Source: {esc(card.get('source', 'not recorded'))}. For comparison, the paper's "
        "DLPose dataset: 51 larvae, 5.1 h, 61,644 frames at 3 FPS in 165 clips, pose error "
        "0.0105 ± 0.0241 against manual annotation.</p>"
        + table_html(["", "this dataset"], [[esc(a), esc(b)] for a, b in rows])
    )


def _model_row(name: str, row: dict) -> list[str]:
    paper = PAPER[name]
    return [
        esc(LABELS[name]),
        pm(row["accuracy"], row["accuracy_std"], 100),
        f"{paper[0]:.2f}",
        pm(row["fp_rate"], row["fp_rate_std"], 100),
        f"{paper[1]:.2f}",
        pm(row["fdd"], row["fdd_std"], 1, 3),
        f"{paper[2]:.2f}",
    ]


def section_tables(page: Page) -> str:
    s = page.summary
    header = [
        "Model",
        "Accuracy % (ours)",
        "(paper)",
        "FP rate % (ours)",
        "(paper)",
        "FDD (ours)",
        "(paper)",
    ]
    parts = []
    for title, names in (
        ("Table 1: Path2Pose against the baselines", TABLE1),
        ("Table 2: the AttnCnNet decoder against its variants", TABLE2),
    ):
        rows = [_model_row(n, s["models"][n]) for n in names if n in s["models"]]
        parts.append(f"<h3>{esc(title)}</h3>" + table_html(header, rows, "numbers"))
    holds = {True: "holds", False: "does not hold", None: "cannot be judged (model missing)"}
    o = s["orderings"]
    parts.append(
        "<p>The paper's orderings on our data: Path2Pose has the lowest accuracy "
        f"(Table 1: {holds[o['table1.path2pose_best_accuracy']]}, Table 2: "
        f"{holds[o['table2.path2pose_best_accuracy']]}), the highest FP rate (Table 1: "
        f"{holds[o['table1.path2pose_best_fp_rate']]}, Table 2: "
        f"{holds[o['table2.path2pose_best_fp_rate']]}), the lowest FDD (Table 1: "
        f"{holds[o['table1.path2pose_best_fdd']]}, Table 2: "
        f"{holds[o['table2.path2pose_best_fdd']]})."
        f" Ours: mean ± sd over {s['folds']} grouped folds of {s['windows']} test windows; the "
        "paper's: one 80/20 split of 1000 windows after 20,000 epochs per model. Accuracy near "
        "50 % and an FP rate near 50 % mean the classifier cannot tell the synthesized windows "
        "from the real ones.</p>"
    )
    header = [
        "Model",
        "epochs",
        "path NMPJPE",
        "path CC",
        "head travel CC",
        "tail travel CC",
        "EW1 CC p<0.05",
        "EB1 CC p<0.05",
    ]
    rows = []
    for name, row in s["models"].items():
        rows.append(
            [
                esc(LABELS[name]),
                row["epochs"],
                pm(row["path_nmpjpe"], row["path_nmpjpe_std"], 1, 4),
                pm(row["path_cc"], row["path_cc_std"], 1, 3),
                pm(row["head_travel_cc"], row["head_travel_cc_std"], 1, 3),
                pm(row["tail_travel_cc"], row["tail_travel_cc_std"], 1, 3),
                f"{100 * row['ew1_significant']:.0f} %",
                f"{100 * row['eb1_significant']:.0f} %",
            ]
        )
    parts.append("<h3>Every model on every measure</h3>" + table_html(header, rows, "numbers"))
    parts.append(
        "<p>Path NMPJPE: head error over the real body length (paper: 0.0037 ± 0.0024); "
        "CCs: Pearson, real against synthesized, mean ± sd over windows; the last two "
        "columns: share of windows whose eigenwave 1 / eigenbody 1 correlate "
        "significantly with the real ones.</p>"
    )
    return "".join(parts)


def _strip(ax, seq: np.ndarray, colour: str, title: str, n_init: int) -> None:
    """Poses of a sequence side by side, every third frame, the whole sequence turned so that
    its first frame points up (its own motion is kept: a turn shows as a turn)."""
    nodes = centerline(seq[0])
    axis = nodes[-1] - nodes[0]
    turn = np.pi / 2 - np.arctan2(-axis[1], axis[0])  # screen y is down: flip it for the plot
    c, s_ = np.cos(turn), np.sin(turn)
    flipped = seq * np.array([1, -1])
    turned = (flipped - flipped[0].mean(0)) @ np.array([[c, -s_], [s_, c]]).T
    length = float(np.median(body_length(seq)))
    frames = range(0, len(seq), 3)
    for i, t in enumerate(frames):
        pose = turned[t] + np.array([i * 0.45 * length, 0])
        alpha = 0.45 if t < n_init else 1.0
        ax.fill(*np.vstack([pose, pose[:1]]).T, color=colour, alpha=0.15 * alpha)
        ax.plot(*np.vstack([pose, pose[:1]]).T, color=colour, lw=1, alpha=alpha)
        for a, b in PAIRS:
            ax.plot(*pose[[a, b]].T, color=colour, lw=0.5, alpha=0.6 * alpha)
        ax.plot(*pose[HEAD], "o", color="#1b9e3a", ms=3)
        ax.plot(*pose[TAIL], "o", color="#d0402b", ms=3)
    ax.set_title(title, fontsize=10, loc="left")
    ax.set_aspect("equal")
    ax.axis("off")


def section_path(page: Page) -> str:
    s = page.summary
    ex = page.npz("evaluation", "examples.npz")
    windows = page.csv("evaluation", "per_window.csv")
    ours = windows[windows["model"] == "path2pose"]
    n_init, fps = s["n_init"], page.fps
    real, synth = ex["real"][0], ex["path2pose"][0]
    fig = plt.figure(figsize=(12, 7.5))
    grid = fig.add_gridspec(3, 3, height_ratios=[1, 1, 1.3])
    _strip(
        fig.add_subplot(grid[0, :]),
        real,
        REAL_COLOUR,
        "(a) a real test sequence, every 3rd frame (lighter: the 5 given frames; green dot "
        "head, red dot tail)",
        n_init,
    )
    _strip(
        fig.add_subplot(grid[1, :]),
        synth,
        SYNTH_COLOUR,
        "(b) Path2Pose, from the same 5 frames along the same head path",
        n_init,
    )
    ax = fig.add_subplot(grid[2, 0])
    ax.plot(*real[n_init:, HEAD].T, "-", color=GUIDE_COLOUR, lw=2, label="guiding path")
    ax.plot(*synth[n_init:, HEAD].T, "o", color=SYNTH_COLOUR, ms=3, label="synthesized head")
    ax.plot(*real[:n_init, HEAD].T, "o", color=REAL_COLOUR, ms=4, label="initial path")
    ax.set_aspect("equal", adjustable="datalim")
    ax.invert_yaxis()
    ax.set_xlabel(f"x ({s['units']})")
    ax.set_ylabel(f"y ({s['units']})")
    ax.set_title("(c) guiding path and synthesized head", fontsize=10, loc="left")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[2, 1])
    t = np.arange(len(real)) / fps
    ax.plot(t, travel_distance(real, TAIL), color=REAL_COLOUR, label="real")
    ax.plot(t, travel_distance(synth, TAIL), color=SYNTH_COLOUR, label="Path2Pose")
    ax.axvspan(0, (n_init - 1) / fps, color="0.9", label="given frames")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tail travel (body lengths)")
    ax.set_title("(d) tail travel distance", fontsize=10, loc="left")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[2, 2])
    bins = np.linspace(-1, 1, 21)
    ax.hist(ours["head_travel_cc"].dropna(), bins, color="0.55", alpha=0.8, label="head")
    ax.hist(ours["tail_travel_cc"].dropna(), bins, color=SYNTH_COLOUR, alpha=0.6, label="tail")
    ax.set_xlabel("Pearson CC, real vs synthesized travel")
    ax.set_ylabel("windows")
    ax.set_title("(e) travel-distance CC over test windows", fontsize=10, loc="left")
    ax.legend(fontsize=8)
    fig.tight_layout()
    row = s["models"]["path2pose"]
    return png_html(
        fig,
        "Fig. 4: path and dynamics",
        "After the paper's Fig. 4. Look for: (a) and (b) alike in shape and in the "
        "segment lines crowding where a peristaltic wave passes; (c) blue dots on the "
        "red line (path CC here "
        f"{row['path_cc']:.3f}, paper 0.9956); (d) the tail's stepwise advance in "
        "both curves; (e) CCs near 1 (the head follows its path by construction, the "
        f"tail need not: mean tail CC {row['tail_travel_cc']:.2f}).",
    )


def section_morphology(page: Page) -> str:
    s = page.summary
    ex = page.npz("evaluation", "examples.npz")
    windows = page.csv("evaluation", "per_window.csv")
    n = int(ex["ew_real"].shape[-1])
    n_init, fps = s["n_init"], page.fps
    fig = plt.figure(figsize=(12, 8))
    grid = fig.add_gridspec(n, 4)
    t = np.arange(ex["ew_real"].shape[1]) / fps
    for col, (kind, name) in enumerate((("ew", "eigenwave"), ("eb", "eigenbody"))):
        for c in range(n):
            ax = fig.add_subplot(grid[c, col])
            ax.plot(t, ex[f"{kind}_real"][0, :, c], color=REAL_COLOUR, label="real")
            ax.plot(t, ex[f"{kind}_synth"][0, :, c], color=SYNTH_COLOUR, label="Path2Pose")
            ax.axvspan(0, (n_init - 1) / fps, color="0.9")
            ax.set_ylabel(f"{name} {c + 1}", fontsize=8)
            ax.tick_params(labelsize=7)
            if c == 0:
                panel = "(a) eigenwaves" if kind == "ew" else "(b) eigenbodies"
                ax.set_title(f"{panel} of one test window", fontsize=10, loc="left")
                ax.legend(fontsize=7)
            if c == n - 1:
                ax.set_xlabel("time (s)", fontsize=8)
    metrics = [f"{k}{c}" for k in ("ew", "eb") for c in range(1, n + 1)]
    labels = [m.upper().replace("EW", "EW").replace("EB", "EB") for m in metrics]
    ax = fig.add_subplot(grid[: n // 2, 2:])
    models = [m for m in LABELS if m in set(windows["model"])]
    width = 0.8 / len(models)
    for i, model in enumerate(models):
        here = windows[windows["model"] == model]
        share = [100 * (here[f"{m}_p"] < 0.05).mean() for m in metrics]
        ax.bar(
            np.arange(len(metrics)) + i * width, share, width, label=LABELS[model].split(" (")[0]
        )
    ax.set_xticks(np.arange(len(metrics)) + 0.4 - width / 2, labels, fontsize=8)
    ax.set_ylabel("windows with p < 0.05 (%)")
    ax.set_ylim(0, 100)
    ax.set_title("(c) share of significant CCs, real vs synthesized", fontsize=10, loc="left")
    ax.legend(fontsize=7, ncol=3)
    ax = fig.add_subplot(grid[n // 2 :, 2:])
    ours = windows[windows["model"] == "path2pose"]
    ax.boxplot([ours[f"{m}_cc"].dropna() for m in metrics], tick_labels=labels)
    ax.axhline(0, color="0.7", lw=0.8)
    ax.set_ylabel("Pearson CC (Path2Pose)")
    ax.set_title("(d) CC distributions over test windows", fontsize=10, loc="left")
    ax.tick_params(labelsize=8)
    fig.tight_layout()
    var = s["eigen_variance"]
    return png_html(
        fig,
        "Fig. 5: morphology",
        f"After the paper's Fig. 5. Top {n} eigenwaves (normalized segment lengths; "
        f"{100 * var['waves']:.0f} % of their variance here, paper > 90 %) and "
        f"eigenbodies (angles between segments; {100 * var['bodies']:.0f} %, paper "
        "> 70 %), PCA fitted on the real training frames. Look for: the blue curves "
        "tracking the green ones in (a) and (b); high bars in (c), highest for the "
        "first components; boxes high above 0 in (d).",
    )


def section_long(page: Page) -> str:
    s = page.summary
    long = s["long"]
    if not long["cases"]:
        return "<p>No test clip is long enough for a long sequence of even one piece.</p>"
    pieces = page.csv("evaluation", "long_pieces.csv")
    clf = page.csv("evaluation", "long_classifier.csv")
    arrays = page.npz("evaluation", "long.npz")
    n_init, n_synth, k = s["n_init"], s["n_synth"], long["pieces"]
    fig, axes = plt.subplots(1, 5, figsize=(15, 3.6))
    ax = axes[0]
    real, synth = arrays["real"][0], arrays["synth"][0]
    ax.plot(*real[:, HEAD].T, "-", color=GUIDE_COLOUR, lw=1.5, label="guiding path")
    colours = plt.cm.viridis(np.linspace(0, 0.9, k))
    for piece in range(k):
        frames = slice(n_init + piece * n_synth, n_init + (piece + 1) * n_synth)
        ax.plot(
            *synth[frames, HEAD].T, "o", ms=2.5, color=colours[piece], label=f"piece {piece + 1}"
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.invert_yaxis()
    ax.set_title("(a) guide and synthesized head", fontsize=10, loc="left")
    ax.set_xlabel(f"x ({s['units']})")
    ax.set_ylabel(f"y ({s['units']})")
    ax.legend(fontsize=7)
    p = long["anova_p"]
    ax = axes[1]
    ax.boxplot(
        [pieces.loc[pieces["piece"] == i, "path_nmpjpe"] for i in range(1, k + 1)],
        tick_labels=[str(i) for i in range(1, k + 1)],
    )
    ax.set_title(f"(b) path NMPJPE, ANOVA p = {p['path_nmpjpe']:.2g}", fontsize=10, loc="left")
    ax.set_ylabel("path NMPJPE")
    for ax, key, title in (
        (axes[2], "accuracy", "(c) classifier accuracy"),
        (axes[3], "fp_rate", "(d) FP rate"),
    ):
        if len(clf):
            ax.boxplot(
                [100 * clf.loc[clf["piece"] == i, key] for i in range(1, k + 1)],
                tick_labels=[str(i) for i in range(1, k + 1)],
            )
        ax.set_title(f"{title}, p = {p[key]:.2g}", fontsize=10, loc="left")
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
    ax = axes[4]
    ax.boxplot(
        [pieces.loc[pieces["piece"] == i, "body_length_ratio"] for i in range(1, k + 1)],
        tick_labels=[str(i) for i in range(1, k + 1)],
    )
    ax.axhline(1, color="0.6", lw=0.8)
    ax.set_title("(e) body length / real", fontsize=10, loc="left")
    for ax in axes[1:]:
        ax.set_xlabel("piece")
    fig.tight_layout()
    return png_html(
        fig,
        "Fig. 7: long sequences",
        f"After the paper's Fig. 7: {long['cases']} real test paths of {k} pieces "
        f"({n_init} + {k} x {n_synth} frames), synthesized recursively (each piece "
        "starts from the last 5 synthesized frames). Look for: flat boxes across "
        f"pieces (no accumulating error; paper ANOVA p = {PAPER_LONG_P['path_nmpjpe']}, "
        f"{PAPER_LONG_P['accuracy']}, {PAPER_LONG_P['fp_rate']}) and (e) near 1: a "
        "body that shrinks or grows from piece to piece is drifting.",
    )


def section_animations(page: Page) -> str:
    s, p = page.summary, page.params
    ex = page.npz("evaluation", "examples.npz")
    arrays = page.npz("evaluation", "long.npz")
    n_init, fps = s["n_init"], page.fps
    play = fps * p.playback
    parts = []
    real, ours = ex["real"][0], ex["path2pose"][0]
    guide = real[n_init:, HEAD]
    panels = [
        drawing.Panel("real", real, guide, n_init),
        drawing.Panel("Path2Pose", ours, guide, n_init),
    ]
    parts.append(
        gif_html(
            drawing.animation_frames(panels, fps, p.animation_size),
            play,
            "animation: real and Path2Pose",
            f"A test window, real (left) and synthesized (right) from the same "
            f"{n_init} given frames (drawn lighter) along the same head path (grey); "
            f"red: the head's trace. Played at {p.playback:g}x real time. Look for "
            "the segment lines bunching in a wave that runs from tail (hollow dot) "
            "to head (filled dot) in both.",
        )
    )
    others = [m for m in LABELS if m in ex and m != "path2pose"]
    if others:
        size = max(16, p.animation_size * 3 // 4)
        panels = [
            drawing.Panel("real", real, guide, n_init),
            drawing.Panel("Path2Pose", ours, guide, n_init),
        ]
        panels += [drawing.Panel(LABELS[m].split(" (")[0], ex[m][0], guide, n_init) for m in others]
        parts.append(
            gif_html(
                drawing.animation_frames(panels, fps, size),
                play,
                "animation: every model",
                "The same window for every model of Tables 1 and 2. The MSE-trained "
                "baselines tend to an average, stiff body; look at the body shape "
                "and the wave, not only at the head.",
            )
        )
    if not len(arrays["real"]):
        return "".join(parts)
    real_long, synth_long = arrays["real"][0], arrays["synth"][0]
    guide = real_long[n_init:, HEAD]
    panels = [
        drawing.Panel("real", real_long, guide, n_init),
        drawing.Panel("Path2Pose, recursive", synth_long, guide, n_init),
    ]
    parts.append(
        gif_html(
            drawing.animation_frames(panels, fps, p.animation_size),
            play,
            "animation: a long sequence",
            f"A long sequence ({len(real_long)} frames, {s['long']['pieces']} "
            "pieces) along a real test path: real (left), Path2Pose recursively "
            "(right). Watch the body's size from piece to piece against the scale "
            "bar.",
        )
    )
    return "".join(parts)


def labelled_clips(page: Page) -> list[tuple[str, str, pd.DataFrame]]:
    """(video, clip, its pose rows) of the longest clips, one per video first."""
    folder = Path(page.inputs["smoothed"])
    candidates = []
    for video_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        table = posetable.read(video_dir / posetable.FILE_NAME)
        for clip, rows in posetable.clips(table):
            candidates.append((len(rows), video_dir.name, clip, rows))
    candidates.sort(key=lambda c: (-c[0], c[1], c[2]))
    chosen, seen = [], set()
    for _n, video, clip, rows in candidates:
        if video not in seen:
            chosen.append((video, clip, rows))
            seen.add(video)
    for _n, video, clip, rows in candidates:
        if all(c[1] != clip for c in chosen):
            chosen.append((video, clip, rows))
    return chosen[: page.params.n_labelled]


def section_labelled(page: Page) -> str:
    p = page.params
    frames_dir = Path(page.inputs["frames"])
    parts = []
    for video, clip, rows in labelled_clips(page):
        index = pd.read_csv(frames_dir / video / "frames.csv").set_index("frame")
        rows = rows.iloc[: p.labelled_frames]
        poses = posetable.keypoints(rows)
        first = np.asarray(
            Image.open(frames_dir / video / index.loc[int(rows["frame"].iloc[0]), "file"])
        )
        box = drawing.crop_box(poses, 12, first.shape[:2])
        scale = p.labelled_size / (box[2] - box[0])
        images = []
        for pose, (_, row) in zip(poses, rows.iterrows(), strict=True):
            source = index.loc[int(row["frame"])]
            image = np.asarray(Image.open(frames_dir / video / source["file"]))
            images.append(
                drawing.labelled_frame(
                    image, pose, box, scale, f"{clip}  t = {row['time_s']:.1f} s"
                )
            )
        fps = len(rows) / max(float(rows["time_s"].iloc[-1] - rows["time_s"].iloc[0]), 1e-9)
        parts.append(
            gif_html(
                images,
                fps * p.playback,
                f"labelled video {clip}",
                f"{esc(clip)}: {len(rows)} kept frames ({video}), the smoothed "
                "keypoints drawn over them (rainbow from tail to head; white: "
                f"contour and segment lines), played at {p.playback:g}x real time.",
            )
        )
    intro = (
        "<p>The poses of the dataset over the frames they come from: a pose that leaves "
        "the larva, swaps its sides or lags behind it shows here first.</p>"
    )
    return intro + '<div class="gallery">' + "".join(parts) + "</div>"


@dataclass(frozen=True)
class Section:
    key: str
    title: str
    needs: tuple[str, ...]
    render: Callable[[Page], str]


def _figure(value) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.4g}"


def section_real(page: Page) -> str:
    """The real frames (score-real) beside the simulated test larva (score-poses,
    score-segment, simulate's look), each figure's sim-to-real ratio, the views, a lab's first
    frames and the picture of the frames with both sets of points."""
    real = page.json("real_scores", "scores.json")
    rounds = page.json("pose_scores", "rounds.json") if "pose_scores" in page.inputs else {}
    segment = page.json("segment_scores", "scores.json") if "segment_scores" in page.inputs else {}

    def row(name: str, simulated, measured) -> list[str]:
        ratio = measured / simulated if simulated and measured is not None else None
        return [esc(name), _figure(simulated), _figure(measured), _figure(ratio)]

    rows = [
        [esc("larva found"), "—", f"{real['real.found']:.0f} of {real['real.frames']:.0f}", "—"],
        row("mask IoU", segment.get("mask_iou"), real.get("real.mask_iou")),
        row(
            "mask IoU, classical threshold",
            segment.get("mask_iou_classical"),
            real.get("real.mask_iou_classical"),
        ),
    ]
    for r in sorted({k.rsplit("round", 1)[1] for k in real if ".round" in k}, key=int):
        sim = rounds.get(r, {})
        for name, label in (("nmpjpe", "NMPJPE"), ("pck05", "PCK@0.05"), ("swap_rate", "swaps")):
            rows.append(
                row(f"{label}, round {r}", sim.get(name), real.get(f"real.{name}.round{r}"))
            )
    html_parts = [
        "<p>The real frames bound as <code>inputs.real_frames</code> (shared/reference: 40 "
        "DLPose frames with the paper authors' keypoints) through the pipeline's segmenter, crop "
        "and keypoint models, as a lab's video would go; beside them the simulated test larva, "
        "and real / simulated (a ratio above 1 is a figure worse on real larvae for an error, "
        "better for IoU and PCK).</p>",
        table_html(["figure", "simulated test larva", "real frames", "real / simulated"], rows),
    ]
    views = sorted({k.split(".", 2)[2] for k in real if k.startswith("real.found.")})
    if views:
        view_rows = [
            [esc(v), _figure(real.get(f"real.found.{v}")), _figure(real.get(f"real.mask_iou.{v}")),
             _figure(real.get(f"real.nmpjpe.{v}"))]
            for v in views
        ]  # fmt: skip
        html_parts += [
            "<h3>Other headings, sizes and fields</h3>",
            table_html(["view", "found", "mask IoU", "NMPJPE"], view_rows),
        ]
    first = sorted((int(k.rsplit("k", 1)[1]), v) for k, v in real.items() if ".nmpjpe.k" in k)
    if first:
        html_parts += [
            "<h3>A lab's first frames</h3><p>The last round's keypoint model fine-tuned on k "
            "of the first real frames, scored on the later ones.</p>",
            table_html(["k annotated", "NMPJPE"], [[str(k), _figure(v)] for k, v in first]),
        ]
    looks = sorted(k.split(".", 2)[2] for k in real if k.startswith("real.look."))
    if looks and "truth" in page.inputs:
        simulated = {}
        for npz in sorted(Path(page.inputs["truth"]).glob("*/truth.npz")):
            with np.load(npz, allow_pickle=False) as z:
                for name in looks:
                    if f"look_{name}" in z:
                        simulated.setdefault(name, []).append(float(z[f"look_{name}"]))
        look_rows = [
            [esc(n), _figure(np.mean(simulated[n]) if n in simulated else None),
             _figure(real[f"real.look.{n}"])]
            for n in looks
        ]  # fmt: skip
        html_parts += [
            "<h3>How the larvae look</h3><p>Measured against the keypoints, the larva brought "
            "to 96 px (stages/common/appearance.py): the midline's brightness over the sides' "
            "(core), the glow past the edge, the segment bands' contrast, the background's "
            "noise, the tail end's brightness over the mid-body's (tail_end).</p>",
            table_html(["figure", "simulated videos", "real frames"], look_rows),
        ]
    picture = Path(page.inputs["real_scores"]) / "real.png"
    if picture.is_file():
        html_parts.append(
            image_html(picture.read_bytes(), "image/png", "real frames",
                       "Real frames: the authors' keypoints (top) and the last round's (bottom).")
        )  # fmt: skip
    return "".join(html_parts)


CHOICE_HEADER = ["frames chosen by", "frames", "gross errors", "NMPJPE", "NMPJPE p95",
                 "head/tail swaps"]  # fmt: skip


def section_rounds(page: Page) -> str:
    """The refinement rounds against the truth (score-poses): the mean error beside what a mean
    hides (the worst twentieth, the share of gross errors, the swaps); and, where refine-baseline
    ran, round 1 with its frames chosen otherwise, at the same budget."""
    rounds = page.json("pose_scores", "rounds.json")
    names = (("nmpjpe", "NMPJPE"), ("nmpjpe_p95", "NMPJPE p95"), ("gross_rate", "gross errors"),
             ("swap_rate", "head/tail swaps"), ("side_swap_rate", "side swaps"),
             ("nmpjpe_all", "NMPJPE, every larva"))  # fmt: skip
    header = ["round", *(label for _, label in names)]
    rows = [
        [str(r), *(_figure(rounds[r].get(k)) for k, _ in names)] for r in sorted(rounds, key=int)
    ]
    # the masks the same rounds' crops came from (score-segment), where it ran
    segment_scores = page.inputs.get("segment_scores")
    if segment_scores is not None and (Path(segment_scores) / "rounds.json").is_file():
        segments = page.json("segment_scores", "rounds.json")
        header.append("mask IoU")
        for row in rows:
            row.append(_figure(segments.get(row[0], {}).get("mask_iou")))
    parts = [
        "<p>Each round's keypoint model on every kept frame of the larvae no annotation came "
        "from, against the simulator's truth. A gross error: NMPJPE above 0.05, head and tail or "
        "the two sides swapped, or no pose; the figure a round should move when the mean is "
        "already below the annotator's own label error. The mask IoU is that of the masks the "
        "round's crops were cut from, against the truth's body (the segmenter the round used: "
        "a round whose corrections showed it right keeps the one before).</p>",
        table_html(header, rows, "numbers"),
    ]
    ordered = sorted(rounds, key=int)
    behaviours = {}  # behaviour -> (frames, gross rate by round), in the first round's order
    for r in ordered:
        for state, figures in rounds[r].get("by_state", {}).items():
            behaviours.setdefault(state, (figures["frames"], {}))[1][r] = figures["gross_rate"]
    if behaviours:
        total = sum(frames for frames, _ in behaviours.values())
        behaviour_rows = [
            [esc(state), f"{frames} ({100 * frames / total:.1f} %)",
             *(_figure(rates.get(r)) for r in ordered)]
            for state, (frames, rates) in behaviours.items()
        ]  # fmt: skip
        parts += [
            "<h3>Gross errors by behaviour</h3><p>The same frames by what the truth says the "
            "larva was doing: where round 0 fails, and whether the rounds' corrections reach "
            "it.</p>",
            table_html(
                ["behaviour", "frames", *(f"round {r}" for r in ordered)],
                behaviour_rows,
                "numbers",
            ),
        ]
    folder = page.inputs.get("refine_baseline")
    if folder is not None and (Path(folder) / "frame_choice.csv").is_file():
        table = pd.read_csv(Path(folder) / "frame_choice.csv")
        seeds = table[table["seed"] >= 0]
        figures = ("gross_rate", "nmpjpe", "nmpjpe_p95", "swap_rate")
        choice_rows = [["round 0 (start)", "0", *(_figure(table.iloc[0][k]) for k in figures)]]
        for strategy, group in seeds.groupby("strategy", sort=False):
            choice_rows.append([esc(strategy), str(int(group["frames"].iloc[0])),
                                *(_figure(group[k].mean()) for k in figures)])  # fmt: skip
        parts += [
            "<h3>Round 1 by frame choice</h3><p>Round 1 trained again from round 0's model with "
            "its frames chosen by the queue, at random, evenly in time or by DeepLabCut's "
            f"k-means (refine-baseline; means over {seeds['seed'].nunique()} seed(s); "
            "<code>make frame-choice</code> compares all four over 5).</p>",
            table_html(CHOICE_HEADER, choice_rows, "numbers"),
        ]
    return "".join(parts)


#: The page, in order. A section is shown when the stage has all the inputs it needs.
SECTIONS = (
    Section("overview", "Overview", ("evaluation",), section_overview),
    Section("dataset", "The dataset", ("dataset",), section_dataset),
    Section("tables", "Tables 1 and 2", ("evaluation",), section_tables),
    Section("path", "Path and dynamics", ("evaluation",), section_path),
    Section(
        "morphology", "Morphology: eigenwaves and eigenbodies", ("evaluation",), section_morphology
    ),
    Section("long", "Long sequences", ("evaluation",), section_long),
    Section(
        "animations", "Real and synthesized, side by side", ("evaluation",), section_animations
    ),
    Section("labelled", "Labelled videos", ("frames", "smoothed"), section_labelled),
    Section("rounds", "Refinement rounds", ("pose_scores",), section_rounds),
    Section("real", "Real frames", ("real_scores",), section_real),
)

STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1180px; margin: 2em auto; padding: 0 1em;
       color: #222; line-height: 1.45; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ddd; padding-bottom: 0.2em;
margin-top: 2em; } nav a { margin-right: 1em; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
table.numbers td:not(:first-child) { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f3f3f3; } figure { margin: 1em 0; } figure img { max-width: 100%; }
figcaption { font-size: 0.9em; color: #444; max-width: 1100px; }
.gallery { display: flex; flex-wrap: wrap; gap: 1em; } .gallery figure { width: 260px; }
#load-status { color: #666; font-size: 0.9em; border-top: 1px solid #ddd; padding-top: 0.5em; }
"""

CHECK_SCRIPT = """
window.addEventListener('load', function () {
  var images = Array.prototype.slice.call(document.images);
  var broken = images.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  var status = document.getElementById('load-status');
  status.textContent = broken.length
    ? broken.length + ' of ' + images.length + ' figures failed to load: '
      + broken.map(function (i) { return i.alt; }).join(', ')
    : 'All ' + images.length + ' figures and animations loaded.';
  document.body.setAttribute('data-images', images.length);
  document.body.setAttribute('data-broken', broken.length);
  if (broken.length) { console.error('report: ' + status.textContent); }
});
"""


def render(inputs: dict[str, Path], params: Params, title: str = "dlpose report") -> str:
    """The whole page as one HTML string."""
    page = Page(inputs, params)
    shown = [s for s in SECTIONS if all(n in inputs and Path(inputs[n]).is_dir() for n in s.needs)]
    nav = "".join(f'<a href="#{s.key}">{esc(s.title)}</a>' for s in shown)
    body = "".join(
        f'<section id="{s.key}"><h2>{esc(s.title)}</h2>{s.render(page)}</section>' for s in shown
    )
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<style>{STYLE}</style></head><body><h1>{esc(title)}</h1>"
        "<p>Larva poses from GCaMP videos, and the Path2Pose motion model trained on them, "
        "measured as in Chen et al. (FITEE 2023). Every figure is embedded in this file.</p>"
        f"<nav>{nav}</nav>{body}"
        f'<p id="load-status">Checking the figures...</p><script>{CHECK_SCRIPT}</script>'
        "</body></html>"
    )


def run(ctx: Context) -> None:
    page = render(ctx.inputs, ctx.params)
    (ctx.out / PAGE).write_text(page, encoding="utf-8")
    ctx.metric("report.mb", len(page.encode()) / 1e6)


#: What the page shows where the work folder has it: the real frames' figures (score-real,
#: when real frames are bound), the simulated test larva's beside them and the rounds' and the
#: frame choices' figures (the demo's).
OPTIONAL = ("real_scores", "pose_scores", "segment_scores", "truth", "refine_baseline")

STAGE = Stage(
    name="report",
    run=run,
    inputs=("dataset", "evaluation", "frames", "smoothed", *OPTIONAL),
    optional=OPTIONAL,
    outputs=("report",),
    params=Params,
    scope="once",
    doc="one self-contained HTML page: dataset card, Tables 1-2, Figs. 4/5/7, animations, "
    "labelled videos",
)
