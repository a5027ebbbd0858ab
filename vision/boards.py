"""Coded-marker boards of the crane rig: the crane-tip board, the length bar, the 3D calibration
cross and the large pattern used for gimbal-axis calibration.

Every board is a frozen dataclass with

* ``dictionary`` (OpenCV predefined name), ``marker_ids`` (list),
* ``corners_board_m(id) -> (4, 3)`` in OpenCV corner order (TL, TR, BR, BL as seen from the front)
  and ``all_corners() -> (ids (M,), corners (M, 4, 3))``, in the board frame [m],
* ``targets(px_per_m=4000) -> list[PlanarTarget]`` (textures for rendering; cached),
* ``print_sheets() -> list[PrintSheet]`` (vector description of the printable sheets), and
* ``to_dict()`` / ``from_dict(d)`` (the ``boards:`` entries of a rig file; :func:`board_from_dict`
  dispatches on ``"type"``).

Marker-id ranges of ``DICT_4X4_250`` are disjoint between the boards of one scene:
crane-tip board 0-9, length bar 10-19, cross 20-99, axis pattern 100-249 (:data:`ID_RANGES`).

Texture convention (vision.render): a patch covers x in [0, w], y in [0, h] of its plane, columns
along +x, rows along +y, z into the board. A marker's printed pattern is ``bits + 2`` cells wide
(the dictionary's black border included); marker edges are laid on whole texels, so rendered
corners are exact. Labels stuck on a surface sit :data:`vision.render.DECAL_OFFSET_M` in front of it.

Printing: :func:`sheet_png` rasterises a sheet at a stated DPI, each edge on the nearest printer
dot (``px = x_m / 0.0254 * dpi``, rounded per edge, so no error accumulates); :func:`sheet_svg`
writes exact millimetre rectangles.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from vision.errors import InputError
from vision.markers import dictionary_size, get_dictionary, marker_cells
from vision.render import DECAL_OFFSET_M, PlanarTarget

#: Disjoint marker-id ranges (inclusive) of the boards of one scene.
ID_RANGES: dict[str, tuple[int, int]] = {
    "crane-tip": (0, 9),
    "length-bar": (10, 19),
    "cross": (20, 99),
    "axis-pattern": (100, 249),
}

FACE_GREY = 120  # painted steel of the cross and the bar, texture units
INCH_M = 0.0254


# ---------------------------------------------------------------------------- printable sheets
@dataclass(frozen=True, eq=False)
class PrintSheet:
    """One printable sheet: black rectangles on white paper.

    Attributes
    ----------
    name : sheet name (used in file names).
    size_m : (width_m, height_m) of the sheet.
    black_rects_m : (K, 4) rectangles ``[x0, y0, x1, y1]`` [m], x right, y down from the top-left.
    note : human description (ids, sizes) put into the SVG.
    """

    name: str
    size_m: tuple[float, float]
    black_rects_m: np.ndarray
    note: str = ""


def sheet_pixels(size_m: tuple[float, float], dpi: float) -> tuple[int, int]:
    """(width_px, height_px) of a sheet at ``dpi``: ``round(size_m / 0.0254 * dpi)``."""
    return int(round(size_m[0] / INCH_M * dpi)), int(round(size_m[1] / INCH_M * dpi))


def sheet_png(sheet: PrintSheet, dpi: float = 300.0) -> np.ndarray:
    """Rasterise a sheet at ``dpi``: (rows, cols) uint8, 255 white, 0 black.

    Every rectangle edge is placed on the printer dot nearest to ``x_m / 0.0254 * dpi``, so any
    distance on the print is exact to half a dot (0.042 mm at 300 dpi).
    """
    if not dpi > 0:
        raise InputError(f"dpi must be positive, got {dpi}")
    w, h = sheet_pixels(sheet.size_m, dpi)
    if w * h > 400e6:
        raise InputError(f"sheet {sheet.name} at {dpi} dpi would be {w}x{h} px; use a lower --dpi or SVG")
    img = np.full((h, w), 255, np.uint8)
    k = dpi / INCH_M
    for x0, y0, x1, y1 in np.asarray(sheet.black_rects_m, float).reshape(-1, 4):
        c0, c1 = int(round(x0 * k)), int(round(x1 * k))
        r0, r1 = int(round(y0 * k)), int(round(y1 * k))
        img[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = 0
    return img


def sheet_svg(sheet: PrintSheet) -> str:
    """The sheet as SVG in millimetres (width/height in mm, viewBox in mm: print at 100 %)."""
    wmm, hmm = sheet.size_m[0] * 1e3, sheet.size_m[1] * 1e3

    def f(v: float) -> str:
        return f"{v:.4f}".rstrip("0").rstrip(".")

    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{f(wmm)}mm" height="{f(hmm)}mm" '
        f'viewBox="0 0 {f(wmm)} {f(hmm)}" shape-rendering="crispEdges">',
        f"<title>stereotrack {sheet.name}</title>",
        f"<desc>{sheet.note} Print at 100 % (no scaling); units are mm.</desc>",
        f'<rect x="0" y="0" width="{f(wmm)}" height="{f(hmm)}" fill="#ffffff"/>',
        '<g fill="#000000">',
    ]
    for x0, y0, x1, y1 in np.asarray(sheet.black_rects_m, float).reshape(-1, 4) * 1e3:
        out.append(f'<rect x="{f(x0)}" y="{f(y0)}" width="{f(x1 - x0)}" height="{f(y1 - y0)}"/>')
    out += ["</g>", "</svg>", ""]
    return "\n".join(out)


def texture_rects(texture: np.ndarray, size_m: tuple[float, float]) -> np.ndarray:
    """Black regions (value < 128) of a texture as rectangles [m] (K, 4): runs per row, rows with
    identical runs merged. Exact when the texture's edges lie on texel edges."""
    black = np.asarray(texture) < 128
    rows, cols = black.shape
    sx, sy = size_m[0] / cols, size_m[1] / rows
    pad = np.zeros((rows, 1), bool)
    diff = np.diff(np.hstack([pad, black, pad]).astype(np.int8), axis=1)
    rects: list[list[float]] = []
    open_runs: dict[tuple[int, int], int] = {}  # (c0, c1) -> first row
    prev: set[tuple[int, int]] = set()
    for r in range(rows + 1):
        if r < rows:
            starts = np.flatnonzero(diff[r] == 1)
            ends = np.flatnonzero(diff[r] == -1)
            runs = set(zip(starts.tolist(), ends.tolist(), strict=True))
        else:
            runs = set()
        for run in prev - runs:
            r0 = open_runs.pop(run)
            rects.append([run[0] * sx, r0 * sy, run[1] * sx, r * sy])
        for run in runs - prev:
            open_runs[run] = r
        prev = runs
    return np.array(rects, float).reshape(-1, 4)


def sheets_from_targets(board, name: str = "board", px_per_m: float = 10000.0) -> list[PrintSheet]:
    """Printable sheets of any board that only offers ``targets()`` (e.g. vision.calib_boards).

    Each flat patch becomes one sheet whose black rectangles are the texture's black texel runs,
    requested at ``px_per_m`` (0.1 mm texels by default), so sizes are exact for boards whose
    edges fall on texel edges (the calibration boards' do) and within half a texel otherwise.
    """
    targets = board.targets(px_per_m)
    out = []
    for i, t in enumerate(targets):
        nm = name if len(targets) == 1 else f"{name}-{i}"
        w, h = t.size_m
        out.append(PrintSheet(nm, (w, h), texture_rects(t.texture, t.size_m), f"{nm}: {w * 1e3:g} x {h * 1e3:g} mm."))
    return out


def _marker_rects(dictionary: str, marker_id: int, x0: float, y0: float, side_m: float) -> list[list[float]]:
    """Black cells of one marker as rectangles (runs merged per row) [m]."""
    cells = marker_cells(dictionary, marker_id)
    n = cells.shape[0]
    c = side_m / n
    rects = []
    for r in range(n):
        row = cells[r]
        j = 0
        while j < n:
            if row[j]:
                k = j
                while k < n and row[k]:
                    k += 1
                rects.append([x0 + j * c, y0 + r * c, x0 + k * c, y0 + (r + 1) * c])
                j = k
            else:
                j += 1
    return rects


# ---------------------------------------------------------------------------- common machinery
def _translate(x: float, y: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _check_dictionary(name: str, ids, where: str) -> int:
    """Validate the dictionary name and ids; return the marker's cells per side (bits + 2)."""
    d = get_dictionary(name)
    n = dictionary_size(d)
    ids = [int(i) for i in ids]
    bad = [i for i in ids if not 0 <= i < n]
    if bad:
        raise InputError(f"{where}: marker ids {bad} are not in {name} (ids 0..{n - 1})")
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InputError(f"{where}: marker ids {dup} are used twice")
    return d.markerSize + 2


def _positive(where: str, name: str, v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} must be a number, got {v!r}") from None
    if not (np.isfinite(x) and x > 0):
        raise InputError(f"{where}: {name} must be positive, got {v!r}")
    return x


def _marker_texture(dictionary: str, marker_id: int, texels_per_cell: int, quiet_cells: int = 0) -> np.ndarray:
    """A white label with one marker: ((n + 2q) * t)^2 uint8."""
    cells = marker_cells(dictionary, marker_id)
    if quiet_cells:
        cells = np.pad(cells, quiet_cells, constant_values=False)
    img = np.where(cells, 0, 255).astype(np.uint8)
    return np.kron(img, np.ones((texels_per_cell, texels_per_cell), np.uint8))


def _uniform_texture(value: int) -> np.ndarray:
    return np.full((4, 4), value, np.uint8)


class _CodedBoard:
    """Shared behaviour; subclasses define ``_marker_frames``, ``_patches`` and ``print_sheets``."""

    type_name = "?"

    # -- features
    def _marker_frames(self) -> list[tuple[int, np.ndarray, float]]:  # (id, T_board_marker, side_m)
        raise NotImplementedError

    @property
    def marker_ids(self) -> list[int]:
        return [m[0] for m in self._marker_frames()]

    def marker_side_m(self, marker_id: int) -> float:
        for i, _, s in self._marker_frames():
            if i == marker_id:
                return s
        raise InputError(f"marker id {marker_id} is not on the {self.type_name} board (ids {self.marker_ids})")

    def corners_board_m(self, marker_id: int) -> np.ndarray:
        """(4, 3) corners of marker ``marker_id`` in the board frame [m], OpenCV order (TL, TR, BR, BL)."""
        for i, T, s in self._marker_frames():
            if i == int(marker_id):
                q = np.array([[0, 0, 0, 1], [s, 0, 0, 1], [s, s, 0, 1], [0, s, 0, 1]], float)
                return (q @ T.T)[:, :3]
        raise InputError(f"marker id {marker_id} is not on the {self.type_name} board (ids {self.marker_ids})")

    def all_corners(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), corners (M, 4, 3))`` of every marker, in the board frame [m]."""
        ids = np.array(self.marker_ids, dtype=int)
        return ids, np.array([self.corners_board_m(i) for i in ids]).reshape(-1, 4, 3)

    def marker_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), centres (M, 3))`` in the board frame [m]."""
        ids, c = self.all_corners()
        return ids, c.mean(axis=1)

    # -- textures
    def targets(self, px_per_m: float = 4000.0) -> list[PlanarTarget]:
        """Textured patches of the board for rendering (cached per board and resolution)."""
        return list(_cached_targets(self, float(_positive(self.type_name, "px_per_m", px_per_m))))

    def _patches(self, px_per_m: float) -> list[PlanarTarget]:
        raise NotImplementedError

    def print_sheets(self) -> list[PrintSheet]:
        raise NotImplementedError

    # -- serialisation
    def to_dict(self) -> dict:
        d = {"type": self.type_name}
        for k, v in asdict(self).items():
            d[k] = _plain(v)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str | None = None):
        where = where or cls.type_name
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping, got {type(d).__name__}")
        if d.get("type", cls.type_name) != cls.type_name:
            raise InputError(f"{where}: type is {d.get('type')!r}, expected {cls.type_name!r}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names - {"type"})
        if unknown:
            raise InputError(f"{where}: unknown field(s) {unknown}; valid: {sorted(names)}")
        kwargs = {}
        for k, v in d.items():
            if k == "type":
                continue
            kwargs[k] = _tupled(v)
        try:
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None


def _plain(v):
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _tupled(v):
    if isinstance(v, list | tuple):
        return tuple(_tupled(x) for x in v)
    return v


@functools.lru_cache(maxsize=32)
def _cached_targets(board: _CodedBoard, px_per_m: float) -> tuple[PlanarTarget, ...]:
    # The same PlanarTarget objects every frame let the renderer reuse its mip chains.
    return tuple(board._patches(px_per_m))


def _texels_per_cell(cell_m: float, px_per_m: float) -> int:
    return max(1, int(round(cell_m * px_per_m)))


def _on_grid(v: float, cell: float) -> bool:
    k = v / cell
    return abs(k - round(k)) < 1e-6


# ---------------------------------------------------------------------------- flat marker board
def _grid_layout(cols: int, rows: int, first_id: int, margin_x: int, margin_y: int, pitch: int, cell_m: float):
    return tuple(
        (first_id + r * cols + c, (margin_x + c * pitch) * cell_m, (margin_y + r * pitch) * cell_m)
        for r in range(rows)
        for c in range(cols)
    )


# Crane-tip board: 0.40 x 0.60 m, 0.12 m 4x4 markers (cell 0.02 m): two rows of two and one
# centred at the bottom, so "the lowest marker" (seed 002) is unique: id 4.
_TIP_CELL = 0.02
_TIP_MARKERS = (
    (0, 3 * _TIP_CELL, 3 * _TIP_CELL),
    (1, 11 * _TIP_CELL, 3 * _TIP_CELL),
    (2, 3 * _TIP_CELL, 12 * _TIP_CELL),
    (3, 11 * _TIP_CELL, 12 * _TIP_CELL),
    (4, 7 * _TIP_CELL, 21 * _TIP_CELL),
)


@dataclass(frozen=True)
class MarkerBoard(_CodedBoard):
    """A flat printed board of square markers; by default the crane-tip board.

    Board frame: origin at the top-left corner of the sheet, x along its width, y along its height
    (down when mounted), z into the board.

    Attributes
    ----------
    size_m : (width_m, height_m) of the sheet.
    marker_m : side of each marker's black square (border included) [m].
    markers : ``((id, x_m, y_m), ...)`` top-left corner of each marker's black square [m].
        Positions and the sheet size must be whole multiples of the marker cell
        ``marker_m / (bits + 2)``, and every marker needs one cell of white around it.
    tip_point : ``(x, y, z)`` of the crane tip (hook pivot) in the board frame [m], or None.
        Default: 0.10 m below the bottom edge, centred, 0.05 m behind the board plane.
    tracked_id : the marker the gimbals centre on (seed 002: the lowest one), or None.
    dictionary : OpenCV predefined dictionary name.
    name : label used in sheet names.
    """

    size_m: tuple[float, float] = (0.40, 0.60)
    marker_m: float = 0.12
    markers: tuple[tuple[int, float, float], ...] = _TIP_MARKERS
    tip_point: tuple[float, float, float] | None = (0.20, 0.70, 0.05)
    tracked_id: int | None = 4
    dictionary: str = "DICT_4X4_250"
    name: str = "crane-tip"

    type_name = "marker_board"

    def __post_init__(self) -> None:
        where = f"{self.type_name} {self.name!r}"
        w = _positive(where, "size_m[0]", self.size_m[0])
        h = _positive(where, "size_m[1]", self.size_m[1])
        s = _positive(where, "marker_m", self.marker_m)
        object.__setattr__(self, "size_m", (w, h))
        object.__setattr__(self, "marker_m", s)
        try:
            markers = tuple((int(i), float(x), float(y)) for i, x, y in self.markers)
        except (TypeError, ValueError):
            raise InputError(f"{where}: markers must be a list of (id, x_m, y_m)") from None
        if not markers:
            raise InputError(f"{where}: needs at least one marker")
        object.__setattr__(self, "markers", markers)
        n = _check_dictionary(self.dictionary, [m[0] for m in markers], where)
        cell = s / n
        for v, what in ((w, "size_m[0]"), (h, "size_m[1]")):
            if not _on_grid(v, cell):
                raise InputError(f"{where}: {what}={v} is not a multiple of the marker cell {cell:.6g} m")
        occupied = np.zeros((round(h / cell), round(w / cell)), bool)
        for i, x, y in markers:
            if not (_on_grid(x, cell) and _on_grid(y, cell)):
                raise InputError(f"{where}: marker {i} at ({x}, {y}) is not on the {cell:.6g} m cell grid")
            c0, r0 = round(x / cell), round(y / cell)
            if c0 < 1 or r0 < 1 or c0 + n + 1 > occupied.shape[1] or r0 + n + 1 > occupied.shape[0]:
                raise InputError(f"{where}: marker {i} needs one white cell between it and the sheet edge")
            if occupied[r0 - 1 : r0 + n + 1, c0 - 1 : c0 + n + 1].any():
                raise InputError(f"{where}: marker {i} overlaps (or touches) another marker")
            occupied[r0 : r0 + n, c0 : c0 + n] = True
        if self.tip_point is not None:
            tp = tuple(float(v) for v in self.tip_point)
            if len(tp) != 3:
                raise InputError(f"{where}: tip_point must be (x, y, z) [m], got {self.tip_point}")
            object.__setattr__(self, "tip_point", tp)
        if self.tracked_id is not None:
            object.__setattr__(self, "tracked_id", int(self.tracked_id))
            if self.tracked_id not in [m[0] for m in markers]:
                raise InputError(f"{where}: tracked_id {self.tracked_id} is not one of its markers")

    @property
    def tip_point_m(self) -> np.ndarray | None:
        """(3,) crane-tip point in the board frame [m] (None for a board without one)."""
        return None if self.tip_point is None else np.array(self.tip_point, float)

    @property
    def cell_m(self) -> float:
        return self.marker_m / (get_dictionary(self.dictionary).markerSize + 2)

    def _marker_frames(self):
        return [(i, _translate(x, y), self.marker_m) for i, x, y in self.markers]

    def _patches(self, px_per_m: float) -> list[PlanarTarget]:
        cell = self.cell_m
        t = _texels_per_cell(cell, px_per_m)
        cols, rows = round(self.size_m[0] / cell), round(self.size_m[1] / cell)
        tex = np.full((rows * t, cols * t), 255, np.uint8)
        for i, x, y in self.markers:
            m = _marker_texture(self.dictionary, i, t)
            c0, r0 = round(x / cell) * t, round(y / cell) * t
            tex[r0 : r0 + m.shape[0], c0 : c0 + m.shape[1]] = m
        return [PlanarTarget(tex, self.size_m)]

    def print_sheets(self) -> list[PrintSheet]:
        rects = []
        for i, x, y in self.markers:
            rects += _marker_rects(self.dictionary, i, x, y, self.marker_m)
        ids = [m[0] for m in self.markers]
        note = (
            f"{self.name}: {self.size_m[0] * 1e3:g} x {self.size_m[1] * 1e3:g} mm, {len(ids)} markers "
            f"{self.dictionary} ids {ids}, marker {self.marker_m * 1e3:g} mm."
        )
        return [PrintSheet(self.name, self.size_m, np.array(rects).reshape(-1, 4), note)]


def crane_tip_board() -> MarkerBoard:
    """The crane-tip board (the :class:`MarkerBoard` defaults)."""
    return MarkerBoard()


def large_axis_pattern(first_id: int = 100, cols: int = 8, rows: int = 6) -> MarkerBoard:
    """A 1.2 x 0.9 m flat pattern of 8 x 6 markers (0.10 m, ids 100..147) for gimbal-axis calibration.

    Cell 0.1/6 m; margins 5 and 4 cells, pitch 8 cells (gap 2 cells = 33 mm). ``cols`` x ``rows``
    other than 8 x 6: a smaller sheet of the same layout (the extra boards placed around a gimbal
    so its sweeps span wide angles; ids ``first_id`` .. ``first_id + cols * rows - 1``).
    """
    cell = 0.1 / 6
    return MarkerBoard(
        size_m=((10 + (cols - 1) * 8 + 6) * cell, (8 + (rows - 1) * 8 + 6) * cell),
        marker_m=0.1,
        markers=_grid_layout(cols, rows, first_id, 5, 4, 8, cell),
        tip_point=None,
        tracked_id=None,
        name="axis-pattern",
    )


# ---------------------------------------------------------------------------- length bar
@dataclass(frozen=True)
class LengthBar(_CodedBoard):
    """A bar with a marker label at each end and one in the middle (seed 002: 1124.56 mm).

    Board frame: origin at the centre of end marker ``ids[0]``, x towards end marker ``ids[2]``,
    y across the bar, z into the bar. The bar is a grey strip (z = 0) with three white labels
    (marker + one white cell each side) stuck :data:`DECAL_OFFSET_M` in front of it, so marker
    corners have z = -DECAL_OFFSET_M.

    Attributes
    ----------
    length_m : distance between the two end-marker centres [m].
    marker_m : marker side (black border included) [m].
    ids : (end A, middle, end B) marker ids.
    overhang_m : bar length beyond each end-marker centre [m].
    """

    length_m: float = 1.12456
    marker_m: float = 0.08
    ids: tuple[int, int, int] = (10, 11, 12)
    overhang_m: float = 0.08
    dictionary: str = "DICT_4X4_250"
    name: str = "length-bar"

    type_name = "length_bar"

    def __post_init__(self) -> None:
        where = f"{self.type_name} {self.name!r}"
        for k in ("length_m", "marker_m", "overhang_m"):
            object.__setattr__(self, k, _positive(where, k, getattr(self, k)))
        ids = tuple(int(i) for i in self.ids)
        if len(ids) != 3:
            raise InputError(f"{where}: ids must be (end A, middle, end B), got {self.ids}")
        object.__setattr__(self, "ids", ids)
        _check_dictionary(self.dictionary, ids, where)
        if self.length_m < 2 * self.label_m:
            raise InputError(f"{where}: length_m {self.length_m} leaves no room for three {self.label_m:.3f} m labels")
        if self.overhang_m < self.label_m / 2:
            raise InputError(f"{where}: overhang_m must be at least half a label ({self.label_m / 2:.4f} m)")

    @property
    def cell_m(self) -> float:
        return self.marker_m / (get_dictionary(self.dictionary).markerSize + 2)

    @property
    def label_m(self) -> float:
        return self.marker_m + 2 * self.cell_m

    @property
    def bar_width_m(self) -> float:
        return self.label_m + 2 * self.cell_m

    @property
    def end_ids(self) -> tuple[int, int]:
        return self.ids[0], self.ids[2]

    @property
    def middle_id(self) -> int:
        return self.ids[1]

    def _label_centres(self) -> list[tuple[int, float]]:
        return [(self.ids[0], 0.0), (self.ids[1], self.length_m / 2), (self.ids[2], self.length_m)]

    def _marker_frames(self):
        s = self.marker_m
        return [(i, _translate(x - s / 2, -s / 2, -DECAL_OFFSET_M), s) for i, x in self._label_centres()]

    def _patches(self, px_per_m: float) -> list[PlanarTarget]:
        bw = self.bar_width_m
        strip = PlanarTarget(
            _uniform_texture(FACE_GREY),
            (self.length_m + 2 * self.overhang_m, bw),
            _translate(-self.overhang_m, -bw / 2),
        )
        t = _texels_per_cell(self.cell_m, px_per_m)
        out = [strip]
        L = self.label_m
        for i, x in self._label_centres():
            out.append(PlanarTarget(_marker_texture(self.dictionary, i, t, 1), (L, L), _translate(x - L / 2, -L / 2, -DECAL_OFFSET_M)))
        return out

    def print_sheets(self) -> list[PrintSheet]:
        """One strip sheet (bar length x bar width) with the three markers at their exact spacing."""
        w, h = self.length_m + 2 * self.overhang_m, self.bar_width_m
        rects = []
        for i, x in self._label_centres():
            rects += _marker_rects(self.dictionary, i, self.overhang_m + x - self.marker_m / 2, (h - self.marker_m) / 2, self.marker_m)
        note = (
            f"{self.name}: markers {list(self.ids)} ({self.dictionary}, {self.marker_m * 1e3:g} mm); "
            f"end-marker centres {self.length_m * 1e3:.2f} mm apart."
        )
        return [PrintSheet(self.name, (w, h), np.array(rects), note)]


# ---------------------------------------------------------------------------- calibration cross
@dataclass(frozen=True)
class _Face:
    name: str
    T_board_face: np.ndarray = field(compare=False)
    size_m: tuple[float, float]
    labels: tuple[tuple[int, float, float], ...]  # (id, centre x, centre y) in face coords [m]


def _face_frame(centre, normal_out, up, w: float, h: float) -> np.ndarray:
    """Face frame: x = up x n, y = -up, z = -n (into the solid); origin at the face's top-left."""
    n = np.asarray(normal_out, float)
    u = np.asarray(up, float)
    x = np.cross(u, n)
    y = -u
    z = -n
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = np.asarray(centre, float) - x * w / 2 - y * h / 2
    return T


@dataclass(frozen=True)
class CalibrationCross(_CodedBoard):
    """A 3D cross of square beams with coded markers on several planes; it defines the world frame.

    Geometry (board frame = world frame: origin at the centre of the crossing on the floor, z up):
    two beams of square section ``beam_m`` lying on the floor along x and y, each ``arm_m`` long
    in total, and a vertical mast ``mast_m`` high on top of the crossing. Labels (a marker with one
    white cell around it, ``beam_m`` square) sit on the beams' top faces and side faces at
    +-0.4 and +-0.8 of the half-arm, and on the four mast faces at 25 % and 70 % of its height,
    :data:`DECAL_OFFSET_M` proud of the surface. Default: 32 markers, ids 20..51.
    """

    arm_m: float = 1.5
    beam_m: float = 0.2
    mast_m: float = 1.0
    marker_m: float = 0.15
    first_id: int = 20
    dictionary: str = "DICT_4X4_250"
    name: str = "cross"

    type_name = "calibration_cross"

    def __post_init__(self) -> None:
        where = f"{self.type_name} {self.name!r}"
        for k in ("arm_m", "beam_m", "marker_m"):
            object.__setattr__(self, k, _positive(where, k, getattr(self, k)))
        object.__setattr__(self, "mast_m", float(self.mast_m))
        if self.mast_m < 0:
            raise InputError(f"{where}: mast_m must be >= 0, got {self.mast_m}")
        object.__setattr__(self, "first_id", int(self.first_id))
        if self.label_m > self.beam_m + 1e-12:
            raise InputError(f"{where}: a label ({self.label_m:.4f} m) does not fit on a {self.beam_m} m beam face")
        if 0.4 * self.arm_m / 2 - self.label_m / 2 < self.beam_m / 2:
            raise InputError(f"{where}: arm_m {self.arm_m} too short for its labels beside the crossing")
        if 0 < self.mast_m < 2 * self.label_m:
            raise InputError(f"{where}: mast_m {self.mast_m} too short for two labels ({self.label_m:.3f} m)")
        n_ids = len(self._label_specs())
        _check_dictionary(self.dictionary, range(self.first_id, self.first_id + n_ids), where)

    @property
    def cell_m(self) -> float:
        return self.marker_m / (get_dictionary(self.dictionary).markerSize + 2)

    @property
    def label_m(self) -> float:
        return self.marker_m + 2 * self.cell_m

    # -- geometry
    def _label_specs(self) -> list[tuple[str, float, float]]:
        """Faces with labels and label centres in face coords, before id assignment."""
        return [(f.name, x, y) for f in self._faces(with_ids=False) for _, x, y in f.labels]

    @functools.cached_property
    def faces(self) -> list[_Face]:
        return self._faces(with_ids=True)

    def _faces(self, with_ids: bool) -> list[_Face]:
        A, B, Hm = self.arm_m, self.beam_m, self.mast_m
        X, Y, Z = np.eye(3)
        d = [-0.8 * A / 2, -0.4 * A / 2, 0.4 * A / 2, 0.8 * A / 2]
        faces: list[tuple[str, np.ndarray, tuple[float, float], list[tuple[float, float]]]] = []
        # Top faces (outward +z); "up" in the face picks its in-plane orientation.
        faces.append(("x-arm-top", _face_frame((0, 0, B), Z, Y, A, B), (A, B), [(A / 2 + s, B / 2) for s in d]))
        faces.append(("y-arm-top", _face_frame((0, 0, B), Z, -X, A, B), (A, B), [(A / 2 + s, B / 2) for s in d]))
        # Side faces of the x arm (outward +-y) and of the y arm (outward +-x), z up.
        for sgn, nm in ((1, "x-arm-side-pos-y"), (-1, "x-arm-side-neg-y")):
            T = _face_frame((0, sgn * B / 2, B / 2), sgn * Y, Z, A, B)
            # face x axis = z x n: for n=+y it is -x; place labels by their world x.
            labels = [((-s if sgn > 0 else s) + A / 2, B / 2) for s in d]
            faces.append((nm, T, (A, B), labels))
        for sgn, nm in ((1, "y-arm-side-pos-x"), (-1, "y-arm-side-neg-x")):
            T = _face_frame((sgn * B / 2, 0, B / 2), sgn * X, Z, A, B)
            labels = [(s + A / 2, B / 2) for s in d]
            faces.append((nm, T, (A, B), labels))
        # End caps (no labels).
        for sgn in (1, -1):
            faces.append((f"x-arm-end-{'pos' if sgn > 0 else 'neg'}", _face_frame((sgn * A / 2, 0, B / 2), sgn * X, Z, B, B), (B, B), []))
            faces.append((f"y-arm-end-{'pos' if sgn > 0 else 'neg'}", _face_frame((0, sgn * A / 2, B / 2), sgn * Y, Z, B, B), (B, B), []))
        if Hm > 0:
            for n, nm in ((X, "mast-pos-x"), (-X, "mast-neg-x"), (Y, "mast-pos-y"), (-Y, "mast-neg-y")):
                T = _face_frame(np.array([0, 0, B + Hm / 2]) + n * B / 2, n, Z, B, Hm)
                faces.append((nm, T, (B, Hm), [(B / 2, Hm * 0.3), (B / 2, Hm * 0.75)]))
            faces.append(("mast-top", _face_frame((0, 0, B + Hm), Z, Y, B, B), (B, B), []))
        out = []
        next_id = self.first_id
        for nm, T, size, labels in faces:
            lab = []
            for x, y in labels:
                lab.append((next_id if with_ids else -1, x, y))
                next_id += 1
            out.append(_Face(nm, T, size, tuple(lab)))
        return out

    def _label_frames(self):
        L = self.label_m
        for f in self.faces:
            for i, x, y in f.labels:
                yield f, i, f.T_board_face @ _translate(x - L / 2, y - L / 2, -DECAL_OFFSET_M)

    def _marker_frames(self):
        c = self.cell_m
        return [(i, T @ _translate(c, c), self.marker_m) for _, i, T in self._label_frames()]

    def _patches(self, px_per_m: float) -> list[PlanarTarget]:
        # (Cutting the long faces into pieces to shrink their bounding boxes was measured: the
        # per-patch overhead costs more than the pixels saved.)
        out = [PlanarTarget(_uniform_texture(FACE_GREY), f.size_m, f.T_board_face) for f in self.faces]
        t = _texels_per_cell(self.cell_m, px_per_m)
        L = self.label_m
        for _, i, T in self._label_frames():
            out.append(PlanarTarget(_marker_texture(self.dictionary, i, t, 1), (L, L), T))
        return out

    def print_sheets(self) -> list[PrintSheet]:
        """One sheet per face that carries labels, face-sized, labels at their exact positions."""
        sheets = []
        s = self.marker_m
        for f in self.faces:
            if not f.labels:
                continue
            rects = []
            for i, x, y in f.labels:
                rects += _marker_rects(self.dictionary, i, x - s / 2, y - s / 2, s)
            ids = [i for i, _, _ in f.labels]
            note = f"{self.name} face {f.name}: {f.size_m[0] * 1e3:g} x {f.size_m[1] * 1e3:g} mm, markers {ids} ({self.dictionary}, {s * 1e3:g} mm)."
            sheets.append(PrintSheet(f"{self.name}-{f.name}", f.size_m, np.array(rects), note))
        return sheets


# ---------------------------------------------------------------------------- dispatch
BOARD_TYPES: dict[str, type] = {
    MarkerBoard.type_name: MarkerBoard,
    LengthBar.type_name: LengthBar,
    CalibrationCross.type_name: CalibrationCross,
}


def board_from_dict(d: dict, where: str = "board"):
    """Any board from its ``to_dict()`` form, by its ``"type"`` field.

    Types: ``marker_board``, ``length_bar``, ``calibration_cross``, and the calibration boards of
    :mod:`vision.calib_boards` (``chessboard``, ``charuco``) when that module provides ``from_dict``.
    """
    if not isinstance(d, dict) or "type" not in d:
        raise InputError(f"{where}: expected a mapping with a 'type' field")
    kind = d["type"]
    if kind in BOARD_TYPES:
        return BOARD_TYPES[kind].from_dict(d, where)
    if kind in ("chessboard", "charuco"):
        from vision import calib_boards

        fn = getattr(calib_boards, "board_from_dict", None)
        if fn is not None:
            return fn(d)
    raise InputError(f"{where}: unknown board type {kind!r}; valid: {', '.join(BOARD_TYPES)}, chessboard, charuco")


#: Named boards of the crane rig (``stereotrack boards export NAME``).
NAMED_BOARDS = {
    "tip": crane_tip_board,
    "length-bar": LengthBar,
    "cross": CalibrationCross,
    "axis-pattern": large_axis_pattern,
}


def board_by_name(name: str):
    """A named rig board (tip, length-bar, cross, axis-pattern) or a calibration-board spec."""
    if name in NAMED_BOARDS:
        return NAMED_BOARDS[name]()
    if ":" in name:
        from vision.calib_boards import parse_board_spec

        return parse_board_spec(name)
    raise InputError(f"unknown board {name!r}; valid: {', '.join(NAMED_BOARDS)}, or a spec like chessboard:9x6:0.025")


def check_disjoint_ids(boards) -> None:
    """Raise InputError when two boards of one scene share a marker id of the same dictionary."""
    seen: dict[tuple[str, int], str] = {}
    for b in boards:
        for i in b.marker_ids:
            key = (b.dictionary, int(i))
            if key in seen:
                raise InputError(f"marker id {i} ({b.dictionary}) is on both {seen[key]} and {b.name}")
            seen[key] = b.name
