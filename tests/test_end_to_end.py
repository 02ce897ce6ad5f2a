"""The whole demo DAG on a tiny preset: simulate -> ... -> synthesize, through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main

TINY_CONFIG = """
run: {seed: 3}
simulate: {larvae: 2, seconds: 50, size: [256, 256]}
windows: {step: 10}
train-path2pose:
  batch_size: 16
  epochs: 1
  pose_hidden: 16
  pose_out: 16
  mix_hidden: 32
  mix_out: 16
  enc_d_model: 32
  enc_d_k: 8
  enc_d_v: 8
  enc_d_inner: 32
  enc_heads: 2
  enc_layers: 1
  dec_embed: 32
  dec_widths: [16, 8]
  dec_d_model: 16
  dec_d_k: 8
  dec_d_v: 8
  dec_d_inner: 16
  dec_heads: 2
  dec_t_hidden: 16
  head_hidden: 16
  disc_channels: [8, 16, 16, 16, 32]
synthesize: {n_pieces: 1, n_sequences: 2, n_animations: 1}
train-baselines: {models: [cnn], epochs: 1, variant_epochs: 1, hidden: 8, layers: 1}
evaluate:
  folds: 2
  classifier_epochs: 1
  classifier_channels: [4, 8, 8, 8, 8]
  n_pieces: 1
report: {n_labelled: 1, labelled_frames: 6, labelled_size: 64, animation_size: 64}
"""


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    config = root / "tiny.yaml"
    config.write_text(TINY_CONFIG)
    work = root / "work"
    code = main(["run", "--config", str(config), "--workdir", str(work), "--jobs", "2", "-q"])
    return code, config, work


def test_every_stage_runs_and_records_its_figures(demo_run):
    code, _, work = demo_run
    assert code == 0
    metrics = json.loads((work / "metrics.json").read_text())
    for key in (
        "clips.boundary_error_frames",
        "smooth.nmpjpe_before",
        "smooth.nmpjpe_after",
        "smooth.jitter_before",
        "smooth.jitter_after",
        "smooth.wave_amplitude_ratio",
        "dataset.windows_train",
        "dataset.windows_test",
        "path2pose.path_nmpjpe",
        "path2pose.path_cc",
        "eval.path2pose.accuracy",
        "eval.cnn.fdd",
    ):
        assert np.isfinite(metrics[key]), key
    # what the truth lets us check already on a 50 s video
    assert metrics["clips.boundary_error_frames"] <= 1
    assert metrics["smooth.nmpjpe_after"] < metrics["smooth.nmpjpe_before"]
    train = np.load(work / "dataset" / "train.npy", allow_pickle=False)
    assert train.shape[1:] == (40, 22, 2) and len(train) == metrics["dataset.windows_train"]
    assert np.abs(train).max() <= 1.0
    assert "Tables 1 and 2" in (work / "report" / "index.html").read_text()


def test_second_run_is_a_no_op(demo_run, capsys):
    code, config, work = demo_run
    assert code == 0
    capsys.readouterr()
    assert main(["run", "--config", str(config), "--workdir", str(work)]) == 0
    out = capsys.readouterr().out
    assert "> " not in out and "= report: up to date" in out
    main(["status", "--config", str(config), "--workdir", str(work)])
    assert "stale" not in capsys.readouterr().out


def test_metrics_prints_the_headline_figures_then_says_how_many_more(demo_run, capsys):
    from fnmatch import fnmatch

    from stages.registry import HEADLINE

    code, config, work = demo_run
    assert code == 0
    capsys.readouterr()
    assert main(["metrics", "--config", str(config), "--workdir", str(work)]) == 0
    lines = capsys.readouterr().out.splitlines()
    keys = [line.split()[0] for line in lines[:-1]]
    figures = json.loads((work / "metrics.json").read_text())
    # every headline figure this run made, in HEADLINE's order, and nothing per-video
    expected = [k for pattern in HEADLINE for k in sorted(figures) if fnmatch(k, pattern)]
    assert keys == expected and "path2pose.path_cc" in keys
    assert (
        lines[-1] == f"({len(figures) - len(keys)} more figures: dlpose metrics --all shows them)"
    )


def comparable(work) -> dict[str, object]:
    """Every result file of a run, with what must differ between two runs taken out: the work
    folder's own path (sources.csv names the videos' paths), the wall-clock timings the
    stages record (simulate.fps, the training history's seconds) and the times of day they
    write into text files (a round's `created`, say)."""
    import csv
    import io
    import re

    import torch

    out: dict[str, object] = {}
    for path in sorted(work.rglob("*")):
        rel = path.relative_to(work)
        if not path.is_file() or any(p.startswith(".") for p in rel.parts):
            continue
        if path.suffix == ".pt":
            state = torch.load(path, weights_only=True)
            for row in state.get("history", []):
                row.pop("seconds", None)
            out[rel.as_posix()] = repr(state)  # tensors print their values
            continue
        data = path.read_bytes().replace(str(work).encode(), b"<work>")
        if path.suffix in (".json", ".csv", ".md", ".txt", ".yaml"):
            data = re.sub(rb"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d", b"<time>", data)
        if rel.as_posix() == "metrics.json":
            figures = json.loads(data)
            figures.pop("simulate.fps", None)
            data = figures
        elif rel.name == "history.csv":
            rows = list(csv.DictReader(io.StringIO(data.decode())))
            data = [{k: v for k, v in row.items() if k != "seconds"} for row in rows]
        out[rel.as_posix()] = data
    return out


def test_the_dask_executor_gives_the_same_outputs(demo_run, dask_scheduler, tmp_path):
    code, config, work = demo_run
    assert code == 0
    dask_work = tmp_path / "work"
    argv = ["run", "--config", str(config), "--workdir", str(dask_work), "-q"]
    assert main([*argv, "--executor", "dask", "--scheduler", dask_scheduler]) == 0
    local, dask = comparable(work), comparable(dask_work)
    assert local.keys() == dask.keys()
    assert [name for name in local if local[name] != dask[name]] == []
