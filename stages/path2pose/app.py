"""`dlpose app`: a local web page where a person draws a path and watches a larva crawl it.

A FastAPI application served by uvicorn (127.0.0.1 unless `--host` asks for another address),
and one static page (stages/path2pose/app_page/: HTML, JavaScript and CSS that ship with dlpose;
the page loads nothing from elsewhere). The server synthesizes with the very code of `dlpose
synthesize` (synthesize.synthesize_drawn on the checkpoint's generator): the same points, seed
and initial pose give the same poses as the command.

The page's coordinates are body lengths (its grid); the poses it downloads are in the data's
units (the command's poses.npy). The API, all JSON:
    GET  /api/model                 the checkpoint: frame rate, pieces, initial poses, limits
    GET  /api/init/{i}              initial pose i (5 frames, body lengths), to preview it
    POST /api/checkpoint            {"path"}: serve another checkpoint
    POST /api/parse                 {"text", "name"}: a dropped CSV or JSON as a path's points
    POST /api/synthesize            {"paths": [{"points", "times"}], "speed", "init", "seed"}:
                                    a stream of lines, {"progress": k, "of": n} per piece, then
                                    {"result": ...} or {"error": "..."}
    GET  /api/results/{id}/{path}/poses.csv | poses.npy | animation.gif
A bad request is answered with {"error": one sentence} (status 400, or 413 past a limit), and
the server goes on serving.
"""

import argparse
import io
import ipaddress
import json
import logging
import queue
import socket
import tempfile
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.command import Command
from pipeline.errors import DlposeError, InputError
from stages.common.skeleton import KEYPOINT_NAMES
from stages.path2pose import synthesize

log = logging.getLogger("dlpose")

PAGE = Path(__file__).with_name("app_page")
#: What one request may ask for: enough for a page's drawing (a stroke of the mouse gives a point
#: every few milliseconds), small enough that no request holds the server for minutes.
MAX_PATHS = 8
MAX_POINTS = 20_000  # per path
MAX_PIECES = 100  # per path: 3500 frames, about 20 minutes of larva at 3 FPS
#: Results kept for download (the latest ones).
KEPT_RESULTS = 16


class RequestError(ValueError):
    """A request the page must be told about in one sentence (status: 400, or 413 too large)."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


@dataclass
class Result:
    lines: list[synthesize.Polyline]
    poses: list[np.ndarray]  # per path (5 + N, 22, 2), the data's units
    guides: list[np.ndarray]  # per path (N, 2), the data's units
    fps: float


class Synthesizer:
    """The loaded checkpoint and the latest results; one synthesis at a time (the seed is
    torch's global one)."""

    def __init__(
        self,
        checkpoint: Path,
        device: str = "cpu",
        precision: str = synthesize.Params.precision,
        model: tuple | None = None,
    ):
        """`model`: (generator, data facts) to serve instead of the checkpoint's (make bench)."""
        self.device, self.precision = device, precision
        self.lock = threading.Lock()
        self.results: OrderedDict[str, Result] = OrderedDict()
        if model is None:
            self.load(checkpoint)
        else:
            self.checkpoint, (self.G, self.data) = Path(checkpoint), model

    def load(self, checkpoint: Path) -> None:
        """Serve `checkpoint` from now on; InputError naming it when it does not load."""
        G, data = synthesize.load_generator(checkpoint, self.device, self.precision)
        with self.lock:
            self.checkpoint, self.G, self.data = Path(checkpoint), G, data

    @property
    def fps(self) -> float:
        return float(self.data.get("fps") or synthesize.Params.fps)

    def model(self) -> dict:
        data, cfg = self.data, self.G.cfg
        speeds = synthesize.speeds_of(data) * self.fps / data["body_length"]
        return {
            "checkpoint": str(self.checkpoint),
            "fps": self.fps,
            "n_init": cfg.n_init,
            "n_synth": cfg.n_synth,
            "init_poses": len(data["init_poses"]),
            "units": data["units"],
            "keypoints": list(KEYPOINT_NAMES),
            "speed_bl_per_s": {
                "median": float(np.median(speeds.mean(axis=1))),
                "max": float(np.quantile(speeds, 0.995)),
            },
            "limits": {"paths": MAX_PATHS, "points": MAX_POINTS, "pieces": MAX_PIECES},
        }

    def init_pose(self, index: int) -> list:
        poses = self.data["init_poses"].numpy()
        if not 0 <= index < len(poses):
            raise RequestError(
                f"initial pose {index} does not exist: the checkpoint holds {len(poses)}"
            )
        pose = poses[index] / self.data["body_length"]
        return (pose - pose[-1, 11]).round(5).tolist()  # the last frame's head at 0, 0

    def lines_of(self, request: dict) -> list[synthesize.Polyline]:
        """The request's paths as checked polylines in body lengths (RequestError)."""
        paths = request.get("paths")
        if not isinstance(paths, list) or not paths:
            raise RequestError("draw a path first: the request holds none")
        if len(paths) > MAX_PATHS:
            raise RequestError(f"{len(paths)} paths at once; at most {MAX_PATHS}", 413)
        timed = request.get("speed", "data") == "drawing"
        lines = []
        for i, path in enumerate(paths, start=1):
            points = path.get("points") if isinstance(path, dict) else None
            if not isinstance(points, list):
                raise RequestError(f"path {i}: its points are not a list of [x, y]")
            if len(points) > MAX_POINTS:
                raise RequestError(f"path {i}: {len(points)} points; at most {MAX_POINTS}", 413)
            times = path.get("times") if timed else None
            try:
                rows = np.asarray(points, dtype=np.float64)
                if times is not None:
                    rows = np.column_stack([rows, np.asarray(times, dtype=np.float64)])
                lines.append(synthesize.polyline_of(rows, f"path {i}"))
            except ValueError as exc:
                raise RequestError(f"path {i}: {exc}") from None
        return lines

    def run(self, request: dict, on_piece, lines=None) -> tuple[str, dict]:
        """Synthesize a request (`lines`: its paths, when lines_of has checked them already):
        (result id, what the page shows); RequestError for a bad one."""
        lines = self.lines_of(request) if lines is None else lines
        seed, init = request.get("seed", 0), request.get("init")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise RequestError(f"the seed must be a whole number, got {seed!r}")
        if init is not None and (not isinstance(init, int) or isinstance(init, bool)):
            raise RequestError(f"the initial pose must be a number or random, got {init!r}")
        warnings: list[str] = []
        with self.lock:
            G, data, fps = self.G, self.data, self.fps
            try:
                synthesize.check_init_index(data, init)
                self._check_length(lines, data)
                torch.manual_seed(seed)  # as `dlpose synthesize --seed` does
                results = synthesize.synthesize_drawn(
                    G,
                    data,
                    lines,
                    "body_lengths",
                    np.random.default_rng(seed),
                    synthesize.Params.path_smoothing,
                    fps,
                    warnings.append,
                    init_index=init,
                    on_piece=on_piece,
                )
            except ValueError as exc:
                raise RequestError(str(exc)) from None
        scale, unit = data["scale"], data["body_length"]
        result = Result(
            lines, [p * scale for p, _ in results], [g * scale for _, g in results], fps
        )
        key = uuid.uuid4().hex[:12]
        self.results[key] = result
        while len(self.results) > KEPT_RESULTS:
            self.results.popitem(last=False)
        shown = {
            "id": key,
            "fps": fps,
            "n_init": G.cfg.n_init,
            "warnings": warnings,
            "paths": [
                {
                    "points": line.points.tolist(),  # as synthesized (repeats dropped), exact
                    "poses": (poses / unit).round(4).tolist(),  # body lengths, as drawn
                    "guide": (guide / unit).round(4).tolist(),
                }
                for line, (poses, guide) in zip(lines, results, strict=True)
            ],
        }
        return key, shown

    def _check_length(self, lines: list[synthesize.Polyline], data: dict) -> None:
        """RequestError for a path longer than MAX_PIECES pieces at the data's median speed."""
        per_frame = float(np.median(synthesize.speeds_of(data).mean(axis=1)))
        for line in lines:
            length = float(np.linalg.norm(np.diff(line.points, axis=0), axis=1).sum())
            if line.times is not None:
                frames = line.times[-1] * self.fps
            else:
                frames = length * data["body_length"] / max(per_frame, 1e-9)
            pieces = frames / self.G.cfg.n_synth
            if pieces > MAX_PIECES:
                raise RequestError(
                    f"{line.name}: about {pieces:.0f} pieces of {self.G.cfg.n_synth} frames; "
                    f"at most {MAX_PIECES} in one request: draw a shorter path",
                    413,
                )

    def download(self, key: str, index: int, name: str) -> tuple[bytes, str]:
        """(content, media type) of a result's file for path `index` (RequestError)."""
        if key not in self.results:
            raise RequestError(f"result {key} is no longer kept: synthesize again", 404)
        result = self.results[key]
        if not 0 <= index < len(result.poses):
            raise RequestError(f"result {key} has no path {index}", 404)
        poses, guide = result.poses[index], result.guides[index]
        if name == "poses.npy":
            buffer = io.BytesIO()
            np.save(buffer, poses)  # the command's poses.npy: (5 + N, 22, 2), the data's units
            return buffer.getvalue(), "application/octet-stream"
        if name == "poses.csv":
            return poses_csv(poses, result.fps).encode(), "text/csv"
        if name == "animation.gif":  # the command's animation.gif
            with tempfile.TemporaryDirectory() as folder:
                path = Path(folder) / name
                synthesize.write_gif(path, poses, guide, result.fps)
                return path.read_bytes(), "image/gif"
        raise RequestError(f"no file {name!r} (poses.csv, poses.npy, animation.gif)", 404)


def poses_csv(poses: np.ndarray, fps: float) -> str:
    """A synthesized sequence as CSV: frame, time_s, then x and y of each keypoint by name."""
    columns = [f"{axis}_{name}" for name in KEYPOINT_NAMES for axis in ("x", "y")]
    table = pd.DataFrame(poses.reshape(len(poses), -1), columns=columns)
    table.insert(0, "time_s", np.arange(len(poses)) / fps)
    table.insert(0, "frame", np.arange(len(poses)))
    return table.to_csv(index=False, float_format="%.9g")


def create_app(synthesizer: Synthesizer):
    """The FastAPI application of one Synthesizer."""
    from fastapi import FastAPI, Request
    from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
    from fastapi.staticfiles import StaticFiles

    app = FastAPI(title="dlpose app", docs_url=None, redoc_url=None)
    app.mount("/page", StaticFiles(directory=PAGE), name="page")

    def answer(exc: RequestError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=exc.status)

    async def body(request: Request) -> dict:
        try:
            doc = await request.json()
        except ValueError:
            raise RequestError("the request is not JSON") from None
        if not isinstance(doc, dict):
            raise RequestError("the request is not a JSON object")
        return doc

    @app.get("/")
    def index():
        return FileResponse(PAGE / "index.html")

    @app.get("/api/model")
    def model():
        return synthesizer.model()

    @app.get("/api/init/{index}")
    def init_pose(index: int):
        try:
            return {"pose": synthesizer.init_pose(index)}
        except RequestError as exc:
            return answer(exc)

    @app.post("/api/checkpoint")
    async def checkpoint(request: Request):
        try:
            path = (await body(request)).get("path")
            if not isinstance(path, str) or not path:
                raise RequestError("give the checkpoint's path")
            synthesizer.load(Path(path).expanduser())
        except RequestError as exc:
            return answer(exc)
        except InputError as exc:
            return answer(RequestError(str(exc)))
        log.info("app: serving %s", synthesizer.checkpoint)
        return synthesizer.model()

    @app.post("/api/parse")
    async def parse(request: Request):
        try:
            doc = await body(request)
            text, name = doc.get("text"), str(doc.get("name") or "dropped file")
            if not isinstance(text, str):
                raise RequestError(f"{name}: no text to read")
            try:
                reader = synthesize.rows_of_json if name.lower().endswith(".json") else None
                rows = (reader or synthesize.rows_of_csv)(text)
                line = synthesize.polyline_of(rows, name)
            except ValueError as exc:
                raise RequestError(f"{name}: {exc}") from None
        except RequestError as exc:
            return answer(exc)
        times = None if line.times is None else line.times.tolist()
        return {"points": line.points.tolist(), "times": times}

    @app.post("/api/synthesize")
    async def synthesize_paths(request: Request):
        try:
            doc = await body(request)
            lines = synthesizer.lines_of(doc)  # a bad request is told at once, as plain JSON
        except RequestError as exc:
            return answer(exc)
        events: queue.Queue = queue.Queue()

        def work():
            try:
                _, shown = synthesizer.run(
                    doc, lambda done, of: events.put({"progress": done, "of": of}), lines
                )
                events.put({"result": shown})
            except RequestError as exc:
                events.put({"error": str(exc)})
            except Exception as exc:  # the page is told; the server goes on serving
                log.exception("app: synthesis failed")
                events.put({"error": f"synthesis failed: {exc}"})
            events.put(None)

        threading.Thread(target=work, daemon=True).start()

        def lines():
            while (event := events.get()) is not None:
                yield json.dumps(event) + "\n"

        return StreamingResponse(lines(), media_type="application/x-ndjson")

    @app.get("/api/results/{key}/{index}/{name}")
    def result_file(key: str, index: int, name: str):
        try:
            content, media = synthesizer.download(key, index, name)
        except RequestError as exc:
            return answer(exc)
        headers = {"Content-Disposition": f'attachment; filename="path{index + 1}_{name}"'}
        return Response(content, media_type=media, headers=headers)

    return app


class Served:
    """The app on a free port of 127.0.0.1, in a thread of this process (the browser test and
    `make bench`): `with Served(synthesizer) as url: ...`."""

    def __init__(self, synthesizer: Synthesizer, start_timeout_s: float = 60.0):
        self.synthesizer, self.timeout = synthesizer, start_timeout_s

    def __enter__(self) -> str:
        import uvicorn

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        app = create_app(self.synthesizer)
        self.server = uvicorn.Server(uvicorn.Config(app, port=port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + self.timeout  # a loaded machine starts it slowly
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError(f"the app did not start on port {port}")
            time.sleep(0.05)
        return f"http://127.0.0.1:{port}/"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


def is_local(host: str) -> bool:
    """Whether an address to listen on reaches only this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="a path2pose checkpoint.pt")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only); another address "
        "lets other machines use the page",
    )
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--precision", choices=sorted(synthesize.DTYPES), default=synthesize.Params.precision
    )


def _run(args: argparse.Namespace) -> int:
    import uvicorn

    if not 0 < args.port < 65536:
        raise DlposeError(f"--port must be 1 to 65535, got {args.port}")
    synthesizer = Synthesizer(args.checkpoint, args.device, args.precision)
    if not is_local(args.host):
        print(
            f"dlpose app: listening on {args.host}:{args.port}, which other machines can reach "
            "(asked for with --host); anyone there can use the page and read its results"
        )
    print(f"dlpose app: open http://{args.host}:{args.port}/ (Ctrl-C stops it)")
    uvicorn.run(create_app(synthesizer), host=args.host, port=args.port, log_level="warning")
    return 0


COMMAND = Command(
    name="app",
    help="a local web page: draw a path and watch the larva crawl it (a Path2Pose checkpoint)",
    configure=_configure,
    run=_run,
)
