"""stages/formats/model_record.py: a model folder's model.json and the model each round used."""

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
