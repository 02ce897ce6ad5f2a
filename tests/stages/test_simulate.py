"""The simulator: exact ground truth, determinism, the artifact layout, bad input."""

from __future__ import annotations

import argparse
import json
import signal
import time

import cv2
import numpy as np
import psutil
import pytest
import tifffile

from pipeline.errors import ConfigError, DlposeError
from pipeline.stage import Context
from stages.common.larvaworld import LarvaworldUnavailable
from stages.common.skeleton import body_mask, body_outline, contour_from_centerline
from stages.formats import truth as truth_file
from stages.simulation import playback, world
from stages.simulation import simulate as sim
from stages.simulation.behaviour import (
    REAR_PIVOT,
    STATE_NAMES,
    Arena,
    ProceduralLarva,
    RareBouts,
)
from stages.simulation.body import make_body_plan
from stages.simulation.kinematics import kinematics
from stages.simulation.render import Renderer, body_texture, calcium_trace

TINY = world.Params(larvae=2, seconds=0.3, size=(96, 96))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def procedural():
    """60 s of one procedural larva at 320 px (about 80 px long), with its renderer."""
    params = world.Params(larvae=1, seconds=60.0, size=(320, 320))
    motion, length, _ = world.larva_motion(params, 0, seed=3)
    kp = contour_from_centerline(motion.nodes, motion.half_widths).astype(np.float32)
    renderer = Renderer(
        320, 320, params.look, body_texture(np.random.default_rng(0)), np.random.default_rng(1)
    )
    return params, motion, kp, length, renderer


def test_rendered_mask_matches_keypoint_polygon(procedural):
    params, _, kp, _, renderer = procedural
    for t in np.linspace(0, len(kp) - 1, 12).astype(int):
        pose = kp[t].astype(np.float64)
        x0, y0, x1, y1 = box = renderer.box(pose)
        drawn = np.zeros((320, 320), bool)
        drawn[y0:y1, x0:x1] = renderer.coverage(pose, box) >= 0.5
        # The polygon of the 22 keypoints themselves, filled by OpenCV.
        polygon = np.zeros((320, 320), np.uint8)
        cv2.fillPoly(polygon, [np.round(pose * 16).astype(np.int32)], 1, shift=4)
        assert _iou(drawn, polygon.astype(bool)) >= 0.95
        # And the documented truth mask is what was drawn.
        assert _iou(drawn, body_mask(pose, 320, 320)) >= 0.99
        # The noisy frame, thresholded at a third of the body's level, shows the same body.
        frame = renderer.render(pose, np.zeros(11), 1.0)
        seen = frame > params.signal / 3
        assert _iou(seen, drawn) >= 0.85


def test_keypoints_lie_on_the_body_contour(procedural):
    _, _, kp, _, renderer = procedural
    for t in np.linspace(0, len(kp) - 1, 12).astype(int):
        pose = kp[t].astype(np.float64)
        box = renderer.box(pose)
        mask = (renderer.coverage(pose, box) >= 0.5).astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        edge = np.vstack([c[:, 0, :] for c in contours]) + np.array(box[:2], float)
        distance = np.linalg.norm(pose[:, None, :] - edge[None, :, :], axis=-1).min(axis=1)
        assert distance.max() <= 1.5


def test_head_is_pointed_and_tail_blunt(procedural):
    _, _, kp, _, _ = procedural
    poly = body_outline(kp[0].astype(np.float64))  # starts at the head
    steps = len(poly) // 22

    def turn_deg(i):  # direction change of the outline at point i
        a, b = poly[i] - poly[i - 1], poly[(i + 1) % len(poly)] - poly[i]
        return np.degrees(abs(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))

    head, tail = turn_deg(0), turn_deg(11 * steps)  # keypoint 11 first, keypoint 0 in the middle
    assert head > 80 and tail < 35  # a corner at the head; the tail turns over several steps


def test_pauses_are_exactly_still_and_nothing_else_is(procedural):
    _, motion, kp, _, _ = procedural
    moved = np.abs(np.diff(kp, axis=0)).max(axis=(1, 2)) > 0
    pause = motion.state[1:] == 1
    assert pause.any() and (~pause).any()
    assert not moved[pause].any()
    assert moved[~pause].all()


def test_waves_give_strides_at_the_drawn_frequency():
    plan = make_body_plan(80.0, 0.27)
    larva = ProceduralLarva(plan, Arena((160.0, 160.0), 124.0), 100.0, np.random.default_rng(4))
    motion = larva.simulate(6000)
    kp = contour_from_centerline(motion.nodes, motion.half_widths).astype(np.float32)
    n = len(kp)
    truth = truth_file.Truth(
        video_id="x", keypoints=kp, frame=np.arange(n), time_s=np.arange(n) / 100,
        state=motion.state, state_names=STATE_NAMES, box=np.zeros((n, 4)),
        shortening=motion.shortening, calcium=motion.shortening, fps=100.0, width=320,
        height=320, px_per_mm=80.0, body_length_px=80.0, video_file="", drive="procedural",
        track="",
    )  # fmt: skip
    k = kinematics([truth])
    assert k["stride frequency (Hz)"] == pytest.approx(larva.behaviour.stride_hz, rel=0.1)
    assert k["stride length (body lengths)"] == pytest.approx(
        larva.behaviour.stride_fraction, rel=0.15
    )
    assert 40 < k["segment shortening A2-A7 (%)"] < 65


def test_calcium_rises_fast_and_decays_slowly():
    drive = np.zeros((200, 11))
    drive[10:60] = 0.5  # full contraction for 0.5 s
    ca = calcium_trace(drive, fps=100.0)
    assert ca[10 + 12, 0] > 0.8  # within 120 ms (two rise constants of 60 ms)
    assert 0.2 < ca[60 + 35, 0] < 0.5  # one decay constant (0.35 s) later: about 1/e


def test_same_seed_gives_identical_files_whatever_the_jobs(tmp_path):
    for name in ("a", "b", "c"):
        seed = 1 if name == "c" else 0
        jobs = 2 if name == "b" else 1
        world.simulate(TINY, seed, tmp_path / name / "videos", tmp_path / name / "truth", jobs=jobs)
    for rel in ("videos/larva_00.avi", "videos/larva_01.avi", "truth/larva_00/truth.npz"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
        assert (tmp_path / "a" / rel).read_bytes() != (tmp_path / "c" / rel).read_bytes()


def test_stage_writes_videos_and_truth(tmp_path):
    out = {"videos": tmp_path / "videos", "truth": tmp_path / "truth"}
    for folder in out.values():
        folder.mkdir()
    ctx = Context(
        stage="simulate",
        params=TINY,
        inputs={},
        outputs=out,
        device="cpu",
        seed=0,
        show_progress=False,
    )
    sim.run(ctx)
    assert sorted(p.name for p in out["videos"].iterdir()) == ["larva_00.avi", "larva_01.avi"]
    assert json.loads((out["truth"] / "items.json").read_text()) == ["larva_00", "larva_01"]
    cap = cv2.VideoCapture(str(out["videos"] / "larva_00.avi"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    assert ok and frame.shape[:2] == (96, 96) and n == TINY.n_frames
    tr = truth_file.load_truth(out["truth"] / "larva_00")
    with np.load(out["truth"] / "larva_00" / "truth.npz", allow_pickle=False) as z:
        assert z["keypoints"].dtype == np.float32 and z["frame"].dtype == np.int64
        assert z["state"].dtype == np.int8 and z["box"].shape == (TINY.n_frames, 4)
    assert tr.keypoints.shape == (TINY.n_frames, 22, 2)
    assert set(STATE_NAMES) >= {"run", "pause", "sweep", "turn", "back"}
    np.testing.assert_allclose(tr.time_s, tr.frame / 100.0)
    assert (tr.box[:, :2] <= tr.keypoints.min(axis=1) + 1e-4).all()
    assert (tr.box[:, 2:] >= tr.keypoints.max(axis=1) - 1e-4).all()
    assert tr.width == 96 and tr.fps == 100.0 and "simulate.fps" in ctx.metrics


@pytest.mark.parametrize("codec", ["raw", "tiff"])
def test_other_codecs_hold_the_same_frames(tmp_path, codec):
    params = world.Params(larvae=1, seconds=0.1, size=(96, 96), codec=codec)
    world.simulate(params, 0, tmp_path / "videos", tmp_path / "truth")
    path = tmp_path / "videos" / ("larva_00.tif" if codec == "tiff" else "larva_00.avi")
    if codec == "tiff":
        frames = tifffile.imread(path)
    else:
        import av

        with av.open(str(path)) as container:
            frames = np.stack([f.to_ndarray(format="gray") for f in container.decode(video=0)])
    assert frames.shape == (10, 96, 96) and frames.dtype == np.uint8
    assert frames.max() > 60  # the larva is there


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"drive": "random"}, "drive"),
        ({"seconds": 0.0}, "seconds"),
        ({"seconds": -1.0}, "seconds"),
        ({"larvae": 0}, "larvae"),
        ({"size": (0, 100)}, "size"),
        ({"size": (64, -5)}, "size"),
        ({"codec": "h264"}, "codec"),
        ({"fps": 0.0}, "fps"),
        ({"rear_share": -0.1}, "rear_share"),
        ({"roll_share": 0.1, "drive": "larvaworld"}, "roll_share"),
    ],
)
def test_bad_params_name_the_field(change, field):
    with pytest.raises(ValueError, match=rf"simulate\.{field}"):
        world.Params(**change)


def test_rare_bout_shares_that_sum_past_one_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"c_bend_share \+ rear_share \+ roll_share = 1.2: "):
        world.Params(c_bend_share=0.5, rear_share=0.4, roll_share=0.3)


@pytest.fixture(scope="module")
def rare_motion():
    """200 s of a procedural larva (80 px long) with a tenth of its free bouts each a C-bend, a
    rear and a roll."""
    plan = make_body_plan(80.0, 0.27)
    arena = Arena((160.0, 160.0), 124.0)
    larva = ProceduralLarva(plan, arena, 100.0, np.random.default_rng(2), RareBouts(0.1, 0.1, 0.1))
    return larva.simulate(20000), plan, arena


def _bouts(state: np.ndarray, code: int) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], (state == code).astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def test_c_bends_and_rolls_curl_the_body_without_stretching_it(rare_motion):
    motion, plan, arena = rare_motion
    segments = np.linalg.norm(np.diff(motion.nodes, axis=1), axis=2)
    for name in ("c_bend", "roll"):
        code = STATE_NAMES.index(name)
        bouts = _bouts(motion.state, code)
        assert len(bouts) >= 2, name
        for start, end in bouts:  # the segments as long as before; held poses wobble
            np.testing.assert_allclose(
                segments[start:end], np.broadcast_to(segments[start - 1], (end - start, 11)),
                rtol=1e-9,
            )  # fmt: skip
            assert (np.abs(np.diff(motion.nodes[start:end], axis=0)).max(axis=(1, 2)) > 0).all()
    head_to_tail = np.linalg.norm(motion.nodes[:, -1] - motion.nodes[:, 0], axis=1)
    assert head_to_tail[motion.state == STATE_NAMES.index("c_bend")].min() < 0.65 * plan.length_px
    distance = np.linalg.norm(motion.nodes - np.asarray(arena.center), axis=2)
    assert distance.max() <= arena.radius + 0.45 * plan.length_px


def test_a_roll_moves_the_larva_sideways_and_a_rear_shortens_only_its_front(rare_motion):
    motion, _, _ = rare_motion
    roll = STATE_NAMES.index("roll")
    for start, end in _bouts(motion.state, roll):
        before, after = motion.nodes[start - 1], motion.nodes[end - 1]
        shift = after.mean(axis=0) - before.mean(axis=0)
        axis = (before[-1] - before[0]) / np.linalg.norm(before[-1] - before[0])
        assert abs(shift @ axis) < 0.05 * np.linalg.norm(shift)  # across the body, not along
        np.testing.assert_allclose(after - after.mean(axis=0), before - before.mean(axis=0),
                                   atol=1e-6)  # fmt: skip
    segments = np.linalg.norm(np.diff(motion.nodes, axis=1), axis=2)
    bouts = _bouts(motion.state, STATE_NAMES.index("rear"))
    assert bouts
    for start, end in bouts:
        relative = segments[start:end] / segments[start - 1]
        np.testing.assert_allclose(relative[:, :REAR_PIVOT], 1.0, rtol=1e-9)
        assert relative[:, REAR_PIVOT:].min() < 0.71 and relative.max() <= 1 + 1e-9
        np.testing.assert_allclose(motion.nodes[end - 1], motion.nodes[start - 1], atol=1e-9)


def test_no_rare_bouts_is_the_world_from_before_they_existed():
    """Zero shares draw nothing from the random stream: the demo's world stays as it was (the
    states and the head of 60 s of larva 0, seed 7, from the code before rare bouts)."""
    params = world.Params(larvae=1, seconds=60.0, size=(320, 320))
    motion, _, _ = world.larva_motion(params, 0, seed=7)
    assert np.bincount(motion.state).tolist() == [4314, 383, 496, 807]
    np.testing.assert_allclose(motion.nodes[-1, -1], [130.8673812969546, 135.2659780856834])


def test_an_interrupt_ends_the_renders_at_once(tmp_path):
    """Ctrl-C (and SIGTERM, which pipeline.cli turns into the same) while the larvae render in
    two processes: their workers end now, not after their videos (here about a minute each)."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    params = world.Params(larvae=2, seconds=120.0, size=(384, 384))
    # Processes of other tests in this process (a test runner's worker) are not this pool's.
    before = {child.pid for child in psutil.Process().children(recursive=True)}
    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 4.0)
    started = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            world.simulate(params, 0, tmp_path / "videos", tmp_path / "truth", jobs=2)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    workers = [
        child
        for child in psutil.Process().children(recursive=True)
        if child.pid not in before and "spawn_main" in " ".join(child.cmdline())
    ]
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive and time.monotonic() - started < 30


def test_command_turns_bad_values_into_a_config_error(tmp_path):
    parser = argparse.ArgumentParser()
    sim.COMMAND.configure(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--larvae", "-1"])
    with pytest.raises(ConfigError, match=r"simulate\.larvae"):
        sim.COMMAND.run(args)


def test_command_writes_what_the_stage_writes(tmp_path):
    parser = argparse.ArgumentParser()
    sim.COMMAND.configure(parser)
    args = parser.parse_args(
        [
            "--out",
            str(tmp_path / "cmd"),
            "--larvae",
            "2",
            "--seconds",
            "0.3",
            "--size",
            "96",
            "96",
            "--seed",
            "0",
        ]
    )
    assert sim.COMMAND.run(args) == 0
    world.simulate(TINY, 0, tmp_path / "fn" / "videos", tmp_path / "fn" / "truth")
    for rel in ("videos/larva_01.avi", "truth/larva_01/truth.npz"):
        assert (tmp_path / "cmd" / rel).read_bytes() == (tmp_path / "fn" / rel).read_bytes()


def test_unavailable_larvaworld_names_the_fallback(tmp_path, monkeypatch):
    def offline(dish):
        raise LarvaworldUnavailable("no network")

    monkeypatch.setattr(playback, "load_tracks", offline)
    params = world.Params(larvae=1, seconds=0.1, size=(96, 96), drive="larvaworld")
    with pytest.raises(DlposeError, match="--drive procedural"):
        world.simulate(params, 0, tmp_path / "videos", tmp_path / "truth")


def test_the_dish_wall_bounds_the_motion():
    params = world.Params(larvae=1, seconds=120.0, size=(200, 200))
    motion, length, _ = world.larva_motion(params, 0, seed=5)
    kp = contour_from_centerline(motion.nodes, motion.half_widths)
    assert kp.min() >= 0 and kp.max() <= 200  # never leaves the view (4 mm < the 5 mm dish)
    travelled = np.linalg.norm(np.diff(motion.nodes[:, -1], axis=0), axis=1).sum()
    assert travelled > 5 * length  # it does crawl about


def test_procedural_larva_is_reproducible():
    plan_params = world.Params(larvae=1, seconds=5.0, size=(200, 200))
    a, _, _ = world.larva_motion(plan_params, 0, seed=9)
    b, _, _ = world.larva_motion(plan_params, 0, seed=9)
    np.testing.assert_array_equal(a.nodes, b.nodes)


def test_report_without_a_reference_shows_synthetic_frames_only(tmp_path, monkeypatch, capsys):
    from functools import partial

    from stages.simulation import report

    # the nuisance study at its smallest (its full size renders 3 larvae for 60 s per setting)
    monkeypatch.setattr(
        report, "nuisance_study", partial(report.nuisance_study, seconds=1.0, larvae=1)
    )
    parser = argparse.ArgumentParser()
    sim.COMMAND.configure(parser)
    out, pages = tmp_path / "run", tmp_path / "report"
    small = ["--larvae", "1", "--seconds", "0.3", "--size", "96", "96"]
    args = parser.parse_args(["--out", str(out), *small, "--report", str(pages)])
    assert sim.COMMAND.run(args) == 0
    printed = capsys.readouterr().out
    assert "no --reference GIF given: the figures show synthetic frames only" in printed
    for name in ("figure_procedural.png", "nuisances.png", "nuisances.md"):
        assert (pages / name).is_file() and f"wrote {pages / name}" in printed
    # a reference that is not there is named, not silently left out
    args.reference = tmp_path / "missing.gif"
    with pytest.raises(DlposeError, match=r"missing\.gif.*reference GIF not found"):
        sim.COMMAND.run(args)
