"""`make bench` figures of where the demo's time goes: `demo.stage_s.<stage>`, the seconds the
jobs of each stage ran in the last full `make demo` (work/demo, recorded by `dlpose demo`: the
refinement passes summed, a per-video stage's videos summed), and `demo.stage_share.<stage>`,
its share of their sum. Set beside an earlier bench.json, they show which stage grew. Nothing
is measured here: a demo takes an hour; without a full demo in work/demo this gives nothing
(and says so).
"""

import json
import logging
from pathlib import Path

from stages.scoring.demo import STAGE_S

log = logging.getLogger("dlpose")

#: The work folder `make demo` uses (Makefile).
DEMO_WORKDIR = Path("work/demo")


def benchmark() -> dict[str, float]:
    figures_file = DEMO_WORKDIR / "metrics.json"
    figures = json.loads(figures_file.read_text()) if figures_file.is_file() else {}
    stages = {k: float(v) for k, v in figures.items() if k.startswith(STAGE_S)}
    if not stages:
        log.info("demo stages: %s holds no full demo's stage times (run make demo)", figures_file)
        return {}
    total = sum(stages.values())
    shares = {k.replace(STAGE_S, "demo.stage_share."): v / total for k, v in stages.items()}
    return {**stages, **shares}
