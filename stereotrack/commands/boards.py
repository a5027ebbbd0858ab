"""`stereotrack boards export`: printable targets at exact scale (PNG at a DPI, or SVG in mm)."""

from __future__ import annotations

from pathlib import Path

from vision.errors import InputError


def register(sub, group) -> None:
    boards = group("boards", "marker boards and calibration targets")
    p = boards.add_parser(
        "export",
        help="write a board as a printable PNG (at --dpi) or SVG (mm) at exact scale",
        description="Write a printable board. NAME: tip (crane-tip board), length-bar, cross (one sheet "
        "per face: FILE_<face>.ext), axis-pattern, or a calibration-board spec such as "
        "chessboard:9x6:0.025 or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT. The format follows FILE's "
        "extension (.png or .svg). PNG pixels = size_m / 0.0254 * dpi, each edge on the nearest dot.",
    )
    p.add_argument("name", metavar="NAME", help="tip | length-bar | cross | axis-pattern | BOARD_SPEC")
    p.add_argument("--out", required=True, help="output file, .png or .svg")
    p.add_argument("--dpi", type=float, default=300.0, help="PNG resolution [dots per inch] (default 300)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def png_bytes(img, dpi: float) -> bytes:
    """PNG of a grey image with its resolution stored (pHYs chunk, pixels per metre)."""
    import struct
    import zlib

    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError("cannot encode the sheet as PNG")
    data = buf.tobytes()
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_ihdr = 8 + 8 + 13 + 4  # signature, IHDR length+type, IHDR data, CRC
    return data[:end_ihdr] + chunk + data[end_ihdr:]


def _write_png(path: Path, img, dpi: float) -> None:
    try:
        path.write_bytes(png_bytes(img, dpi))
    except OSError as exc:
        raise InputError(f"--out {path}: cannot write ({exc.strerror})") from None


def run(args) -> int:
    from stereotrack.cli import print_json
    from vision.boards import (
        board_by_name,
        sheet_pixels,
        sheet_png,
        sheet_svg,
        sheets_from_targets,
    )

    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in (".png", ".svg"):
        raise InputError(f"--out {args.out}: the extension must be .png or .svg")
    if not args.dpi > 0:
        raise InputError(f"--dpi must be positive, got {args.dpi}")
    if not out.parent.exists():
        raise InputError(f"--out {args.out}: folder {out.parent} does not exist")
    board = board_by_name(args.name)

    written = []
    if hasattr(board, "print_sheets"):
        sheets = board.print_sheets()
    elif hasattr(board, "targets"):
        sheets = sheets_from_targets(board, name=args.name.replace(":", "_"))
    else:
        raise InputError(f"board {args.name!r} cannot be exported (no print_sheets() or targets())")
    for sheet in sheets:
        suffix = sheet.name.removeprefix(f"{getattr(board, 'name', '')}-")
        path = out if len(sheets) == 1 else out.with_name(f"{out.stem}_{suffix}{out.suffix}")
        if ext == ".svg":
            try:
                path.write_text(sheet_svg(sheet))
            except OSError as exc:
                raise InputError(f"--out {path}: cannot write ({exc.strerror})") from None
            size_px = None
        else:
            img = sheet_png(sheet, args.dpi)
            _write_png(path, img, args.dpi)
            size_px = list(sheet_pixels(sheet.size_m, args.dpi))
        written.append({"file": str(path), "sheet": sheet.name, "size_mm": [v * 1e3 for v in sheet.size_m], "size_px": size_px})

    result = {"board": args.name, "format": ext[1:], "dpi": args.dpi if ext == ".png" else None, "files": written}
    if args.json:
        print_json(result)
    else:
        for w in written:
            px = f", {w['size_px'][0]}x{w['size_px'][1]} px at {args.dpi:g} dpi" if w["size_px"] else ""
            print(f"{w['file']}: {w['sheet']} {w['size_mm'][0]:.2f} x {w['size_mm'][1]:.2f} mm{px} (print at 100 %)")
    return 0
