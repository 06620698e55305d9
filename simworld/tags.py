"""Fiducial tags on the robots: the tag families, a tag's cells, where it lies, and a printable sheet.

Several robots sharing one view are told apart by a fiducial tag on top of each (as Duckietown's
Autolab does with AprilTag 36h11). The tags are OpenCV's own (``cv2.aruco``): a family here is one
of its predefined dictionaries, named explicitly in ``TAG_FAMILIES``, and a tag's bits come from
``cv2.aruco.generateImageMarker``, so what the simulator draws and what a printer prints is the
real tag that ``cv2.aruco.ArucoDetector`` reads.

Geometry of one tag (docs/tags.md):

* a tag of a family with ``bits`` x ``bits`` code cells is a square of ``cells = bits + 2`` cells:
  the code inside a black border one cell wide. ``tag_size_m`` is the side of that black square;
* on paper it sits in a white quiet zone ``QUIET_CELLS`` cells wide (the detector finds the tag by
  its black border against white), so the paper's side is ``tag_size_m * (cells + 2) / cells``;
* the tag frame: ``a`` runs from the printed tag's left edge to its right edge (as it reads), ``b``
  from its top edge to its bottom edge; the tag's centre is at (0, 0). Mounted on a robot, the
  tag's centre is the robot's centre and ``a`` points forward, so ``b`` points 90 degrees
  counter-clockwise of forward in the floor frame (simworld.world: the default camera then shows the
  tag as it reads, not mirrored). OpenCV reports a tag's corners in the order top-left, top-right,
  bottom-right, bottom-left, so a robot's forward direction in an image is from corner 0 to 1.

The robot model is a disc on the floor (no height), so the tag lies flat at floor level, like the
body outline (simworld.render).
"""
from __future__ import annotations

import functools
import math
import struct
import zlib
from typing import NamedTuple

import numpy as np

__all__ = ["TagFamily", "TAG_FAMILIES", "DEFAULT_TAG_FAMILY", "DEFAULT_TAG_SIZE_M", "QUIET_CELLS",
           "family", "dictionary", "tag_cells", "tag_lattice", "paper_side_m", "tag_sheet", "page_paths", "write_png"]

DEFAULT_TAG_FAMILY = "apriltag_36h11"
# The largest 36h11 tag whose paper (one quiet cell around) lies on the default 0.15 m body
# disc: 0.15 * sqrt(2) * 8 / 10 = 0.1697 m. It is also the one that reads farthest out
# (docs/tags.md, the reading range, measured by bench/tag_range.py).
DEFAULT_TAG_SIZE_M = 0.165
QUIET_CELLS = 1  # white cells around the black border, on paper and as drawn


class TagFamily(NamedTuple):
    """One of OpenCV's predefined dictionaries: its ``cv2.aruco`` constant, how many tags it holds
    (ids 0 .. ids - 1) and the side of its code in cells (without the border)."""

    cv2_name: str
    ids: int
    bits: int


# Our name -> OpenCV's dictionary. Mapped explicitly (rather than derived from whatever cv2.aruco
# exports) so that a world file means the same tags with every OpenCV; tests/test_tags.py checks
# ids and bits against the installed cv2.
TAG_FAMILIES: dict[str, TagFamily] = {
    "apriltag_16h5": TagFamily("DICT_APRILTAG_16h5", 30, 4),
    "apriltag_25h9": TagFamily("DICT_APRILTAG_25h9", 35, 5),
    "apriltag_36h10": TagFamily("DICT_APRILTAG_36h10", 2320, 6),
    "apriltag_36h11": TagFamily("DICT_APRILTAG_36h11", 587, 6),
    "aruco_original": TagFamily("DICT_ARUCO_ORIGINAL", 1024, 5),
    "aruco_mip_36h12": TagFamily("DICT_ARUCO_MIP_36h12", 250, 6),
    **{f"aruco_{b}x{b}_{n}": TagFamily(f"DICT_{b}X{b}_{n}", n, b) for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)},
}


def family(name: str) -> TagFamily:
    """The family called ``name``; ValueError (listing the known names) otherwise."""
    fam = TAG_FAMILIES.get(name) if isinstance(name, str) else None
    if fam is None:
        raise ValueError(f"unknown tag family {name!r}; known: {', '.join(TAG_FAMILIES)}")
    return fam


def paper_side_m(name: str, tag_size_m: float) -> float:
    """Side of the tag's paper: the black square and its white quiet zone."""
    cells = family(name).bits + 2
    return tag_size_m * (cells + 2 * QUIET_CELLS) / cells


@functools.cache
def dictionary(name: str):
    """OpenCV's ``cv2.aruco.Dictionary`` of the family (for detectors)."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, family(name).cv2_name))


@functools.cache
def tag_cells(name: str, tag_id: int) -> np.ndarray:
    """The tag's cells, black border included: a read-only (cells, cells) bool array, True = black,
    row 0 = the tag's top edge, column 0 its left edge (as it reads)."""
    import cv2

    fam = family(name)
    if not (isinstance(tag_id, int) and 0 <= tag_id < fam.ids):
        raise ValueError(f"tag id {tag_id!r} out of range for {name} (ids 0-{fam.ids - 1})")
    cells = fam.bits + 2
    img = cv2.aruco.generateImageMarker(dictionary(name), tag_id, cells, borderBits=1)
    out = img < 128
    out.setflags(write=False)
    return out


def tag_lattice(x: float, y: float, yaw: float, size_m: float, a, b):
    """Floor points (world x, y) of the tag-frame points (a, b) (in units of the tag's side, centre
    at 0) of a tag of side ``size_m`` centred at (x, y), its ``a`` axis along ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    a = np.asarray(a, float) * size_m
    b = np.asarray(b, float) * size_m
    return x + c * a - s * b, y + s * a + c * b


# --- a printable sheet ---------------------------------------------------------------------------------
_MM_PER_INCH = 25.4


PAGES_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0)}  # portrait: width, height


def tag_sheet(ids, size_mm: float, name: str = DEFAULT_TAG_FAMILY, dpi: int = 300,
              margin_mm: float = 10.0) -> tuple[list[np.ndarray], dict]:
    """Pages of tags to print: white grey-level images at ``dpi``, and what they hold.

    Each tag is drawn with its white quiet zone, a thin grey cutting frame 2 mm further out, and
    "id N  FAMILY  SIZE mm" under it, in rows on A4 pages (A3 when one tag does not fit on A4).
    Returns (pages, info): info holds the dpi, the paper, each page's size in pixels and
    millimetres and, per tag, its id, page and the side of its black square in pixels.
    """
    import cv2

    fam = family(name)
    ids = [int(i) for i in ids]
    if not ids:
        raise ValueError("tags: need at least one id")
    for i in ids:
        if not 0 <= i < fam.ids:
            raise ValueError(f"tags: id {i} out of range for {name} (ids 0-{fam.ids - 1})")
    if len(set(ids)) != len(ids):
        raise ValueError(f"tags: an id is given twice in {ids}")
    cells = fam.bits + 2
    box_mm = size_mm * (cells + 2 * QUIET_CELLS) / cells + 4.0  # the paper, and 2 mm to the cutting frame
    paper = next((p for p, (w, h) in PAGES_MM.items() if box_mm + 8.0 <= min(w, h) - 2 * margin_mm), None)
    if not (math.isfinite(size_mm) and size_mm >= 5.0) or paper is None:
        most = (PAGES_MM["A3"][0] - 2 * margin_mm - 12.0) * cells / (cells + 2 * QUIET_CELLS)
        raise ValueError(f"tags: --size-mm must be in [5, {most:.0f}] (an A3 page), got {size_mm!r}")
    px_per_mm = dpi / _MM_PER_INCH
    tag_px = round(size_mm * px_per_mm)  # OpenCV spreads the cells over it to the pixel
    quiet_px = round(tag_px * QUIET_CELLS / cells)
    cut_px = round(2.0 * px_per_mm)
    label_px = round(8.0 * px_per_mm)
    box_w = tag_px + 2 * (quiet_px + cut_px)
    box_h = box_w + label_px
    margin, gap = round(margin_mm * px_per_mm), round(4.0 * px_per_mm)
    width, height = (round(x * px_per_mm) for x in PAGES_MM[paper])
    per_row = max(1, (width - 2 * margin + gap) // (box_w + gap))
    per_page = per_row * max(1, (height - 2 * margin + gap) // (box_h + gap))
    thick = max(1, round(0.3 * px_per_mm))
    pages: list[np.ndarray] = []
    placed = []
    for k, tag_id in enumerate(ids):
        page, slot = divmod(k, per_page)
        if page == len(pages):
            pages.append(np.full((height, width), 255, np.uint8))
        sheet = pages[page]
        r, c = divmod(slot, per_row)
        x0, y0 = margin + c * (box_w + gap), margin + r * (box_h + gap)
        cv2.rectangle(sheet, (x0, y0), (x0 + box_w - 1, y0 + box_h - 1), 160, max(1, round(0.2 * px_per_mm)))
        tx, ty = x0 + quiet_px + cut_px, y0 + quiet_px + cut_px
        sheet[ty:ty + tag_px, tx:tx + tag_px] = cv2.aruco.generateImageMarker(dictionary(name), tag_id, tag_px, borderBits=1)
        text = f"id {tag_id}  {name}  {tag_px / px_per_mm:.1f} mm"
        scale = 3.0 * px_per_mm / 22.0  # Hershey simplex capitals are ~22 units high at scale 1
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        while tw > box_w - 2 * cut_px and scale > 0.2:  # long names under small tags
            scale *= 0.9
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        base = ty + tag_px + quiet_px + (label_px + th) // 2
        cv2.putText(sheet, text, (x0 + (box_w - tw) // 2, base), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA)
        placed.append({"id": tag_id, "page": page + 1, "x_px": tx, "y_px": ty, "side_px": tag_px})
    info = {"family": name, "dpi": dpi, "paper": paper, "pages": len(pages), "width_px": width, "height_px": height,
            "width_mm": width / px_per_mm, "height_mm": height / px_per_mm,
            "tag_mm": tag_px / px_per_mm, "asked_mm": float(size_mm), "tags": placed}
    return pages, info


def page_paths(out, pages: int) -> list:
    """Where the pages of a sheet go: ``out``, then ``out`` with -2, -3, ... before its suffix."""
    from pathlib import Path

    out = Path(out)
    return [out] + [out.with_name(f"{out.stem}-{k}{out.suffix}") for k in range(2, pages + 1)]


def write_png(path, img: np.ndarray, dpi: int) -> None:
    """Write ``img`` as a PNG that says its resolution (a pHYs chunk), so that printing it at 100%
    gives the physical size it was drawn for."""
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("tags: PNG encoding failed")
    data = buf.tobytes()
    ppm = round(dpi / 0.0254)  # pixels per metre
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_ihdr = 8 + 4 + 4 + 13 + 4  # signature, then IHDR: length, type, 13 bytes of data, CRC
    with open(path, "wb") as f:
        f.write(data[:end_ihdr] + chunk + data[end_ihdr:])
