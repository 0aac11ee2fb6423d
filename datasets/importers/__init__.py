"""Importers: turn other archives into robolabel sessions, registered by format name.

    from datasets.importers import import_archive, importer_names
    import_archive("apc2016", Path("scene-0000"), Path("sessions/apc-0000"))

An importer is a class with a `name`, a one-line `description`, `detect(src) -> bool`
(whether a path looks like its format, without reading much) and
`run(src, out, **options) -> Path` (the written session folder). Built-in importers live in
their own modules and are imported on first use; a plug-in registers itself with
`@register_importer("name")` on its class.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

from datasets.errors import SessionError

_BUILTIN = {
    "apc2016": "datasets.importers.apc2016",
    "images": "datasets.importers.images",
}
_REGISTRY: dict[str, type[Importer]] = {}


class Importer(Protocol):
    name: str
    description: str

    def detect(self, src: Path) -> bool: ...

    def run(self, src: Path, out: Path, **options: Any) -> Path: ...


def register_importer(name: str):
    """Class decorator: make an importer available under `name`."""

    def wrap(cls: type) -> type:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return wrap


def importer_names() -> list[str]:
    return sorted(set(_BUILTIN) | set(_REGISTRY))


def get_importer(name: str) -> Importer:
    """The importer registered as `name`; an unknown name lists the known ones."""
    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    if name not in _REGISTRY:
        raise SessionError(
            f"unknown import format {name!r}; known formats: {', '.join(importer_names())}"
        )
    return _REGISTRY[name]()


def detect_format(src: Path) -> str | None:
    """Name of the first importer that recognises `src`, or None."""
    for name in importer_names():
        if get_importer(name).detect(Path(src)):
            return name
    return None


def import_archive(fmt: str, src: Path, out: Path, **options: Any) -> Path:
    """Import `src` in format `fmt` as a new session at `out`; return the session path."""
    importer = get_importer(fmt)
    src = Path(src)
    if not src.exists():
        raise SessionError(f"{src}: no such file or folder to import")
    if not importer.detect(src):
        guess = detect_format(src)
        hint = f"; it looks like {guess!r}" if guess else ""
        raise SessionError(f"{src} is not in the {fmt} format{hint}")
    return importer.run(src, Path(out), **options)


@contextlib.contextmanager
def staged_session_folder(out: Path) -> Iterator[Path]:
    """A hidden sibling folder to build an imported session in; it is moved to `out` only
    when the import completes, so a failed import leaves nothing at `out`. Refuses an
    `out` that already holds files."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SessionError(f"{out} already exists and is not empty; choose a new --out")
    tmp = out.with_name(f".{out.name}.importing-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        yield tmp
        if out.is_dir():
            out.rmdir()
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
