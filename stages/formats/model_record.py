"""A trained model folder's model.json (stages/common/training.py train_rounds writes it): the
model's key, its last round, and `chain`, the rounds that trained it with the key after each.

A later round whose corrections showed the model right trains nothing and is left out of the
chain (train_rounds' `needs_round`), so the model a pipeline round used is the last one trained
up to it: `used_in_round`. A model made without rounds (the classical segmenter) has no chain.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.errors import InputError

FILE_NAME = "model.json"


def read(folder: str | Path) -> dict:
    path = Path(folder) / FILE_NAME
    if not path.is_file():
        raise InputError(path, "missing (written by the stage that trains the model)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(path, f"not JSON ({error.msg} at line {error.lineno})") from None


def used_in_round(record: dict, round_: int) -> tuple[int | None, str | None]:
    """(the round whose training made the model round `round_` used, that model's key): the last
    chain entry up to `round_`; (None, the record's own key) for a model with no chain."""
    trained = [(int(r), key) for r, key in record.get("chain", []) if int(r) <= round_]
    return trained[-1] if trained else (None, record.get("model"))


def round_history(previous: dict, record: dict, round_: int, current: dict) -> dict:
    """A scoring stage's figures by round (its rounds.json): `current` (with the "model" it
    scored) as round `round_`'s, and the earlier rounds' of `previous` whose model the record
    still names for them (used_in_round); a stale one (its round retrained since) or a later
    round's (one since taken away) is dropped. Each round is scored when it is the newest; an
    earlier model is not run again."""
    kept = {
        r: h
        for r, h in previous.items()
        if int(r) < round_ and h["model"] == used_in_round(record, int(r))[1]
    }
    return {**kept, str(round_): current}
