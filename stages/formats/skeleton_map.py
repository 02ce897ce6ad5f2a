"""A skeleton map: which node of another tool's skeleton is which of dlpose's 22 keypoints.

A small YAML file, one line per keypoint the other skeleton has, dlpose's keypoint name first
(annotations/labels.txt lists them) and the other file's node name second:

    tail: Tail
    head: Head
    side_a_05: LeftMid

A keypoint the map leaves out is hidden in every imported frame; a node it leaves out is not
imported. With no map, the other skeleton's nodes must carry dlpose's own names.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import InputError
from stages.common.skeleton import KEYPOINT_NAMES

EXAMPLE = "tail: <node>\nside_a_01: <node>\n...\nhead: <node>"


class _UniqueKeys(yaml.SafeLoader):
    """A YAML loader that refuses a key given twice (PyYAML keeps the last one silently)."""


def _mapping(loader: _UniqueKeys, node: yaml.MappingNode):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"keypoint {key!r} is mapped twice", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeys.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)


def read(path: Path) -> dict[str, str]:
    """keypoint -> node of a map file; InputError naming the file and the bad entry."""
    path = Path(path)
    try:
        raw = yaml.load(path.read_text(encoding="utf-8-sig"), Loader=_UniqueKeys)
    except OSError as exc:
        raise InputError(path, f"cannot read the skeleton map: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not a skeleton map: {exc}") from None
    if not isinstance(raw, dict) or not raw:
        raise InputError(path, f"a skeleton map is lines 'keypoint: node', such as\n{EXAMPLE}")
    mapping = {}
    for keypoint, node in raw.items():
        if keypoint not in KEYPOINT_NAMES:
            raise InputError(
                path,
                f"{keypoint!r} is not one of dlpose's keypoints ({', '.join(KEYPOINT_NAMES)})",
            )
        if not isinstance(node, str) or not node:
            raise InputError(path, f"keypoint {keypoint!r}: the node must be a name, got {node!r}")
        mapping[str(keypoint)] = node
    nodes = list(mapping.values())
    twice = sorted({n for n in nodes if nodes.count(n) > 1})
    if twice:
        which = [k for k, n in mapping.items() if n == twice[0]]
        raise InputError(path, f"node {twice[0]!r} is mapped twice (to {', '.join(which)})")
    return mapping


def indices(nodes: list[str], mapping: dict[str, str] | None, label_file: Path) -> np.ndarray:
    """(22,) index into `nodes` of each keypoint, -1 where the map leaves it hidden.
    `mapping` None: the nodes must be dlpose's own names. InputError naming the label file."""
    if mapping is None:
        if set(KEYPOINT_NAMES) <= set(nodes):
            return np.array([nodes.index(k) for k in KEYPOINT_NAMES])
        raise InputError(
            label_file,
            f"its skeleton's nodes ({', '.join(nodes)}) are not dlpose's keypoints: give "
            f"--skeleton-map MAP.yaml, lines 'keypoint: node' such as\n{EXAMPLE}\n"
            f"(dlpose's keypoints: {', '.join(KEYPOINT_NAMES)})",
        )
    unknown = [n for n in mapping.values() if n not in nodes]
    if unknown:
        raise InputError(
            label_file,
            f"the skeleton map names node {unknown[0]!r}, which its skeleton does not have "
            f"(its nodes: {', '.join(nodes)})",
        )
    return np.array([nodes.index(mapping[k]) if k in mapping else -1 for k in KEYPOINT_NAMES])
