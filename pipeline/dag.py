"""The stage graph, built from the stages' declarations only.

An artifact is made by exactly one stage, or bound to an external folder in the config's
`inputs:` section; a bound artifact's producer is switched off (a lab's videos replace the
simulated ones). A stage whose inputs cannot all be made is "unavailable" and says why.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from pipeline.errors import GraphError
from pipeline.stage import Stage


@dataclass(frozen=True)
class Graph:
    stages: dict[str, Stage]  # all declared stages, in topological order
    producers: dict[str, str]  # artifact -> stage that makes it
    bound: frozenset[str]  # artifacts bound to external folders
    unavailable: dict[str, str]  # stage -> why it cannot run with this config
    absent: dict[str, frozenset[str]]  # stage -> its optional inputs this config cannot make

    @property
    def order(self) -> list[str]:
        return list(self.stages)

    @property
    def active(self) -> list[str]:
        return [name for name in self.stages if name not in self.unavailable]

    def inputs_of(self, name: str) -> tuple[str, ...]:
        """The inputs stage `name` runs with: its inputs but the optional ones absent here."""
        absent = self.absent.get(name, frozenset())
        return tuple(a for a in self.stages[name].inputs if a not in absent)

    def upstream(self, name: str) -> list[str]:
        """Stages whose outputs `name` reads directly (bound artifacts have none)."""
        return [
            self.producers[a]
            for a in self.inputs_of(name)
            if a in self.producers and a not in self.bound
        ]

    def closure(self, targets: Iterable[str]) -> list[str]:
        """The targets and everything upstream of them, in topological order."""
        wanted: set[str] = set()
        todo = list(targets)
        while todo:
            name = todo.pop()
            if name not in wanted:
                wanted.add(name)
                todo.extend(self.upstream(name))
        return [name for name in self.stages if name in wanted]

    def check_names(self, names: Iterable[str]) -> None:
        for name in names:
            if name not in self.stages:
                raise GraphError(
                    f"unknown stage {name!r}; stages: {', '.join(self.stages) or 'none'}"
                )


def build_graph(stages: Iterable[Stage], bound: Iterable[str] = ()) -> Graph:
    stages = list(stages)
    bound = frozenset(bound)
    by_name: dict[str, Stage] = {}
    producers: dict[str, str] = {}
    for stage in stages:
        if stage.name in by_name:
            raise GraphError(f"two stages are named {stage.name!r}")
        by_name[stage.name] = stage
        if not stage.outputs:
            raise GraphError(f"stage {stage.name!r} declares no outputs")
        for artifact in stage.outputs:
            if artifact in producers:
                raise GraphError(
                    f"artifact {artifact!r} is made by two stages: {producers[artifact]!r} "
                    f"and {stage.name!r}"
                )
            producers[artifact] = stage.name
        unknown = [s for s in stage.reads_settings if s not in {t.config_section for t in stages}]
        if unknown:
            raise GraphError(f"stage {stage.name!r} reads the settings of no stage: {unknown[0]!r}")
        stray = [a for a in stage.optional if a not in stage.inputs]
        if stray:
            raise GraphError(f"stage {stage.name!r}: optional {stray[0]!r} is not an input of it")
        if stage.scope == "per_video" and stage.inputs and stage.inputs[0] in stage.optional:
            raise GraphError(
                f"per-video stage {stage.name!r} takes its videos from an optional input"
            )
        if stage.scope == "per_video" and not stage.inputs:
            raise GraphError(f"per-video stage {stage.name!r} needs an input to take videos from")
    unknown_bound = sorted(bound - producers.keys() - {a for s in stages for a in s.inputs})
    if unknown_bound:
        raise GraphError(f"inputs: no stage reads or makes artifact {unknown_bound[0]!r}")

    order = _topological(by_name, producers, bound)
    unavailable: dict[str, str] = {}
    absent: dict[str, frozenset[str]] = {}
    for name in order:
        stage = by_name[name]
        if any(a in bound for a in stage.outputs):
            unavailable[name] = (
                "off: its output "
                + ", ".join(a for a in stage.outputs if a in bound)
                + " is bound to an external folder (inputs:)"
            )
            continue
        missing = set()
        for artifact in stage.inputs:
            if artifact in bound:
                continue
            maker = producers.get(artifact)
            if artifact in stage.optional and (maker is None or maker in unavailable):
                missing.add(artifact)
                continue
            if maker is None:
                unavailable[name] = (
                    f"needs artifact {artifact!r}, which no stage makes; bind it to a folder "
                    f"with inputs.{artifact}=PATH"
                )
                break
            if maker in unavailable:
                unavailable[name] = f"needs {artifact!r} from {maker}, which cannot run"
                break
        if missing:
            absent[name] = frozenset(missing)
    return Graph({n: by_name[n] for n in order}, producers, bound, unavailable, absent)


def _topological(by_name: dict[str, Stage], producers: dict[str, str], bound) -> list[str]:
    """Kahn-free depth-first order with cycle reporting; declaration order breaks ties."""
    order: list[str] = []
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(name: str) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = [*path[path.index(name) :], name]
            raise GraphError("the stages form a cycle: " + " -> ".join(cycle))
        state[name] = 1
        path.append(name)
        for artifact in by_name[name].inputs:
            maker = producers.get(artifact)
            if maker is not None and artifact not in bound:
                visit(maker)
        path.pop()
        state[name] = 2
        order.append(name)

    for name in by_name:
        visit(name)
    return order


def to_text(graph: Graph) -> str:
    lines = []
    for name, stage in graph.stages.items():
        scope = " (per video)" if stage.scope == "per_video" else ""
        absent = graph.absent.get(name, frozenset())
        ins = ", ".join(
            f"{a} [external]" if a in graph.bound else f"{a} [absent]" if a in absent else a
            for a in stage.inputs
        )
        ins = ins or "-"
        lines.append(f"{name}{scope}: {ins} -> {', '.join(stage.outputs)}")
        if name in graph.unavailable:
            lines.append(f"    unavailable: {graph.unavailable[name]}")
        elif stage.doc:
            lines.append(f"    {stage.doc}")
    return "\n".join(lines)


def to_dot(graph: Graph) -> str:
    lines = ["digraph dlpose {", "  rankdir=LR;", "  node [shape=box];"]
    for name, stage in graph.stages.items():
        style = ", style=dashed" if name in graph.unavailable else ""
        shape = ", peripheries=2" if stage.scope == "per_video" else ""
        lines.append(f'  "{name}" [label="{name}"{style}{shape}];')
    for artifact in sorted(graph.bound):
        lines.append(f'  "{artifact}" [shape=folder];')
    for name in graph.stages:
        for artifact in graph.inputs_of(name):
            source = artifact if artifact in graph.bound else graph.producers.get(artifact)
            if source:
                lines.append(f'  "{source}" -> "{name}" [label="{artifact}"];')
    lines.append("}")
    return "\n".join(lines) + "\n"
