"""Exporters: write the accepted frames of labeled sessions as training shards.

    from datasets.exporters import export, ExportOptions
    export([Path("sessions/")], "hdf5", Path("shards/"), ExportOptions(split={"train": .9, "val": .1}))

Formats register by name (`@register_exporter("name")` on a writer class whose constructor
takes `(out, objects)`; see datasets/exporters/base.py for the Writer protocol). Built-ins:
hdf5, webdataset, bop, coco, imported on first use. Every export writes `OUT/index.json`
last: the options, the source sessions and runs, the object ids, per split the rounds and
the shards (path, frames, bytes), the frames left out (rejected, below --min-quality,
unlabeled) and, with skip_bad, what was skipped and why.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from datasets.errors import SessionError
from datasets.exporters.base import (
    INDEX,
    ExportOptions,
    ExportResult,
    NoProgress,
    Progress,
    parse_split,
    run_export,
)

_BUILTIN = {
    "hdf5": "datasets.exporters.hdf5",
    "webdataset": "datasets.exporters.webdataset",
    "bop": "datasets.exporters.bop",
    "coco": "datasets.exporters.coco",
}
_REGISTRY: dict[str, type] = {}

__all__ = [
    "INDEX",
    "ExportOptions",
    "ExportResult",
    "NoProgress",
    "Progress",
    "export",
    "exporter_names",
    "get_exporter",
    "parse_split",
    "register_exporter",
]


def register_exporter(name: str):
    """Class decorator: make a shard writer available as export format `name`."""

    def wrap(cls: type) -> type:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return wrap


def exporter_names() -> list[str]:
    return sorted(set(_BUILTIN) | set(_REGISTRY))


def get_exporter(name: str) -> type:
    """The writer class of format `name`; an unknown name lists the known ones."""
    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    if name not in _REGISTRY:
        raise SessionError(
            f"unknown export format {name!r}; known formats: {', '.join(exporter_names())}"
        )
    return _REGISTRY[name]


def export(
    sessions: list[Path],
    fmt: str,
    out: Path,
    options: ExportOptions | None = None,
    progress: Progress | None = None,
) -> ExportResult:
    """Export the labeled sessions (session folders or folders of sessions) to `out`."""
    writer_cls = get_exporter(fmt)
    return run_export(
        list(sessions), Path(out), writer_cls, options or ExportOptions(), progress, fmt
    )
