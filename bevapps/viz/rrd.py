"""Reading ``.rrd`` recordings back: what a file holds (:func:`summarise_rrd`) and one
component's values per frame (:func:`read_component`), with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevapps.viz.viewer import import_rerun
from bevcore.errors import InputFormatError
from bevcore.files import check_input_file

__all__ = ["EntitySummary", "RrdSummary", "format_summary", "read_component", "summarise_rrd"]


@dataclass
class EntitySummary:
    """One entity of a recording: rows (log calls), component columns, static or not, and
    the frames it has data at."""

    rows: int = 0
    components: set[str] = field(default_factory=set)
    static: bool = False
    frames: set[int] = field(default_factory=set)


@dataclass
class RrdSummary:
    """What an ``.rrd`` file holds (see :func:`summarise_rrd`)."""

    path: Path
    size_bytes: int
    application_id: str
    recording_id: str
    entities: dict[str, EntitySummary]
    timelines: dict[str, tuple[float, float]]  # name → (min, max); ``time`` in seconds
    frames: int  # distinct values of the ``frame`` timeline
    blueprint: bool

    @property
    def bytes_per_frame(self) -> float:
        return self.size_bytes / max(self.frames, 1)


def _open_reader(path: str | Path):
    p = Path(path)
    if not os.path.lexists(p):
        raise InputFormatError("no such .rrd file", p)
    check_input_file(p, ".rrd file", max_bytes=None)  # a regular file: a FIFO or device would hang the reader
    import_rerun("reading .rrd files")
    import rerun.chunk as rrc

    try:
        reader = rrc.RrdReader(p)
        recordings = reader.recordings()
    except Exception as exc:  # the bindings raise ValueError/OSError/RuntimeError variants
        raise InputFormatError(f"not a readable Rerun .rrd file ({_reason(exc, p)})", p) from None
    if not recordings:
        raise InputFormatError("holds no recording", p)
    return reader, recordings, reader.blueprints()


def _reason(exc: BaseException, path: Path) -> str:
    """The bindings' message without its "Failed to read RRD file at PATH: " prefix, on one line."""
    text = " ".join(str(exc).split())
    for prefix in (f"Failed to read RRD file at {path}: ", "Failed to read RRD file: "):
        text = text.removeprefix(prefix)
    return text or type(exc).__name__


def _stream(reader: Any, recording: Any, path: str | Path):
    """The chunks of ``recording``; a chunk the reader cannot decode (a damaged file: a bad CRC, an
    lz4 error) is an :class:`InputFormatError` naming the file, not the bindings' RuntimeError."""
    chunks = iter(reader.stream(store=recording))
    while True:
        try:
            chunk = next(chunks)
        except StopIteration:
            return
        except Exception as exc:  # RuntimeError / ValueError / OSError of the Rust bindings
            raise InputFormatError(f"damaged Rerun .rrd file, a chunk cannot be read ({_reason(exc, Path(path))})",
                                   path) from None
        yield chunk


def _index_values(batch, name: str) -> np.ndarray:
    col = batch.column(name)
    if name == "time":
        return np.asarray(col.cast("int64").to_numpy(zero_copy_only=False), np.float64) / 1e9
    return np.asarray(col.to_numpy(zero_copy_only=False))


def summarise_rrd(path: str | Path) -> RrdSummary:
    """Entities, timelines and frame count of the first recording of an ``.rrd`` file.

    Read with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41); recording properties (``/__…``)
    are left out.

    Args:
        path: the ``.rrd`` file (a regular file).

    Returns:
        The :class:`RrdSummary`: size in bytes, application and recording ids, entities (rows,
        components, static, frames), timeline ranges (``time`` in seconds), frame count and
        whether a blueprint is included.

    Raises:
        InputFormatError: naming the file, when it is missing, not a regular file, not a
            readable ``.rrd`` or holds no recording.
        BevappsError: the Rerun SDK is not installed.
    """
    reader, recordings, blueprints = _open_reader(path)
    entities: dict[str, EntitySummary] = {}
    ranges: dict[str, tuple[float, float]] = {}
    frames: set[int] = set()
    for chunk in _stream(reader, recordings[0], path):
        ent = chunk.entity_path
        if ent.startswith("/__"):  # recording properties
            continue
        s = entities.setdefault(ent, EntitySummary())
        s.rows += chunk.num_rows
        batch = chunk.to_record_batch()
        for f in batch.schema:
            if (f.metadata or {}).get(b"rerun:kind") == b"data":
                s.components.add(f.name)
        if chunk.is_static:
            s.static = True
            continue
        for name in chunk.timeline_names:
            v = _index_values(batch, name)
            if len(v) == 0:
                continue
            lo, hi = float(v.min()), float(v.max())
            old = ranges.get(name)
            ranges[name] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
            if name == "frame":
                fr = set(v.astype(np.int64).tolist())
                s.frames |= fr
                frames |= fr
    p = Path(path)
    return RrdSummary(path=p, size_bytes=p.stat().st_size, application_id=recordings[0].application_id,
                      recording_id=recordings[0].recording_id, entities=dict(sorted(entities.items())),
                      timelines=dict(sorted(ranges.items())), frames=len(frames), blueprint=bool(blueprints))


def format_summary(summary: RrdSummary) -> str:
    """A plain-text report of :func:`summarise_rrd`'s result.

    Args:
        summary: the summary to print.

    Returns:
        Size (MB), ids, frames and KB per frame, the timelines, and one line per entity (rows,
        frames or static, archetypes); no trailing newline.
    """
    s = summary
    lines = [
        f"{s.path}: {s.size_bytes / 1e6:.2f} MB, application {s.application_id!r}, "
        f"recording {s.recording_id}",
        f"{s.frames} frames, {s.bytes_per_frame / 1e3:.1f} KB per frame"
        + (", default blueprint included" if s.blueprint else ""),
        "timelines:",
    ]
    for name, (lo, hi) in s.timelines.items():
        unit = " s" if name == "time" else ""
        lines.append(f"  {name:<6} {lo:g} .. {hi:g}{unit}")
    lines.append("entities:")
    width = max([len(e) for e in s.entities] + [10])
    for ent, e in s.entities.items():
        where = "static" if e.static and not e.frames else f"{len(e.frames)} frames"
        archetypes = sorted({c.split(":")[0] for c in e.components})
        lines.append(f"  {ent:<{width}}  {e.rows:>6} rows  {where:<12} {', '.join(archetypes)}")
    return "\n".join(lines)


def read_component(path: str | Path, entity: str, component: str) -> dict[int, Any]:
    """Values of one component of one entity per frame, in the first recording of ``path``.

    E.g. ``read_component("run.rrd", "world/tracks", "Points2D:positions")`` →
    ``{frame: value}``.

    Args:
        path: the ``.rrd`` file.
        entity: the entity path, with or without the leading ``/``.
        component: the column name, ``"<Archetype>:<field>"``.

    Returns:
        ``{frame: value}`` sorted by frame: numeric lists as float64 numpy arrays, ragged or
        other values as read; the last row wins when a frame was logged twice; static data
        under key -1. Empty when the entity or component is absent.

    Raises:
        InputFormatError: as :func:`summarise_rrd`.
        BevappsError: the Rerun SDK is not installed.
    """
    reader, recordings, _ = _open_reader(path)
    want = "/" + entity.strip("/")
    out: dict[int, Any] = {}
    for chunk in _stream(reader, recordings[0], path):
        if chunk.entity_path != want:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        values = batch.column(component).to_pylist()
        keys = [-1] * len(values) if chunk.is_static else _index_values(batch, "frame").astype(int).tolist()
        for k, v in zip(keys, values):
            try:
                arr = np.asarray(v)
            except ValueError:  # ragged lists (e.g. line strips of different lengths)
                arr = None
            out[int(k)] = arr.astype(np.float64) if arr is not None and arr.dtype.kind in "biuf" else v
    return dict(sorted(out.items()))
