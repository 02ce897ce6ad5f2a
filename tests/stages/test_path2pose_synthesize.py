"""synthesize: the recursion, stitched real sequences, hand-drawn paths, the stage, the command."""

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from PIL import Image

from pipeline.errors import InputError
from pipeline.stage import Context
from stages.common.skeleton import HEAD
from stages.path2pose import long_sequences
from stages.path2pose import synthesize as sy
from stages.path2pose import trainer as tr
from stages.path2pose.model import Generator, Path2PoseConfig, body_lengths
from tests.stages.path2pose_fixtures import TINY, TINY_CONFIG, crawl, make_dataset, windows_of


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset folder, path2pose folder) after 1 epoch of a tiny model; test clips 200 frames."""
    root = tmp_path_factory.mktemp("synth")
    dataset = make_dataset(root / "dataset", n_test_clips=2, frames_per_clip=200)
    train, test, facts = tr.load_windows(dataset)
    params = tr.Params(batch_size=16, epochs=1, val_windows=4, **TINY)
    data = tr.data_summary(train, facts, np.random.default_rng(0))
    (root / "path2pose").mkdir()
    tr.train(train[:32], test, params, root / "path2pose", data=data)
    return dataset, root / "path2pose"


class Spy(torch.nn.Module):
    """A generator that records what it is given (and answers with a real tiny generator)."""

    def __init__(self, body_units: bool = False):
        super().__init__()
        torch.manual_seed(0)
        self.inner = Generator(Path2PoseConfig(**{**TINY, "body_units": body_units}))
        self.cfg = self.inner.cfg
        self.calls, self.units = [], []

    def forward(self, path, init, unit=None):
        out = self.inner(path, init, unit)
        self.calls.append((path.clone(), init.clone(), out.clone()))
        self.units.append(unit)
        return out


def test_recursion_is_continuous_and_recentred():
    G = Spy()
    init = torch.randn(2, 5, 22, 2) + torch.tensor([3.0, -2.0])
    path = torch.cumsum(torch.full((2, 140, 2), 0.05), dim=1) + init[:, -1:, HEAD]
    poses = long_sequences.synthesize_long(G, init, path)
    assert poses.shape == (2, 5 + 4 * 35, 22, 2)  # 140 frames: 4 whole pieces
    assert torch.equal(poses[:, :5], init)
    assert len(G.calls) == 4
    for k, (piece_path, piece_init, local_out) in enumerate(G.calls):
        # Each piece is generated in the frame of its first initial head...
        assert torch.equal(piece_init[:, 0, HEAD], torch.zeros(2, 2))
        previous = poses[:, 5 + 35 * k - 5 : 5 + 35 * k]  # the last 5 frames so far (global)
        offset = previous[:, 0, HEAD]
        # ...and its initial poses are exactly the last 5 frames of the previous piece.
        assert torch.equal(piece_init, previous - offset[:, None, None])
        assert torch.equal(piece_path, path[:, 35 * k : 35 * (k + 1)] - offset[:, None])
        assert torch.equal(poses[:, 5 + 35 * k : 5 + 35 * (k + 1)],
                           local_out + offset[:, None, None])  # fmt: skip


def test_a_path_of_36_frames_is_walked_to_its_end():
    G = Spy()
    init = torch.randn(1, 5, 22, 2)
    step = torch.tensor([0.05, -0.02])
    path = init[:, -1:, HEAD] + torch.arange(1, 37)[None, :, None] * step
    poses = long_sequences.synthesize_long(G, init, path)
    assert poses.shape == (1, 5 + 36, 22, 2)  # every path frame, nothing beyond its end
    assert len(G.calls) == 2
    second_path, _, second_out = G.calls[1]
    offset = poses[:, 35, HEAD]  # the head of the second piece's first initial frame
    # The second piece's guide: the path's last frame, then 34 frames further along its line.
    expected = path[0, 35] + torch.arange(0, 35)[:, None] * step
    torch.testing.assert_close(second_path[0] + offset[0], expected)
    assert torch.equal(poses[0, 40], second_out[0, 0] + offset[0])
    # Shorter than one piece works the same way; an empty path is an error.
    assert long_sequences.synthesize_long(G, init, path[:, :3]).shape == (1, 8, 22, 2)
    with pytest.raises(ValueError, match="path has 0 frames"):
        long_sequences.synthesize_long(G, init, path[:, :0])


def test_a_body_unit_model_keeps_the_first_pieces_length_for_every_piece():
    G = Spy(body_units=True)
    init = torch.from_numpy(
        windows_of(crawl(60, np.random.default_rng(0)))[:1, :5].astype(np.float32)
    )
    path = init[:, -1:, HEAD] + torch.arange(1, 71)[None, :, None] * torch.tensor([0.05, 0.0])
    poses = long_sequences.synthesize_long(G, init, path)
    first = body_lengths(init).mean(dim=1)
    assert len(G.units) == 2 and all(torch.equal(u, first) for u in G.units)
    # The second piece starts from the first's last 5 frames scaled about their last head to
    # the first initial poses' length: the same last head, the same shape, the larva's length.
    second_path, second_init, _ = G.calls[1]
    offset = path[:, 35] - second_path[:, 0]  # the piece's frame: its first initial head
    fed_back = poses[:, 35:40]
    torch.testing.assert_close(body_lengths(second_init).mean(dim=1), first)
    torch.testing.assert_close(second_init[:, -1, HEAD] + offset, fed_back[:, -1, HEAD])
    ratio = body_lengths(fed_back).mean(dim=1) / first
    torch.testing.assert_close(
        (second_init - second_init[:, -1:, HEAD : HEAD + 1]) * ratio,
        fed_back - fed_back[:, -1:, HEAD : HEAD + 1],
    )
    assert not torch.allclose(ratio, torch.ones(1), atol=1e-3)  # it was rescaled at all


def test_keep_length_scales_about_the_last_head():
    init = torch.from_numpy(
        windows_of(crawl(60, np.random.default_rng(2)))[:2, :5].astype(np.float32)
    )
    wanted = torch.tensor([1.5, 0.5]) * body_lengths(init).mean(dim=1)
    kept = long_sequences.keep_length(init, wanted)
    torch.testing.assert_close(body_lengths(kept).mean(dim=1), wanted)
    torch.testing.assert_close(kept[:, -1, HEAD], init[:, -1, HEAD])
    # Lengths already right: unchanged.
    torch.testing.assert_close(
        long_sequences.keep_length(init, body_lengths(init).mean(dim=1)), init
    )


def test_bad_shapes_are_clear_errors():
    G = Generator(TINY_CONFIG)
    with pytest.raises(
        ValueError, match=r"init must have shape \(B, 5, 22, 2\), got \(1, 4, 22, 2\)"
    ):
        long_sequences.synthesize_long(G, torch.zeros(1, 4, 22, 2), torch.zeros(1, 35, 2))
    with pytest.raises(ValueError, match=r"path must have shape \(1, N, 2\)"):
        long_sequences.synthesize_long(G, torch.zeros(1, 5, 22, 2), torch.zeros(1, 35, 3))


def test_stitching_consecutive_windows_restores_the_sequence():
    sequence = crawl(100, np.random.default_rng(1))
    windows = windows_of(sequence)  # head-origin windows every 10 frames
    stitched = long_sequences.stitch(windows.astype(np.float32), step=10)
    assert stitched.shape == (40 + 10 * (len(windows) - 1), 22, 2)
    expected = sequence[: len(stitched)] - sequence[0, HEAD]
    np.testing.assert_allclose(stitched, expected, atol=1e-4)


def test_long_test_sequences_come_from_one_clip_and_do_not_overlap():
    rng = np.random.default_rng(2)
    windows = np.concatenate([windows_of(crawl(160, rng)), windows_of(crawl(160, rng))])
    per_clip = len(windows) // 2
    table = pd.DataFrame({"video": "v", "clip": np.repeat(["c0", "c1"], per_clip),
                          "first_frame": np.tile(np.arange(per_clip) * 10, 2)})  # fmt: skip
    sequences, rows = long_sequences.long_test_sequences(windows.astype(np.float32), table, 75)
    # 160 frames per clip hold two non-overlapping 75-frame sequences each, the second
    # starting at the first window after frame 74.
    assert sequences.shape == (4, 75, 22, 2)
    assert list(rows["clip"]) == ["c0", "c0", "c1", "c1"]
    assert list(rows["first_frame"]) == [0, 80, 0, 80]


def test_read_polyline_csv_json_and_bad_files(tmp_path):
    (tmp_path / "a.csv").write_text("x,y\n0,0\n3,4\n3,4\n6,8\n")
    line = sy.read_polyline(tmp_path / "a.csv")
    np.testing.assert_array_equal(line.points, [[0, 0], [3, 4], [6, 8]])  # repeat dropped
    assert line.times is None and line.name == "a"
    (tmp_path / "b.csv").write_text("0,0\n1,1\n")
    np.testing.assert_array_equal(sy.read_polyline(tmp_path / "b.csv").points, [[0, 0], [1, 1]])
    (tmp_path / "c.json").write_text(json.dumps({"points": [[0, 0], [2, 0]]}))
    np.testing.assert_array_equal(sy.read_polyline(tmp_path / "c.json").points, [[0, 0], [2, 0]])
    # With times a repeated point is a pause, and kept.
    (tmp_path / "t.csv").write_text("x,y,t\n0,0,1\n2,0,3\n2,0,5\n")
    timed = sy.read_polyline(tmp_path / "t.csv")
    np.testing.assert_array_equal(timed.times, [0, 2, 4])
    assert len(timed.points) == 3
    (tmp_path / "d.json").write_text(json.dumps([[1, 1]]))
    with pytest.raises(InputError, match="at least 2 points"):
        sy.read_polyline(tmp_path / "d.json")
    with pytest.raises(InputError, match="not found"):
        sy.read_polyline(tmp_path / "none.csv")
    (tmp_path / "z.csv").write_text("x,y\n1,1\n1,1\n1,1\n")
    with pytest.raises(InputError, match=r"zero length \(all 3 points are equal\)"):
        sy.read_polyline(tmp_path / "z.csv")
    (tmp_path / "back.csv").write_text("x,y,t\n0,0,0\n1,0,2\n2,0,1\n")
    with pytest.raises(InputError, match="times \\(column t\\) must increase; point 2 has t = 1"):
        sy.read_polyline(tmp_path / "back.csv")


def test_a_timed_path_faster_than_the_data_is_clipped_and_said(trained):
    _, path2pose = trained
    _, data = sy.load_generator(path2pose / tr.CHECKPOINT)
    fastest = data["max_path_speed"]
    # 20 body lengths in 10 s at 3 FPS: far faster than any larva of the data.
    line = sy.Polyline(np.array([[0.0, 0.0], [20.0, 0.0]]), np.array([0.0, 10.0]), "dash")
    warnings = []
    _, guide = sy.drawn_path_inputs(
        line, "body_lengths", data, np.random.default_rng(0), 0.0, 3.0, warnings.append
    )
    steps = np.linalg.norm(np.diff(guide, axis=0), axis=1)
    assert steps.max() <= fastest * (1 + 1e-4)  # float32 rounding
    np.testing.assert_allclose(guide[-1], [20 * data["body_length"], 0], atol=1e-4)
    assert len(warnings) == 1 and warnings[0].startswith("dash: 30 of its frames are drawn faster")
    assert f"so the walk lasts {len(guide) / 3:.1f} s, not 10.0 s" in warnings[0]
    # A slow timed path keeps its own timing: 1 body length in 20 s is 60 frames.
    slow = sy.Polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([0.0, 20.0]), "slow")
    _, guide = sy.drawn_path_inputs(slow, "body_lengths", data, np.random.default_rng(0), 0.0, 3.0)
    assert len(guide) == 60


def test_walked_polyline_follows_it_at_the_real_speeds():
    points = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    speeds = np.full((3, 39), 0.25)
    walked = sy.walk_polyline(points, speeds, np.random.default_rng(0), smoothing=0)
    assert len(walked) == 60  # 15 units at 0.25 per frame
    steps = np.linalg.norm(np.diff(np.r_[points[:1], walked], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.25, atol=1e-9)
    np.testing.assert_allclose(walked[-1], [10, 5])
    smooth = sy.walk_polyline(points, speeds, np.random.default_rng(0), smoothing=1.5)
    assert np.abs(smooth - walked).max() < 0.3  # only the corner is rounded


def test_initial_pose_is_turned_to_face_the_path():
    init = np.stack([crawl(5, np.random.default_rng(3))]).astype(np.float32)[0]
    faced = sy.face_path(init, np.array([5.0, 5.0]), np.array([0.0, 1.0]))
    np.testing.assert_allclose(faced[-1, HEAD], [5, 5], atol=1e-5)
    axis = faced[-1, HEAD] - sy.centerline(faced[-1])[6]
    np.testing.assert_allclose(axis / np.linalg.norm(axis), [0, 1], atol=1e-5)


def test_stage_run_writes_sequences_scores_and_animations(trained, tmp_path):
    dataset, path2pose = trained
    (tmp_path / "drawn.csv").write_text("x,y\n0,0\n3,0\n3,2\n")
    out = tmp_path / "synthesis"
    out.mkdir()
    params = sy.Params(n_pieces=4, n_sequences=2, n_animations=1,
                       path_file=str(tmp_path / "drawn.csv"))  # fmt: skip
    ctx = Context(stage="synthesize", params=params,
                  inputs={"path2pose": path2pose, "dataset": dataset}, outputs={"synthesis": out},
                  device="cpu", seed=0, show_progress=False)  # fmt: skip
    sy.run(ctx)
    synth, real = np.load(out / "dataset_synth.npy"), np.load(out / "dataset_real.npy")
    # 200-frame test clips: 145 frames hold 4 pieces; one sequence per clip.
    assert synth.shape == real.shape == (2, 145, 22, 2)
    np.testing.assert_array_equal(synth[:, :5], real[:, :5])
    assert np.load(out / "dataset_guide.npy").shape == (2, 140, 2)
    pieces = pd.read_csv(out / "pieces.csv")
    assert sorted(pieces["piece"].unique()) == [1, 2, 3, 4]
    assert "synthesize.piece4_path_nmpjpe" in ctx.metrics
    with Image.open(out / "dataset_000.gif") as gif:
        assert gif.n_frames == 145
    drawn, drawn_guide = np.load(out / "drawn_synth.npy"), np.load(out / "drawn_guide.npy")
    assert drawn.shape[0] == 1 and drawn.shape[1] == 5 + drawn_guide.shape[1]
    assert (out / "drawn.gif").is_file()


def test_a_drawn_path_of_36_frames_is_synthesized_to_its_last_point(trained):
    _, path2pose = trained
    G, data = sy.load_generator(path2pose / tr.CHECKPOINT)
    # One real speed series of 0.1 body lengths per frame: 3.6 body lengths take 36 frames.
    speed = 0.1 * data["body_length"]
    data = {**data, "path_speeds": torch.full((1, 39), speed)}
    warnings = []
    line = sy.Polyline(np.array([[0.0, 0.0], [3.6, 0.0]]), name="drawn")
    [(poses, guide)] = sy.synthesize_drawn(
        G, data, [line], "body_lengths", np.random.default_rng(0), 0.0, 3.0, warnings.append
    )
    assert len(guide) == 36 and poses.shape == (5 + 36, 22, 2)
    np.testing.assert_allclose(guide[-1], [3.6 * data["body_length"], 0], atol=1e-4)
    assert warnings == [
        "drawn: 36 frames = 1 whole 35-frame piece(s) + 1; the last piece's guide is "
        "extended by 34 frames along the path's last direction and its output cut where the "
        "path ends"
    ]


def test_many_drawn_paths_are_synthesized_in_one_batch(trained):
    _, path2pose = trained
    G, data = sy.load_generator(path2pose / tr.CHECKPOINT)
    speeds = torch.full((1, 39), 0.1 * data["body_length"])
    data = {**data, "path_speeds": speeds}
    lines = [sy.Polyline(np.array([[0.0, 0.0], [d, 0.0]]), name=f"p{d}") for d in (0.5, 3.6, 8.0)]
    calls = []
    original = G.forward
    G.forward = lambda path, init, **kw: calls.append(len(path)) or original(path, init, **kw)
    results = sy.synthesize_drawn(
        G, data, lines, "body_lengths", np.random.default_rng(0), 0.0, 3.0
    )
    assert [len(guide) for _, guide in results] == [5, 36, 80]
    assert [len(poses) for poses, _ in results] == [10, 41, 85]  # each cut at its own end
    assert calls == [3, 3, 3]  # 3 pieces for the longest path, all paths in every call


def test_command_synthesizes_a_drawn_path_in_pixels(trained, tmp_path):
    _, path2pose = trained
    scale = tr.load_checkpoint(path2pose / tr.CHECKPOINT)["data"]["scale"]
    (tmp_path / "p.csv").write_text(f"x,y\n100,100\n{100 + 6 * scale},100\n")
    parser = argparse.ArgumentParser()
    sy.COMMAND.configure(parser)
    args = parser.parse_args(["--checkpoint", str(path2pose / tr.CHECKPOINT), "--path",
                              str(tmp_path / "p.csv"), "--units", "px", "--out",
                              str(tmp_path / "out")])  # fmt: skip
    assert sy.COMMAND.run(args) == 0
    poses, guide = np.load(tmp_path / "out" / "poses.npy"), np.load(tmp_path / "out" / "guide.npy")
    assert poses.shape[1:] == (22, 2) and len(poses) == 5 + len(guide)
    # The guide starts near the polyline's first point and runs along y = 100 (pixels).
    np.testing.assert_allclose(guide[:, 1], 100, atol=1e-3)
    assert 100 < guide[0, 0] < 100 + scale
    np.testing.assert_allclose(poses[4, HEAD], [100, 100], atol=1e-3)
    assert (tmp_path / "out" / "animation.gif").is_file()


def test_piece_scores_measure_path_and_body_length():
    real = crawl(145, np.random.default_rng(0))[None]
    same = sy.piece_scores(real, real, 5, 35)
    assert same["piece"].tolist() == [1, 2, 3, 4]
    np.testing.assert_allclose(same["path_nmpjpe"], 0.0, atol=1e-12)
    np.testing.assert_allclose(same["body_length_ratio"], 1.0)
    half = real.copy()
    half[:, 40:] = real[:, 40:, 11:12] + 0.5 * (real[:, 40:] - real[:, 40:, 11:12])
    shrunk = sy.piece_scores(half, real, 5, 35)
    np.testing.assert_allclose(shrunk["body_length_ratio"], [1.0, 0.5, 0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(shrunk["path_nmpjpe"], 0.0, atol=1e-12)  # heads untouched
