"""The bench beside the public Path2Pose code: finding and loading it, and saying so without it."""

import logging
import sys

from stages.bench import public_path2pose as bench

#: A stand-in with the public code's layout and its way of importing (top-level `models.` and,
#: inside models/, bare module names), so the loader's path handling is tested without it.
FILES = {
    "models/__init__.py": "",
    "models/attention.py": "class Encoder:\n    pass\n",
    "models/generator_attn_cn.py": (
        "from models.attention import Encoder\n\nclass Gen_attn_cn(Encoder):\n    pass\n"
    ),
    "models/discriminator.py": "from attention import Encoder\n\nclass Disc_cnn_40(Encoder):\n"
    "    pass\n",
}


def make_public(folder):
    root = folder / "code" / "path2pose"
    for name, text in FILES.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_the_public_code_is_found_in_a_clone_or_its_own_folder(tmp_path):
    root = make_public(tmp_path)
    assert bench.public_root(tmp_path) == root
    assert bench.public_root(root) == root
    assert bench.public_root(root / "models") is None


def test_loading_leaves_nothing_of_it_importable(tmp_path):
    root = make_public(tmp_path)
    path_before = list(sys.path)
    gen, disc = bench.load_public(root)
    assert (gen.__name__, disc.__name__) == ("Gen_attn_cn", "Disc_cnn_40")
    assert sys.path == path_before
    assert not {"models", "models.attention", "attention"} & set(sys.modules)


def test_without_the_public_code_the_bench_says_so_and_records_nothing(
    tmp_path, monkeypatch, caplog
):
    monkeypatch.delenv(bench.ENV, raising=False)
    with caplog.at_level(logging.INFO, logger="dlpose"):
        assert bench.benchmark() == {}
    assert "P2P_PUBLIC is not set" in caplog.text
    monkeypatch.setenv(bench.ENV, str(tmp_path))
    with caplog.at_level(logging.INFO, logger="dlpose"):
        assert bench.benchmark() == {}
    assert f"P2P_PUBLIC={tmp_path} holds no models/generator_attn_cn.py" in caplog.text


def test_the_floor_counts_a_matmul_s_flops():
    import torch

    a, b = torch.ones(2, 3), torch.ones(3, 4)
    assert bench.counted_flops(lambda: a @ b) == 2 * 2 * 3 * 4
    gemm, flops = bench.matmul_timer()
    assert flops == bench.counted_flops(gemm) == 2 * bench.GEMM_SIZE**3


def test_alternated_medians_run_each_function_in_turns_after_a_warm_up():
    calls = []
    medians = bench.alternated_medians([lambda: calls.append("a"), lambda: calls.append("b")], 3)
    assert calls == ["a", "b"] * 4
    assert len(medians) == 2 and all(m >= 0 for m in medians)
