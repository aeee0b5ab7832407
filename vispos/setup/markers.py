"""Print-ready ArUco marker sheets (PDF or SVG) at exact physical size.

One sheet (page) per marker. Everything is drawn as vector rectangles in millimetres, so
the printed black square is ``size_m`` exactly when printed at 100 % ("actual size").
Each sheet carries:

* the marker: the black square of side ``size_m`` (the ``size_m`` of the config's marker
  map), made of (bits + 2) x (bits + 2) cells, the outer ring black;
* a white quiet zone around it (``quiet_cells`` cells wide, default 1) with a thin grey
  cut line at its outer edge; nothing else is printed inside it;
* small print below: dictionary, id, black-square size, and "print at 100 %";
* a 100 mm scale bar with 10 mm ticks to check the printer's scale with a ruler.

When the page cannot hold marker + quiet zone + margins + the print below it,
:func:`layout` returns the smallest ISO A page that can and a warning saying so: the
size is never scaled down.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vispos.errors import VisposError

PAGES_MM = {
    "A0": (841.0, 1189.0), "A1": (594.0, 841.0), "A2": (420.0, 594.0), "A3": (297.0, 420.0),
    "A4": (210.0, 297.0), "A5": (148.0, 210.0), "letter": (215.9, 279.4), "legal": (215.9, 355.6),
}
MARGIN_MM = 10.0      # printers cannot print to the edge
FOOTER_MM = 28.0      # small print + scale bar below the quiet zone
SCALE_BAR_MM = 100.0
PT_PER_MM = 72.0 / 25.4


def marker_cells(dictionary: str, marker_id: int) -> np.ndarray:
    """(bits+2) x (bits+2) bool array, True = black, row 0 at the top (OpenCV's image)."""
    from vispos.vision.dictionaries import make_dictionary

    try:
        d = make_dictionary(dictionary)
    except ValueError as exc:
        raise VisposError(str(exc)) from None
    n = d.bytesList.shape[0]
    if not 0 <= marker_id < n:
        raise VisposError(f"marker id {marker_id} is not in {dictionary} (ids 0..{n - 1})")
    cells = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker_id, cells)
    return img < 128


def parse_page(text: str) -> tuple[str, tuple[float, float]]:
    """``A4``, ``letter``, or ``WIDTHxHEIGHT`` in mm (``600x800``)."""
    for name, wh in PAGES_MM.items():
        if text.lower() == name.lower():
            return name, wh
    try:
        w, h = (float(v) for v in text.lower().split("x"))
    except ValueError:
        raise VisposError(f"--page must be one of {', '.join(PAGES_MM)} or WIDTHxHEIGHT in mm, "
                          f"got {text!r}") from None
    if w <= 0 or h <= 0:
        raise VisposError(f"--page sizes must be > 0 mm, got {text!r}")
    return f"{w:g}x{h:g} mm", (w, h)


@dataclass(frozen=True, slots=True)
class Sheet:
    """Page layout of one marker sheet, all in mm from the page's top-left corner."""

    page_name: str
    page_mm: tuple[float, float]
    marker_mm: float           # side of the black square
    cell_mm: float
    quiet_mm: float
    x0_mm: float               # top-left of the black square
    y0_mm: float
    warning: str | None


def layout(size_m: float, bits: int, page: str = "A4", quiet_cells: float = 1.0) -> Sheet:
    """Where the marker goes on the page; a bigger page (and a warning) if it does not fit."""
    if not 0 < size_m <= 5.0:
        raise VisposError(f"--size-m must be in (0, 5] m, got {size_m:g}")
    if quiet_cells < 0.25:
        raise VisposError(f"--quiet-cells must be >= 0.25 (the detector needs a white border "
                          f"around the black one), got {quiet_cells:g}")
    marker = size_m * 1000.0
    cell = marker / (bits + 2)
    quiet = quiet_cells * cell
    need_w = marker + 2 * quiet + 2 * MARGIN_MM
    need_w = max(need_w, SCALE_BAR_MM + 2 * MARGIN_MM + 10)
    need_h = marker + 2 * quiet + 2 * MARGIN_MM + FOOTER_MM
    name, (pw, ph) = parse_page(page)
    warning = None

    def fits(w, h):
        return (w >= need_w and h >= need_h) or (h >= need_w and w >= need_h)

    if not fits(pw, ph):
        bigger = [(n, wh) for n, wh in PAGES_MM.items() if n.startswith("A") and fits(*wh)]
        if bigger:
            new_name, (nw, nh) = min(bigger, key=lambda b: b[1][0] * b[1][1])
        else:
            new_name, (nw, nh) = f"{need_w:.0f}x{need_h:.0f} mm", (np.ceil(need_w), np.ceil(need_h))
        warning = (f"{name} ({pw:g} x {ph:g} mm) cannot hold a {marker:g} mm marker with its quiet zone "
                   f"and margins (needs {need_w:.0f} x {need_h:.0f} mm): written on {new_name} "
                   f"({nw:g} x {nh:g} mm) instead, at exact size")
        name, (pw, ph) = new_name, (nw, nh)
    if not (pw >= need_w and ph >= need_h):  # use landscape when portrait does not fit
        pw, ph = ph, pw
    x0 = (pw - marker) / 2
    y0 = MARGIN_MM + quiet + max(0.0, (ph - need_h) / 2)  # centred vertically
    return Sheet(name, (float(pw), float(ph)), marker, cell, quiet, x0, y0, warning)


def _rects(cells: np.ndarray, sheet: Sheet) -> list[tuple[float, float, float, float]]:
    """White cells inside the black square as (x, y, w, h) mm, merged along rows."""
    out = []
    for r, row in enumerate(cells):
        c = 0
        while c < len(row):
            if row[c]:
                c += 1
                continue
            start = c
            while c < len(row) and not row[c]:
                c += 1
            out.append((sheet.x0_mm + start * sheet.cell_mm, sheet.y0_mm + r * sheet.cell_mm,
                        (c - start) * sheet.cell_mm, sheet.cell_mm))
    return out


def _labels(dictionary: str, marker_id: int, sheet: Sheet) -> list[str]:
    return [f"ArUco {dictionary} id {marker_id}   black square {sheet.marker_mm:g} mm "
            f"({sheet.marker_mm / 1000:g} m), cell {sheet.cell_mm:.2f} mm",
            "Print at 100 % / actual size (no 'fit to page'); check the bar below is 100 mm; "
            "keep the white border clear"]


def _scale_bar(sheet: Sheet) -> tuple[float, float]:
    """Left end (x, y) mm of the 100 mm scale bar's baseline."""
    y = sheet.y0_mm + sheet.marker_mm + sheet.quiet_mm + 20.0
    return (sheet.page_mm[0] - SCALE_BAR_MM) / 2, y


def svg_sheet(dictionary: str, marker_id: int, sheet: Sheet) -> str:
    """One marker sheet as an SVG document in millimetres."""
    cells = marker_cells(dictionary, marker_id)
    pw, ph = sheet.page_mm
    q = sheet.quiet_mm
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           f'<svg xmlns="http://www.w3.org/2000/svg" width="{pw:g}mm" height="{ph:g}mm" '
           f'viewBox="0 0 {pw:g} {ph:g}" shape-rendering="crispEdges">',
           f'<title>ArUco {dictionary} id {marker_id}, {sheet.marker_mm:g} mm</title>',
           f'<rect x="0" y="0" width="{pw:g}" height="{ph:g}" fill="#ffffff"/>',
           f'<rect x="{sheet.x0_mm - q:.4f}" y="{sheet.y0_mm - q:.4f}" '
           f'width="{sheet.marker_mm + 2 * q:.4f}" height="{sheet.marker_mm + 2 * q:.4f}" fill="none" '
           f'stroke="#b0b0b0" stroke-width="0.3" stroke-dasharray="2 2"/>',
           f'<rect x="{sheet.x0_mm:.4f}" y="{sheet.y0_mm:.4f}" width="{sheet.marker_mm:.4f}" '
           f'height="{sheet.marker_mm:.4f}" fill="#000000"/>']
    for x, y, w, h in _rects(cells, sheet):
        out.append(f'<rect x="{x:.4f}" y="{y:.4f}" width="{w:.4f}" height="{h:.4f}" fill="#ffffff"/>')
    ty = sheet.y0_mm + sheet.marker_mm + q + 5.0
    for k, text in enumerate(_labels(dictionary, marker_id, sheet)):
        out.append(f'<text x="{pw / 2:g}" y="{ty + 4.0 * k:.2f}" font-family="Helvetica, Arial, sans-serif" '
                   f'font-size="2.8" text-anchor="middle" fill="#000000">{_xml(text)}</text>')
    bx, by = _scale_bar(sheet)
    out.append(f'<rect x="{bx:.4f}" y="{by:.4f}" width="{SCALE_BAR_MM:g}" height="0.5" fill="#000000"/>')
    for k in range(11):
        tall = 4.0 if k % 5 == 0 else 2.5
        out.append(f'<rect x="{bx + 10 * k - 0.15:.4f}" y="{by - tall:.4f}" width="0.3" '
                   f'height="{tall:g}" fill="#000000"/>')
    out.append(f'<text x="{bx + SCALE_BAR_MM / 2:g}" y="{by + 4:.2f}" font-family="Helvetica, Arial, '
               f'sans-serif" font-size="2.8" text-anchor="middle">100 mm</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _xml(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _pdf_text(s: str) -> str:
    return s.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")


def _page_stream(dictionary: str, marker_id: int, sheet: Sheet) -> bytes:
    """PDF content stream; PDF user space is points from the bottom-left corner."""
    cells = marker_cells(dictionary, marker_id)
    ph = sheet.page_mm[1]
    k = PT_PER_MM

    def rect(x, y, w, h):  # top-left mm -> PDF re operator
        return f"{x * k:.3f} {(ph - y - h) * k:.3f} {w * k:.3f} {h * k:.3f} re"

    q = sheet.quiet_mm
    ops = ["1 g", rect(0, 0, sheet.page_mm[0], ph), "f",
           "0.69 G 0.57 w [5.67 5.67] 0 d",
           rect(sheet.x0_mm - q, sheet.y0_mm - q, sheet.marker_mm + 2 * q, sheet.marker_mm + 2 * q), "S",
           "[] 0 d 0 g", rect(sheet.x0_mm, sheet.y0_mm, sheet.marker_mm, sheet.marker_mm), "f", "1 g"]
    ops += [rect(*r) + " f" for r in _rects(cells, sheet)]
    ops.append("0 g")
    ty = sheet.y0_mm + sheet.marker_mm + q + 5.0
    size_pt = 2.8 * k
    for i, text in enumerate(_labels(dictionary, marker_id, sheet)):
        # centre approximately: Helvetica averages ~0.5 em per character
        w_mm = 0.5 * 2.8 * len(text)
        x = (sheet.page_mm[0] - w_mm) / 2
        ops.append(f"BT /F1 {size_pt:.2f} Tf {x * k:.3f} {(ph - ty - 4.0 * i) * k:.3f} Td "
                   f"({_pdf_text(text)}) Tj ET")
    bx, by = _scale_bar(sheet)
    ops.append(rect(bx, by, SCALE_BAR_MM, 0.5) + " f")
    for j in range(11):
        tall = 4.0 if j % 5 == 0 else 2.5
        ops.append(rect(bx + 10 * j - 0.15, by - tall, 0.3, tall) + " f")
    ops.append(f"BT /F1 {size_pt:.2f} Tf {(bx + SCALE_BAR_MM / 2 - 4.5) * k:.3f} "
               f"{(ph - by - 4.0) * k:.3f} Td (100 mm) Tj ET")
    return ("\n".join(ops) + "\n").encode("latin-1")


def pdf_document(dictionary: str, ids: list[int], sheets: list[Sheet]) -> bytes:
    """A PDF with one page per marker (vector, exact size; PrintScaling None)."""
    objs: list[bytes] = []
    n = len(ids)
    # 1 catalog, 2 pages, 3 font, then per page: page object, content stream
    kids = " ".join(f"{4 + 2 * i} 0 R" for i in range(n))
    objs.append(b"<< /Type /Catalog /Pages 2 0 R /ViewerPreferences << /PrintScaling /None >> >>")
    objs.append(f"<< /Type /Pages /Kids [{kids}] /Count {n} >>".encode())
    objs.append(b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica /Encoding /WinAnsiEncoding >>")
    for i, (mid, sheet) in enumerate(zip(ids, sheets, strict=True)):
        w, h = sheet.page_mm[0] * PT_PER_MM, sheet.page_mm[1] * PT_PER_MM
        objs.append(f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {w:.3f} {h:.3f}] "
                    f"/Resources << /Font << /F1 3 0 R >> >> /Contents {5 + 2 * i} 0 R >>".encode())
        stream = _page_stream(dictionary, mid, sheet)
        objs.append(f"<< /Length {len(stream)} >>\nstream\n".encode() + stream + b"endstream")
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for i, body in enumerate(objs):
        offsets.append(len(out))
        out += f"{i + 1} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    for off in offsets:
        out += f"{off:010d} 00000 n \n".encode()
    out += (f"trailer\n<< /Size {len(objs) + 1} /Root 1 0 R /Info << /Title (ArUco {dictionary} markers) "
            f"/Producer (vispos markers) >> >>\nstartxref\n{xref}\n%%EOF\n").encode()
    return bytes(out)


def parse_ids(text: str) -> list[int]:
    """``1,2,5-8`` -> [1, 2, 5, 6, 7, 8]."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = (int(v) for v in part.split("-"))
                if b < a:
                    raise ValueError
                ids.extend(range(a, b + 1))
            elif part:
                ids.append(int(part))
    except ValueError:
        raise VisposError(f"--ids must be ids or ranges like 1,2,5-8, got {text!r}") from None
    if not ids:
        raise VisposError("--ids: no ids given")
    if len(set(ids)) != len(ids):
        raise VisposError(f"--ids: repeated ids in {text!r}")
    return ids
