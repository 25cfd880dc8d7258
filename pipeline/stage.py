"""Stage declarations.

A stage is a declaration plus functions: a name, the profile section holding its frozen params, its
upstream stages, a ``CODE_VERSION`` that is bumped when its algorithm changes, and how it runs.

Two shapes of stage exist:

* a *whole* stage implements ``run(ctx) -> summary``, writing its files into ``ctx.workdir``. It
  owns that directory across attempts: after a kill it finds what it left there (a training stage
  resumes from its checkpoints) and must overwrite or remove anything it does not reuse;
* a *per-item* stage implements ``items(ctx)`` (ordered item ids, e.g. image ids),
  ``process(ctx, item_ids) -> rows`` (writes the items' files and returns one status row per item)
  and ``finalize(ctx, rows) -> summary`` (writes the tables). The runner splits the items into
  chunks, records each finished chunk, fans chunks out to ``--workers`` processes or ``--shard I/N``
  machines, resumes a killed run where it stopped, and publishes the union.

Every stage declares its ``outputs`` (``pipeline.catalog.Output``). It writes them through
``ctx.output(name, item)`` and reads its upstream versions through the handles in ``ctx.inputs``
(``pipeline.catalog.Artifact``); the runner refuses to publish anything else.

Library code never sees a ``StageContext``: stages unpack it and call the libraries with plain
arguments.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from pipeline.catalog import Artifact, Output, check_outputs
from pipeline.config import params_to_dict


@dataclass(frozen=True)
class StageContext:
    """What a running stage may see: its params, handles on its inputs, and where its declared
    outputs go (``workdir``, the version's partial directory, reached through ``output``)."""

    stage: str
    version: str
    params: Any
    inputs: Mapping[str, Artifact]
    workdir: Path
    # Sections of other stages this one is allowed to read (declared in ``reads``), e.g. the
    # dataset root; they are part of the version id.
    extra: Mapping[str, Any] = field(default_factory=dict)
    outputs: Sequence[Output] = ()

    def output(self, name: str, item: str | None = None) -> Path:
        """The path to write a declared output to (its folder is made)."""
        for out in self.outputs:
            if out.name == name:
                path = self.workdir / out.relpath(item)
                (path if out.folder else path.parent).mkdir(parents=True, exist_ok=True)
                return path
        raise KeyError(f"stage {self.stage} declares no output {name!r} "
                       f"(declared: {', '.join(o.name for o in self.outputs) or 'none'})")


@dataclass(frozen=True)
class Stage:
    """A declared batch job.

    ``upstream`` may be a tuple or a function of the loaded config (a stage whose inputs depend on
    a parameter, e.g. ``dataset`` reads synth-data only when no real KITTI root is given).
    ``fingerprint`` returns a content fingerprint of any external input (a KITTI root, a CAD
    folder) so that the version id changes when that input does. A stage whose external input
    splits into parts that different readers need (a KITTI root's images, calib, labels) gives
    ``parts`` instead: one content fingerprint per part, all of them in its own version. A stage
    downstream that reads only some of them names them in ``reads_parts`` ({upstream: parts}): its
    version then depends on that upstream's code, params and those parts, not on the upstream's
    version, so a label edit leaves a stage that reads only images and calib as it is.
    """

    name: str
    section: str
    params_cls: type
    code_version: int
    upstream: Sequence[str] | Callable[[Any], Sequence[str]] = ()
    outputs: Sequence[Output] = ()
    reads: Sequence[str] = ()
    run: Callable[[StageContext], dict] | None = None
    items: Callable[[StageContext], list[str]] | None = None
    process: Callable[[StageContext, list[str]], list[dict]] | None = None
    finalize: Callable[[StageContext, list[dict]], dict] | None = None
    fingerprint: Callable[[Any], str | None] | None = None
    parts: Callable[[Any], dict[str, str] | None] | None = None
    reads_parts: Mapping[str, Sequence[str]] = field(default_factory=dict)
    preview: Callable[..., None] | None = None  # preview(artifact, png_path, item=, instance=)
    # Items per chunk when the profile's [chunk_size] section names none for this stage's section.
    chunk_size: int = 8
    description: str = ""
    # Params that change how the work is reported but never what it produces (e.g. val_every):
    # recorded in the manifest, left out of the version id, so changing them reuses the output.
    # A params class may list more in its ``UNVERSIONED`` class attribute.
    unversioned: Sequence[str] = ()
    # A stage's code reused under another name, as one member of a family (render-pseudo-gt-vob):
    # ``inputs_as`` maps an upstream of this stage to the name its code reads it under (its base
    # stage's upstream, render-pseudo-gt-vob's fit-shapes-vob as "fit-shapes"); ``pinned`` fixes
    # sections it reads to values of its own instead of the profile's (pseudo_gt.variant = "vob"),
    # in its version like any read.
    inputs_as: Mapping[str, str] = field(default_factory=dict)
    pinned: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        per_item = (self.items, self.process, self.finalize)
        if self.run is None and any(f is None for f in per_item):
            raise ValueError(f"stage {self.name}: give run, or all of items/process/finalize")
        if self.run is not None and any(f is not None for f in per_item):
            raise ValueError(f"stage {self.name}: run and items/process/finalize are exclusive")
        if not self.outputs:
            raise ValueError(f"stage {self.name}: declare its outputs")
        check_outputs(self.name, self.outputs)
        if not dataclasses.is_dataclass(self.params_cls):
            raise ValueError(f"stage {self.name}: params_cls must be a dataclass")
        if self.parts is not None and self.fingerprint is not None:
            raise ValueError(f"stage {self.name}: give fingerprint or parts, not both")
        if any(not names for names in self.reads_parts.values()):
            raise ValueError(f"stage {self.name}: reads_parts names an upstream without parts")
        unread = sorted(set(self.pinned) - set(self.reads))
        if unread:
            raise ValueError(f"stage {self.name}: pins sections it does not read: {unread}")
        if not callable(self.upstream) and set(self.inputs_as) - set(self.upstream):
            raise ValueError(f"stage {self.name}: inputs_as names stages not upstream of it: "
                             f"{sorted(set(self.inputs_as) - set(self.upstream))}")
        if len(set(self.inputs_as.values())) != len(self.inputs_as):
            raise ValueError(f"stage {self.name}: inputs_as gives two upstreams one name")
        if self.chunk_size < 1:
            raise ValueError(f"stage {self.name}: chunk size must be >= 1")
        unknown = set(self.unversioned) - {f.name for f in dataclasses.fields(self.params_cls)}
        if unknown:
            raise ValueError(f"stage {self.name}: unversioned names unknown params {sorted(unknown)}")

    @property
    def per_item(self) -> bool:
        return self.run is None

    def upstream_for(self, config: Any) -> tuple[str, ...]:
        up = self.upstream(config) if callable(self.upstream) else self.upstream
        return tuple(up)

    def section_value(self, section: str, config: Any) -> Any:
        """What this stage sees of a section it reads: its pinned value, else the profile's."""
        return self.pinned[section] if section in self.pinned else config[section]

    def versioned_keys(self, params: Any) -> dict:
        """The params that enter the version id: all but ``unversioned`` and the class's ``UNVERSIONED``."""
        return unversioned_removed(params, self.unversioned)


def unversioned_removed(params: Any, extra: Sequence[str] = ()) -> dict:
    """A params dataclass as a dict without the keys that never change an output."""
    skip = set(extra) | set(getattr(type(params), "UNVERSIONED", ()))
    return {k: v for k, v in params_to_dict(params).items() if k not in skip}


def check_dag(stages: Sequence[Stage], config: Any) -> list[str]:
    """Validate names and edges and return the stages in a topological order.

    Rejects duplicate names, unknown upstream names and cycles when the stages are loaded.
    """
    by_name: dict[str, Stage] = {}
    for st in stages:
        if st.name in by_name:
            raise ValueError(f"duplicate stage name {st.name!r}")
        by_name[st.name] = st
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ValueError(f"stage cycle: {' -> '.join(path + (name,))}")
        state[name] = 1
        for up in by_name[name].upstream_for(config):
            if up not in by_name:
                raise ValueError(f"stage {name!r} names unknown upstream {up!r}")
            visit(up, path + (name,))
        state[name] = 2
        order.append(name)

    for st in stages:
        visit(st.name, ())
    return order
