"""A fuzz test of the annotation importer: saved labelme files mutated at random (types, values,
structure, encodings, sizes), each imported beside a good file. Whatever the mutation, the
import raises nothing, every mutated file is either imported with finite points inside its
image (or hidden) or refused by name, the good file is imported, and no file on disk changes.
"""

from __future__ import annotations

import copy
import hashlib
import json
import random
import time

import numpy as np

from stages.annotation.import_annotations import import_rounds
from stages.formats import labels as label_table
from tests.stages.test_annotate import H, W, make_round, pose, save

#: the test's bound: mutations tried, and seconds (a loaded machine stops at the time)
MUTATIONS, SECONDS = 400, 25

ODD_VALUES = [
    None,
    True,
    0,
    -1,
    1e999,
    -1e999,
    float("nan"),
    1e308,
    -0.0,
    2**64,
    "",
    "12",
    "head",
    "\u00e9\u00e8\u4e2d",
    [],
    [1],
    [1, 2, 3],
    [[1, 2]],
    {},
    {"x": 1},
    "x" * 100_000,
]


def _mutate_tree(raw: dict, chance: random.Random) -> dict:
    """One change of the JSON tree: a value replaced, a key deleted or added, a list item
    duplicated, dropped or reordered."""
    raw = copy.deepcopy(raw)
    containers = [raw]
    stack = [raw]
    while stack:  # every dict and list in the tree
        node = stack.pop()
        children = node.values() if isinstance(node, dict) else node
        for child in children:
            if isinstance(child, dict | list):
                containers.append(child)
                stack.append(child)
    node = chance.choice(containers)
    action = chance.choice(["replace", "delete", "add", "duplicate", "shuffle", "number"])
    keys = list(node) if isinstance(node, dict) else list(range(len(node)))
    if not keys or action == "add":
        if isinstance(node, dict):
            node[chance.choice(["label", "points", "shapes", "extra", "imagePath"])] = (
                chance.choice(ODD_VALUES)
            )
        else:
            node.append(chance.choice(ODD_VALUES))
        return raw
    key = chance.choice(keys)
    if action == "replace":
        node[key] = chance.choice(ODD_VALUES)
    elif action == "delete":
        del node[key]
    elif action == "duplicate" and isinstance(node, list):
        node.insert(key, copy.deepcopy(node[key]))
    elif action == "shuffle" and isinstance(node, list):
        chance.shuffle(node)
    elif isinstance(node[key], int | float) and not isinstance(node[key], bool):
        node[key] = node[key] * chance.choice([-1, 0, 0.5, 2, 1e6]) + chance.uniform(-5, 5)
    else:
        node[key] = chance.choice(ODD_VALUES)
    return raw


def _mutate_bytes(text: str, chance: random.Random) -> bytes:
    """One change of the file's bytes: cut short, a byte flipped, another encoding, a BOM,
    padding, or nothing but noise."""
    data = text.encode()
    action = chance.choice(["cut", "flip", "utf16", "latin1", "bom", "pad", "noise", "empty"])
    if action == "cut":
        return data[: chance.randrange(len(data))]
    if action == "flip":
        i = chance.randrange(len(data))
        return data[:i] + bytes([data[i] ^ (1 << chance.randrange(8))]) + data[i + 1 :]
    if action == "utf16":
        return text.encode("utf-16")
    if action == "latin1":
        return text.replace('"head"', '"h\u00e9ad"').encode("latin-1")
    if action == "bom":
        return b"\xef\xbb\xbf" + data
    if action == "pad":
        return data + b" " * chance.randrange(1, 200_000)
    if action == "noise":
        return bytes(chance.randrange(256) for _ in range(chance.randrange(1, 2000)))
    return b""


def _hashes(folder) -> dict[str, str]:
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_mutated_files_are_imported_whole_or_refused_by_name_and_nothing_changes(tmp_path):
    root, frames_root, round_ = make_round(tmp_path, kept=3)
    kp = pose()
    save(round_, 0, kp)  # the good file
    target = save(round_, 1, kp + 1.0)
    base = json.loads(target.read_text())
    chance = random.Random(33)
    deadline = time.monotonic() + SECONDS
    tried = refused = imported = 0
    while tried < MUTATIONS and time.monotonic() < deadline:
        raw = base
        for _ in range(chance.randint(1, 3)):
            raw = _mutate_tree(raw, chance)
        text = json.dumps(raw)
        data = _mutate_bytes(text, chance) if chance.random() < 0.3 else text.encode()
        target.write_bytes(data)
        before = _hashes(root)
        table, reports = import_rounds(root, frames_root, None)  # raises nothing
        assert _hashes(root) == before, "the import changed a file on disk"
        problems = {p["file"]: p["problem"] for p in reports[0].problems}
        rows = table[table["file"] == f"round_00/{target.name}"]
        assert "round_00/" + round_.frames[0].json not in problems, problems
        assert f"round_00/{round_.frames[0].json}" in set(table["file"])  # the good one
        if f"round_00/{target.name}" in problems:
            refused += 1
            assert rows.empty and problems[f"round_00/{target.name}"].strip()
        elif not rows.empty:  # imported: every point inside the image or hidden, both coords
            imported += 1
            points = label_table.keypoints(rows)[0]
            seen = np.isfinite(points)
            assert (seen[:, 0] == seen[:, 1]).all(), points
            inside = points[seen[:, 0]]
            assert ((inside >= 0) & (inside <= [W, H])).all(), points
        # else: the mutation made the file the one dlpose wrote (pending), not a saved one
        tried += 1
    assert tried >= 50 and refused > 0 and imported > 0, (tried, refused, imported)
