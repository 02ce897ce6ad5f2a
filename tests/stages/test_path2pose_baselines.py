"""The comparison models: baselines and decoder variants on Path2Pose's interface and trainer."""

import numpy as np
import pytest
import torch

from pipeline.stage import Context
from stages.common.skeleton import joint_angles, segment_lengths
from stages.path2pose import baselines as bl
from stages.path2pose import train_baselines as tb
from stages.path2pose import trainer as tr
from stages.path2pose.inference import InferenceGenerator, inference_model
from stages.path2pose.model import Generator, Path2PoseConfig, skeleton_adjacency
from tests.stages.path2pose_fixtures import TINY, TINY_CONFIG, crawl, make_dataset, windows_of

SMALL = bl.BaselineConfig(hidden=16, layers=1, experts=2, gate_hidden=8)


@pytest.mark.parametrize("name", bl.MODELS)
def test_every_model_maps_path_and_init_to_poses_and_learns(name):
    torch.manual_seed(0)
    G = bl.build(name, bl.model_config(name, TINY_CONFIG, SMALL))
    if name == "mann":  # its gating features are fitted on training frames first
        G.fit(windows_of(crawl(60, np.random.default_rng(0))))
    path, init = torch.randn(4, 35, 2) * 0.1, torch.randn(4, 5, 22, 2) * 0.1
    out = G(path, init)
    assert out.shape == (4, 35, 22, 2)
    out.square().mean().backward()
    missing = [n for n, p in G.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert not missing, missing
    with pytest.raises(ValueError, match="path must have shape"):
        G(path[:, :30], init)


def test_variants_keep_every_size_but_the_decoder():
    cfg = bl.model_config("variant_gcn", TINY_CONFIG, SMALL)
    assert cfg.decoder == "gcn" and cfg.enc_d_model == TINY_CONFIG.enc_d_model
    assert bl.model_config("variant_lstm", TINY_CONFIG, SMALL).decoder == "lstm"
    assert bl.model_config("cnn", TINY_CONFIG, SMALL) is SMALL
    assert bl.is_adversarial("variant_lstm") and not bl.is_adversarial("mann")
    with pytest.raises(ValueError, match="unknown model 'gan'"):
        bl.build("gan", SMALL)
    with pytest.raises(ValueError, match="decoder must be attn, gcn or lstm"):
        Path2PoseConfig(decoder="rnn")


def test_the_gcn_adjacency_is_the_normalized_skeleton_graph():
    a = skeleton_adjacency(22)
    assert torch.allclose(a, a.T)
    # Node 5: itself, contour neighbours 4 and 6, and 17 across the body (22 - 5).
    assert set(torch.nonzero(a[5]).flatten().tolist()) == {4, 5, 6, 17}
    # The tail and the head have no partner across: self and two neighbours only.
    assert set(torch.nonzero(a[0]).flatten().tolist()) == {21, 0, 1}
    eigenvalues = torch.linalg.eigvalsh(a)
    assert eigenvalues.max() == pytest.approx(1.0, abs=1e-5)  # D^-1/2 (A + I) D^-1/2


def test_only_the_attention_decoder_has_the_folded_inference_path():
    G = Generator(Path2PoseConfig(**{**TINY, "decoder": "gcn"})).eval()
    with pytest.raises(ValueError, match="folds the AttnCnNet decoder"):
        InferenceGenerator(G)
    fast = inference_model(G)
    assert fast is not G and not fast.training
    torch.manual_seed(0)
    a = fast(torch.zeros(1, 35, 2), torch.zeros(1, 5, 22, 2))
    torch.manual_seed(0)
    assert torch.equal(a, G(torch.zeros(1, 35, 2), torch.zeros(1, 5, 22, 2)))


def test_mann_gating_reads_eigenwave_1_and_eigenbody_1():
    rng = np.random.default_rng(0)
    windows = np.concatenate([windows_of(crawl(100, rng)) for _ in range(2)]).astype(np.float32)
    G = bl.build("mann", SMALL)
    G.fit(windows)
    assert G.wave_axis.abs().sum() > 0 and G.body_axis.abs().sum() > 0
    waves, angles = bl.shape_features(torch.from_numpy(windows[:3]))
    lengths = segment_lengths(windows[:3])
    assert np.allclose(waves.numpy(), lengths / lengths.sum(-1, keepdims=True), atol=1e-5)
    assert np.allclose(angles.numpy(), joint_angles(windows[:3]), atol=1e-5)


def test_baselines_train_with_the_mse_pose_loss(tmp_path):
    dataset = make_dataset(tmp_path / "dataset", frames_per_clip=100)
    train, test, _ = tr.load_windows(dataset)
    params = tr.Params(batch_size=8, epochs=15, val_windows=4, lr_g=3e-3, **TINY)
    trainer, history = tr.train(train[:16], test, params, tmp_path, model="rnn", model_cfg=SMALL)
    assert trainer.D is None
    losses = [row["g_loss_adv"] for row in history]  # the MSE pose loss for a baseline
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])
    ckpt = tr.load_checkpoint(tmp_path / tr.CHECKPOINT)
    assert ckpt["model"] == "rnn" and "discriminator" not in ckpt
    G = tr.generator_of(ckpt)
    assert isinstance(G, bl.RNNBaseline) and not G.training


def test_the_stage_trains_each_model_from_the_path2pose_checkpoint(tmp_path):
    dataset = make_dataset(tmp_path / "dataset", frames_per_clip=100)
    (tmp_path / "path2pose").mkdir()
    train, test, _ = tr.load_windows(dataset)
    params = tr.Params(batch_size=8, epochs=1, val_windows=4, **TINY)
    tr.train(train[:16], test, params, tmp_path / "path2pose")
    out = tmp_path / "baselines"
    out.mkdir()
    p = tb.Params(
        models=("mann", "variant_gcn"),
        epochs=2,
        variant_epochs=1,
        hidden=16,
        layers=1,
        experts=2,
        gate_hidden=8,
    )
    ctx = Context(
        stage="train-baselines",
        params=p,
        inputs={"dataset": dataset, "path2pose": tmp_path / "path2pose"},
        outputs={"baselines": out},
        device="cpu",
        seed=0,
        show_progress=False,
    )
    tb.run(ctx)
    gcn = tr.load_checkpoint(out / "variant_gcn" / tr.CHECKPOINT)
    assert gcn["epoch"] == 1 and gcn["config"]["decoder"] == "gcn"
    assert gcn["config"]["enc_d_model"] == TINY["enc_d_model"]  # Path2Pose's sizes
    assert tr.load_checkpoint(out / "mann" / tr.CHECKPOINT)["epoch"] == 2
    assert set(ctx.metrics) >= {"baselines.mann.path_nmpjpe", "baselines.variant_gcn.path_nmpjpe"}
    with pytest.raises(ValueError, match="models: unknown model 'path2pose'"):
        tb.Params(models=("path2pose",))
