"""report: the page's sections on a tiny evaluation, and the page in headless Chromium."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.stage import Context
from stages.common.skeleton import body_mask
from stages.formats import posetable
from stages.path2pose import evaluate as ev
from stages.path2pose import report
from tests.stages.path2pose_fixtures import FAST_EVALUATION, crawl, make_dataset, train_tiny

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: The flags the project runs Chromium with: headless, no sandbox (as root), nothing online.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]  # fmt: skip


def frames_and_poses(root: Path, video: str, n: int = 30) -> None:
    """A `frames` and a `smoothed` artifact for one video: a bright larva on a dark frame."""
    poses = crawl(n, np.random.default_rng(5), body=40.0) + np.array([60.0, 60.0])
    frames = root / "frames" / video
    frames.mkdir(parents=True)
    rows = []
    for i, pose in enumerate(poses):
        image = np.full((160, 160), 30, np.uint8)
        image[body_mask(pose, 160, 160)] = 200
        Image.fromarray(image).save(frames / f"{i:06d}.png")
        rows.append(f"{i},{i * 33},{i / 3:.2f},{i / 3},{i:06d}.png")
    (frames / "frames.csv").write_text(
        "frame,source_frame,time_s,target_s,file\n" + "\n".join(rows)
    )
    smoothed = root / "smoothed" / video
    smoothed.mkdir(parents=True)
    table = posetable.make_table(video, f"{video}_c00", np.arange(n), np.arange(n) / 3, poses)
    posetable.write(table, smoothed / posetable.FILE_NAME)


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("report")
    dataset = make_dataset(root / "dataset", n_test_clips=2, frames_per_clip=120)
    checkpoint = train_tiny(dataset, root / "path2pose")
    train_tiny(dataset, root / "baselines" / "mann", "mann")
    evaluation = root / "evaluation"
    evaluation.mkdir()
    ev.evaluate(dataset, ev.checkpoints_in(checkpoint, root / "baselines"),
                ev.Params(**FAST_EVALUATION), evaluation)  # fmt: skip
    frames_and_poses(root, "larva_a")
    frames_and_poses(root, "larva_b")
    out = root / "report"
    out.mkdir()
    inputs = {"dataset": dataset, "evaluation": evaluation, "frames": root / "frames",
              "smoothed": root / "smoothed"}  # fmt: skip
    ctx = Context(stage="report", params=report.Params(n_labelled=2, labelled_frames=12),
                  inputs=inputs, outputs={"report": out}, device="cpu", seed=0,
                  show_progress=False)  # fmt: skip
    report.run(ctx)
    return out / report.PAGE


def test_the_page_holds_every_section_and_embeds_every_figure(page):
    text = page.read_text()
    for section in report.SECTIONS:
        shown = section.key not in ("real", "rounds")  # their inputs: the tests below
        assert (f'id="{section.key}"' in text) == shown, section.key
    # Self-contained: every image is a data URI; nothing is fetched from anywhere.
    sources = re.findall(r'<img [^>]*src="([^"]{0,30})', text)
    assert len(sources) == 8 and all(s.startswith("data:image/") for s in sources)
    assert "http://" not in text and "https://" not in text
    assert "74.81" in text and "MANN (Zhang H et al., 2018)" in text  # Table 1 beside the paper
    assert text.count("image/gif") == 5  # 3 animations + 2 labelled videos; 3 PNG figures


def test_a_section_without_its_inputs_is_left_out(page):
    inputs = {"dataset": page.parent.parent / "dataset"}
    html = report.render(inputs, report.Params())
    assert 'id="dataset"' in html and 'id="tables"' not in html and 'id="labelled"' not in html


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs it)")
def test_the_page_opens_in_headless_chromium_with_every_image_loaded(page, tmp_path):
    shot = tmp_path / "screenshot.png"
    common = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
              "--enable-logging=stderr", "--v=0"]  # fmt: skip
    env = {**os.environ, "HOME": str(tmp_path)}
    dom = subprocess.run([*common, "--dump-dom", page.as_uri()], capture_output=True, text=True,
                         timeout=120, env=env, check=True)  # fmt: skip
    n_images = page.read_text().count("<img ")
    assert f'data-images="{n_images}"' in dom.stdout and 'data-broken="0"' in dom.stdout
    assert f"All {n_images} figures and animations loaded." in dom.stdout
    # The page logs nothing when all is well: any console line is an error or a warning.
    assert "CONSOLE" not in dom.stderr, [ln for ln in dom.stderr.splitlines() if "CONSOLE" in ln]
    subprocess.run([*common, f"--screenshot={shot}", "--window-size=1280,2400",
                    "--hide-scrollbars", page.as_uri()], capture_output=True, timeout=120,
                   env=env, check=True)  # fmt: skip
    with Image.open(shot) as image:
        pixels = np.asarray(image.convert("L"), np.float64)
    assert pixels.shape == (2400, 1280)
    assert pixels.std() > 20  # text, tables and figures, not a blank page
    assert (pixels < 128).mean() > 0.01  # dark ink (text, lines) on the page


def test_the_real_frames_section_sets_each_figure_beside_the_simulated_larvas(page, tmp_path):
    """The optional inputs (Stage.optional): real_scores shows the section, and the simulated
    test larva's figures (pose_scores, segment_scores) give each figure its sim-to-real ratio."""
    root = page.parent.parent
    real = tmp_path / "real_scores"
    real.mkdir()
    figures = {"real.frames": 40, "real.found": 40, "real.mask_iou": 0.75,
               "real.nmpjpe.round0": 0.03, "real.pck05.round0": 0.8, "real.swap_rate.round0": 0,
               "real.found.turn090": 38, "real.mask_iou.turn090": 0.7,
               "real.nmpjpe.turn090": 0.031, "real.nmpjpe.k5": 0.0146}  # fmt: skip
    (real / "scores.json").write_text(json.dumps(figures))
    Image.new("RGB", (8, 8)).save(real / "real.png")
    (tmp_path / "pose_scores").mkdir()
    rounds = {"0": {"nmpjpe": 0.0075, "pck05": 0.99, "swap_rate": 0.0}}
    (tmp_path / "pose_scores" / "rounds.json").write_text(json.dumps(rounds))
    inputs = {"dataset": root / "dataset", "evaluation": root / "evaluation",
              "frames": root / "frames", "smoothed": root / "smoothed", "real_scores": real,
              "pose_scores": tmp_path / "pose_scores"}  # fmt: skip
    text = report.render(inputs, report.Params(n_labelled=0))
    section = text[text.index('id="real"') :]
    assert "40 of 40" in section
    assert "<td>0.0075</td><td>0.03</td><td>4</td>" in section  # NMPJPE 4 times the simulated
    assert "<td>turn090</td><td>38</td><td>0.7</td><td>0.031</td>" in section
    assert "<td>5</td><td>0.0146</td>" in section
    assert 'alt="real frames" src="data:image/png;base64,' in section


def test_the_rounds_section_shows_gross_errors_and_the_frame_choices(page, tmp_path):
    root = page.parent.parent
    (tmp_path / "pose_scores").mkdir()
    rounds = {str(r): {"nmpjpe": 0.01 - r / 1000, "nmpjpe_p95": 0.08 - r / 100,
                       "gross_rate": 0.12 / (r + 1), "swap_rate": 0.02, "side_swap_rate": 0.0,
                       "nmpjpe_all": 0.009,
                       "by_state": {"run": {"frames": 90, "nmpjpe": 0.008, "gross_rate": 0.0},
                                    "c_bend": {"frames": 10, "nmpjpe": 0.1,
                                               "gross_rate": 0.8 / (r + 1)}}}
              for r in range(3)}  # fmt: skip
    (tmp_path / "pose_scores" / "rounds.json").write_text(json.dumps(rounds))
    (tmp_path / "segment_scores").mkdir()  # score-segment's rounds: round 1 kept round 0's
    segments = {"0": {"model": "a", "mask_iou": 0.7}, "2": {"model": "b", "mask_iou": 0.91}}
    (tmp_path / "segment_scores" / "rounds.json").write_text(json.dumps(segments))
    choice = tmp_path / "refine_baseline"
    choice.mkdir()
    (choice / "frame_choice.csv").write_text(
        "strategy,seed,frames,nmpjpe,nmpjpe_p95,gross_rate,pck05,swap_rate,side_swap_rate\n"
        "round 0,-1,0,0.01,0.08,0.12,0.9,0.02,0\n"
        "queue,0,15,0.009,0.05,0.05,0.95,0.01,0\nqueue,1,15,0.009,0.05,0.07,0.95,0.01,0\n"
        "random,0,15,0.0095,0.07,0.10,0.93,0.02,0\nrandom,1,15,0.0095,0.07,0.08,0.93,0.02,0\n"
    )
    inputs = {"dataset": root / "dataset", "evaluation": root / "evaluation",
              "frames": root / "frames", "smoothed": root / "smoothed",
              "pose_scores": tmp_path / "pose_scores", "refine_baseline": choice,
              "segment_scores": tmp_path / "segment_scores"}  # fmt: skip
    text = report.render(inputs, report.Params(n_labelled=0))
    section = text[text.index('id="rounds"') : text.index("</section>", text.index('id="rounds"'))]
    assert "<td>2</td><td>0.008</td><td>0.06</td><td>0.04</td>" in section
    assert "<th>mask IoU</th>" in section
    assert "<td>0.009</td><td>0.91</td></tr>" in section  # round 2's row ends with its masks'
    assert "<td>0.009</td><td>—</td></tr>" in section  # round 1's: not scored
    assert "means over 2 seed(s)" in section
    assert "<td>queue</td><td>15</td><td>0.06</td>" in section  # the mean of 0.05 and 0.07
    assert "<td>random</td><td>15</td><td>0.09</td>" in section
    # by behaviour: frames with their share, then the gross-error rate of each round
    assert "<td>c_bend</td><td>10 (10.0 %)</td><td>0.8</td><td>0.4</td><td>0.2667</td>" in section
    # without refine_baseline the rounds are shown alone
    del inputs["refine_baseline"]
    text = report.render(inputs, report.Params(n_labelled=0))
    assert 'id="rounds"' in text and "by frame choice" not in text
