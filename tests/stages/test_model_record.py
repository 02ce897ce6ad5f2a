"""stages/formats/model_record.py: a model folder's model.json, the model each round used, and
the rounds' figures kept while their model is still the chain's."""

import json

import pytest

from pipeline.errors import InputError
from stages.formats import model_record

# trained in rounds 0 and 2; round 1's corrections showed round 0's model right
RECORD = {"model": "c", "round": 2, "chain": [[0, "a"], [2, "c"]]}


@pytest.mark.parametrize(
    ("round_", "used"), [(0, (0, "a")), (1, (0, "a")), (2, (2, "c")), (5, (2, "c"))]
)
def test_a_round_uses_the_model_last_trained_up_to_it(round_, used):
    assert model_record.used_in_round(RECORD, round_) == used


def test_a_model_without_rounds_is_its_own_for_every_round():
    classical = {"method": "classical", "model": "classical"}
    assert model_record.used_in_round(classical, 0) == (None, "classical")
    assert model_record.used_in_round(classical, 3) == (None, "classical")


def test_read_gives_the_record_and_names_a_missing_or_broken_file(tmp_path):
    (tmp_path / "model.json").write_text(json.dumps(RECORD))
    assert model_record.read(tmp_path) == RECORD
    (tmp_path / "model.json").write_text('{"model": ')
    with pytest.raises(InputError, match=r"model\.json.*not JSON"):
        model_record.read(tmp_path)
    with pytest.raises(InputError, match=r"empty[/\\]model\.json.*missing"):
        model_record.read(tmp_path / "empty")


def figures(model: str, iou: float) -> dict:
    return {"model": model, "mask_iou": iou}


def test_earlier_rounds_are_kept_while_the_chain_names_their_segmenter():
    # rounds 0 and 1 used round 0's segmenter; round 2's corrections retrained it
    segmenter = {"model": "b", "chain": [[0, "a"], [2, "b"]]}
    previous = {"0": figures("a", 0.70), "1": figures("a", 0.70)}
    history = model_record.round_history(previous, segmenter, 2, figures("b", 0.90))
    assert history == {"0": figures("a", 0.70), "1": figures("a", 0.70), "2": figures("b", 0.90)}


def test_a_retrained_earlier_round_or_a_removed_later_one_drops_its_figures():
    # round 0's annotations changed: its segmenter is another, so its old figures are stale
    segmenter = {"model": "a2", "chain": [[0, "a2"]]}
    previous = {"0": figures("a", 0.70), "1": figures("a", 0.72), "2": figures("b", 0.90)}
    history = model_record.round_history(previous, segmenter, 1, figures("a2", 0.8))
    assert history == {"1": figures("a2", 0.8)}
    # the same segmenter, but round 2 taken away: rounds past the current one are dropped
    segmenter = {"model": "a", "chain": [[0, "a"]]}
    history = model_record.round_history(previous, segmenter, 1, figures("a", 0.72))
    assert history == {"0": figures("a", 0.70), "1": figures("a", 0.72)}
