"""What the vision trainers share: checkpoints, random states, mixed precision, and the chain of
refinement rounds (a model per round, each warm-started from the one before).

Checkpoints are torch.save'd dicts of tensors and plain values, read back with
weights_only=True (no pickle), written atomically, and tagged with a `format` string so a file
of another kind is a clear error. A round chain is the list of keys of the models trained so
far, one per annotation round: round r's key digests its training data, the params and round
r-1's key, so a model is reused exactly when everything it was made from is unchanged.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from contextlib import nullcontext
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.device import capped_threads, keep_freed_memory, set_torch_threads
from pipeline.errors import InputError, Waiting
from stages.formats import labels as label_table
from stages.formats.labels import ID_COLUMNS
from stages.formats.posetable import COORD_COLUMNS


def save_checkpoint(path: Path, ckpt: dict) -> None:
    """Write atomically: an interrupted write never leaves a truncated checkpoint behind."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def read_torch_file(path: str | Path, kind: str):
    """torch.load of a file, without pickle (weights_only); InputError naming the file in one
    line when it is missing or unreadable (`kind` names what it should be: "checkpoint")."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"{kind} file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt or foreign file
        # torch's messages run to many lines (the weights-only one a page on pickle): the first
        # says what failed.
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        why = lines[0]
        if why.startswith("Weights only load failed"):
            why = "it holds more than tensors and plain values (read without pickle)"
        raise InputError(path, f"not a readable {kind} file: {why}") from None


def load_checkpoint(path: str | Path, fmt: str, what: str) -> dict:
    """A checkpoint dict of format `fmt`, read without pickle; InputError naming the file when
    it is missing, unreadable or of another kind (`what` says which kind was expected)."""
    path = Path(path)
    ckpt = read_torch_file(path, "checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        found = ckpt.get("format") if isinstance(ckpt, dict) else None
        raise InputError(
            path, f"not a dlpose {what} checkpoint (format {fmt}; this file: {found or 'none'})"
        )
    return ckpt


def rng_state(device: torch.device, numpy_rng: np.random.Generator) -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": json.dumps(numpy_rng.bit_generator.state)}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device, numpy_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"])
    numpy_rng.bit_generator.state = json.loads(state["numpy"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


CPU_PRECISIONS = ("fp32", "bf16")


def check_cpu_precision(value: str, section: str) -> None:
    if value not in CPU_PRECISIONS:
        raise ValueError(f"{section}.cpu_precision must be 'fp32' or 'bf16', got {value!r}")


def cpu_bf16_native() -> bool:
    """Whether this CPU computes bfloat16 itself (AVX512-BF16 or AMX): elsewhere oneDNN emulates
    it, slower than float32. torch has no public query; these private ones are torch.cpu's
    own. Not `torch.ops.mkldnn._is_mkldnn_bf16_supported()`: it is true on any AVX-512 CPU,
    where oneDNN emulates bfloat16. On the 2-core Xeon of 2026-12-22 (AVX-512 with VNNI, no
    BF16, no AMX) it was true, and the demo's HRNet training step under bfloat16 took 1.10 s
    against 0.56 s in float32 (batch 32 at 128 x 64)."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def cpu_autocast(device: torch.device | str, cpu_precision: str):
    """bfloat16 autocast for a model run on the CPU with cpu_precision "bf16", where the CPU
    computes bfloat16 natively; a no-op otherwise (float32, or another device, whose precision
    `amp` decides). Convolutions and matmuls run on AMX / AVX512-BF16: measured on this
    machine's Xeon, a keypoint training step 1.7x and inference 2.7x faster, Mask R-CNN 1.5x
    and 2.1x, with the demo's test-larva NMPJPE 0.00747 -> 0.00747 and mask IoU 0.9333 ->
    0.9331 (the same trained models, run both ways). Weights, optimizer state and losses stay
    float32. Without native bfloat16 it runs float32 (warn_cpu_precision says so)."""
    if torch.device(device).type != "cpu" or cpu_precision != "bf16" or not cpu_bf16_native():
        return nullcontext()
    return torch.autocast(device_type="cpu", dtype=torch.bfloat16)


def warn_cpu_precision(ctx, cpu_precision: str) -> None:
    """A stage's warning where it was asked for bfloat16 on a CPU that would emulate it."""
    if torch.device(ctx.device).type == "cpu" and cpu_precision == "bf16" and not cpu_bf16_native():
        ctx.warn(
            f"{ctx.stage}.cpu_precision bf16: this CPU has no native bfloat16 (AVX512-BF16 or "
            "AMX), where it would be emulated and slower; running in float32"
        )


def autocast(device: torch.device, amp: bool, cpu_precision: str = "fp32"):
    """Mixed precision on CUDA (bfloat16 where supported, else float16) when `amp`; on the CPU
    bfloat16 when cpu_precision is "bf16" (cpu_autocast). Returns (context manager, GradScaler):
    the scaler scales losses for float16 only."""
    if device.type == "cpu":
        return cpu_autocast(device, cpu_precision), torch.amp.GradScaler("cuda", enabled=False)
    if device.type != "cuda" or not amp:
        return nullcontext(), torch.amp.GradScaler("cuda", enabled=False)
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    context = torch.autocast(device_type="cuda", dtype=dtype)
    return context, torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)


def one_cycle(optimizer: torch.optim.Optimizer, total_steps: int):
    """The learning rate of a round: a linear warm-up over its first tenth, then a cosine down
    to zero (as OneCycleLR, which fails on rounds of a few steps)."""
    warm = max(1, round(0.1 * total_steps))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return float(
            0.5 * (1.0 + np.cos(np.pi * min(1.0, (step - warm) / max(1, total_steps - warm))))
        )

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# --- the chain of refinement rounds ---------------------------------------------------------
def rows_of_round(table: pd.DataFrame, round_: int) -> pd.DataFrame:
    """The annotations a model of round `round_` learns from: of each frame, its latest
    annotation among rounds 0..round_."""
    upto = table[table["round"] <= round_]
    latest = upto.groupby(["video", "source_frame"])["round"].transform("max")
    return (
        upto[upto["round"] == latest].sort_values(["video", "source_frame"]).reset_index(drop=True)
    )


def data_digest(rows: pd.DataFrame, frames_root: Path) -> str:
    """What a round's model is made from: the labels (frame ids, points, outline; not when or
    from which file they were imported) and the bytes of their frames."""
    content = rows[[*ID_COLUMNS, *COORD_COLUMNS, "polygon"]].reset_index(drop=True)
    digest = hashlib.sha256(pd.util.hash_pandas_object(content, index=False).values.tobytes())
    for path in label_table.frame_files(rows, frames_root):
        digest.update(path.read_bytes())
    return digest.hexdigest()


def chain_keys(
    table: pd.DataFrame, params: dict, start: str, frames_root: Path
) -> list[tuple[int, str]]:
    """(round, key) of every round that has annotations, in order. `start` digests where round
    0 starts from (random weights of a seed, or a weights file)."""
    keys, previous = [], start
    for round_ in sorted({int(r) for r in table["round"]}):
        digest = hashlib.sha256()
        digest.update(previous.encode())
        digest.update(json.dumps(params, sort_keys=True, default=str).encode())
        digest.update(data_digest(rows_of_round(table, round_), frames_root).encode())
        previous = digest.hexdigest()[:16]
        keys.append((round_, previous))
    return keys


def reusable(previous_chain: list, chain: list) -> int:
    """How many leading rounds of `chain` the previous output covers: its rounds (those it
    trained; a round its model did not need is absent) are, in order, the same keys in `chain`,
    and the leading rounds end at the last of them found. A key's data includes every round
    before it, so a round the previous output left out before one it trained was left out for
    the same model and frames as now."""
    count, matched = 0, 0
    for index, new in enumerate(chain):
        if matched < len(previous_chain) and list(previous_chain[matched]) == list(new):
            matched += 1
            count = index + 1
    return count


CHECKPOINT, MODEL_FILE, HISTORY = "checkpoint.pt", "model.json", "history.csv"


def check_round_settings(params, stage: str, counts: tuple[str, ...] = ()) -> None:
    """The settings every round trainer shares, checked: `steps`, `epoch_steps`, `batch_size`
    and the names in `counts` at least 1, `refine_steps` >= 0 (0: later rounds keep round 0's
    model), `val_fraction` in (0, 1). ValueError naming `stage`.`field`."""
    if params.refine_steps < 0:
        raise ValueError(f"{stage}.refine_steps must be >= 0, got {params.refine_steps}")
    for name in ("steps", "epoch_steps", "batch_size", *counts):
        if getattr(params, name) < 1:
            raise ValueError(f"{stage}.{name} must be at least 1, got {getattr(params, name)}")
    if not 0 < params.val_fraction < 1:
        raise ValueError(f"{stage}.val_fraction must be in (0, 1), got {params.val_fraction}")


def round_file(round_: int) -> str:
    """The weights of one round's model, kept beside the last checkpoint (a baseline or a
    report may need an earlier round's model)."""
    return f"round_{int(round_):02d}.pt"


def train_rounds(
    ctx,
    *,
    artifact: str,
    table: pd.DataFrame,
    params,
    fmt: str,
    what: str,
    frames_root: Path,
    new_trainer,
    fit,
    pretrained: Path | None = None,
    needs_round=None,
) -> dict:
    """Train (or reuse) one model per annotation round into ctx.outputs[artifact].

    `params` is the stage's Params (with `steps`, `refine_steps`, `weights`, `resume` and
    `model_config()`); `new_trainer()` builds a trainer with state(), load_state(ckpt,
    model_only), reset_schedule(steps), load_weights(path) and `device`; `fit(trainer, rows,
    steps, round_, first_step, rng, history, save)` trains one round on its rows and returns the
    round's figures. Round 0 starts from random weights of the seed (or `weights`, or the
    `pretrained` weights of the pretrain stage, checked by the caller) and trains
    `steps`; each later round starts from the round before and trains `refine_steps` (0: later
    rounds keep round 0's model). `needs_round(trainer, rows)`, when given, is asked before each
    later round with the model as it stands and the frames first annotated in that round: a
    round it answers False for is not trained (the model stays, and so does the output, byte
    for byte, when no other round is trained). The
    output keeps the last round's checkpoint, model.json (the chain of the trained rounds' keys,
    figures per round) and history.csv; rounds whose key is unchanged since the previous output
    are reused, so a new round of annotations trains only itself.
    """

    out = ctx.outputs[artifact]
    plain = {k: v for k, v in asdict(params).items() if k != "resume"}
    start = f"weights:{params.weights}" if params.weights else f"seed:{ctx.seed}"
    if pretrained is not None:
        start = "pretrained:" + hashlib.sha256(Path(pretrained).read_bytes()).hexdigest()
    # the checkpoint format counts: a round trained by a model of another architecture (a
    # format's version) is trained again, not loaded into weights it does not fit
    chain = chain_keys(table, {**plain, "format": fmt}, start, frames_root)
    if params.refine_steps == 0:
        # later rounds do not retrain this model: round 0's stays, byte for byte, and so do
        # the outputs made from it (the engine sees the same content downstream)
        chain = chain[:1]
    previous = ctx.previous.get(artifact)
    done, info, trained_before = 0, {}, []
    if previous is not None and (previous / MODEL_FILE).is_file():
        info = json.loads((previous / MODEL_FILE).read_text())
        trained_before = [tuple(c) for c in info.get("chain", [])]
        done = reusable(trained_before, chain)
        if done == len(chain) and sum(tuple(c) in trained_before for c in chain) < len(
            trained_before
        ):
            # rounds were taken away since (a round's annotations deleted): the previous
            # output's checkpoint is a later round's, so the last round kept is trained again
            # (from its own seeded streams: the same model it was)
            done = max(i for i, c in enumerate(chain) if tuple(c) in trained_before)
    effective = [c for c in chain[:done] if tuple(c) in trained_before]  # the models kept
    for round_, _ in effective:  # the weights of the rounds reused
        shutil.copyfile(previous / round_file(round_), out / round_file(round_))
    kept = effective[-1][0] if effective else -1
    rounds_info = {k: v for k, v in info.get("rounds", {}).items() if int(k) <= kept}
    history: list[dict] = []
    if done and (previous / HISTORY).is_file():
        old = pd.read_csv(previous / HISTORY, float_precision="round_trip")
        history = plain_records(old[old["round"] <= kept])

    rng = np.random.default_rng([ctx.seed, 17])
    trainer = new_trainer()
    device = trainer.device
    first_step = 0
    if params.resume:
        ckpt = load_checkpoint(params.resume, fmt, what)
        check_config(ckpt, asdict(params.model_config()), params.resume)
        trainer.load_state(ckpt, model_only=False)
        set_rng_state(ckpt["rng"], device, rng)
        history, first_step = list(ckpt["history"]), int(ckpt["step"])
        done = next(i for i, c in enumerate(chain) if c[0] == ckpt["round"])
        effective = [tuple(c) for c in ckpt["chain"][:-1]]  # the rounds before the resumed one
    elif effective:  # from the last reused round's model (the previous output may hold later)
        start_from = load_checkpoint(previous / round_file(kept), fmt, what)
        trainer.load_state(start_from, model_only=True)
    elif params.weights or pretrained is not None:
        source = pretrained if pretrained is not None else params.weights
        missing = trainer.load_weights(source)
        ctx.log.info("%s: %s loaded, %d tensors stay random", ctx.stage, source, len(missing))

    def save_state(step, *, round_, upto, rng, trainer):
        ckpt = {
            "format": fmt,
            "round": round_,
            "step": step,
            "config": asdict(params.model_config()),
            "params": asdict(params),
            **trainer.state(),
            "rng": rng_state(device, rng),
            "history": history,
            "chain": [list(c) for c in upto],
        }
        save_checkpoint(out / CHECKPOINT, ckpt)
        pd.DataFrame(history).to_csv(out / HISTORY, index=False)

    trained = False  # whether this run trained a round (the trainer then holds its optimizer)
    for index in range(done, len(chain)):
        round_, key = chain[index]
        resumed = params.resume and index == done
        if index and needs_round is not None and not resumed and chain[index] not in trained_before:
            rows = rows_of_round(table, round_)
            if not needs_round(trainer, rows[rows["round"] == round_]):
                continue
        steps = params.steps if index == 0 else params.refine_steps
        if trained:
            # a later round starts from the round before's weights alone, with a new optimizer,
            # as it does when the round before is reused from an earlier output: rounds
            # trained in one run give the bytes of rounds trained one run each
            weights = trainer.state()["model"]
            trainer = new_trainer()
            trainer.load_state({"model": weights}, model_only=True)
        if not resumed:
            trainer.reset_schedule(steps)
            first_step = 0
            # each round draws from its own seeded streams, so a round trains the same whether
            # the rounds before it were trained in this run or reused from an earlier output
            rng = np.random.default_rng([ctx.seed, 17, round_])
            torch.manual_seed(
                int(np.random.SeedSequence([ctx.seed, 17, round_]).generate_state(1)[0])
            )

        effective.append(chain[index])
        trained = True

        save = partial(save_state, round_=round_, upto=list(effective), rng=rng, trainer=trainer)
        rows = rows_of_round(table, round_)
        figures = fit(trainer, rows, steps, round_, first_step, rng, history, save)
        rounds_info[str(round_)] = {"key": key, **figures}
        weights = {
            "format": fmt,
            "round": round_,
            "config": asdict(params.model_config()),
            "model": trainer.state()["model"],
        }
        save_checkpoint(out / round_file(round_), weights)
    if not trained and effective == trained_before:
        for name in (CHECKPOINT, MODEL_FILE, HISTORY):
            if (previous / name).is_file():
                shutil.copyfile(previous / name, out / name)
        ctx.log.info("%s: every round's model is up to date; reused", ctx.stage)
        return json.loads((out / MODEL_FILE).read_text())
    if not trained:
        # a later round's model was taken away (its annotations changed) and the rounds left
        # did not need training: the output is the last kept round's model, a finished round
        round_ = effective[-1][0]
        steps = params.steps if len(effective) == 1 else params.refine_steps
        save_state(steps, round_=round_, upto=effective, rng=rng, trainer=trainer)
    info = {
        "model": effective[-1][1],
        "round": effective[-1][0],
        "config": asdict(params.model_config()),
        "params": {k: v for k, v in asdict(params).items() if k != "resume"},
        "chain": [list(c) for c in effective],
        "start": start,  # what round 0 started from: seed:N, weights:FILE or pretrained:SHA256
        "rounds": rounds_info,
    }
    (out / MODEL_FILE).write_text(json.dumps(info, indent=1))
    return info


def train_annotated(
    ctx,
    *,
    artifact: str,
    fmt: str,
    what: str,
    new_trainer,
    fit_round,
    pretrained=None,
    needs_round=None,
) -> dict:
    """train_rounds on the annotation table (`labels`) and the stored frames (`frames`), each
    round fitted by fit_round(..., frames_root=, progress=), round 0 from `pretrained` weights
    when given, a later round only where `needs_round` says so (train_rounds); waits for a
    person while nothing is annotated yet."""
    keep_freed_memory()
    table = label_table.read(ctx.inputs["labels"])
    if table.empty:
        raise Waiting(
            "no annotated frame yet: annotate the exported round (dlpose annotate status shows "
            "it and the labelme command), then run again"
        )
    frames_root = ctx.inputs["frames"]
    return train_rounds(
        ctx,
        artifact=artifact,
        table=table,
        params=ctx.params,
        fmt=fmt,
        what=what,
        frames_root=frames_root,
        new_trainer=new_trainer,
        pretrained=pretrained,
        needs_round=needs_round,
        fit=partial(
            fit_round,
            frames_root=frames_root,
            progress=lambda it, desc: ctx.progress(it, desc=desc),
        ),
    )


def plain_records(table: pd.DataFrame) -> list[dict]:
    """A table's rows as dicts of plain Python values (a checkpoint holds no numpy scalars:
    torch.load(weights_only=True) refuses them), every float as it is (to_json would round
    it to 10 decimals, and a reused round's history would differ from a retrained one's)."""
    return table.to_dict(orient="records")  # pandas boxes them as Python's int and float


def check_config(ckpt: dict, wanted: dict, path) -> None:
    """InputError naming every model field in which a checkpoint differs from `wanted`."""
    diffs = []
    for name, value in wanted.items():
        stored = ckpt["config"].get(name)
        if isinstance(stored, list | tuple) and isinstance(value, list | tuple):
            stored, value = tuple(stored), tuple(value)
        if stored != value:
            diffs.append(f"{name} (checkpoint {stored!r}, requested {value!r})")
    if diffs:
        raise InputError(path, "model config does not match the checkpoint: " + "; ".join(diffs))


def use_threads() -> int:
    """Set and return torch's thread count for a training or evaluation stage: the cores the
    engine gives it, but no more than $DLPOSE_TORCH_THREADS (pipeline/device.py) when that is
    set, for the stages' own commands too."""
    threads = capped_threads(min(torch.get_num_threads(), os.cpu_count() or 1))
    set_torch_threads(threads)
    return threads
