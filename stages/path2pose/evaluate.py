"""evaluate: the paper's evaluation of synthesized motion (2.3, 2.4, 3.3-3.5) on our data.

For every model of the comparison (Path2Pose, its decoder variants, the baselines) each test
window's real first 5 frames and real head path are given to the model, and its 35 frames
are compared with the real ones:
- path: head path NMPJPE (over the real body length) and Pearson CC against the guiding path;
- dynamics: Pearson CC of the head's and the tail's travel distance s(t) = ||p(t) - p(0)|| / L,
  real against synthesized (Fig. 4d, 4e);
- morphology: eigenwaves and eigenbodies (PCA fitted on the real training frames, top
  `n_components`); per window and component the Pearson CC of real and synthesized scores over
  the 35 frames, and the share with p < 0.05 (Fig. 5);
- realism: the 3D-CNN classifier (classifier.py) trained on real vs this model's windows:
  accuracy and FP rate, mean and spread over `folds` grouped folds (Tables 1, 2);
- FDD: one classifier per fold trained on real vs the pooled windows of all models (one
  counterpart per real window, from the models in turn); the Fréchet distance of its
  penultimate features, held-out real windows vs each model's counterparts of them.
Long sequences (3.5, Fig. 7): real test sequences of 5 + 35 x n_pieces frames, every
`long_stride` frames, synthesized recursively by Path2Pose; per piece the path NMPJPE, the body
length over the real one, and the classifier's accuracy and FP rate on that piece's 40-frame
windows (its 5 initial + 35 frames); one-way ANOVA across pieces (scipy.stats.f_oneway).

Output artifact `evaluation`: summary.json (every figure, the tables' rows, the orderings),
table1.md, table2.md, per_window.csv, classifier.csv, fdd.csv, long_pieces.csv,
long_classifier.csv, examples.npz (a few real and synthesized windows of every model, px, and
Path2Pose's eigenwave / eigenbody scores of them), long.npz (the long real and synthesized
sequences, px).
`dlpose evaluate` runs the same on folders outside the pipeline and prints Tables 1 and 2.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.stats import f_oneway

from pipeline.command import Command
from pipeline.config import build_params, parse_set
from pipeline.errors import InputError
from pipeline.stage import Context, Stage
from stages.common.skeleton import HEAD, QUARTER_TURNS, TAIL, body_length, rotate
from stages.common.training import use_threads
from stages.path2pose import baselines
from stages.path2pose.classifier import ClassifierConfig, cross_validate, predict
from stages.path2pose.inference import inference_model
from stages.path2pose.long_sequences import long_test_sequences, synthesize_long
from stages.path2pose.metrics import (
    ShapeSpace,
    feature_frechet,
    path_cc,
    path_nmpjpe,
    pearson,
    travel_distance,
)
from stages.path2pose.paper import LABELS, PAPER, TABLE1, TABLE2
from stages.path2pose.trainer import CHECKPOINT, generator_of, load_checkpoint, load_windows

SECTION = "evaluate"

N_EXAMPLES = 4


@dataclass(frozen=True)
class Params:
    folds: int = 5  # grouped folds; each is the paper's 80/20 split; the spread is over folds
    classifier_epochs: int = 500  # paper
    classifier_channels: tuple[int, int, int, int, int] = (128, 256, 256, 256, 256)
    classifier_batch: int = 64
    classifier_lr: float = 1e-4
    classifier_min_steps: int = 0  # the paper's 500 epochs are enough on its 1000 windows
    n_components: int = 4  # top eigenwaves / eigenbodies (paper: 4)
    # Quarter turns applied to the test windows (and long sequences): the paper does not turn
    # its 1000 test windows; a small test set gains samples this way (the model is trained on
    # all four turns, so each turned window is as valid a test case as the original).
    rotations: tuple[int, ...] = (0,)
    max_windows: int = 1000  # the paper's 1000 synthesized sequences
    n_pieces: int = 4  # pieces of a long sequence (paper: 4, 145 frames)
    long_stride: int = 35  # frames between the starts of two long test sequences
    batch_size: int = 256  # synthesis batch

    def __post_init__(self):
        if self.folds < 2:
            raise ValueError(f"folds must be >= 2, got {self.folds}")
        for name in ("n_components", "max_windows", "n_pieces", "long_stride", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.rotations or any(r not in QUARTER_TURNS for r in self.rotations):
            raise ValueError(f"rotations must be among 0, 90, 180, 270, got {self.rotations}")
        if len(set(self.rotations)) != len(self.rotations):
            raise ValueError(f"rotations must not repeat, got {self.rotations}")
        self.classifier()  # its own checks, named

    def classifier(self) -> ClassifierConfig:
        return ClassifierConfig(
            channels=self.classifier_channels,
            epochs=self.classifier_epochs,
            batch_size=self.classifier_batch,
            lr=self.classifier_lr,
            min_steps=self.classifier_min_steps,
        )


# ------------------------------------------------------------------------------ inputs


def load_models(checkpoints: dict[str, Path], n_frames: int, n_keypoints: int) -> dict:
    """name -> trained generator (eval mode) for each checkpoint; InputError naming the file
    when it is missing, corrupt, another model than its name says, or made for other windows."""
    models = {}
    for name, path in checkpoints.items():
        ckpt = load_checkpoint(path)
        stored = ckpt.get("model", "path2pose")
        if stored != name:
            raise InputError(path, f"holds a {stored} model, expected {name}")
        cfg = ckpt["config"]
        if cfg.get("n_keypoints") != n_keypoints:
            raise InputError(
                path,
                f"the model was trained for {cfg.get('n_keypoints')} keypoints; "
                f"the dataset's windows have {n_keypoints}",
            )
        frames = cfg.get("n_init", 0) + cfg.get("n_synth", 0)
        if frames != n_frames:
            raise InputError(
                path,
                f"the model synthesizes {cfg.get('n_init')} + "
                f"{cfg.get('n_synth')} = {frames}-frame windows; the dataset's "
                f"windows have {n_frames} frames",
            )
        models[name] = (generator_of(ckpt, path), ckpt)
    return models


def checkpoints_in(path2pose: Path, baselines_dir: Path | None) -> dict[str, Path]:
    """Path2Pose's checkpoint, and every comparison model's found under baselines_dir/<name>/."""
    found = {"path2pose": Path(path2pose)}
    if baselines_dir is not None:
        for name in baselines.MODELS[1:]:
            path = Path(baselines_dir) / name / CHECKPOINT
            if path.is_file():
                found[name] = path
    return found


def window_shape(dataset: Path) -> tuple[int, ...]:
    """The shape of the dataset's test windows, read from the .npy header (InputError if bad)."""
    path = Path(dataset) / "test.npy"
    if not path.is_file():
        raise InputError(path, "missing (the `dataset` artifact holds train.npy and test.npy)")
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False).shape
    except ValueError as exc:
        raise InputError(path, f"not a plain .npy array: {exc}") from None


def test_groups(table: pd.DataFrame, window: int) -> np.ndarray:
    """A group id per test window: windows of one clip whose first frames fall in the same
    `window`-frame block. Folds keep groups whole, so overlapping neighbours (step < window)
    mostly stay on one side; only neighbours across a block edge can straddle two folds."""
    keys = table["clip"].astype(str) + ":" + (table["first_frame"] // window).astype(str)
    return pd.factorize(keys)[0]


def turned(windows: np.ndarray, groups: np.ndarray, rotations: tuple[int, ...]):
    """Windows under each quarter turn (turn-major) and their groups (a turn keeps the group)."""
    return (
        np.concatenate([rotate(windows, r) for r in rotations]).astype(np.float32),
        np.tile(groups, len(rotations)),
    )


@torch.inference_mode()
def synthesize_windows(
    G: torch.nn.Module, real: np.ndarray, n_init: int, seed: int, batch: int, device: str
) -> np.ndarray:
    """Windows (n, 40, 22, 2): the real first n_init frames, then G's frames for the real path."""
    fast = inference_model(G.to(device))
    out = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for start in range(0, len(real), batch):
            chunk = torch.from_numpy(real[start : start + batch]).to(device)
            out.append(fast(chunk[:, n_init:, HEAD], chunk[:, :n_init]).float().cpu().numpy())
    return np.concatenate([real[:, :n_init], np.concatenate(out)], axis=1)


# ----------------------------------------------------------------------------- figures


def window_scores(real: np.ndarray, synth: np.ndarray, space: ShapeSpace, n_init: int):
    """One row per window: path NMPJPE and CC, head and tail travel CC, and the CC and p-value
    of each eigenwave and eigenbody, over the synthesized frames."""
    frames = slice(n_init, None)
    rows = {
        "path_nmpjpe": path_nmpjpe(synth[:, frames, HEAD], real[:, frames]),
        "path_cc": path_cc(real[:, frames, HEAD], synth[:, frames, HEAD]),
    }
    for name, keypoint in (("head", HEAD), ("tail", TAIL)):
        # Travel from the window's first frame, compared over the synthesized frames.
        a = travel_distance(real, keypoint)[:, frames]
        b = travel_distance(synth, keypoint)[:, frames]
        rows[f"{name}_travel_cc"] = pearson(a, b)[0]
    for kind, project in (("ew", space.waves), ("eb", space.bodies)):
        a, b = project(real[:, frames]), project(synth[:, frames])  # (n, T, components)
        r, p = pearson(np.moveaxis(a, -1, 1), np.moveaxis(b, -1, 1))  # (n, components)
        for c in range(r.shape[1]):
            rows[f"{kind}{c + 1}_cc"], rows[f"{kind}{c + 1}_p"] = r[:, c], p[:, c]
    return pd.DataFrame(rows)


def summarize_windows(scores: pd.DataFrame, n_components: int) -> dict[str, float]:
    out = {}
    for column in ("path_nmpjpe", "path_cc", "head_travel_cc", "tail_travel_cc"):
        out[column] = float(scores[column].mean())
        out[f"{column}_std"] = float(scores[column].std(ddof=0))
    for kind in ("ew", "eb"):
        for c in range(1, n_components + 1):
            out[f"{kind}{c}_cc"] = float(scores[f"{kind}{c}_cc"].median())
            out[f"{kind}{c}_significant"] = float((scores[f"{kind}{c}_p"] < 0.05).mean())
    return out


def piece_windows(sequences: np.ndarray, piece: int, n_init: int, n_synth: int) -> np.ndarray:
    """The 40-frame windows of piece k (1-based) of long sequences: its n_init initial frames
    and its n_synth frames, shifted so the head of the first frame is at the origin."""
    start = (piece - 1) * n_synth
    w = sequences[:, start : start + n_init + n_synth]
    return (w - w[:, :1, HEAD : HEAD + 1]).astype(np.float32)


def anova_p(groups: list[np.ndarray]) -> float:
    """One-way ANOVA p-value across groups (NaN when it is undefined: constant values)."""
    groups = [np.asarray(g, np.float64)[np.isfinite(g)] for g in groups]
    if len(groups) < 2 or min(map(len, groups)) < 2:
        return float("nan")
    if all(np.ptp(g) == 0 for g in groups):
        return float("nan")
    return float(f_oneway(*groups).pvalue)


# ------------------------------------------------------------------------------ tables


def table_markdown(summary: dict, models: tuple[str, ...], title: str) -> str:
    folds = summary["folds"]
    lines = [
        f"**{title}** (ours: mean ± sd over {folds} folds; paper: Chen et al. 2023)",
        "",
        "| Model | Accuracy (%) ours | paper | FP rate (%) ours | paper | FDD ours | paper |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in models:
        row = summary["models"].get(name)
        paper = PAPER[name]
        if row is None:
            lines.append(
                f"| {LABELS[name]} | not trained | {paper[0]:.2f} | | {paper[1]:.2f} | "
                f"| {paper[2]:.2f} |"
            )
            continue
        lines.append(
            f"| {LABELS[name]} | {100 * row['accuracy']:.2f} ± {100 * row['accuracy_std']:.2f} "
            f"| {paper[0]:.2f} | {100 * row['fp_rate']:.2f} ± {100 * row['fp_rate_std']:.2f} "
            f"| {paper[1]:.2f} | {row['fdd']:.3g} ± {row['fdd_std']:.2g} | {paper[2]:.2f} |"
        )
    return "\n".join(lines) + "\n"


def orderings(summary: dict) -> dict[str, bool | None]:
    """Which of the paper's orderings hold: Path2Pose lowest accuracy, highest FP rate, lowest
    FDD among the models of each table (None when a table has only Path2Pose)."""
    result = {}
    for table, names in (("table1", TABLE1), ("table2", TABLE2)):
        rows = {n: summary["models"][n] for n in names if n in summary["models"]}
        others = [r for n, r in rows.items() if n != "path2pose"]
        ours = rows.get("path2pose")
        for key, better in (("accuracy", min), ("fp_rate", max), ("fdd", min)):
            if ours is None or not others:
                result[f"{table}.path2pose_best_{key}"] = None
                continue
            best = better(r[key] for r in rows.values())
            result[f"{table}.path2pose_best_{key}"] = bool(ours[key] == best)
    return result


# ------------------------------------------------------------------------------ the run


def evaluate(
    dataset: Path,
    checkpoints: dict[str, Path],
    p: Params,
    out: Path,
    *,
    device: str = "cpu",
    seed: int = 0,
    warn: Callable[[str], None] = lambda message: None,
    log: Callable[[str], None] = lambda message: None,
) -> dict:
    """Everything the module doc lists, written to `out`; returns the summary."""
    dataset, out = Path(dataset), Path(out)
    shape = window_shape(dataset)
    if len(shape) != 4 or shape[-1] != 2:
        raise InputError(
            dataset / "test.npy", f"expected windows (n, frames, keypoints, 2), got shape {shape}"
        )
    models = load_models(checkpoints, shape[1], shape[2])
    train, test, facts = load_windows(dataset)
    scale = float(facts["scale"])
    table_file = dataset / "test_windows.csv"
    if not table_file.is_file():
        raise InputError(table_file, "missing (one row per test window: video, clip, first_frame)")
    table = pd.read_csv(table_file)
    if len(table) != len(test):
        raise InputError(table_file, f"has {len(table)} rows for {len(test)} test windows")
    cfg = models["path2pose"][0].cfg
    n_init, n_synth = cfg.n_init, cfg.n_synth
    groups = test_groups(table, test.shape[1])
    n_groups = len(np.unique(groups))
    if n_groups < p.folds:
        raise InputError(
            dataset / "test.npy",
            f"{len(test)} test windows in {n_groups} independent groups: fewer than "
            f"evaluate.folds = {p.folds} classifier folds; lower evaluate.folds or give the "
            "dataset more test windows",
        )
    if len(test) > p.max_windows:
        keep = np.random.default_rng(seed).choice(len(test), p.max_windows, replace=False)
        keep.sort()
        test, table, groups = test[keep], table.iloc[keep].reset_index(drop=True), groups[keep]
    real, real_groups = turned(test, groups, p.rotations)
    space = ShapeSpace(train[:, :: max(1, train.shape[1] // 8)], p.n_components)
    clf = p.classifier()
    log(
        f"evaluate: {len(real)} test windows ({len(test)} x {len(p.rotations)} turns), "
        f"{len(models)} models, {p.folds} folds"
    )

    synth, per_window, classifier_rows = {}, [], []
    for name, (G, _) in models.items():
        synth[name] = synthesize_windows(G, real, n_init, seed, p.batch_size, device)
        scores = window_scores(real, synth[name], space, n_init)
        per_window.append(scores.assign(model=name, window=np.arange(len(real))))
        for row in cross_validate(real, synth[name], real_groups, clf, p.folds, seed, device):
            classifier_rows.append({"model": name, **row})
        log(f"evaluate: {name} scored")
    per_window = pd.concat(per_window, ignore_index=True)
    classifier = pd.DataFrame(classifier_rows)

    # FDD: one classifier per fold on real vs the pooled synthesized windows of all models.
    # The pooled class holds one counterpart per real window, taken from the models in turn
    # (balanced classes, and the cost of one model's classifier); the features are then those
    # of the held-out real windows and of every model's counterparts of them.
    names = list(models)
    n = len(real)
    pooled = np.stack([synth[name] for name in names])[np.arange(n) % len(names), np.arange(n)]
    fdd_rows = []

    def fold_fdd(fold: int, model, test_idx: np.ndarray) -> None:
        held_out = np.unique(test_idx % n)
        _, real_features = predict(model, real[held_out])
        for name in names:
            _, features = predict(model, synth[name][held_out])
            value = feature_frechet(real_features, features)
            fdd_rows.append({"model": name, "fold": fold, "fdd": value})

    cross_validate(real, pooled, real_groups, clf, p.folds, seed, device, on_fold=fold_fdd)
    fdd = pd.DataFrame(fdd_rows)
    log("evaluate: FDD done")

    summary: dict = {
        "folds": p.folds,
        "windows": len(real),
        "rotations": list(p.rotations),
        "epochs": {},
        "models": {},
    }
    summary["eigen_variance"] = {
        "waves": float(space.waves_pca.explained_variance_ratio_.sum()),
        "bodies": float(space.bodies_pca.explained_variance_ratio_.sum()),
    }
    for name, (_, ckpt) in models.items():
        row = summarize_windows(per_window[per_window["model"] == name], p.n_components)
        for frame, key in ((classifier, "accuracy"), (classifier, "fp_rate"), (fdd, "fdd")):
            values = frame.loc[frame["model"] == name, key]
            row[key], row[f"{key}_std"] = float(values.mean()), float(values.std(ddof=0))
        row["epochs"] = int(ckpt["epoch"])
        summary["models"][name] = row

    long = long_sequences(
        models["path2pose"][0], test, table, p, n_init, n_synth, seed, device, warn
    )
    summary["long"] = long["summary"]
    summary["orderings"] = orderings(summary)

    # Files.
    per_window.to_csv(out / "per_window.csv", index=False)
    classifier.to_csv(out / "classifier.csv", index=False)
    fdd.to_csv(out / "fdd.csv", index=False)
    long["pieces"].to_csv(out / "long_pieces.csv", index=False)
    long["classifier"].to_csv(out / "long_classifier.csv", index=False)
    np.savez_compressed(out / "long.npz", real=long["real"] * scale, synth=long["synth"] * scale)
    picks = np.linspace(0, len(test) - 1, min(N_EXAMPLES, len(test))).round().astype(int)
    ours = synth["path2pose"][picks]
    np.savez_compressed(
        out / "examples.npz",
        real=real[picks] * scale,
        index=picks,
        **{n: synth[n][picks] * scale for n in names},
        ew_real=space.waves(real[picks]),
        ew_synth=space.waves(ours),
        eb_real=space.bodies(real[picks]),
        eb_synth=space.bodies(ours),
    )
    summary["scale"], summary["units"], summary["fps"] = scale, facts.get("units"), facts.get("fps")
    summary["n_init"], summary["n_synth"] = n_init, n_synth
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "table1.md").write_text(table_markdown(summary, TABLE1, "Table 1"))
    (out / "table2.md").write_text(table_markdown(summary, TABLE2, "Table 2"))
    return summary


def long_sequences(
    G,
    test,
    table,
    p: Params,
    n_init: int,
    n_synth: int,
    seed: int,
    device: str,
    warn: Callable[[str], None],
) -> dict:
    """Fig. 7: recursive long sequences along real test paths; per-piece figures and ANOVA."""
    for n_pieces in range(p.n_pieces, 0, -1):
        real, rows = long_test_sequences(test, table, n_init + n_pieces * n_synth, p.long_stride)
        if len(real) >= 2:
            break
    if len(real) == 0:
        warn("no test clip holds consecutive windows for a long sequence: no long-sequence figures")
        empty = pd.DataFrame(columns=["case", "piece", "path_nmpjpe", "body_length_ratio"])
        summary = {
            "pieces": 0,
            "cases": 0,
            "sequences": 0,
            "folds": 0,
            "per_piece": {},
            "anova_p": dict.fromkeys(("path_nmpjpe", "accuracy", "fp_rate"), float("nan")),
        }
        shape = (0, n_init, *test.shape[2:])
        return {
            "summary": summary,
            "pieces": empty,
            "classifier": pd.DataFrame(),
            "real": np.zeros(shape, np.float32),
            "synth": np.zeros(shape, np.float32),
        }
    if n_pieces < p.n_pieces:
        warn(
            f"no test clip is long enough for two {p.n_pieces}-piece sequences; using "
            f"{n_pieces} piece(s)"
        )
    groups = pd.factorize(rows["clip"].astype(str) + ":" + rows["first_frame"].astype(str))[0]
    real, groups = turned(real, groups, p.rotations)
    fast = inference_model(G.to(device))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        init = torch.from_numpy(real[:, :n_init]).to(device)
        guide = torch.from_numpy(real[:, n_init:, HEAD]).to(device)
        synth = synthesize_long(fast, init, guide).cpu().numpy()
    piece_rows, classifier_rows = [], []
    folds = min(p.folds, len(np.unique(groups)))
    for k in range(1, n_pieces + 1):
        frames = slice(n_init + (k - 1) * n_synth, n_init + k * n_synth)
        nmpjpe = path_nmpjpe(synth[:, frames, HEAD], real[:, frames])
        ratio = body_length(synth[:, frames]).mean(1) / body_length(real[:, frames]).mean(1)
        piece_rows += [
            {"case": i, "sequence": groups[i], "piece": k, "path_nmpjpe": e, "body_length_ratio": r}
            for i, (e, r) in enumerate(zip(nmpjpe, ratio, strict=True))
        ]
        if folds >= 2:
            a = piece_windows(real, k, n_init, n_synth)
            b = piece_windows(synth, k, n_init, n_synth)
            for row in cross_validate(a, b, groups, p.classifier(), folds, seed, device):
                classifier_rows.append({"piece": k, **row})
    pieces = pd.DataFrame(piece_rows)
    classifier = pd.DataFrame(classifier_rows, columns=["piece", "fold", "accuracy", "fp_rate"])
    summary = {
        "pieces": n_pieces,
        "cases": len(real),
        "sequences": len(np.unique(groups)),
        "folds": folds,
        "per_piece": {},
    }
    for k in range(1, n_pieces + 1):
        here = pieces[pieces["piece"] == k]
        there = classifier[classifier["piece"] == k]
        summary["per_piece"][k] = {
            "path_nmpjpe": float(here["path_nmpjpe"].mean()),
            "path_nmpjpe_std": float(here["path_nmpjpe"].std(ddof=0)),
            "body_length_ratio": float(here["body_length_ratio"].mean()),
            "accuracy": float(there["accuracy"].mean()) if len(there) else float("nan"),
            "fp_rate": float(there["fp_rate"].mean()) if len(there) else float("nan"),
        }
    # One value per test sequence and piece: the mean over its quarter turns. The turns are one
    # larva's path seen four ways (a body-frame model treats them alike), so counted as four
    # cases they would make the ANOVA's error degrees of freedom four times too many and its p
    # too small for the same evidence. (Sequences `long_stride` frames apart still overlap.)
    per_sequence = pieces.groupby(["piece", "sequence"])["path_nmpjpe"].mean()
    by_piece = [per_sequence.loc[k].to_numpy() for k in range(1, n_pieces + 1)]
    summary["anova_p"] = {"path_nmpjpe": anova_p(by_piece)}
    for key in ("accuracy", "fp_rate"):
        summary["anova_p"][key] = anova_p(
            [classifier.loc[classifier["piece"] == k, key] for k in range(1, n_pieces + 1)]
        )
    return {
        "summary": summary,
        "pieces": pieces,
        "classifier": classifier,
        "real": real,
        "synth": synth,
    }


def record(metric: Callable[[str, float], None], summary: dict) -> None:
    """The demo keys: eval.<model>.{accuracy, fp_rate, fdd, path_nmpjpe, ...}, eval.long.*."""
    for name, row in summary["models"].items():
        for key in (
            "accuracy",
            "fp_rate",
            "fdd",
            "path_nmpjpe",
            "path_cc",
            "tail_travel_cc",
            "ew1_significant",
            "eb1_significant",
        ):
            metric(f"eval.{name}.{key}", row[key])
    long = summary["long"]
    for key, value in long["anova_p"].items():
        metric(f"eval.long.anova_p_{'path' if key == 'path_nmpjpe' else key}", value)
    for k, row in long["per_piece"].items():
        metric(f"eval.long.body_length_ratio_piece{k}", row["body_length_ratio"])
        metric(f"eval.long.path_nmpjpe_piece{k}", row["path_nmpjpe"])


def run(ctx: Context) -> None:
    use_threads()
    checkpoints = checkpoints_in(
        Path(ctx.inputs["path2pose"]) / CHECKPOINT, Path(ctx.inputs["baselines"])
    )
    summary = evaluate(
        ctx.inputs["dataset"],
        checkpoints,
        ctx.params,
        ctx.out,
        device=ctx.device,
        seed=ctx.seed,
        warn=ctx.warn,
        log=ctx.log.info,
    )
    record(ctx.metric, summary)


STAGE = Stage(
    name=SECTION,
    run=run,
    inputs=("dataset", "path2pose", "baselines"),
    outputs=("evaluation",),
    params=Params,
    scope="once",
    doc="the paper's metrics for Path2Pose and the comparison models; Tables 1-2; long sequences",
    gpu=True,
)


# ------------------------------------------------------------------------------ command


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="a `dataset` artifact folder")
    parser.add_argument("--checkpoint", type=Path, required=True, help="Path2Pose checkpoint.pt")
    parser.add_argument(
        "--baselines",
        type=Path,
        default=None,
        help="a `baselines` folder (<model>/checkpoint.pt), optional",
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any evaluate param, as YAML (folds=3)",
    )


def _run_command(args: argparse.Namespace) -> int:
    values, sources = {}, {}
    for text in args.set:
        _, key, value = parse_set(f"{SECTION}.{text}")
        values[key], sources[f"{SECTION}.{key}"] = value, "--set"
    params = build_params(Params, SECTION, values, sources)
    args.out.mkdir(parents=True, exist_ok=True)
    summary = evaluate(
        args.dataset,
        checkpoints_in(args.checkpoint, args.baselines),
        params,
        args.out,
        device=args.device,
        seed=args.seed,
        warn=print,
        log=print,
    )
    print()
    print((args.out / "table1.md").read_text())
    print((args.out / "table2.md").read_text())
    long = summary["long"]
    print(
        f"Long sequences ({long['pieces']} pieces, {long['cases']} cases of "
        f"{long['sequences']} sequences): one-way ANOVA across pieces p = "
        f"{long['anova_p']['path_nmpjpe']:.3g} (path NMPJPE, per sequence), "
        f"{long['anova_p']['accuracy']:.3g} (accuracy), {long['anova_p']['fp_rate']:.3g} "
        f"(FP rate); paper: 0.9311, 0.2028, 0.5143"
    )
    print(f"wrote {args.out}")
    return 0


COMMAND = Command(
    name="evaluate",
    help="the paper's evaluation of a Path2Pose checkpoint (and baselines): Tables 1-2",
    configure=_configure,
    run=_run_command,
)
