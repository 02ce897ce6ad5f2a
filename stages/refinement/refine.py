"""`dlpose refine`: the refinement rounds' driver (a command, not a stage).

A round is a person's work between two runs, so the loop lives outside the DAG: each pass of
`dlpose refine` runs the DAG up to the next round's export (import the saved files, retrain the
segmenter and the keypoint model from the last round's, estimate, flag, export the queue),
then, if the newest round waits for annotation, either stops and says what to open in labelme
(a person) or, in the demo (`--annotator simulated`), lets the simulated annotator fill it
through the same files and import, and passes again. It stops when the refinement is finished
(`export-queue.max_rounds`) or a person is needed. Every pass is a plain DAG run, so an
interrupted refine resumes where it stopped.

The round ledger is the stage `ledger` (ledger.py); the demo's random-frames baseline of round 1
is `refine-baseline` (stages/scoring/refine_baseline.py).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import cli, dag, registry
from pipeline.command import Command
from pipeline.errors import DlposeError
from pipeline.runner import LocalExecutor
from pipeline.workdir import holding
from stages.formats import rounds
from stages.formats.labels import rejected_lines
from stages.formats.rounds import status_lines
from stages.simulation.annotator import simulate_round

#: What a refine pass runs up to: everything that makes the next round, and the round's figures.
#: Not refine-baseline: it trains a model of its own and would retrain after every round (its
#: inputs change), while only round 1 counts for it; `dlpose run` runs it once, at the end.
PASS_TARGETS = ("export-round", "export-queue", "ledger", "score-poses", "score-segment",
                "score-annotations")  # fmt: skip


# --- the driver ---------------------------------------------------------------------------
def _configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--annotator",
        choices=["person", "simulated"],
        default="person",
        help="who annotates a new round: a person in labelme (the pass stops and says how), "
        "or the demo's simulated annotator (needs the simulator's truth)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="worker processes per-video stages use")
    cli.add_common_arguments(parser)


def _pending(root: Path) -> rounds.Round | None:
    """The newest round, if some of its frames still wait for annotation."""
    found = rounds.read_rounds(root)
    if not found:
        return None
    newest = found[-1]
    return newest if any(newest.state(f) == "pending" for f in newest.frames) else None


def _refine(args: argparse.Namespace) -> int:
    with cli.shared_workers(args, registry.load(), args.jobs) as workers:
        return refine_rounds(args, workers).code


@dataclass
class Passes:
    """What `dlpose refine`'s passes did: the exit code, the jobs they ran, those they found up
    to date, and per stage the seconds its jobs ran (summed over the passes)."""

    code: int = 0
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, runner) -> None:
        """Count a pass's runner in."""
        self.ran += runner.ran
        self.reused += runner.reused
        for stage, seconds in runner.stage_seconds.items():
            self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds

    def ended(self, code: int) -> Passes:
        self.code = code
        return self


def refine_rounds(args: argparse.Namespace, workers: LocalExecutor | None) -> Passes:
    """`dlpose refine`: what its passes did (Passes). It holds the annotations folder from its
    first pass to its last (the simulated annotator writes there between passes): a second
    refine on the same folder stops. Every pass runs on the command's `workers`
    (cli.shared_workers)."""
    reg = registry.load()
    config = cli.resolve_config(args, reg)
    with holding(config.inputs["annotations"], f"dlpose refine of {args.workdir}"):
        return _refine_passes(args, reg, config, workers)


def _refine_passes(args, reg, config, workers: LocalExecutor | None) -> Passes:
    graph = dag.build_graph(reg.stages, bound=config.inputs)
    targets = [t for t in PASS_TARGETS if t in graph.stages and t not in graph.unavailable]
    root = config.inputs["annotations"]
    truth = Path(args.workdir) / "truth"
    passes = Passes()
    for _ in range(1000):  # each pass either annotates a round or ends the loop
        waiting = _pending(root)
        if waiting is not None:
            if args.annotator == "person":
                if not waiting.saved():
                    # Not started: first a pass, so that what changed since the round was
                    # exported shows now, not after it is annotated: a video added or a setting
                    # changed (a frame rate given to a TIFF stack the last pass skipped), or
                    # frames of the round before saved after a `dlpose run` exported this one
                    # from a model of fewer frames. A round without saved files is exported
                    # anew where its inputs changed.
                    ok, runner = cli.run_pipeline(
                        args, reg, targets, jobs=args.jobs, workers=workers
                    )
                    passes.add(runner)
                    if not ok:
                        return passes.ended(1)
                print("\n".join(status_lines(root) + rejected_lines(args.workdir)))
                print(f"annotate {waiting.folder.name} in labelme, then run `dlpose refine` again")
                return passes
            if "truth" in config.inputs or not truth.is_dir():
                raise DlposeError(f"{truth}: the simulated annotator needs the simulator's truth")
            written = simulate_round(waiting, truth, config.run.seed)
            print(f"{waiting.folder}: the simulated annotator annotated {written} frames")
        ok, runner = cli.run_pipeline(args, reg, targets, jobs=args.jobs, workers=workers)
        passes.add(runner)
        if not ok:
            return passes.ended(1)
        if _pending(root) is not None:
            continue
        if runner.waiting:
            return passes  # a stage waits for something a pass cannot make (it said what)
        record = Path(args.workdir) / "next_round" / "next_round.json"
        finished = record.is_file() and not json.loads(record.read_text()).get("exported")
        if finished:
            print("refinement finished: " + json.loads(record.read_text()).get("why", ""))
            print("\n".join(status_lines(root) + rejected_lines(args.workdir)))
            return passes
    raise DlposeError("dlpose refine: no end after 1000 passes (a round keeps coming back)")


REFINE_COMMAND = Command(
    name="refine",
    help="refinement rounds: import, retrain, re-estimate, flag, export the next round",
    configure=_configure,
    run=_refine,
)
