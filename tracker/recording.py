"""Reading stereotrack recordings back through rerun's catalog / dataframe API.

A recording (``.rrd``, written by :class:`tracker.rerun_stream.RerunPublisher`) is served by a
local :class:`rerun.server.Server` as a one-segment dataset; the catalog client's dataset reader
(``dataset.reader(index="frame")``) returns a DataFusion frame, which we collect as a pyarrow
table and turn into numpy arrays per entity and component (no pandas). The schema of the
entities is ``recordings/README.md``.

>>> rec = read_recording("recordings/sample.rrd")            # doctest: +SKIP
>>> rec["world/tip"].values("positions").shape                # (N, 1, 3)  # doctest: +SKIP
>>> t_ns, frame, tip = tip_track("recordings/sample.rrd")     # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vision.errors import InputError

FRAME = "frame"
CAPTURE_TIME = "capture_time"
#: images are big and rarely needed for analysis: left out unless asked for (see
#: :meth:`RecordingReader.read`); rerun's filters have no mid-path wildcard, so the image
#: entities are found in the schema and excluded by name
NO_IMAGES = "no-images"
DEFAULT_CONTENTS = NO_IMAGES


def _is_image_entity(entity: str) -> bool:
    parts = entity.strip("/").split("/")
    return "image" in parts


@dataclass
class EntitySeries:
    """All rows of one entity: index values and its components.

    Attributes
    ----------
    entity : entity path without the leading slash, e.g. ``"world/tip"``.
    static : True when the entity has only static data (no index values).
    frame : (N,) int64 frame numbers of the rows (empty for static data).
    capture_time_ns : (N,) int64 capture times [ns] (empty for static data).
    components : component name (e.g. ``"positions"``, ``"scalars"``, ``"translation"``) ->
        (flat values (total, ...), lengths (N,)): row i holds ``values[offsets[i]:offsets[i+1]]``.
    static_components : the same for the entity's static data (one row), e.g. a camera's Pinhole.
    archetypes : component name -> rerun archetype (e.g. ``"rerun.archetypes.Points3D"``).
    """

    entity: str
    static: bool
    frame: np.ndarray
    capture_time_ns: np.ndarray
    components: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    static_components: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    archetypes: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame)

    def rows(self, component: str) -> list[np.ndarray]:
        """Per-row arrays of a component (ragged allowed)."""
        values, lengths = self._get(component)
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        return [values[offsets[i]:offsets[i + 1]] for i in range(len(lengths))]

    def values(self, component: str) -> np.ndarray:
        """(N, k, ...) array of a component whose rows all have the same length k."""
        values, lengths = self._get(component)
        if len(lengths) == 0:
            return values.reshape((0, 0) + values.shape[1:])
        if np.any(lengths != lengths[0]):
            raise InputError(f"{self.entity}:{component}: rows have different lengths "
                             f"({lengths.min()}..{lengths.max()}); use rows()")
        return values.reshape((len(lengths), int(lengths[0])) + values.shape[1:])

    def static_value(self, component: str) -> np.ndarray:
        """The (only) row of a static component, e.g. ``static_value("image_from_camera")``."""
        if component not in self.static_components:
            raise InputError(f"{self.entity}: no static component '{component}' (has {sorted(self.static_components)})")
        values, lengths = self.static_components[component]
        return values[: int(lengths[0])] if len(lengths) else values

    def scalars(self) -> np.ndarray:
        """(N,) values of a ``Scalars`` entity (one scalar per row)."""
        return self.values("scalars")[:, 0]

    def _get(self, component: str) -> tuple[np.ndarray, np.ndarray]:
        if component not in self.components:
            raise InputError(f"{self.entity}: no component '{component}' (has {sorted(self.components)})")
        return self.components[component]


def _check_path(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"recording not found: {path}")
    with path.open("rb") as fh:
        magic = fh.read(4)
    if magic not in (b"RRF2", b"RRF1", b"RRF0"):
        raise InputError(f"{path}: not a rerun recording (.rrd): bad magic {magic!r}")
    return path


def _column_to_numpy(col) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A data column (ChunkedArray of list<item>) -> (row has data (R,), flat values, lengths)."""
    import pyarrow as pa

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    lists = arr.filter(pa.array(valid)) if not valid.all() else arr
    if len(lists) == 0:
        return valid, np.zeros(0), np.zeros(0, dtype=np.int64)
    lengths = np.asarray(lists.value_lengths().fill_null(0).to_numpy(zero_copy_only=False), dtype=np.int64)
    flat = lists.flatten()
    inner = flat
    shape: list[int] = []
    while pa.types.is_fixed_size_list(inner.type):
        shape.append(inner.type.list_size)
        inner = inner.flatten()
    if pa.types.is_list(inner.type) or pa.types.is_large_list(inner.type) or pa.types.is_struct(inner.type):
        # nested variable lists (line strips, blobs...): keep python objects
        values = np.array(flat.to_pylist(), dtype=object)
        return valid, values, lengths
    try:
        np_inner = inner.to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, NotImplementedError):
        np_inner = np.array(inner.to_pylist(), dtype=object)
    values = np_inner.reshape((len(flat), *shape)) if shape else np_inner
    return valid, values, lengths


def _table_to_entities(tbl, static: bool, out: dict[str, EntitySeries]) -> None:
    names = tbl.column_names
    frame_all = (np.asarray(tbl.column(FRAME).combine_chunks().fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)
                 if FRAME in names else None)
    if CAPTURE_TIME in names:
        ct = tbl.column(CAPTURE_TIME).combine_chunks().cast("int64")
        ct_all = np.asarray(ct.fill_null(np.iinfo(np.int64).min).to_numpy(zero_copy_only=False), dtype=np.int64)
    else:
        ct_all = None
    for i in range(len(names)):
        meta = tbl.schema.field(i).metadata or {}
        if meta.get(b"rerun:kind") != b"data":
            continue
        if not static and meta.get(b"rerun:is_static") == b"true":
            continue  # static columns are repeated on every row of an index query
        entity = meta[b"rerun:entity_path"].decode().lstrip("/")
        comp = meta.get(b"rerun:component", b"").decode()
        arch = meta.get(b"rerun:archetype", b"").decode()
        short = comp.split(":", 1)[1] if ":" in comp else comp
        valid, values, lengths = _column_to_numpy(tbl.column(i))
        if not valid.any():
            continue
        es = out.get(entity)
        if es is None:
            es = out[entity] = EntitySeries(entity=entity, static=True, frame=np.zeros(0, np.int64),
                                            capture_time_ns=np.zeros(0, np.int64))
        es.archetypes[short] = arch
        if static:
            es.static_components[short] = (values, lengths)
            continue
        fr = frame_all[valid] if frame_all is not None else np.zeros(int(valid.sum()), np.int64)
        tc = ct_all[valid] if ct_all is not None else np.zeros(int(valid.sum()), np.int64)
        if es.static:  # first temporal component: it defines the rows
            es.static, es.frame, es.capture_time_ns = False, fr, tc
        elif len(es.frame) != len(fr) or np.any(es.frame != fr):
            # components of one entity logged on different rows (rare): own entry "entity:component"
            es = out.setdefault(f"{entity}:{short}", EntitySeries(entity=entity, static=False, frame=fr, capture_time_ns=tc))
        es.components[short] = (values, lengths)


class RecordingReader:
    """A served recording: open once, query several times (context manager)."""

    def __init__(self, path: str | Path) -> None:
        import rerun as rr

        self.path = _check_path(path)
        try:
            self._server = rr.server.Server(host="127.0.0.1", datasets={"recording": [str(self.path.resolve())]})
        except Exception as exc:
            raise InputError(f"{self.path}: rerun could not load the recording ({exc})") from None
        self._client = self._server.client()
        self.dataset = self._client.get_dataset("recording")

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._server is not None and self._server.is_running():
            self._server.shutdown()
        self._server = None

    def schema(self):
        """The dataset's arrow schema (every entity/component column)."""
        return self.dataset.schema().to_arrow()

    def entities(self) -> list[str]:
        out = set()
        for f in self.schema():
            meta = f.metadata or {}
            if meta.get(b"rerun:kind") == b"data":
                e = meta[b"rerun:entity_path"].decode().lstrip("/")
                if not e.startswith("__"):  # rerun's own, e.g. __properties
                    out.add(e)
        return sorted(out)

    def _filter(self, contents):
        if contents is None:
            return None
        if contents == NO_IMAGES:
            return ["/**"] + [f"-/{e}/**" for e in self.entities() if _is_image_entity(e)]
        return [contents] if isinstance(contents, str) else list(contents)

    def image_entities(self) -> list[str]:
        return [e for e in self.entities() if _is_image_entity(e)]

    def image_counts(self) -> dict[str, int]:
        """Rows of every encoded-image entity, without transferring the JPEG blobs (the query
        projects one small column)."""
        out = {}
        for f in self.schema():
            meta = f.metadata or {}
            if meta.get(b"rerun:kind") != b"data" or not f.name.endswith("EncodedImage:media_type"):
                continue
            entity = meta[b"rerun:entity_path"].decode().lstrip("/")
            df = self.dataset.filter_contents([f"/{entity}"]).reader(index=FRAME)
            col = df.select(f.name).to_arrow_table().column(0)
            out[entity] = int(len(col) - col.null_count)
        return out

    def table(self, index: str | None = FRAME, contents: Sequence[str] | str | None = DEFAULT_CONTENTS):
        """The pyarrow table of the dataframe query over ``index`` (None = static data only).
        ``contents``: rerun entity-path filter expressions, None = everything,
        ``NO_IMAGES`` (default) = everything but the camera images."""
        flt = self._filter(contents)
        ds = self.dataset if flt is None else self.dataset.filter_contents(flt)
        return ds.reader(index=index).to_arrow_table()

    def read(self, contents: Sequence[str] | str | None = DEFAULT_CONTENTS, index: str = FRAME) -> dict[str, EntitySeries]:
        out: dict[str, EntitySeries] = {}
        _table_to_entities(self.table(None, contents), True, out)
        _table_to_entities(self.table(index, contents), False, out)
        return out


def read_recording(path: str | Path, contents: Sequence[str] | str | None = DEFAULT_CONTENTS,
                   index: str = FRAME) -> dict[str, EntitySeries]:
    """Every entity of a recording as numpy arrays (see :class:`EntitySeries`).

    Parameters
    ----------
    path : the ``.rrd`` file.
    contents : rerun entity-path filter expressions (default: everything but the images).
    index : the timeline whose rows are returned (``"frame"`` or ``"capture_time"``).
    """
    with RecordingReader(path) as r:
        return r.read(contents, index)


def _entity(rec: dict[str, EntitySeries], name: str, path) -> EntitySeries:
    if name not in rec:
        raise InputError(f"{path}: the recording has no entity '{name}'")
    return rec[name]


def tip_track(path: str | Path, *, filtered: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measured (or filtered) crane-tip track of a recording.

    Returns
    -------
    t_ns : (N,) int64 capture times [ns]; frame : (N,) int64 frame numbers;
    tip_world_m : (N, 3) float64 tip positions in the world frame [m] (float32 precision).
    """
    name = "world/tip_filtered" if filtered else "world/tip"
    rec = read_recording(path, contents=f"/{name}")
    if name not in rec:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    es = rec[name]
    pos = es.values("positions").reshape(-1, 3).astype(np.float64)
    order = np.argsort(es.frame, kind="stable")
    return es.capture_time_ns[order], es.frame[order], pos[order]


def scalar_series(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ``Scalars`` entity (e.g. ``"timeseries/latency/total"``): (t_ns, frame, values)."""
    entity = entity.lstrip("/")
    rec = read_recording(path, contents=f"/{entity}")
    es = _entity(rec, entity, path)
    order = np.argsort(es.frame, kind="stable")
    return es.capture_time_ns[order], es.frame[order], es.scalars()[order]


def summarize(path: str | Path) -> dict:
    """Entities, time range, frame count, tip count and size of a recording (for ``replay --dry-run``)."""
    path = _check_path(path)
    with RecordingReader(path) as r:
        rec = r.read(contents=NO_IMAGES)
        images = r.image_counts()
        r_entities = r.entities()
    frames = np.concatenate([e.frame for e in rec.values() if not e.static] or [np.zeros(0, np.int64)])
    times = np.concatenate([e.capture_time_ns for e in rec.values() if not e.static and len(e.capture_time_ns)] or [np.zeros(0, np.int64)])
    times = times[times != np.iinfo(np.int64).min]
    ents = sorted(set(r_entities))
    tip = rec.get("world/tip")
    out = {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "entities": ents,
        "n_entities": len(ents),
        "frames": int(len(np.unique(frames))),
        "frame_range": [int(frames.min()), int(frames.max())] if len(frames) else None,
        "capture_time_ns": [int(times.min()), int(times.max())] if len(times) else None,
        "duration_s": float((times.max() - times.min()) / 1e9) if len(times) else 0.0,
        "tip_samples": len(tip) if tip is not None else 0,
        "images": images,
    }
    return out


def transforms(es: EntitySeries) -> np.ndarray:
    """(N, 4, 4) transforms of a ``Transform3D`` entity logged with translation + mat3x3
    (rerun stores 3x3 matrices column-major)."""
    if "translation" in es.components:
        t = es.values("translation").reshape(-1, 3)
        R = es.values("mat3x3").reshape(-1, 3, 3).transpose(0, 2, 1)
    else:  # a static transform
        t = es.static_value("translation").reshape(-1, 3)
        R = es.static_value("mat3x3").reshape(-1, 3, 3).transpose(0, 2, 1)
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def transform_series(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A per-frame ``Transform3D`` entity (e.g. ``"world/cam0"``): (t_ns, frame, T (N, 4, 4))."""
    entity = entity.lstrip("/")
    rec = read_recording(path, contents=f"/{entity}")
    es = _entity(rec, entity, path)
    order = np.argsort(es.frame, kind="stable")
    return es.capture_time_ns[order], es.frame[order], transforms(es)[order]
