"""`dlpose app`: the API gives what `dlpose synthesize` gives for the same points and seed,
answers every bad request with one sentence and goes on serving; and in a real browser
(headless Chromium driven by Playwright) a path drawn with the mouse is crawled by the larva,
and the downloaded CSV is the command's poses."""

import argparse
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from stages.common.skeleton import HEAD
from stages.path2pose import app as app_module
from stages.path2pose import synthesize as sy
from stages.path2pose import trainer as tr
from tests.stages.path2pose_fixtures import TINY, make_dataset

fastapi_testclient = pytest.importorskip("fastapi.testclient")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny Path2Pose of 2 epochs, anchored to its path as the demo's is (path_anchor)."""
    root = tmp_path_factory.mktemp("app")
    dataset = make_dataset(root / "dataset", n_test_clips=2, frames_per_clip=200)
    train, test, facts = tr.load_windows(dataset)
    params = tr.Params(batch_size=16, epochs=2, val_windows=4, path_anchor=True, **TINY)
    data = tr.data_summary(train, facts, np.random.default_rng(0))
    (root / "path2pose").mkdir()
    tr.train(train[:32], test, params, root / "path2pose", data=data)
    return root / "path2pose" / tr.CHECKPOINT


@pytest.fixture(scope="module")
def client(checkpoint):
    synthesizer = app_module.Synthesizer(checkpoint)
    return fastapi_testclient.TestClient(app_module.create_app(synthesizer))


def events(response) -> list[dict]:
    return [json.loads(line) for line in response.text.splitlines() if line]


def s_path(length: float, n: int = 200) -> list[list[float]]:
    """An S-shaped path `length` body lengths long (roughly), in body lengths."""
    x = np.linspace(2, 2 + length, n)
    return np.stack([x, 6 + 2 * np.sin(2 * np.pi * (x - 2) / length)], axis=1).tolist()


def command_poses(checkpoint: Path, points, seed: int, tmp_path: Path, init=None) -> np.ndarray:
    """What `dlpose synthesize` writes for these points (body lengths) and seed."""
    path = tmp_path / "drawn.csv"
    pd.DataFrame(points, columns=["x", "y"]).to_csv(path, index=False, float_format="%.17g")
    parser = argparse.ArgumentParser()
    sy.COMMAND.configure(parser)
    argv = ["--checkpoint", str(checkpoint), "--path", str(path), "--out", str(tmp_path / "out")]
    argv += ["--seed", str(seed)] + (["--init", str(init)] if init is not None else [])
    assert sy.COMMAND.run(parser.parse_args(argv)) == 0
    return np.load(tmp_path / "out" / "poses.npy")


def test_the_api_synthesizes_what_the_command_does_with_progress_per_piece(
    client, checkpoint, tmp_path
):
    model = client.get("/api/model").json()
    points = s_path(8.0)
    response = client.post(
        "/api/synthesize", json={"paths": [{"points": points}], "seed": 3, "init": 2}
    )
    got = events(response)
    result = got[-1]["result"]
    progress = [e["progress"] for e in got[:-1]]
    assert progress == list(range(1, got[0]["of"] + 1)) and got[0]["of"] >= 2
    (path,) = result["paths"]
    poses = np.asarray(path["poses"])
    assert poses.shape[1:] == (22, 2) and len(poses) == model["n_init"] + len(path["guide"])
    csv = client.get(f"/api/results/{result['id']}/0/poses.csv")
    table = pd.read_csv(io.StringIO(csv.text))
    assert list(table.columns[:4]) == ["frame", "time_s", "x_tail", "y_tail"]
    downloaded = table.iloc[:, 2:].to_numpy().reshape(-1, 22, 2)
    expected = command_poses(checkpoint, path["points"], 3, tmp_path, init=2)
    np.testing.assert_allclose(downloaded, expected, rtol=1e-6, atol=1e-4)
    npy = np.load(io.BytesIO(client.get(f"/api/results/{result['id']}/0/poses.npy").content))
    np.testing.assert_array_equal(npy, expected)
    gif = client.get(f"/api/results/{result['id']}/0/animation.gif")
    assert gif.content[:6] == b"GIF89a"


def test_several_paths_are_one_batch_and_each_is_its_own(client):
    paths = [{"points": s_path(4.0)}, {"points": [[1, 1], [1, 9]]}]
    result = events(client.post("/api/synthesize", json={"paths": paths, "seed": 0}))[-1]
    assert len(result["result"]["paths"]) == 2
    second = np.asarray(result["result"]["paths"][1]["guide"])
    np.testing.assert_allclose(second[:, 0], 1.0, atol=0.05)  # along x = 1, as drawn


@pytest.mark.parametrize(
    "request_,status,message",
    [
        ({"paths": [{"points": [[3, 3]]}]}, 400, "path 1: a polyline needs at least 2 points"),
        (
            {"paths": [{"points": [[3, 3], [3, 3], [3, 3]]}]},
            400,
            "path 1: polyline has zero length",
        ),
        ({"paths": []}, 400, "draw a path first"),
        ({"paths": [{"points": "nope"}]}, 400, "path 1: its points are not a list of [x, y]"),
        ({"paths": [{"points": [[0, 0], [1, 1]]}] * 9}, 413, "9 paths at once; at most 8"),
        ({"paths": [{"points": [[0, 0]] * 20001}]}, 413, "path 1: 20001 points; at most 20000"),
        (
            {"paths": [{"points": [[0, 0], [1, 1]]}], "init": 10_000},
            400,
            "initial pose 10000 does not exist",
        ),
        ({"paths": [{"points": [[0, 0], [1, 1]]}], "seed": "x"}, 400, "the seed must be"),
    ],
)
def test_a_bad_request_is_one_sentence_and_the_server_goes_on(client, request_, status, message):
    response = client.post("/api/synthesize", json=request_)
    if response.headers["content-type"].startswith("application/json"):
        assert response.status_code == status
        error = response.json()["error"]
    else:  # found out while synthesizing: the stream's last line
        error = events(response)[-1]["error"]
    assert error.startswith(message), error
    ok = client.post("/api/synthesize", json={"paths": [{"points": [[0, 0], [2, 0]]}]})
    assert "result" in events(ok)[-1]


def test_a_path_longer_than_the_limit_is_refused_before_any_work(client):
    model = client.get("/api/model").json()
    per_piece = model["speed_bl_per_s"]["median"] * model["n_synth"] / model["fps"]
    long = [[0, 0], [per_piece * 150, 0]]
    error = events(client.post("/api/synthesize", json={"paths": [{"points": long}]}))[-1]
    assert "pieces of 35 frames; at most 100 in one request" in error["error"]


def test_a_drawing_faster_than_any_larva_is_walked_slower_and_said(client):
    paths = [{"points": [[0, 0], [50, 0]], "times": [0, 1]}]
    result = events(client.post("/api/synthesize", json={"paths": paths, "speed": "drawing"}))
    (warning,) = [w for w in result[-1]["result"]["warnings"] if "faster" in w]
    assert "drawn faster than any larva of the data crawls" in warning


@pytest.mark.parametrize(
    "text,name,message",
    [
        ("x,y\n0,0\n1,1\n2,0\n", "s.csv", None),
        ("x,y\n0,0\n", "one.csv", "one.csv: a polyline needs at least 2 points"),
        ("x,y\n0,0\n1,oops\n", "bad.csv", "bad.csv: not a polyline (CSV x,y[,t] or JSON"),
        ("x,y\n0,0\nnan,1\n", "nan.csv", "nan.csv: polyline holds NaN or infinite"),
        ('{"points": 3}', "bad.json", "bad.json: a polyline needs at least 2 points"),
        ("\x00\x01", "binary.csv", "binary.csv: "),
    ],
)
def test_a_dropped_file_is_read_by_the_commands_rules(client, text, name, message):
    doc = client.post("/api/parse", json={"text": text, "name": name}).json()
    if message is None:
        assert doc["points"] == [[0, 0], [1, 1], [2, 0]] and doc["times"] is None
    else:
        assert doc["error"].startswith(message), doc


def test_a_checkpoint_that_does_not_load_is_one_sentence_and_the_old_one_serves(client, tmp_path):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    response = client.post("/api/checkpoint", json={"path": str(bad)})
    assert response.status_code == 400
    assert response.json()["error"].startswith(f"{bad}: not a readable checkpoint")
    assert client.get("/api/model").json()["checkpoint"] != str(bad)
    assert client.get("/api/results/nope/0/poses.csv").json()["error"].startswith("result nope")


def test_only_a_loopback_address_is_local():
    assert app_module.is_local("127.0.0.1") and app_module.is_local("::1")
    assert app_module.is_local("localhost")
    assert not app_module.is_local("0.0.0.0") and not app_module.is_local("192.168.1.5")


def test_a_non_local_address_is_said(checkpoint, monkeypatch, capsys):
    started = {}
    monkeypatch.setattr("uvicorn.run", lambda app, **kw: started.update(kw))
    parser = argparse.ArgumentParser()
    app_module.COMMAND.configure(parser)
    args = parser.parse_args(["--checkpoint", str(checkpoint), "--host", "0.0.0.0"])
    assert app_module.COMMAND.run(args) == 0
    assert started["host"] == "0.0.0.0"
    assert "which other machines can reach (asked for with --host)" in capsys.readouterr().out
    default = parser.parse_args(["--checkpoint", str(checkpoint)])
    assert default.host == "127.0.0.1"


# --- in a real browser ----------------------------------------------------------------------
@pytest.fixture
def served(checkpoint):
    synthesizer = app_module.Synthesizer(checkpoint)
    with app_module.Served(synthesizer) as url:
        yield url, synthesizer


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Each point's distance to the nearest piece of the polyline."""
    a, b = line[:-1][None], line[1:][None]
    p = points[:, None]
    t = np.clip(((p - a) * (b - a)).sum(-1) / np.maximum(((b - a) ** 2).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1).min(axis=1)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs it)")
def test_a_path_drawn_with_the_mouse_is_crawled_and_downloads_as_the_command_gives(
    served, checkpoint, tmp_path
):
    sync_api = pytest.importorskip("playwright.sync_api")
    url, synthesizer = served
    model = synthesizer.model()
    px = 48  # the page's pixels per body length (app.js PX)
    per_piece = model["speed_bl_per_s"]["median"] * model["n_synth"] / model["fps"]
    length = min(10 * per_piece, 17.0)  # ten pieces where the field allows
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"],
        )  # fmt: skip
        try:
            page = browser.new_page(viewport={"width": 1340, "height": 900}, accept_downloads=True)
            page.goto(url)
            page.wait_for_function("window.dlpose.model !== null", timeout=60_000)
            box = page.locator("#field").bounding_box()
            page.mouse.click(box["x"] + 100, box["y"] + 100)  # a click: a path of one point
            page.click("#synthesize")
            page.wait_for_selector("#message.error")
            error = page.text_content("#message")
            page.click("#clear")
            drawn = np.asarray(s_path(length, n=120))
            page.mouse.move(box["x"] + drawn[0, 0] * px, box["y"] + drawn[0, 1] * px)
            page.mouse.down()
            for x, y in drawn[1:]:
                page.mouse.move(box["x"] + x * px, box["y"] + y * px)
            page.mouse.up()
            page.fill("#seed", "5")
            page.click("#synthesize")
            page.wait_for_function("window.dlpose.result !== null", timeout=120_000)
            result = page.evaluate("window.dlpose.result")
            first_frame_ms = page.evaluate("window.dlpose.firstFrameMs")
            page.wait_for_function("window.dlpose.frame > 2", timeout=30_000)  # it plays
            with page.expect_download() as download:
                page.click("#csv")
            csv = tmp_path / "page.csv"
            download.value.save_as(csv)
        finally:
            browser.close()
    assert error.startswith("path 1: a polyline needs at least 2 points"), error
    (path,) = result["paths"]
    sent = np.asarray(path["points"])
    np.testing.assert_allclose(sent, drawn, atol=0.05)  # the mouse's points, in body lengths
    heads = np.asarray(path["poses"])[result["n_init"] :, HEAD]
    assert distance_to_polyline(heads, sent).max() < 1.0  # within a body length of the path
    pieces = math.ceil(len(path["guide"]) / model["n_synth"])
    assert pieces >= 5
    # measured, not held to a bar here (a loaded machine): `make bench` records app.first_frame_s
    print(f"drawn path of {pieces} pieces -> first frame shown: {first_frame_ms:.0f} ms")
    table = pd.read_csv(csv)
    expected = command_poses(checkpoint, path["points"], 5, tmp_path)
    np.testing.assert_allclose(
        table.iloc[:, 2:].to_numpy().reshape(-1, 22, 2), expected, rtol=1e-6, atol=1e-4
    )
