"""InferenceGenerator: the same function as Generator.eval(), in fp32 exactly, in bf16 nearly."""

import pytest
import torch

from stages.path2pose.inference import InferenceGenerator
from stages.path2pose.long_sequences import synthesize_long
from stages.path2pose.model import Generator, Path2PoseConfig
from tests.stages.path2pose_fixtures import TINY, TINY_CONFIG

#: Widths at which the Mix shortcut (2 + 16 + 2 -> 20) and the first decoder block's residual
#: (32 -> 32) are identities, the other branch of the folding.
IDENTITY_CONFIG = Path2PoseConfig(**{**TINY, "mix_out": 20, "dec_widths": (32, 8)})


def trained_looking(cfg: Path2PoseConfig, seed: int = 0) -> Generator:
    """A generator whose BatchNorms have non-trivial affine weights and running statistics."""
    torch.manual_seed(seed)
    G = Generator(cfg)
    with torch.no_grad():
        for module in G.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.3, 0.3)
        for _ in range(3):  # running statistics from a few training-mode batches
            G(torch.randn(8, 35, 2) * 0.3, torch.randn(8, 5, 22, 2) * 0.3)
    return G.eval()


def outputs(G, seed: int, batch: int = 3) -> torch.Tensor:
    torch.manual_seed(seed)
    path, init = torch.randn(batch, 35, 2) * 0.2, torch.randn(batch, 5, 22, 2) * 0.2
    with torch.inference_mode():
        return G(path, init)  # draws its noise after the inputs: the same noise for G and fast


@pytest.mark.parametrize("cfg", [TINY_CONFIG, IDENTITY_CONFIG, Path2PoseConfig()],
                         ids=["tiny", "identity-shortcuts", "paper"])  # fmt: skip
def test_fp32_inference_path_is_the_eval_generator(cfg):
    G = trained_looking(cfg)
    fast = InferenceGenerator(G)
    expected = outputs(G, seed=1)
    torch.testing.assert_close(outputs(fast, seed=1), expected, rtol=0, atol=1e-5)
    assert not torch.equal(outputs(fast, seed=2), expected)  # the noise still matters


def test_bf16_inference_path_is_close_to_fp32():
    G = trained_looking(Path2PoseConfig())
    expected = outputs(G, seed=1)
    got = outputs(InferenceGenerator(G, torch.bfloat16), seed=1)
    assert got.dtype == torch.float32
    error = (got - expected).abs().max().item()
    assert 0 < error < 0.03 * expected.abs().max().item()


def test_inference_path_runs_the_recursion_like_the_generator():
    G = trained_looking(TINY_CONFIG)
    fast = InferenceGenerator(G)
    init = torch.randn(2, 5, 22, 2) * 0.2
    path = torch.cumsum(torch.full((2, 105, 2), 0.02), dim=1)
    torch.manual_seed(3)
    expected = synthesize_long(G, init, path)
    torch.manual_seed(3)
    torch.testing.assert_close(synthesize_long(fast, init, path), expected, rtol=0, atol=1e-5)


def test_inference_path_is_a_copy_and_checks_shapes():
    G = trained_looking(TINY_CONFIG)
    fast = InferenceGenerator(G)
    before = outputs(fast, seed=1)
    with torch.no_grad():
        G.head[-1].bias.add_(1.0)
    torch.testing.assert_close(outputs(fast, seed=1), before, rtol=0, atol=0)
    assert not any(p.requires_grad for p in fast.parameters())
    state = torch.get_rng_state()
    InferenceGenerator(G)
    assert torch.equal(torch.get_rng_state(), state)  # building it draws no random numbers
    with pytest.raises(ValueError, match=r"init must have shape \(B, 5, 22, 2\)"):
        fast(torch.zeros(1, 35, 2), torch.zeros(1, 4, 22, 2))


@pytest.mark.parametrize(
    "flags",
    [{"body_units": True}, {"body_units": True, "body_frame": True, "path_anchor": True}],
)
def test_fast_path_in_body_units_is_the_eval_generator(flags):
    G = trained_looking(Path2PoseConfig(**{**TINY, **flags}))
    fast = InferenceGenerator(G)
    torch.testing.assert_close(outputs(fast, seed=3), outputs(G, seed=3), rtol=1e-4, atol=1e-5)
