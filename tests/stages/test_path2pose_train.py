"""train-path2pose: the training loop, checkpoints, exact resume, the stage, bad input."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.errors import DlposeError, InputError
from pipeline.stage import Context
from stages.path2pose import train as tr
from stages.path2pose import trainer as p2p_trainer
from stages.path2pose.trainer import CHECKPOINT, HISTORY, Params, load_checkpoint, load_windows
from tests.stages.path2pose_fixtures import TINY, make_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("dataset"), frames_per_clip=120)


def tiny(**changes) -> Params:
    return Params(**{"batch_size": 8, "epochs": 2, "val_windows": 8, **TINY, **changes})


def test_tiny_overfit_run_the_path_loss_falls(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    _, history = p2p_trainer.train(train[:8], test, tiny(epochs=25, lr_g=2e-3), tmp_path, seed=0)
    path_loss = [row["g_loss_path"] for row in history]
    assert np.mean(path_loss[-3:]) < 0.5 * np.mean(path_loss[:3])
    table = pd.read_csv(tmp_path / HISTORY)
    assert list(table["epoch"]) == list(range(1, 26))
    assert {"d_loss", "g_loss_adv", "val_path_mse", "val_path_nmpjpe", "lr_g"} <= set(table)


def test_bf16_cpu_training_still_learns_the_path(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    params = tiny(epochs=25, lr_g=2e-3, cpu_precision="bf16")
    trainer, history = p2p_trainer.train(train[:8], test, params, tmp_path, seed=0)
    assert trainer.amp_dtype == torch.bfloat16
    path_loss = [row["g_loss_path"] for row in history]
    assert np.mean(path_loss[-3:]) < 0.5 * np.mean(path_loss[:3])
    assert all(p.dtype == torch.float32 for p in trainer.G.parameters())  # fp32 master weights


def test_learning_rate_follows_the_public_schedule(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    p = tiny(epochs=3, lr_decay=0.5)  # a fast decay, to see it in 3 epochs
    _, history = p2p_trainer.train(train[:8], test, p, tmp_path, seed=0)
    for row in history:
        factor = np.exp(-0.5 * (row["epoch"] - 1)) * 0.5 + 0.5
        assert row["lr_g"] == pytest.approx(1e-4 * factor)
        assert row["lr_d"] == pytest.approx(5e-4 * factor)


def test_checkpoint_holds_everything_and_loads_without_pickle(dataset, tmp_path):
    train, test, facts = load_windows(dataset)
    data = p2p_trainer.data_summary(train, facts, np.random.default_rng(0))
    p2p_trainer.train(train[:16], test, tiny(epochs=1), tmp_path, seed=0, data=data)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT)  # weights_only=True inside
    assert ckpt["epoch"] == 1
    for key in ("generator", "discriminator", "opt_g", "opt_d", "sched_g", "sched_d", "rng",
                "config", "params", "history", "data"):  # fmt: skip
        assert key in ckpt
    assert ckpt["params"]["batch_size"] == 8
    assert ckpt["data"]["scale"] == pytest.approx(facts["scale"])
    assert ckpt["data"]["init_poses"].shape[1:] == (5, 22, 2)


def test_two_epochs_equal_one_plus_resume_bit_identically(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    train = train[:24]
    straight, first, resumed = tmp_path / "straight", tmp_path / "first", tmp_path / "resumed"
    for folder in (straight, first, resumed):
        folder.mkdir()
    p2p_trainer.train(train, test, tiny(epochs=2), straight, seed=3)
    p2p_trainer.train(train, test, tiny(epochs=1), first, seed=3)
    p2p_trainer.train(train, test, tiny(epochs=2, resume=str(first / CHECKPOINT)), resumed, seed=3)
    a, b = load_checkpoint(straight / CHECKPOINT), load_checkpoint(resumed / CHECKPOINT)
    for net in ("generator", "discriminator"):
        assert a[net].keys() == b[net].keys()
        for name in a[net]:
            assert torch.equal(a[net][name], b[net][name]), f"{net}.{name}"
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    assert a["opt_g"]["state"][0]["exp_avg"].equal(b["opt_g"]["state"][0]["exp_avg"])
    assert (
        pd.read_csv(straight / HISTORY)
        .drop(columns="seconds")
        .equals(pd.read_csv(resumed / HISTORY).drop(columns="seconds"))
    )


def test_resume_with_another_model_config_names_the_fields(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    p2p_trainer.train(train[:8], test, tiny(epochs=1), tmp_path, seed=0)
    other = tiny(epochs=2, dec_widths=(8, 4), head_hidden=8, resume=str(tmp_path / CHECKPOINT))
    with pytest.raises(InputError, match=r"dec_widths \(checkpoint \(16, 8\), requested \(8, 4\)\)"
                       r"; head_hidden \(checkpoint 16, requested 8\)"):  # fmt: skip
        p2p_trainer.train(train[:8], test, other, tmp_path / "again", seed=0)


def test_resume_from_a_foreign_file_is_an_input_error(tmp_path):
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a dlpose Path2Pose checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_bad_dataset_arrays_are_input_errors(tmp_path):
    np.save(tmp_path / "train.npy", np.zeros((4, 40, 21, 2), np.float32))
    np.save(tmp_path / "test.npy", np.zeros((4, 40, 22, 2), np.float32))
    with pytest.raises(InputError, match=r"train.npy: expected windows \(n, 40, 22, 2\), got"):
        load_windows(tmp_path)
    bad = np.zeros((4, 40, 22, 2), np.float32)
    bad[0, 3, 4, 1] = np.nan
    np.save(tmp_path / "train.npy", bad)
    with pytest.raises(InputError, match="NaN"):
        load_windows(tmp_path)
    np.save(tmp_path / "train.npy", np.zeros((4, 40, 22, 2), np.float32))
    (tmp_path / "test.npy").unlink()
    with pytest.raises(InputError, match=r"test\.npy: missing"):
        load_windows(tmp_path)


def test_params_validation_names_the_field():
    with pytest.raises(ValueError, match="batch_size"):
        Params(batch_size=0)
    with pytest.raises(ValueError, match="adam_betas"):
        Params(adam_betas=(0.5, 1.5))
    with pytest.raises(ValueError, match="dec_t_kernel"):
        Params(dec_t_kernel=2)
    with pytest.raises(ValueError, match="cpu_precision must be 'fp32' or 'bf16', got 'fp16'"):
        Params(cpu_precision="fp16")
    for weight in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="path_weight must be a number >= 0"):
            Params(path_weight=weight)


def test_the_path_loss_is_the_path_nmpjpe_in_body_lengths(dataset):
    """Known answers: the loss equals the metric, and the same windows in other units (x 7)
    give the same loss; a head on its guide costs only PATH_LOSS_EPS."""
    from stages.common.skeleton import HEAD
    from stages.path2pose.metrics import path_nmpjpe

    _, test, _ = load_windows(dataset)
    real = torch.from_numpy(test[:6])
    rng = np.random.default_rng(0)
    head = real[..., HEAD, :] + torch.from_numpy(rng.normal(0, 0.01, (6, 40, 2)).astype("f4"))
    loss = p2p_trainer.path_loss(head, real)
    assert loss.item() == pytest.approx(path_nmpjpe(head.numpy(), test[:6]).mean(), rel=1e-4)
    assert p2p_trainer.path_loss(7 * head, 7 * real).item() == pytest.approx(loss.item(), rel=1e-4)
    on_guide = real[..., HEAD, :].clone().requires_grad_(True)
    exact = p2p_trainer.path_loss(on_guide, real)
    exact.backward()
    assert exact.item() == pytest.approx(p2p_trainer.PATH_LOSS_EPS)
    assert torch.isfinite(on_guide.grad).all()


def one_epoch_checkpoint(dataset: Path, folder: Path) -> Path:
    """A tiny model's checkpoint after one epoch on 8 windows, in folder (made here)."""
    train, test, _ = load_windows(dataset)
    folder.mkdir()
    p2p_trainer.train(train[:8], test, tiny(epochs=1), folder, seed=0)
    return folder / CHECKPOINT


def test_a_checkpoint_from_before_cpu_precision_resumes(dataset, tmp_path):
    """Checkpoints written before the cpu_precision field resume with its default."""
    old = one_epoch_checkpoint(dataset, tmp_path / "old")
    ckpt = load_checkpoint(old)
    del ckpt["params"]["cpu_precision"]
    torch.save(ckpt, old)
    parser = __import__("argparse").ArgumentParser()
    tr.COMMAND.configure(parser)
    args = parser.parse_args(["--dataset", str(dataset), "--out", str(tmp_path / "new"),
                              "--epochs", "2", "--resume", str(old)])  # fmt: skip
    assert tr.COMMAND.run(args) == 0
    assert load_checkpoint(tmp_path / "new" / CHECKPOINT)["params"]["cpu_precision"] == "fp32"


def test_resuming_a_checkpoint_trained_with_the_mse_path_loss_says_so(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    old = one_epoch_checkpoint(dataset, tmp_path / "old")
    ckpt = load_checkpoint(old)
    assert ckpt["path_loss"] == p2p_trainer.PATH_LOSS
    del ckpt["path_loss"]
    torch.save(ckpt, old)
    warnings = []
    params = tiny(epochs=2, resume=str(old))
    p2p_trainer.train(train[:8], test, params, tmp_path, seed=0, warn=warnings.append)
    assert warnings == [
        f"{old}: trained with the path loss as an MSE in the dataset's units (an older dlpose); "
        "it goes on with the path loss in body lengths, weighed path_weight = 1.0"
    ]
    assert load_checkpoint(tmp_path / CHECKPOINT)["path_loss"] == p2p_trainer.PATH_LOSS


def test_a_checkpoint_from_before_decoder_and_body_units_loads_with_them_named(dataset, tmp_path):
    train, test, _ = load_windows(dataset)
    p2p_trainer.train(train[:8], test, tiny(epochs=1), tmp_path, seed=0)
    ckpt = load_checkpoint(tmp_path / CHECKPOINT)
    for key in ("decoder", "body_units"):
        del ckpt["config"][key], ckpt["params"][key]
    del ckpt["model"]
    warnings = []
    G = p2p_trainer.generator_of(ckpt, "old.pt", warnings.append)
    assert G.cfg.decoder == "attn" and G.cfg.body_units is False  # as it was trained
    assert warnings == [
        "old.pt: a checkpoint from an older dlpose; its model lacks decoder = 'attn', "
        "body_units = False (taken so)"
    ]
    p2p_trainer.check_config(ckpt, tiny().model_config(), "old.pt")  # resumable: no difference
    with pytest.raises(InputError, match=r"body_units \(checkpoint False, requested True\)"):
        p2p_trainer.check_config(ckpt, tiny(body_units=True).model_config(), "old.pt")
    ckpt["config"]["attention_kind"] = "linear"
    with pytest.raises(InputError, match="model fields unknown to this dlpose: attention_kind"):
        p2p_trainer.generator_of(ckpt, "new.pt")


def test_stage_run_writes_the_artifact_and_the_path_metrics(dataset, tmp_path):
    out = tmp_path / "path2pose"
    out.mkdir()
    ctx = Context(stage="train-path2pose", params=tiny(epochs=2, batch_size=16),
                  inputs={"dataset": dataset}, outputs={"path2pose": out}, device="cpu",
                  seed=0, show_progress=False)  # fmt: skip
    tr.run(ctx)
    assert {p.name for p in out.iterdir()} == {CHECKPOINT, HISTORY}
    assert 0 < ctx.metrics["path2pose.path_nmpjpe"] < 10
    assert -1 <= ctx.metrics["path2pose.path_cc"] <= 1
    assert ctx.metrics["path2pose.epochs"] == 2
    assert tr.STAGE.inputs == ("dataset",) and tr.STAGE.outputs == ("path2pose",)


def test_command_trains_and_resumes(dataset, tmp_path):
    parser = __import__("argparse").ArgumentParser()
    tr.COMMAND.configure(parser)
    sets = [f"--set={k}={list(v) if isinstance(v, tuple) else v}" for k, v in TINY.items()]
    args = parser.parse_args(["--dataset", str(dataset), "--out", str(tmp_path / "a"),
                              "--epochs", "1", "--batch-size", "16", *sets])  # fmt: skip
    assert tr.COMMAND.run(args) == 0
    resume = str(tmp_path / "a" / CHECKPOINT)
    args = parser.parse_args(["--dataset", str(dataset), "--out", str(tmp_path / "b"),
                              "--epochs", "2", "--resume", resume])  # fmt: skip
    assert tr.COMMAND.run(args) == 0
    assert load_checkpoint(tmp_path / "b" / CHECKPOINT)["epoch"] == 2
    assert json.loads((dataset / "scale.json").read_text())["units"] == "px"


def test_validation_holds_out_whole_clips_and_scores_them(dataset, tmp_path):
    """--validation: the held-out clips' windows (unturned) are scored, none of them trains;
    --config takes a preset file's section, --set still wins over it."""
    config = tmp_path / "preset.yaml"
    config.write_text("train-path2pose:\n  lr_g: 0.002\n  path_weight: 3.0\n")
    parser = __import__("argparse").ArgumentParser()
    tr.COMMAND.configure(parser)
    sets = [f"--set={k}={list(v) if isinstance(v, tuple) else v}" for k, v in TINY.items()]
    out = tmp_path / "run"
    args = parser.parse_args(["--dataset", str(dataset), "--out", str(out), "--epochs", "1",
                              "--batch-size", "8", "--config", str(config), "--set=lr_g=0.001",
                              "--validation", "0.5", *sets])  # fmt: skip
    assert tr.COMMAND.run(args) == 0
    scores = json.loads((out / tr.VALIDATION).read_text())
    index = pd.read_csv(dataset / tr.TRAIN_INDEX)
    assert len(scores["clips"]) == 1 and scores["clips"][0] in set(index["clip"])
    held = index["clip"].isin(scores["clips"])
    assert scores["windows"] == int((held & (index["rotation_deg"] == 0)).sum())
    assert scores["path_nmpjpe"] > 0 and scores["body_length_ratio"] > 0
    params = load_checkpoint(out / CHECKPOINT)["params"]
    assert (params["lr_g"], params["path_weight"]) == (0.001, 3.0)
    train_windows, _, _ = load_windows(dataset)
    keep, val, _ = tr.validation_split(dataset, len(train_windows), 0.5, np.random.default_rng(0))
    assert not (keep & val).any() and keep.sum() == 3 * val.sum() + val.sum()


def test_validation_refuses_what_it_cannot_split(dataset, tmp_path):
    train_windows, _, _ = load_windows(dataset)
    with pytest.raises(InputError, match="leaves none to train on"):
        tr.validation_split(dataset, len(train_windows), 0.9, np.random.default_rng(0))
    with pytest.raises(InputError, match=r"train_windows\.csv: expected a clip"):
        tr.validation_split(dataset, len(train_windows) - 1, 0.5, np.random.default_rng(0))
    with pytest.raises(InputError, match=r"train_windows\.csv: missing"):
        tr.validation_split(tmp_path, 10, 0.5, np.random.default_rng(0))
    parser = __import__("argparse").ArgumentParser()
    tr.COMMAND.configure(parser)
    args = parser.parse_args(["--dataset", str(dataset), "--out", str(tmp_path / "o"),
                              "--validation", "1.5"])  # fmt: skip
    with pytest.raises(DlposeError, match=r"--validation 1\.5: expected a share in"):
        tr.COMMAND.run(args)
    assert not (tmp_path / "o").exists()


def test_gpu_check_runs_its_checks_and_refuses_a_machine_without_cuda(dataset, tmp_path):
    from stages.path2pose import gpu_check

    train, test, _ = load_windows(dataset)
    report = gpu_check.gpu_check(tiny(epochs=1), train[:16], test, tmp_path, "cpu")
    checks = report["checks"]
    assert checks.pop("autocast on the GPU") is False  # on the CPU: no AMP, so not passed
    assert all(checks.values()), checks
    assert report["passed"] is False and (tmp_path / "gpu_check.json").is_file()
    assert gpu_check.random_windows(4).shape == (4, 40, 22, 2)
    if not torch.cuda.is_available():
        parser = __import__("argparse").ArgumentParser()
        gpu_check.COMMAND.configure(parser)
        with pytest.raises(DlposeError, match="gpu-check --device cuda: needs a CUDA GPU"):
            gpu_check.COMMAND.run(parser.parse_args(["--out", str(tmp_path)]))


def test_the_quality_preset_trains_on_the_demos_data():
    """Its figures are quoted as 'trained on the demo's dataset': it is layered over the demo
    preset and sets only the Path2Pose sections, never one that makes the data."""
    import yaml

    from stages.registry import PRESETS_DIR

    quality = yaml.safe_load((PRESETS_DIR / "quality.yaml").read_text())
    assert set(quality) <= {"train-path2pose", "train-baselines", "evaluate", "synthesize"}
    assert (
        "--preset demo --config stages/presets/quality.yaml"
        in (PRESETS_DIR.parents[1] / "Makefile").read_text()
    )


def test_path_speeds_are_the_progress_not_the_head_sweeps():
    """A head that crawls along x at 0.02 per frame while sweeping 0.05 sideways every other
    frame progresses at 0.02, though it moves at about 0.1 per frame; a steady head keeps its
    speed to the window's ends (the point-reflected padding does not slow them down)."""
    t = np.arange(40)
    windows = np.zeros((2, 40, 22, 2))
    windows[:, :, :, 0] = 0.02 * t[:, None]
    windows[1, :, :, 1] = 0.05 * (t % 2)[:, None]
    raw = np.linalg.norm(np.diff(windows[1, :, 11], axis=0), axis=-1).mean()
    speeds = p2p_trainer.path_speeds(windows, fps=3.0)
    assert speeds.shape == (2, 39) and raw > 0.05
    np.testing.assert_allclose(speeds[0], 0.02, rtol=1e-9)
    np.testing.assert_allclose(speeds[1, 5:-5], 0.02, rtol=0.05)
