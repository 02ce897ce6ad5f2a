"""Test-only registry whose declarations form a cycle: a -> b -> a."""

from pipeline.stage import Stage


def _noop(ctx):
    pass


STAGES = [
    Stage("a", _noop, inputs=("from_b",), outputs=("from_a",)),
    Stage("b", _noop, inputs=("from_a",), outputs=("from_b",)),
]
