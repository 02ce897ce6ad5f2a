"""`make bench` figure of `dlpose app`: app.first_frame_s, a drawn path of 10 pieces sent to the
app's server (a real uvicorn server on 127.0.0.1, in this process) until its result has arrived
and is parsed, which is when the page shows the first frame (the page's own drawing of it takes
a few milliseconds more: the browser test prints the whole figure). The issue's bar is 1 s.
The model is Path2Pose at the paper's sizes (the default config; weights at random, which do
not change the work), 2 threads; median of 5 runs after a warm-up.
"""

import json
import statistics
import time
import urllib.request

import numpy as np
import torch

from pipeline.device import torch_threads
from stages.common.skeleton import contour_from_centerline
from stages.path2pose import app, synthesize
from stages.path2pose.inference import InferenceGenerator
from stages.path2pose.model import Generator, Path2PoseConfig

PIECES = 10


def _model() -> tuple[torch.nn.Module, dict]:
    """A generator and the data facts a checkpoint holds, for a larva 10 px long at 3 FPS."""
    torch.manual_seed(0)
    G = Generator(Path2PoseConfig()).eval()
    nodes = np.stack([np.linspace(0, 10, 12), np.zeros(12)], axis=1)
    pose = contour_from_centerline(nodes[None], np.full((1, 10), 0.8))[0]
    init = np.repeat(pose[None], G.cfg.n_init, axis=0)[None].astype(np.float32)
    data = {
        "init_poses": torch.from_numpy(init),
        "path_speeds": torch.full((1, 40), 0.3),  # px per frame: 0.03 body lengths per frame
        "body_length": 10.0,
        "scale": 1.0,
        "units": "px",
        "fps": 3.0,
    }
    return InferenceGenerator(G, synthesize.DTYPES[synthesize.Params.precision]), data


def benchmark(repeats: int = 5) -> dict[str, float]:
    with torch_threads(2):
        G, data = _model()
        synthesizer = app.Synthesizer("(bench)", model=(G, data))
        per_piece = 0.03 * G.cfg.n_synth  # body lengths walked per piece
        x = np.linspace(0, 1, 200)
        curve = np.stack([x, 0.2 * np.sin(2 * np.pi * x)], axis=1)  # an S
        arc = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
        points = (curve * (PIECES - 0.5) * per_piece / arc).tolist()  # 9.5 pieces: 10 calls
        request = {"paths": [{"points": points}], "seed": 0}
        body = json.dumps(request).encode()
        with app.Served(synthesizer) as url:

            def first_frame() -> tuple[float, dict]:
                started = time.perf_counter()
                post = urllib.request.Request(
                    f"{url}api/synthesize", body, {"Content-Type": "application/json"}
                )
                with urllib.request.urlopen(post, timeout=60) as response:
                    for line in response:
                        event = json.loads(line)
                        if "result" in event:
                            return time.perf_counter() - started, event
                raise RuntimeError(f"the app answered no result: {event}")

            _, event = first_frame()  # warm-up
            pieces = -(-len(event["result"]["paths"][0]["guide"]) // G.cfg.n_synth)
            if pieces != PIECES:
                raise RuntimeError(f"the bench path gave {pieces} pieces, not {PIECES}")
            times = [first_frame()[0] for _ in range(repeats)]
    return {"app.first_frame_s": statistics.median(times)}


if __name__ == "__main__":
    for key, value in benchmark().items():
        print(f"{key} = {value:.4g}")
