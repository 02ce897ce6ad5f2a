"""train-baselines: the models Path2Pose is compared with, trained on the same windows.

The decoder variants (LSTM, GCN; paper Table 2) take the trained Path2Pose's sizes and
training settings from its checkpoint, with only the decoder replaced, and train as it did
(LSGAN + path loss) for `variant_epochs` (from scratch, or with `variant_warm_start` from its
encoders and discriminator); the baselines (CNN, RNN, MANN; Table 1) train with
the MSE pose loss for `epochs` at learning rate `lr`, Path2Pose's batch size and schedule.
All through the one trainer of stages/path2pose/trainer.py.

Output artifact `baselines`: one folder per model with `checkpoint.pt` and `history.csv`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

from pipeline.device import keep_freed_memory
from pipeline.stage import Context, Stage
from stages.common.training import use_threads
from stages.path2pose import baselines
from stages.path2pose.baselines import BaselineConfig
from stages.path2pose.trainer import (
    CHECKPOINT,
    config_of,
    data_summary,
    evaluate_windows,
    load_checkpoint,
    load_windows,
    train,
)
from stages.path2pose.trainer import Params as TrainParams


@dataclass(frozen=True)
class Params(BaselineConfig):
    """Which models, how long, and the baselines' sizes (BaselineConfig's fields)."""

    models: tuple[str, ...] = ("cnn", "rnn", "mann", "variant_lstm", "variant_gcn")
    epochs: int = 20000  # the baselines; the paper trains every model 20,000 epochs
    variant_epochs: int = 20000  # the decoder variants (GAN training, as Path2Pose)
    lr: float = 1e-4  # the baselines' Adam learning rate (the variants use Path2Pose's)
    # The paper trains the variants from scratch. A warm start takes the trained Path2Pose's
    # discriminator and every generator weight outside the decoder, so that a short training
    # compares decoders on equal encoders instead of measuring training length.
    variant_warm_start: bool = False

    def __post_init__(self):
        super().__post_init__()
        for name in self.models:
            if name not in baselines.MODELS or name == "path2pose":
                known = ", ".join(m for m in baselines.MODELS if m != "path2pose")
                raise ValueError(f"models: unknown model {name!r}; known: {known}")
        if len(set(self.models)) != len(self.models):
            raise ValueError(f"models must not repeat, got {self.models}")
        for name in ("epochs", "variant_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    def baseline_config(self) -> BaselineConfig:
        return BaselineConfig(**{f.name: getattr(self, f.name) for f in fields(BaselineConfig)})


def run(ctx: Context) -> None:
    p: Params = ctx.params
    keep_freed_memory()
    use_threads()
    checkpoint = Path(ctx.inputs["path2pose"]) / CHECKPOINT
    ckpt = load_checkpoint(checkpoint)
    path2pose_cfg = config_of(ckpt)
    stored = {k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["params"].items()}
    known = {f.name for f in fields(TrainParams)}
    trained = TrainParams(**{k: v for k, v in stored.items() if k in known})
    train_windows, test_windows, facts = load_windows(ctx.inputs["dataset"])
    data = data_summary(train_windows, facts, ctx.rng)
    for name in p.models:
        adversarial = baselines.is_adversarial(name)
        if adversarial:
            params = replace(trained, epochs=p.variant_epochs, resume=None)
        else:
            params = replace(trained, epochs=p.epochs, lr_g=p.lr, resume=None)
        cfg = baselines.model_config(name, path2pose_cfg, p.baseline_config())
        warm = ckpt if adversarial and p.variant_warm_start else None
        out = ctx.out / name
        out.mkdir()
        started = time.perf_counter()
        trainer, history = train(
            train_windows,
            test_windows,
            params,
            out,
            device=ctx.device,
            seed=ctx.seed,
            data=data,
            progress=lambda it, n, desc, m=name: ctx.progress(it, n, f"{m} {desc}"),
            warn=ctx.warn,
            model=name,
            model_cfg=cfg,
            warm_start=warm,
        )
        seconds = time.perf_counter() - started
        scores = evaluate_windows(trainer, test_windows, params.batch_size)
        if not math.isfinite(scores["path_nmpjpe"]):
            ctx.warn(f"{name} diverged: its path NMPJPE on the test windows is not finite")
        ctx.metric(f"baselines.{name}.path_nmpjpe", scores["path_nmpjpe"])
        ctx.log.info(
            "train-baselines: %s, %d epochs in %.1f s", name, history[-1]["epoch"], seconds
        )


STAGE = Stage(
    name="train-baselines",
    run=run,
    inputs=("dataset", "path2pose"),
    outputs=("baselines",),
    params=Params,
    scope="once",
    doc="train the comparison models (CNN, RNN, MANN; decoder variants LSTM, GCN)",
    gpu=True,
)
