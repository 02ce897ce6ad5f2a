"""The Path2Pose networks: shapes, parameter counts, determinism, the grid, bad shapes."""

from dataclasses import fields

import numpy as np
import pytest
import torch
from torch.nn.utils import parametrize

from stages.common.skeleton import body_length, to_grid
from stages.path2pose.model import (
    Discriminator,
    Generator,
    Path2PoseConfig,
    TemporalConv,
    body_lengths,
    count_parameters,
    sinusoid_table,
)
from stages.path2pose.trainer import Params
from tests.stages.path2pose_fixtures import TINY, TINY_CONFIG, crawl, windows_of


def test_paper_sizes_have_the_published_parameter_counts():
    assert count_parameters(Generator()) == 1_998_290
    assert count_parameters(Discriminator()) == 1_709_953


def test_shapes_at_paper_sizes():
    G, D = Generator().eval(), Discriminator().eval()
    with torch.inference_mode():
        poses = G(torch.randn(3, 35, 2), torch.randn(3, 5, 22, 2))
        score = D(torch.randn(3, 40, 22, 2), torch.randn(3, 40, 2))
    assert poses.shape == (3, 35, 22, 2)
    assert score.shape == (3,)


def test_training_mode_batch_of_two_and_gradients_reach_every_parameter():
    G, D = Generator(TINY_CONFIG), Discriminator(TINY_CONFIG)
    init, path = torch.randn(2, 5, 22, 2), torch.randn(2, 35, 2)
    fake = G(path, init)
    D(torch.cat([init, fake], 1), torch.randn(2, 40, 2)).sum().backward()
    missing = [n for n, p in G.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_same_seed_same_networks_and_same_output():
    outputs = []
    for _ in range(2):
        torch.manual_seed(7)
        G = Generator(TINY_CONFIG)
        outputs.append(G(torch.ones(4, 35, 2), torch.ones(4, 5, 22, 2)))
    assert torch.equal(outputs[0], outputs[1])
    torch.manual_seed(8)
    assert not torch.equal(Generator(TINY_CONFIG)(torch.ones(4, 35, 2), torch.ones(4, 5, 22, 2)),
                           outputs[0])  # fmt: skip


def test_every_discriminator_conv_is_spectrally_normalized():
    convs = [m for m in Discriminator().modules() if isinstance(m, torch.nn.Conv3d)]
    assert len(convs) == 6
    assert all(parametrize.is_parametrized(m, "weight") for m in convs)


def test_discriminator_sees_poses_on_the_skeleton_grid():
    """Channel 0/1 of D's input are x/y of the keypoint at (column, row) of GRID_INDEX."""
    D = Discriminator(TINY_CONFIG)
    seen = {}
    D.net[0].register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0]))
    poses = torch.randn(1, 40, 22, 2)
    path = torch.randn(1, 40, 2)
    D(poses, path)
    x = seen["x"][0]  # (4, 40, 11, 2)
    grid = to_grid(poses[0].numpy())  # (40, 2 rows, 11, 2)
    np.testing.assert_array_equal(x[:2].permute(1, 3, 2, 0).numpy(), grid)
    np.testing.assert_array_equal(x[2:, :, 4, 1].T.numpy(), path[0].numpy())


def test_decomposed_skip_linear_equals_the_302_feature_linear():
    """The split evaluation of the decoder's first Linear is the spec's concatenated one."""
    torch.manual_seed(0)
    G = Generator(TINY_CONFIG).eval()
    cfg, seen = G.cfg, {}
    G.embed_norm.register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0]))
    G.path_encoder.register_forward_hook(lambda m, a, out: seen.setdefault("enc", out))
    G.pose_encoder.register_forward_hook(lambda m, a, out: seen.setdefault("pose", out))
    init = torch.randn(2, 5, 22, 2)
    G(torch.randn(2, 35, 2), init)
    b, t = 2, cfg.n_synth
    features = torch.cat([
        seen["enc"][:, :, None].expand(b, t, 22, -1),
        seen["pose"][:, None, None].expand(b, t, 22, -1),
        init[:, -1][:, None].expand(b, t, 22, 2),
    ], dim=-1)  # fmt: skip
    assert features.shape[-1] == cfg.enc_d_model + cfg.pose_out + 2
    torch.testing.assert_close(seen["x"].reshape(-1, cfg.dec_embed),
                               G.embed(features).reshape(-1, cfg.dec_embed))  # fmt: skip


@pytest.mark.parametrize(
    ("path", "init", "message"),
    [
        ((2, 34, 2), (2, 5, 22, 2), r"path must have shape \(B, 35, 2\), got \(2, 34, 2\)"),
        ((2, 35, 2), (2, 5, 21, 2), r"init must have shape \(B, 5, 22, 2\), got \(2, 5, 21, 2\)"),
        ((2, 35, 2), (2, 5, 44), r"init must have shape \(B, 5, 22, 2\), got \(2, 5, 44\)"),
    ],
)
def test_wrong_input_shapes_name_the_shape(path, init, message):
    with pytest.raises(ValueError, match=message):
        Generator(TINY_CONFIG)(torch.zeros(path), torch.zeros(init))


def test_discriminator_rejects_a_short_sequence():
    with pytest.raises(ValueError, match=r"poses must have shape \(B, 40, 22, 2\)"):
        Discriminator(TINY_CONFIG)(torch.zeros(1, 35, 22, 2), torch.zeros(1, 40, 2))


def test_config_rejects_bad_sizes():
    with pytest.raises(ValueError, match="dec_t_kernel"):
        Path2PoseConfig(dec_t_kernel=4)
    with pytest.raises(ValueError, match="n_init"):
        Path2PoseConfig(n_synth=30)


def test_params_carry_every_model_size_with_the_paper_default():
    params = Params()
    config_fields = {f.name for f in fields(Path2PoseConfig)} - {"n_init", "n_synth", "n_keypoints"}
    assert config_fields <= {f.name for f in fields(Params)}
    assert params.model_config() == Path2PoseConfig()


def test_sinusoid_table_known_values():
    table = sinusoid_table(3, 4)
    np.testing.assert_allclose(table[1].numpy(), [np.sin(1), np.cos(1), np.sin(0.01), np.cos(0.01)],
                               rtol=1e-6)  # fmt: skip


def test_temporal_conv_is_a_reflect_padded_conv_over_time():
    conv = TemporalConv(6, 4, 5)
    x = torch.randn(2, 35, 22, 6)
    padded = torch.nn.functional.pad(x.permute(0, 3, 1, 2), (0, 0, 2, 2), mode="reflect")
    expected = torch.nn.functional.conv2d(padded, conv.weight, conv.bias).permute(0, 2, 3, 1)
    torch.testing.assert_close(conv(x), expected)


def test_discriminator_2d_evaluation_is_its_3d_conv_stack():
    """D evaluates its later Conv3d layers as Conv2d: the same as the plain Sequential."""
    torch.manual_seed(0)
    D = Discriminator().eval()  # eval: the spectral norm uses its stored estimate, no iteration
    poses, path = torch.randn(2, 40, 22, 2), torch.randn(2, 40, 2)
    seen = {}
    D.net[0].register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0]))
    with torch.no_grad():
        score = D(poses, path)
        expected = D.net(seen["x"]).reshape(-1)
    torch.testing.assert_close(score, expected, rtol=1e-5, atol=1e-6)


def crawl_windows(seed: int) -> torch.Tensor:
    """Two 40-frame windows of a crawling larva (float32)."""
    rng = np.random.default_rng(seed)
    return torch.from_numpy(windows_of(crawl(60, rng))[:2].astype(np.float32))


def test_body_units_make_the_generator_scale_equivariant():
    """In body units the model sees every larva at length 1: a larva twice as long, on a path
    twice as long, gets exactly twice the poses (same noise)."""
    torch.manual_seed(0)
    G = Generator(Path2PoseConfig(**{**TINY, "body_units": True})).eval()
    window = crawl_windows(seed=0)
    path, init = window[:, 5:, 11], window[:, :5]
    torch.manual_seed(1)
    once = G(path, init)
    torch.manual_seed(1)
    twice = G(2 * path, 2 * init)
    torch.testing.assert_close(twice, 2 * once, rtol=1e-5, atol=1e-5)
    # An explicit unit replaces the initial poses' own body length.
    length = body_lengths(init).mean(dim=1)
    torch.manual_seed(1)
    torch.testing.assert_close(G(path, init, unit=length), once)
    assert torch.allclose(
        body_lengths(init[:, 0]), torch.from_numpy(body_length(init[:, 0].numpy()))
    )


def turned_by(x: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = np.cos(angle), np.sin(angle)
    return x @ torch.tensor([[c, s], [-s, c]], dtype=x.dtype)  # rows turned by +angle


def test_body_frame_makes_generator_and_critic_rotation_equivariant():
    """In the body's frame a window turned by any angle (and scaled, with body units) gives the
    same poses turned back and the same score: the model need not learn each heading."""
    cfg = Path2PoseConfig(**{**TINY, "body_units": True, "body_frame": True})
    torch.manual_seed(0)
    G, D = Generator(cfg).eval(), Discriminator(cfg).eval()  # eval: no power iteration
    window = crawl_windows(seed=0)
    path, init = window[:, 5:, 11], window[:, :5]
    torch.manual_seed(1)
    once = G(path, init)
    torch.manual_seed(1)
    other = G(turned_by(1.5 * path, 2.0), turned_by(1.5 * init, 2.0))
    torch.testing.assert_close(other, turned_by(1.5 * once, 2.0), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(
        D(turned_by(1.5 * window, 2.0), turned_by(1.5 * window[:, :, 11], 2.0)),
        D(window, window[:, :, 11]),
        rtol=1e-4,
        atol=1e-5,
    )
    # Without body_frame the generator is not equivariant (the paper's model, one frame).
    plain = Generator(Path2PoseConfig(**{**TINY, "body_units": True})).eval()
    plain.load_state_dict(G.state_dict())
    torch.manual_seed(1)
    turned = plain(turned_by(path, 2.0), turned_by(init, 2.0))
    torch.manual_seed(1)
    assert not torch.allclose(turned, turned_by(plain(path, init), 2.0), atol=1e-3)


def test_critic_in_body_units_sees_a_too_long_body():
    """With body units the critic judges the window against its initial poses' length: the same
    window with its synthesized frames 10 % too long scores differently, and a whole window
    scaled (another larva) scores the same."""
    cfg = Path2PoseConfig(**{**TINY, "body_units": True})
    torch.manual_seed(0)
    D = Discriminator(cfg).eval()
    window = crawl_windows(seed=1)
    path = window[:, :, 11]
    torch.testing.assert_close(D(1.2 * window, 1.2 * path), D(window, path), rtol=1e-4, atol=1e-5)
    head = window[:, 5:, 11:12]
    longer = torch.cat([window[:, :5], head + 1.1 * (window[:, 5:] - head)], dim=1)
    assert not torch.allclose(D(longer, path), D(window, path), atol=1e-4)


def test_path_anchor_puts_the_output_on_the_guide():
    """With path_anchor the output head gives keypoints relative to each frame's guide point:
    a head that outputs zeros puts every keypoint of every frame on the guide, in any frame."""
    cfg = Path2PoseConfig(**{**TINY, "body_units": True, "body_frame": True, "path_anchor": True})
    G = Generator(cfg).eval()
    torch.nn.init.zeros_(G.head[-1].weight)
    torch.nn.init.zeros_(G.head[-1].bias)
    window = torch.from_numpy(
        windows_of(crawl(60, np.random.default_rng(2)))[:2].astype(np.float32)
    )
    path = window[:, 5:, 11]
    out = G(path, window[:, :5])
    torch.testing.assert_close(out, path[:, :, None].expand_as(out), rtol=1e-5, atol=1e-6)
