"""`swarm targets`: the printable targets, at true size, in one PDF (docs/CAMERA.md, "Targets to print").

* the colour tag pairs of robots 1..N, in the sRGB colours at the middle of the detector's hue ranges,
  one strip per robot with its two discs at their spacing and an arrow to its front;
* the marker sheet: each robot's ArUco marker of the calibration's dictionary, at its size;
* the floor-survey markers (DICT_4X4_50, ids 41-49), sized for the calibration's camera so that their
  cells stay at least MIN_SURVEY_CELL_PX wide at the far corner of the floor it sees.

Every page carries a 100 mm scale bar and the sizes it was drawn at, so that a printer that scaled the
page ("fit to page") is caught with a ruler.  Pages are drawn with matplotlib on a figure of the paper's
size whose axes are the page in millimetres, and written with its PDF backend (PdfPages).
"""

from __future__ import annotations

import colorsys
import math
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure
from matplotlib.patches import Circle, FancyArrow, PathPatch, Rectangle
from matplotlib.path import Path as MplPath

from camera_node.calib import (
    MARKER_DICTIONARIES,
    MIN_SURVEY_CELL_PX,
    VIEW_MARGIN,
    Calibration,
    CameraError,
    CameraModel,
    HueClass,
    look_down_rotation,
    marker_cells,
    smallest_scale,
)

PAPERS = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0), "tabloid": (279.4, 431.8)}
"""Paper sizes (width, height) in mm."""
MARGIN_MM = 10.0
SURVEY_DICTIONARY = "DICT_4X4_50"
SURVEY_IDS = tuple(range(41, 50))
"""The survey markers' ids: 9 of them, above the robot ids a 50-marker dictionary leaves (remove them
from the floor after `swarm calibrate floor`: a marker detector would take them for robots)."""
SURVEY_HEADROOM = 1.1
"""Survey markers are sized for 10 % more than MIN_SURVEY_CELL_PX at the far corner."""
SCALE_BAR_MM = 100.0
INK = "black"
GREY = "0.55"


def tag_srgb(hue: HueClass) -> tuple[int, int, int]:
    """The sRGB colour (0-255) to print a tag of `hue` in: full saturation and value at the middle of
    its hue ranges (OpenCV hue h is 2h degrees), so that a print keeps the most room to either side."""
    r, g, b = colorsys.hsv_to_rgb((hue.centre * 2.0 / 360.0) % 1.0, 1.0, 1.0)
    return round(r * 255), round(g * 255), round(b * 255)


def straight_down(camera: CameraModel, height_m: float) -> CameraModel:
    """`camera` looking straight down from `height_m` above the floor origin: the pose to size targets
    by when the calibration has intrinsics only."""
    rot = look_down_rotation((0.0, 0.0))
    tvec = -rot @ np.array([0.0, 0.0, height_m])
    return replace(camera, rvec=cv2.Rodrigues(rot)[0].ravel(), tvec=tvec)


@dataclass(frozen=True, slots=True)
class SurveySize:
    size_mm: float
    cell_px: float  # the cells' width at the far corner of the floor the camera sees, at that size
    at: tuple[float, float]  # where that is (floor m)


def survey_size(camera: CameraModel, max_mm: float) -> SurveySize:
    """The survey markers' size for a camera with a pose: the smallest multiple of 10 mm whose cells
    are SURVEY_HEADROOM x MIN_SURVEY_CELL_PX wide where the camera sees the floor smallest (60 mm at
    least).  More than `max_mm` (what the paper holds with a white margin of one cell) is refused."""
    floor = camera.visible_floor(0.0, VIEW_MARGIN * camera.resolution[0])
    scale, at = smallest_scale(camera, floor, 0.0)
    cells = marker_cells(SURVEY_DICTIONARY)
    need_mm = MIN_SURVEY_CELL_PX * SURVEY_HEADROOM * cells / scale * 1000.0
    size = max(60.0, math.ceil(need_mm / 10.0 - 1e-9) * 10.0)
    if size > max_mm:
        raise CameraError(
            f"survey markers for this camera need to be {size:.0f} mm wide ({scale / 1000:.2f} px per mm "
            f"at ({at[0]:.2f}, {at[1]:.2f})), more than the paper holds ({max_mm:.0f} mm): use larger "
            "paper (--paper a3), a higher resolution, or a camera closer to the floor"
        )
    return SurveySize(size, scale * size / 1000.0 / cells, at)


def max_survey_mm(paper: str) -> float:
    """The widest survey marker a sheet holds with a white margin of one cell on each side."""
    short = min(PAPERS[paper])
    cells = marker_cells(SURVEY_DICTIONARY)
    return math.floor(short * cells / (cells + 2) / 10.0) * 10.0


# ---------------------------------------------------------------------------------------------------
# Drawing


def _page(paper: str) -> tuple[Figure, Axes]:
    """A figure of the paper's size whose axes are the whole page, in millimetres from bottom left."""
    w, h = PAPERS[paper]
    fig = Figure(figsize=(w / 25.4, h / 25.4))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0.0, w)
    ax.set_ylim(0.0, h)
    ax.axis("off")
    return fig, ax


def _frame(ax: Axes, paper: str, title: str, sizes: str, page: str) -> None:
    """The title and the sizes at the top; the scale bar and the printing note at the bottom."""
    w, h = PAPERS[paper]
    top = h - MARGIN_MM
    ax.text(MARGIN_MM, top, title, fontsize=11, weight="bold", va="top")
    ax.text(w - MARGIN_MM, top, page, fontsize=8, va="top", ha="right", color=GREY)
    ax.text(
        MARGIN_MM, top - 5.0, textwrap.fill(sizes, int((w - 2 * MARGIN_MM) * 0.8)), fontsize=6.5, va="top"
    )
    y = MARGIN_MM + 6.0
    ax.add_patch(Rectangle((MARGIN_MM, y), SCALE_BAR_MM, 2.0, facecolor=INK, edgecolor="none"))
    for k in range(11):
        tick = 4.0 if k % 5 == 0 else 2.5
        ax.add_patch(Rectangle((MARGIN_MM + 10.0 * k - 0.15, y - tick), 0.3, tick, facecolor=INK, lw=0))
    ax.text(MARGIN_MM, y + 3.5, f"{SCALE_BAR_MM:.0f} mm", fontsize=7.5)
    ax.text(
        MARGIN_MM + SCALE_BAR_MM + 6.0,
        y + 1.0,
        "Measure this bar: it must be 100 mm. If it is not, print again\n"
        "at 100 % (actual size), not 'fit to page': every size on the\n"
        "sheet is off by the same factor.",
        fontsize=6.5,
        va="center",
    )


def _marker_patch(dictionary: str, marker_id: int, x: float, y: float, side: float) -> PathPatch:
    """A marker's black cells as one compound path (no seams between cells), its black square's
    bottom-left corner at (x, y) mm, `side` mm wide; the image's top row is the marker's top edge."""
    cells = marker_cells(dictionary)
    bits = cv2.aruco.generateImageMarker(
        cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[dictionary]), marker_id, cells, borderBits=1
    )
    cell = side / cells
    verts, codes = [], []
    for row, col in zip(*np.nonzero(bits < 128), strict=True):
        x0, y0 = x + col * cell, y + (cells - 1 - row) * cell
        verts += [(x0, y0), (x0 + cell, y0), (x0 + cell, y0 + cell), (x0, y0 + cell), (x0, y0)]
        codes += [MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY]
    return PathPatch(MplPath(verts, codes), facecolor=INK, edgecolor="none", lw=0)


def _grid(paper: str, cell_w: float, cell_h: float) -> list[tuple[float, float]]:
    """Bottom-left corners of the cells that fit between the header (14 mm) and the scale bar (22 mm),
    rows from the top."""
    w, h = PAPERS[paper]
    cols = max(int((w - 2 * MARGIN_MM) // cell_w), 1)
    rows = max(int((h - 2 * MARGIN_MM - 36.0) // cell_h), 1)
    left = (w - cols * cell_w) / 2
    top = h - MARGIN_MM - 14.0
    return [(left + c * cell_w, top - (r + 1) * cell_h) for r in range(rows) for c in range(cols)]


def _sheets(
    paper: str, ids: list[int], slots: list[tuple[float, float]], title: str, sizes: str, label: str
) -> Iterator[tuple[Figure, Axes, list[tuple[int, tuple[float, float]]]]]:
    """As many pages as `ids` need, `len(slots)` robots to a page: each page framed, and its robots
    with their slots."""
    chunks = [ids[i : i + len(slots)] for i in range(0, len(ids), len(slots))]
    for n, chunk in enumerate(chunks):
        fig, ax = _page(paper)
        _frame(ax, paper, f"{title}, robots {chunk[0]}-{chunk[-1]}", sizes, f"{label} {n + 1}/{len(chunks)}")
        yield fig, ax, list(zip(chunk, slots, strict=False))


def tag_pages(calib: Calibration, ids: list[int], paper: str) -> Iterator[Figure]:
    """The tag pairs of `ids`: a strip per robot, front disc at the top, an arrow to the front between
    them, cut along the dashed line and lay it on the robot's top, arrow forward, centred."""
    tags = calib.tags
    colours = {h.name: tag_srgb(h) for h in tags.hues}
    d, gap = tags.diameter_m * 1000.0, tags.spacing_m * 1000.0
    slots = _grid(paper, d + 26.0, gap + d + 14.0)
    sizes = (
        f"discs {d:g} mm across, {gap:g} mm apart centre to centre (tags.diameter_m, tags.spacing_m). "
        "Colours: the middle of each hue range; run `swarm calibrate colors` on a frame of them."
    )
    for fig, ax, placed in _sheets(paper, ids, slots, "Colour tags", sizes, "tags"):
        for rid, (x0, y0) in placed:
            front, rear = tags.ids[rid]
            cx, fy = x0 + (d + 26.0) / 2, y0 + 10.0 + gap + d / 2
            for name, cy in ((front, fy), (rear, fy - gap)):
                ax.add_patch(Circle((cx, cy), d / 2, facecolor=np.array(colours[name]) / 255, lw=0))
            ax.add_patch(FancyArrow(cx, fy - gap + d / 2 + 2, 0, gap - d - 4, width=0.6, head_width=3,
                                    head_length=3, length_includes_head=True, color=GREY, lw=0))  # fmt: skip
            ax.add_patch(Rectangle((cx - d / 2 - 4, fy - gap - d / 2 - 4), d + 8, gap + d + 8, fill=False,
                                   ls=(0, (2, 2)), lw=0.4, edgecolor=GREY))  # fmt: skip
            ax.text(cx, y0 + 3.0, f"robot {rid}: {front} / {rear}", fontsize=6.5, ha="center", va="center")
        yield fig


def marker_pages(calib: Calibration, ids: list[int], paper: str) -> Iterator[Figure]:
    """Each robot's marker at the calibration's size, with a 4 mm white margin to cut along (the
    robot's white top is the marker's quiet zone), top edge to the robot's front."""
    m = calib.markers
    side = m.size_m * 1000.0
    slots = _grid(paper, side + 12.0, side + 14.0)
    sizes = (
        f"{m.dictionary}, black square {side:g} mm wide (markers.size_m). Lay each on its robot's white top, "
        "centred, its top edge (the label's side) to the front."
    )
    for fig, ax, placed in _sheets(paper, ids, slots, "Markers", sizes, "markers"):
        for rid, (x0, y0) in placed:
            x, y = x0 + 6.0, y0 + 8.0
            ax.add_patch(_marker_patch(m.dictionary, rid, x, y, side))
            ax.add_patch(Rectangle((x - 4, y - 4), side + 8, side + 8, fill=False, ls=(0, (2, 2)), lw=0.4,
                                   edgecolor=GREY))  # fmt: skip
            ax.text(x + side / 2, y + side + 6.0, f"robot {rid}: front", fontsize=6.5, ha="center")
        yield fig


def survey_pages(size: SurveySize, paper: str) -> Iterator[Figure]:
    """One survey marker per sheet (the paper is its white margin), with ticks at the middle of each
    side, outside the margin, to find its centre when surveying."""
    w, h = PAPERS[paper]
    side = size.size_mm
    cell = side / marker_cells(SURVEY_DICTIONARY)
    sizes = (
        f"{SURVEY_DICTIONARY}, black square {side:g} mm wide (survey size_m {side / 1000:g}), sized for "
        f"{size.cell_px:.1f} px per cell at the far corner. Keep one cell ({cell:.0f} mm) of white around it."
    )
    for n, marker_id in enumerate(SURVEY_IDS):
        fig, ax = _page(paper)
        _frame(ax, paper, f"Floor survey marker {marker_id}", sizes, f"survey {n + 1}/{len(SURVEY_IDS)}")
        x, y = (w - side) / 2, (h - side) / 2
        ax.add_patch(_marker_patch(SURVEY_DICTIONARY, marker_id, x, y, side))
        cx, cy, reach = w / 2, h / 2, side / 2 + cell * 1.2
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            ends = [(cx + dx * reach, cy + dy * reach), (cx + dx * (reach + 6), cy + dy * (reach + 6))]
            ax.plot(*zip(*ends, strict=True), color=INK, lw=0.4)
        note = f"marker {marker_id}: its centre is where the ticks' lines cross; lay it at any rotation"
        ax.text(cx, y - cell * 1.2 - 9, note, fontsize=7, ha="center")
        yield fig


@dataclass(frozen=True, slots=True)
class TargetsWritten:
    pages: dict[str, int]  # section -> pages
    survey: SurveySize | None


def write_targets(
    path: Path,
    calib: Calibration,
    ids: list[int],
    paper: str = "a4",
    survey_camera: CameraModel | None = None,
) -> TargetsWritten:
    """Write the tag pages, the marker pages and (with a posed `survey_camera`) the survey pages of
    robots `ids` into one PDF at `path`."""
    survey = None if survey_camera is None else survey_size(survey_camera, max_survey_mm(paper))
    limit = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[calib.markers.dictionary]).bytesList.shape[
        0
    ]
    marker_ids = [i for i in ids if i < limit]
    sections = {
        "tags": tag_pages(calib, ids, paper),
        "markers": marker_pages(calib, marker_ids, paper),
        "survey": survey_pages(survey, paper) if survey is not None else iter(()),
    }
    pages = dict.fromkeys(sections, 0)
    with PdfPages(path, metadata={"Title": "zenoh-swarm targets", "Creator": "swarm targets"}) as pdf:
        for name, figures in sections.items():
            for fig in figures:
                pdf.savefig(fig)
                pages[name] += 1
    return TargetsWritten(pages, survey)
