"""vispos markers: sheets rendered by independent rasterisers (poppler's pdftoppm,
librsvg's rsvg-convert; ./dev.sh installs both), detected with cv2.aruco, and measured:
ids, black-square size and scale bar in mm at the rendering resolution, page size."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from vispos.cli import main

DPI = 100


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} not installed (./dev.sh installs poppler-utils and librsvg2-bin)")
    return path


def _pdf_pages(pdf: Path, dpi: int = DPI) -> list[np.ndarray]:
    subprocess.run([_need("pdftoppm"), "-r", str(dpi), "-gray", "-png", str(pdf), str(pdf.with_suffix(""))],
                   check=True)
    pages = sorted(pdf.parent.glob(pdf.stem + "-*.png"))
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in pages]


def _svg_image(svg: Path, dpi: int = DPI) -> np.ndarray:
    png = svg.with_suffix(".png")
    subprocess.run([_need("rsvg-convert"), "-d", str(dpi), "-p", str(dpi), "-b", "white", str(svg),
                    "-o", str(png)], check=True)
    return cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)


def _detect(img: np.ndarray) -> dict[int, float]:
    """id -> mean side of the detected black square in mm (sub-pixel corners)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None
    out = {}
    for c, i in zip(corners, ids.ravel(), strict=True):
        c = c.reshape(4, 2)
        side_px = np.mean([np.linalg.norm(c[k] - c[(k + 1) % 4]) for k in range(4)])
        out[int(i)] = side_px / DPI * 25.4
    return out


def _scale_bar_mm(img: np.ndarray) -> float:
    """Length of the longest horizontal black run below the marker (the scale bar)."""
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, _, _ = det.detectMarkers(img)
    below = int(np.concatenate(corners).reshape(-1, 2)[:, 1].max()) + 3
    best = 0
    for row in img[below:] < 128:
        runs = np.diff(np.concatenate([[0], row.astype(int), [0]]))
        starts, ends = np.flatnonzero(runs == 1), np.flatnonzero(runs == -1)
        if len(starts):
            best = max(best, int((ends - starts).max()))
    return best / DPI * 25.4


def test_pdf_sheets(tmp_path, capsys):
    pdf = tmp_path / "m.pdf"
    assert main(["markers", "--dict", "DICT_4X4_50", "--ids", "1,2", "--size-m", "0.1",
                 "--out", str(pdf)]) == 0
    assert "warning" not in capsys.readouterr().err
    pages = _pdf_pages(pdf)
    assert len(pages) == 2
    for want, img in zip((1, 2), pages, strict=True):
        # A4 at 100 dpi
        assert abs(img.shape[1] - 210 / 25.4 * DPI) <= 1 and abs(img.shape[0] - 297 / 25.4 * DPI) <= 1
        found = _detect(img)
        assert list(found) == [want]
        assert abs(found[want] - 100.0) < 0.5  # 100 mm within two pixels' rounding (0.25 mm/px)
        assert abs(_scale_bar_mm(img) - 100.0) < 0.6
    text = subprocess.run([_need("pdftotext"), str(pdf), "-"], capture_output=True, text=True,
                          check=True).stdout
    assert "DICT_4X4_50 id 1" in text and "DICT_4X4_50 id 2" in text and "100 mm" in text
    info = subprocess.run([_need("pdfinfo"), str(pdf)], capture_output=True, text=True, check=True).stdout
    assert re.search(r"Page size:\s+595\.\d+ x 841\.\d+ pts \(A4\)", info)


def test_svg_sheets(tmp_path):
    svg = tmp_path / "m.svg"
    assert main(["markers", "--ids", "7,8", "--size-m", "0.12", "--page", "A3", "--out", str(svg)]) == 0
    for i in (7, 8):
        img = _svg_image(tmp_path / f"m_id{i}.svg")
        found = _detect(img)
        assert list(found) == [i] and abs(found[i] - 120.0) < 0.5
        assert abs(_scale_bar_mm(img) - 100.0) < 0.6
        assert abs(img.shape[1] - 297 / 25.4 * DPI) <= 1
        assert f"DICT_4X4_50 id {i}" in (tmp_path / f"m_id{i}.svg").read_text()


def test_quiet_zone_is_white(tmp_path):
    pdf = tmp_path / "q.pdf"
    assert main(["markers", "--ids", "3", "--size-m", "0.1", "--quiet-cells", "1", "--out", str(pdf)]) == 0
    img = _pdf_pages(pdf)[0]
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, _, _ = det.detectMarkers(img)
    c = corners[0].reshape(4, 2)
    x0, y0 = c.min(0)
    x1, y1 = c.max(0)
    cell_px = 100.0 / 6 / 25.4 * DPI
    work = img.copy()
    work[int(y0) - 2:int(y1) + 3, int(x0) - 2:int(x1) + 3] = 255  # blank the marker itself
    m = int(cell_px) - 3  # the quiet zone, one cell wide, inside the cut line
    ring = work[int(y0) - m:int(y1) + m, int(x0) - m:int(x1) + m]
    assert ring.min() > 200
    # and the black square is there and square: sides 100 mm
    assert abs((x1 - x0) / DPI * 25.4 - 100) < 0.6 and abs((y1 - y0) / DPI * 25.4 - 100) < 0.6


def test_page_too_small_warns_and_keeps_the_size(tmp_path, capsys):
    pdf = tmp_path / "big.pdf"
    assert main(["markers", "--ids", "1", "--size-m", "0.2628", "--out", str(pdf)]) == 0
    err = capsys.readouterr().err
    assert "vispos: warning: A4 (210 x 297 mm) cannot hold a 262.8 mm marker" in err and "A2" in err
    img = _pdf_pages(pdf, dpi=DPI)[0]
    assert abs(img.shape[1] - 420 / 25.4 * DPI) <= 1
    assert abs(_detect(img)[1] - 262.8) < 0.6


@pytest.mark.parametrize("args, words", [
    (["--ids", "50", "--size-m", "0.1", "--out", "x.pdf"], "marker id 50 is not in DICT_4X4_50 (ids 0..49)"),
    (["--ids", "1", "--size-m", "0.1", "--out", "x.png"], "--out must end in .pdf or .svg"),
    (["--ids", "1,a", "--size-m", "0.1", "--out", "x.pdf"], "--ids must be ids or ranges"),
    (["--ids", "1", "--size-m", "0.1", "--page", "B9", "--out", "x.pdf"], "--page must be one of"),
    (["--ids", "1", "--size-m", "-1", "--out", "x.pdf"], "--size-m must be in (0, 5] m"),
    (["--dict", "DICT_9X9_9", "--ids", "1", "--size-m", "0.1", "--out", "x.pdf"], "unknown ArUco dictionary"),
])
def test_bad_input(tmp_path, capsys, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    assert main(["markers", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: ") and words in err
    assert list(tmp_path.iterdir()) == []
