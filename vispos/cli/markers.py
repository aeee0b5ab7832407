"""``vispos markers``: print-ready ArUco sheets (PDF or SVG) at exact physical size.

    vispos markers --dict DICT_4X4_50 --ids 1,2 --size-m 0.2628 --out markers.pdf [--page A4]

A PDF holds one page per marker; an SVG holds one sheet, so several ids give
``NAME_id1.svg``, ``NAME_id2.svg``, ... See :mod:`vispos.setup.markers` for the layout.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vispos.errors import VisposError
from vispos.files import write_atomic


def add_parser(sub) -> None:
    p = sub.add_parser(
        "markers", help="print-ready ArUco marker sheets (PDF/SVG) at exact size",
        description=("Write ArUco markers as vector PDF or SVG sheets whose black square prints at "
                     "exactly --size-m (print at 100 %), with a white quiet zone, the id and "
                     "dictionary in small print and a 100 mm scale bar to check the printer."))
    p.add_argument("--dict", dest="dictionary", default="DICT_4X4_50", metavar="DICT",
                   help="OpenCV predefined dictionary (default DICT_4X4_50)")
    p.add_argument("--ids", required=True, metavar="IDS", help="ids and ranges, e.g. 1,2 or 0-9")
    p.add_argument("--size-m", type=float, required=True, metavar="M",
                   help="side of the black square in metres (the size_m of the config's marker map)")
    p.add_argument("--out", required=True, metavar="FILE.pdf|FILE.svg", help="output file")
    p.add_argument("--page", default="A4", metavar="PAGE",
                   help="A0-A5, letter, legal or WIDTHxHEIGHT in mm (default A4); a page too small "
                        "is replaced by the smallest A page that holds the marker, with a warning")
    p.add_argument("--quiet-cells", type=float, default=1.0, metavar="N",
                   help="white quiet zone around the marker, in marker cells (default 1, min 0.25)")
    p.set_defaults(handler=run)



def run(args) -> int:
    from vispos.setup.markers import layout, marker_cells, parse_ids, pdf_document, svg_sheet
    from vispos.vision.dictionaries import canonical_dictionary

    args.dictionary = canonical_dictionary(args.dictionary)  # the spelling configs use
    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".pdf", ".svg"):
        raise VisposError(f"--out must end in .pdf or .svg, got {out.name!r}")
    ids = parse_ids(args.ids)
    bits = marker_cells(args.dictionary, ids[0]).shape[0] - 2
    for i in ids:
        marker_cells(args.dictionary, i)  # every id valid before anything is written
    sheets = [layout(args.size_m, bits, args.page, args.quiet_cells) for _ in ids]
    if sheets[0].warning:
        print(f"vispos: warning: {sheets[0].warning}", file=sys.stderr)
    if kind == ".pdf":
        files = {out: pdf_document(args.dictionary, ids, sheets)}
    elif len(ids) == 1:
        files = {out: svg_sheet(args.dictionary, ids[0], sheets[0]).encode()}
    else:
        files = {out.with_name(f"{out.stem}_id{i}.svg"): svg_sheet(args.dictionary, i, s).encode()
                 for i, s in zip(ids, sheets, strict=True)}
    for path, data in files.items():
        write_atomic(path, data)
    s = sheets[0]
    print(f"vispos markers: {len(ids)} x {args.dictionary} (ids {', '.join(map(str, ids))}), black square "
          f"{s.marker_mm:g} mm, quiet zone {s.quiet_mm:.1f} mm, on {s.page_name} "
          f"({s.page_mm[0]:g} x {s.page_mm[1]:g} mm) -> {', '.join(str(p) for p in files)}")
    print("print at 100 % (actual size) and check the 100 mm scale bar with a ruler")
    return 0
