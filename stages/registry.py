"""The registry the engine reads (pipeline/registry.py): every stage of dlpose, in order.

STAGES lists the stage declarations in pipeline order (the engine sorts them topologically
anyway); COMMANDS the extra `dlpose` subcommands; BENCHMARKS what `make bench` runs; HEADLINE the
figures `dlpose metrics` (and so `make demo`) prints first, metric keys or fnmatch patterns in
print order (`dlpose metrics --all` prints every figure, the per-video ones too); CHECKS and GOALS
the bars the issues set for the demo's figures (`dlpose metrics --check`, pipeline/checks.py).
"""

from pathlib import Path

from stages.annotation import commands as annotation_commands
from stages.annotation import export, import_annotations, sample
from stages.bench import app as app_bench
from stages.bench import demo_stages as demo_stages_bench
from stages.bench import path2pose as path2pose_bench
from stages.bench import poses as pose_bench
from stages.bench import public_path2pose as public_path2pose_bench
from stages.bench import scale as scale_bench
from stages.bench import threads as threads_bench
from stages.dataset import smooth, windows
from stages.keypoints import estimate
from stages.keypoints import evaluate as evaluate_poses
from stages.keypoints import export as export_poses
from stages.keypoints import train as train_keypoints
from stages.path2pose import app, evaluate, gpu_check, report, synthesize, train_baselines
from stages.path2pose import train as train_path2pose
from stages.refinement import ledger, outliers, pretrain, refine
from stages.scoring import (
    demo,
    pretrain_curve,
    pretrain_segmenter_curve,
    refine_baseline,
    score_annotations,
    score_clips,
    score_outliers,
    score_poses,
    score_real,
    score_segment,
    score_smooth,
)
from stages.segmentation import crop, segment
from stages.segmentation import train as train_segmenter
from stages.simulation import simulate
from stages.video import clips, downsample, ingest

PRESETS_DIR = Path(__file__).parent / "presets"
#: Folders people fill: the labelme annotation rounds (<workdir>/annotations unless bound).
SOURCES = ("annotations",)

STAGES = [
    simulate.STAGE,
    ingest.STAGE,
    downsample.STAGE,
    clips.STAGE,
    score_clips.STAGE,
    import_annotations.STAGE,
    sample.STAGE,
    export.EXPORT_STAGE,
    score_annotations.STAGE,
    pretrain.STAGE,
    train_segmenter.STAGE,
    segment.STAGE,
    score_segment.STAGE,
    crop.STAGE,
    train_keypoints.STAGE,
    estimate.STAGE,
    evaluate_poses.STAGE,
    score_poses.STAGE,
    outliers.STAGE,
    export.QUEUE_STAGE,
    ledger.STAGE,
    refine_baseline.STAGE,
    pretrain_curve.STAGE,
    pretrain_segmenter_curve.STAGE,
    score_real.STAGE,
    smooth.STAGE,
    score_smooth.STAGE,
    score_outliers.STAGE,
    export_poses.STAGE,
    windows.STAGE,
    train_path2pose.STAGE,
    synthesize.STAGE,
    train_baselines.STAGE,
    evaluate.STAGE,
    report.STAGE,
]
COMMANDS = [
    demo.COMMAND,
    simulate.COMMAND,
    annotation_commands.ANNOTATE_COMMAND,
    annotation_commands.CLEAN_COMMAND,
    refine.REFINE_COMMAND,
    windows.COMMAND,
    train_path2pose.COMMAND,
    synthesize.COMMAND,
    app.COMMAND,
    evaluate.COMMAND,
    gpu_check.COMMAND,
]
BENCHMARKS = [
    simulate.benchmark,
    downsample.benchmark,
    score_smooth.benchmark,
    path2pose_bench.benchmark,
    public_path2pose_bench.benchmark,
    app_bench.benchmark,
    demo_stages_bench.benchmark,
    pose_bench.benchmark,
    scale_bench.benchmark,
    threads_bench.benchmark,
    pretrain.benchmark,
]
HEADLINE = (
    "clips.boundary_error_frames",
    "annotation.fraction_annotated",
    "annotation.label_nmpjpe",
    "segment.mask_iou",
    "segment.mask_iou.round*",
    "segment.mask_iou_classical",
    "segment.box_recall50",
    "pose.nmpjpe.round*",
    "pose.gross_rate.round*",
    "pose.swap_rate.round0",
    "refine.nmpjpe.round1.*",
    "refine.gross_rate.round1.*",
    "refine.queue_wins",
    "pretrain.nmpjpe.annotated_*",
    "pretrain.nmpjpe_baseline.annotated_*",
    "pretrain.mask_iou.annotated_*",
    "pretrain.mask_iou_baseline.annotated_*",
    "real.found",
    "real.mask_iou",
    "real.mask_iou_classical",
    "real.nmpjpe.round*",
    "real.swap_rate.round*",
    "real.nmpjpe.pretrained",
    "outliers.recall",
    "outliers.precision",
    "smooth.nmpjpe_after",
    "dataset.windows_train",
    "dataset.windows_test",
    "path2pose.path_nmpjpe",
    "path2pose.path_cc",
    "eval.long.body_length_ratio_piece4",
    "synthesize.drawn10_body_length_ratio_min",
    "eval.path2pose.accuracy",
    "eval.path2pose.fp_rate",
    "eval.path2pose.fdd",
    "eval.long.anova_p_path",
    "demo.wall_s",
)
#: The bars the issues set, held against the demo's figures by `dlpose metrics --check` (CI
#: runs it after `make demo`): a failure, or a figure the run did not make, fails the check.
CHECKS = (
    "segment.mask_iou >= 0.90",  # issue 10, on the test larva no annotation came from
    "segment.box_recall50 == 1.0",  # issue 10
    "pose.nmpjpe.round0 <= 0.02",  # issue 11, before refinement
    "pose.swap_rate.round0 < 0.01",  # issue 11
    # issue 12: no round makes the poses worse than one retraining's draw can (a round's
    # NMPJPE moves about 8 % from one draw of its frames to another: the margin is twice that)
    "pose.nmpjpe.round1 <= 1.15*pose.nmpjpe.round0",
    "pose.nmpjpe.round2 <= 1.15*pose.nmpjpe.round1",
    "pose.nmpjpe.round2 < 0.0105",  # issue 12: below the paper's DLPose after round 2
    "annotation.fraction_annotated <= 0.05",  # issue 12: at most 5 % of kept frames annotated
    "outliers.recall >= 0.8",  # issue 12, on injected gross errors
    "outliers.precision >= 0.5",  # issue 12: recall 0.8 at precision 0.5
    "dataset.windows_train > 0",  # issue 14: the dataset has windows on both sides
    "dataset.windows_test > 0",
    # issue 15: the body holds over 4 pieces, over the evaluation's long sequences (the demo:
    # 11 test paths 10 frames apart, each at 4 quarter turns). Not synthesize's figure of the
    # one sequence the test larva holds without overlap: one sequence's piece-4 ratio has a
    # spread of 0.10 from case to case (0.84 on 2026-12-24's Zen 5 EPYC, whose 44 evaluation
    # cases averaged 1.02), a coin toss for a bar at 0.9.
    "eval.long.body_length_ratio_piece4 >= 0.9",
    "eval.long.body_length_ratio_piece4 <= 1.1",
    # issue 35: the head keeps to its guide (paper 0.0037 / 0.9956; the demo's validation
    # clips, two seeds: 0.0011-0.0037 / 0.9998)
    "path2pose.path_nmpjpe <= 0.010",
    "path2pose.path_cc >= 0.99",
)
#: Bars the issues set that the demo does not meet yet: --check prints them, they fail nothing.
GOALS = (
    "demo.wall_s <= 900",  # issue 14: 15 minutes on a 2-core CPU
    # issue 12: falls round after round (by more than a draw once the demo's world needs it)
    "pose.nmpjpe.round0 > pose.nmpjpe.round1",
    "pose.nmpjpe.round1 > pose.nmpjpe.round2",
    # issue 12: the detector's frames against as many random ones (one draw each: a goal)
    "pose.nmpjpe.round1 < refine.nmpjpe.round1.random",
    # issue 32: a world that needs refining (a share of gross errors at round 0), and rounds
    # that halve it (strictly below half: no gross errors at either end halve nothing)
    "pose.gross_rate.round0 >= 0.05",
    "pose.gross_rate.round2 < 0.5*pose.gross_rate.round0",
    # issue 15
    "synthesize.drawn10_body_length_ratio_min >= 0.9",  # issue 15: 10 pieces of a drawn path
    "synthesize.drawn10_body_length_ratio_max <= 1.1",
    # issue 31, on the real DLPose frames (`make demo` binds shared/reference when it is
    # there; without them these figures are absent and the goals say so)
    "real.found == real.frames",
    "real.mask_iou >= 0.90",
    "real.nmpjpe.round2 <= 0.015",
    "real.swap_rate.round2 == 0",
)
