"""The synthetic overhead camera: what the calibrated camera would see of the virtual world's truth.

The scene is drawn in an ideal pinhole image (the calibration's intrinsics on a canvas large enough for
the whole distorted view), with sub-pixel anti-aliased polygons projected through the camera pose, each
at its own height: robot bodies (a cylinder: hull of bottom and top discs), tags or markers on top,
obstacles.  Then the lens distortion is applied with a precomputed remap, and the sensor effects: uneven
light or colour casts, defocus and motion blur, noise, and JPEG.  The ground truth is the input, so
detection accuracy is measurable.  Everything per-camera (maps, light fields) is computed once, and the
still scene (the floor and what lies on it) once per change, through the optics too: a frame takes the
optics again only in a patch about each robot, as far as the blurs carry it, so it costs the sensor
effects and a few patches, and is the same image, bit for bit, as the whole frame through the optics
(`Renderer.ideal`).  The live synthetic camera renders and detects 30 frames a second beside the
swarm it films (docs/CAMERA.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from camera_node.calib import MARKER_DICTIONARIES, Calibration
from shared.control.limit_cycle import Obstacle
from shared.geometry import Pose, wrap

LIGHTS = ("good", "dim", "gradient", "wb_warm", "wb_cool", "tungsten")
FLOOR_BGR = (172, 174, 170)
FLOORS = {
    "grey": FLOOR_BGR,
    "beige": (150, 190, 214),  # a light wooden or sand-coloured floor
    "blue": (150, 96, 52),  # a blue foam mat
    "green": (70, 130, 60),  # a green mat
    "white": (226, 228, 230),  # white vinyl or painted concrete: as bright as the robots' tops
}
"""Floor colours (BGR, before light) for RenderOptions.floor_bgr."""
PRINTED_SRGB = {
    "red": (255, 0, 0),
    "orange": (255, 165, 0),
    "yellow": (255, 255, 0),
    "lime": (0, 255, 0),
    "green": (0, 128, 0),
    "cyan": (0, 255, 255),
    "blue": (0, 0, 255),
    "violet": (238, 130, 238),
    "magenta": (255, 0, 255),
}
"""Tags printed in plain named sRGB colours (CSS names, as RGB) instead of the detector's ideal hues:
RenderOptions.tag_rgb=PRINTED_SRGB draws what a user who prints "violet" gets."""
BODY_SIDE_BGR = (150, 150, 155)
BODY_TOP_BGR = (226, 228, 228)
OBSTACLE_BGR = (28, 26, 30)
SHIFT = 4  # fixed-point bits for sub-pixel polygon vertices
_ONE = 1 << SHIFT
_NOISE_PAD = 64

_BOX_MARGIN_PX = 3
"""How far beyond a robot's outline its drawing reaches in the frame: anti-aliasing and the remap's
interpolation take 2 px (tests/test_vision.py: barrel and pincushion lenses), and one is spare."""
Row = tuple[int, float, float, float]
_SceneKey = tuple[
    tuple[Obstacle, ...],
    tuple[tuple[float, float, float, tuple[int, ...]], ...],
    tuple[tuple[int, float, float], ...],
    float,
    str,
]


@dataclass(frozen=True, slots=True)
class _Scene:
    """The still scene of `key`: its ideal canvas, and that canvas through the optics."""

    key: _SceneKey
    ideal: np.ndarray
    optics: np.ndarray


@dataclass(frozen=True, slots=True)
class RenderOptions:
    """Scene, sensor and light effects.  `light`: good (slight vignetting), dim (45 %), gradient
        (50-115 % across the image), wb_warm / wb_cool (red and blue gains +-`wb_shift`), tungsten
        (uncorrected incandescent light: strong orange cast).  `blur_sigma_px` is a Gaussian blur and
        `defocus_px` the radius of a disc (pillbox) kernel, what an out-of-focus lens does; `motion_blur_px`
        smears the whole frame horizontally, while `exposure_s` smears each robot along its own velocity
        (Renderer.render's `velocities`).  `floor_bgr` is the floor's colour (FLOORS), `tag_rgb` maps tag
        colour names to the sRGB colours they are drawn in (PRINTED_SRGB; unnamed ones keep their ideal
        hue).  `crosstalk` mixes that fraction of each colour channel into each of the other two, the
    desaturation of a real sensor's overlapping colour filters (0.15 takes a pure red to saturation 200 of
    255), and `bayer` samples the frame through an RGGB mosaic and demosaics it, as a colour camera does."""

    light: str = "good"
    wb_shift: float = 0.3
    noise_sigma: float = 2.0
    blur_sigma_px: float = 0.6
    defocus_px: float = 0.0
    motion_blur_px: float = 0.0
    exposure_s: float = 0.015
    jpeg_quality: int | None = 90
    target: str = "tags"  # or "markers"
    floor_bgr: tuple[int, int, int] = FLOOR_BGR
    tag_rgb: Mapping[str, tuple[int, int, int]] | None = None
    crosstalk: float = 0.0
    bayer: bool = False

    def __post_init__(self) -> None:
        if self.light not in LIGHTS:
            raise ValueError(f"light {self.light!r} is not one of {', '.join(LIGHTS)}")
        if self.target not in ("tags", "markers"):
            raise ValueError("target must be tags or markers")


def rows_of(truth: Mapping[int, Pose] | Iterable[Row]) -> list[Row]:
    """Truth as rows (id, x, y, theta), from a dict of Poses or from rows."""
    if isinstance(truth, Mapping):
        return [(int(rid), p.x, p.y, p.theta) for rid, p in truth.items()]
    return [(int(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in truth]


def hue_bgr(hue: float, value: int = 235) -> tuple[int, int, int]:
    """The fully saturated BGR colour of an OpenCV hue."""
    hsv = np.array([[[round(hue) % 180, 255, value]]], np.uint8)
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


class Renderer:
    """Draws frames of one camera.  Build it once per camera (it precomputes the distortion maps)."""

    def __init__(self, calib: Calibration, options: RenderOptions | None = None) -> None:
        calib.require_pose()
        self.calib = calib
        self.options = options or RenderOptions()
        cam = calib.camera
        self.width, self.height = cam.resolution
        self._rot = cam.rotation
        self._tvec = np.asarray(cam.tvec, np.float64).reshape(3)
        # Where every output pixel comes from in the ideal pinhole image: its undistorted position.
        grid = np.stack(np.meshgrid(np.arange(self.width), np.arange(self.height)), -1).reshape(-1, 2)
        norm = cam.undistort(grid.astype(np.float64))
        fx, fy, cx, cy = cam.matrix[0, 0], cam.matrix[1, 1], cam.matrix[0, 2], cam.matrix[1, 2]
        ideal = np.column_stack([norm[:, 0] * fx + cx, norm[:, 1] * fy + cy])
        lo = np.floor(ideal.min(axis=0)) - 2
        hi = np.ceil(ideal.max(axis=0)) + 2
        self._offset = -lo  # ideal canvas pixel = ideal pixel + offset
        self._canvas_size = (int(hi[0] - lo[0]), int(hi[1] - lo[1]))
        self._k = np.array([[fx, 0, cx + self._offset[0]], [0, fy, cy + self._offset[1]], [0, 0, 1.0]])
        maps = (ideal + self._offset).astype(np.float32).reshape(self.height, self.width, 2)
        self._map1, self._map2 = cv2.convertMaps(maps, None, cv2.CV_16SC2)
        self._tag_bgr = {h.name: hue_bgr(h.centre) for h in calib.tags.hues}
        for name, (r, g, b) in (self.options.tag_rgb or {}).items():
            self._tag_bgr[name] = (b, g, r)
        self._gain: dict[str, np.ndarray] = {}
        self._scene: _Scene | None = None
        self._markers: dict[int, np.ndarray] = {}
        self._noise: np.ndarray | None = None
        self._marker_dict = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[calib.markers.dictionary])

    # -- geometry ------------------------------------------------------------------------------------

    def project(self, points: np.ndarray) -> np.ndarray:
        """Floor points (N, 3) -> ideal canvas pixels (N, 2) (pinhole, no distortion)."""
        cam = points @ self._rot.T + self._tvec
        uv = cam @ self._k.T
        return uv[:, :2] / uv[:, 2:3]

    def _disc(self, x: float, y: float, z: float, radius: float) -> np.ndarray:
        r_px = radius * self._k[0, 0] / 2.0
        n = int(min(max(2 * math.pi * r_px / 2.5, 24), 128))
        a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        pts = np.column_stack([x + radius * np.cos(a), y + radius * np.sin(a), np.full(n, z)])
        return self.project(pts)

    @staticmethod
    def _fill(img: np.ndarray, poly: np.ndarray, bgr: tuple[int, int, int], origin=(0.0, 0.0)) -> None:
        """Fill a canvas polygon into `img`, whose pixel (0, 0) is canvas pixel `origin`."""
        pts = np.round((poly - origin) * _ONE).astype(np.int32)
        cv2.fillPoly(img, [pts], bgr, lineType=cv2.LINE_AA, shift=SHIFT)

    # -- scene -----------------------------------------------------------------------------------------

    def _scene_of(self, key: _SceneKey) -> _Scene:
        """The still part of the scene (floor, obstacles, floor objects and markers) as the ideal canvas
        and through the optics, cached: it changes far less often than the robots move."""
        if self._scene is not None and self._scene.key == key:
            return self._scene
        obstacles, floor_objects, floor_markers, marker_size_m, light = key
        w, h = self._canvas_size
        img = np.empty((h, w, 3), np.uint8)
        img[:] = self.options.floor_bgr
        # a faint fixed floor texture, so that the floor is not a perfectly flat colour
        texture = np.random.default_rng(7).normal(0.0, 3.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
        texture = cv2.resize(texture, (w, h), interpolation=cv2.INTER_LINEAR)
        img = cv2.add(img, cv2.merge([texture] * 3), dtype=cv2.CV_8U)
        z = self.calib.obstacles.height_m
        for ob in obstacles:
            self._fill(img, self._disc(ob.x, ob.y, z, ob.radius_m), OBSTACLE_BGR)
        for ox, oy, radius, bgr in floor_objects:
            self._fill(img, self._disc(ox, oy, 0.0, radius), bgr)
        for marker_id, mx, my in floor_markers:
            self._draw_marker(img, marker_id, mx, my, 0.0, math.pi / 2, marker_size_m)
        self._scene = _Scene(key, img, self._optics(img, light))
        return self._scene

    def _robot_box(self, row: Row, velocity: tuple[float, float, float] | None) -> tuple[int, int, int, int]:
        """The output pixels (x0, y0, x1, y1) that a robot's drawing can reach once distorted: the
        bounding box of the cylinder about it that holds its body, tags or marker (at both ends of the
        exposure when it moves), with a margin for anti-aliasing, interpolation and the polygons'
        chords."""
        cal = self.calib
        reach = max(
            cal.robots.body_radius_m,
            (cal.tags.spacing_m + cal.tags.diameter_m) / 2,
            cal.markers.size_m / math.sqrt(2.0),
        )
        top = max(cal.robots.height_m, cal.tags.height_m, cal.markers.height_m)
        _, x, y, _ = row
        ends = [(x, y)]
        if velocity is not None and self.options.exposure_s > 0:
            half_t = self.options.exposure_s / 2
            ends = [(x + k * velocity[0] * half_t, y + k * velocity[1] * half_t) for k in (-1, 1)]
        a = np.linspace(0.0, 2 * math.pi, 48, endpoint=False)
        ring = np.column_stack([np.cos(a), np.sin(a)]) * reach
        pts = np.vstack(
            [np.column_stack([ring + end, np.full(len(a), z)]) for end in ends for z in (0.0, top)]
        )
        px = self.calib.camera.project(pts)
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - _BOX_MARGIN_PX
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + _BOX_MARGIN_PX + 1
        return int(x0), int(y0), int(x1), int(y1)

    def _draw_robot(
        self, img: np.ndarray, rid: int, x: float, y: float, theta: float, origin=(0.0, 0.0), part="all"
    ) -> None:
        """A robot's `part`: "side" (its body's hull), "top" (the white top with its tags or marker) or
        "all".  All robots are the same height, so drawing every side before any top is the
        painter's algorithm done right: a neighbour's side never covers a top."""
        cal = self.calib
        r, top = cal.robots.body_radius_m, cal.robots.height_m
        if part != "top":
            hull = cv2.convexHull(
                np.vstack([self._disc(x, y, 0.0, r), self._disc(x, y, top, r)]).astype(np.float32)
            ).reshape(-1, 2)
            self._fill(img, hull, BODY_SIDE_BGR, origin)
        if part == "side":
            return
        self._fill(img, self._disc(x, y, top, r), BODY_TOP_BGR, origin)
        c, s = math.cos(theta), math.sin(theta)
        if self.options.target == "tags":
            tags = cal.tags
            pair = tags.ids.get(rid)
            if pair is None:
                return
            half = tags.spacing_m / 2
            for sign, name in ((1.0, pair[0]), (-1.0, pair[1])):
                disc = self._disc(
                    x + sign * half * c, y + sign * half * s, tags.height_m, tags.diameter_m / 2
                )
                self._fill(img, disc, self._tag_bgr[name], origin)
        else:
            m = cal.markers
            self._draw_marker(img, rid, x, y, m.height_m, theta, m.size_m, origin)

    def _draw_moving_robot(
        self, img: np.ndarray, row: Row, velocity: tuple[float, float, float], exposure_s: float, part: str
    ) -> None:
        """A robot moving at `velocity` (vx, vy m/s, omega rad/s) while the shutter is open: the mean of
        sub-frames along its path, centred on its pose (the pose at mid-exposure), drawn over what
        `img` already shows there.  One sub-frame per 0.5 px of travel of the body's rim."""
        rid, x, y, theta = row
        vx, vy, omega = velocity
        half_t = exposure_s / 2
        ends = [(x + k * vx * half_t, y + k * vy * half_t, theta + k * omega * half_t) for k in (-1, 1)]
        rims = [
            self._disc(ex, ey, self.calib.robots.height_m, self.calib.robots.body_radius_m)
            for ex, ey, _ in ends
        ]
        travel = float(np.max(np.hypot(*(rims[1] - rims[0]).T)))
        travel += abs(omega) * exposure_s * float(np.ptp(rims[0][:, 0])) / 2
        if travel < 0.25:
            self._draw_robot(img, rid, x, y, theta, part=part)
            return
        every = np.vstack(
            rims
            + [np.vstack([self._disc(ex, ey, 0.0, self.calib.robots.body_radius_m) for ex, ey, _ in ends])]
        )
        x0, y0 = np.maximum(np.floor(every.min(axis=0)).astype(int) - 2, 0)
        x1, y1 = np.minimum(np.ceil(every.max(axis=0)).astype(int) + 3, (img.shape[1], img.shape[0]))
        if x1 <= x0 or y1 <= y0:
            return
        background = img[y0:y1, x0:x1].copy()
        steps = int(min(max(math.ceil(travel / 0.5) + 1, 2), 32))
        total = np.zeros(background.shape, np.float32)
        for t in np.linspace(-half_t, half_t, steps):
            sub = background.copy()
            self._draw_robot(sub, rid, x + vx * t, y + vy * t, theta + omega * t, (x0, y0), part)
            total += sub
        img[y0:y1, x0:x1] = np.clip(total / steps + 0.5, 0, 255).astype(np.uint8)

    def _marker_texture(self, marker_id: int) -> np.ndarray:
        if marker_id not in self._markers:
            cells = self._marker_dict.markerSize + 2
            side = cells * 12
            tex = cv2.aruco.generateImageMarker(self._marker_dict, marker_id, side, borderBits=1)
            self._markers[marker_id] = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
        return self._markers[marker_id]

    def _draw_marker(
        self,
        img: np.ndarray,
        marker_id: int,
        x: float,
        y: float,
        z: float,
        theta: float,
        size: float,
        origin=(0.0, 0.0),
    ) -> None:
        """A marker lying face up, its top edge (corners 0 -> 1) towards `theta`."""
        if not 0 <= marker_id < self._marker_dict.bytesList.shape[0]:
            return
        f = np.array([math.cos(theta), math.sin(theta)]) * size / 2
        left = np.array([-math.sin(theta), math.cos(theta)]) * size / 2
        c = np.array([x, y])
        corners = np.array([c + f + left, c + f - left, c - f - left, c - f + left])
        dst = self.project(np.column_stack([corners, np.full(4, z)])) - origin
        self.warp_to_pixels(img, self._marker_texture(marker_id), dst)

    @staticmethod
    def warp_to_pixels(img: np.ndarray, texture: np.ndarray, dst: np.ndarray) -> None:
        th, tw = texture.shape[:2]
        x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, img.shape[1]), min(y1, img.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float32)
        homography = cv2.getPerspectiveTransform(src, (dst - [x0, y0]).astype(np.float32))
        roi = img[y0:y1, x0:x1]
        cv2.warpPerspective(
            texture,
            homography,
            (x1 - x0, y1 - y0),
            dst=roi,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )

    # -- sensor ----------------------------------------------------------------------------------------

    def _light_gain(self, light: str) -> np.ndarray:
        """Per-pixel, per-channel gain x128 (uint8) of a light setting, with the lens's vignetting."""
        if light not in self._gain:
            w, h = self.width, self.height
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
            field = 1.0 - 0.12 * r2
            s = self.options.wb_shift
            channel = {
                "good": (1.0, 1.0, 1.0),
                "dim": (0.45, 0.45, 0.45),
                "gradient": (1.0, 1.0, 1.0),
                "wb_warm": (1.0 - s, 1.0, 1.0 + s),
                "wb_cool": (1.0 + s, 1.0, 1.0 - s),
                "tungsten": (0.55, 0.85, 1.25),
            }[light]
            if light == "gradient":
                field = field * (0.5 + 0.65 * xx / w)
            gain = np.stack([field * g for g in channel], -1)
            self._gain[light] = np.clip(gain * 128.0, 0, 255).astype(np.uint8)
        return self._gain[light]

    def _noise_bank(self) -> np.ndarray:
        if self._noise is None:
            shape = (self.height + _NOISE_PAD, self.width + _NOISE_PAD, 3)
            bank = np.random.default_rng(11).normal(128.0, self.options.noise_sigma, shape)
            self._noise = np.clip(bank, 0, 255).astype(np.uint8)
        return self._noise

    def finish(self, ideal: np.ndarray, rng: np.random.Generator, light: str | None = None) -> np.ndarray:
        """Ideal canvas -> camera frame: distortion, light, blur, noise, JPEG."""
        return self._sensor(self._optics(ideal, light or self.options.light), rng)

    def _filter_reach_px(self) -> int:
        """How far the blurs carry a pixel's value (their kernels' radius, summed)."""
        opt = self.options
        reach = 0
        if opt.motion_blur_px > 0:
            reach += max(round(opt.motion_blur_px), 1) // 2
        if opt.defocus_px > 0:
            reach += math.ceil(opt.defocus_px + 0.5)
        if opt.blur_sigma_px > 0:
            reach += math.ceil(4.0 * opt.blur_sigma_px) + 1  # (OpenCV's kernel for 8 bits: 3 sigma)
        return reach

    def _optics(
        self, ideal: np.ndarray, light: str, box: tuple[int, int, int, int] | None = None
    ) -> np.ndarray:
        """The lens and the light: distortion, colour crosstalk, light and blur, of the output pixels in
        `box` (x0, y0, x1, y1; None: the whole frame).  The blurs treat the box's edge as the frame's, so
        only its pixels farther than `_filter_reach_px` from an edge inside the frame are exact."""
        opt = self.options
        x0, y0, x1, y1 = (0, 0, self.width, self.height) if box is None else box
        frame = cv2.remap(ideal, self._map1[y0:y1, x0:x1], self._map2[y0:y1, x0:x1], cv2.INTER_LINEAR)
        if opt.crosstalk > 0:
            c = opt.crosstalk
            mix = np.full((3, 3), c, np.float32) + np.eye(3, dtype=np.float32) * (1.0 - 3.0 * c)
            frame = cv2.transform(frame, mix)
        frame = cv2.multiply(frame, self._light_gain(light)[y0:y1, x0:x1], scale=1.0 / 128.0)
        if opt.motion_blur_px > 0:
            n = max(round(opt.motion_blur_px), 1)
            kernel = np.zeros((n, n), np.float32)
            kernel[n // 2, :] = 1.0 / n
            frame = cv2.filter2D(frame, -1, kernel)
        if opt.defocus_px > 0:
            frame = cv2.filter2D(frame, -1, disc_kernel(opt.defocus_px))
        if opt.blur_sigma_px > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), opt.blur_sigma_px)
        return frame

    def _sensor(self, frame: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The sensor and the encoder: noise, Bayer mosaic, JPEG."""
        opt = self.options
        if opt.noise_sigma > 0:
            # A random window of a fixed noise bank: drawing fresh Gaussian noise every frame is slow.
            dx, dy = rng.integers(0, _NOISE_PAD, 2)
            noise = self._noise_bank()[dy : dy + self.height, dx : dx + self.width]
            frame = cv2.addWeighted(frame, 1.0, noise, 1.0, -128.0)
        if opt.bayer:
            frame = demosaiced(frame)
        if opt.jpeg_quality is not None:
            _, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, opt.jpeg_quality])
            frame = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return frame

    def _redo(self, frame: np.ndarray, ideal: np.ndarray, box: tuple[int, int, int, int], light: str) -> None:
        """Put into `frame` (the still scene through the optics) what the optics make of `ideal` in
        `box`, as far as the blurs carry it: a frame that differs from the still one only there costs
        the optics of a few robot-sized patches, not of the whole frame."""
        reach = self._filter_reach_px()
        w, h = self.width, self.height
        x0, y0, x1, y1 = box
        paste = (max(x0 - reach, 0), max(y0 - reach, 0), min(x1 + reach, w), min(y1 + reach, h))
        if paste[2] <= paste[0] or paste[3] <= paste[1]:
            return  # (off the frame)
        read = (
            max(x0 - 2 * reach, 0),
            max(y0 - 2 * reach, 0),
            min(x1 + 2 * reach, w),
            min(y1 + 2 * reach, h),
        )
        patch = self._optics(ideal, light, read)
        px0, py0, px1, py1 = paste
        frame[py0:py1, px0:px1] = patch[py0 - read[1] : py1 - read[1], px0 - read[0] : px1 - read[0]]

    def render(
        self,
        truth: Mapping[int, Pose] | Iterable[Row],
        obstacles: Sequence[Obstacle] = (),
        rng: np.random.Generator | None = None,
        *,
        light: str | None = None,
        floor_markers: Sequence[tuple[int, float, float]] = (),
        floor_marker_size_m: float = 0.1,
        velocities: Mapping[int, tuple[float, float, float]] | None = None,
        floor_objects: Sequence[tuple[float, float, float, tuple[int, int, int]]] = (),
    ) -> np.ndarray:
        """One BGR frame of robots (`truth`: {id: Pose} or rows (id, x, y, theta)) and obstacles.
        `floor_markers` (id, x, y) are markers of the calibration's dictionary lying on the floor, top
        edge towards +y (for floor calibration).  `velocities` {id: (vx, vy m/s, omega rad/s)} blurs each
        of those robots along its own motion over the options' exposure (the truth is the pose at
        mid-exposure).  `floor_objects` (x, y, radius m, BGR) are coloured discs lying on the floor:
        distractors such as toys, tape or paper."""
        rng = rng if rng is not None else np.random.default_rng()
        light = light or self.options.light
        scene, ideal, boxes = self._draw(
            truth, obstacles, floor_markers, floor_marker_size_m, velocities, floor_objects, light
        )
        frame = scene.optics.copy()
        for box in boxes:
            self._redo(frame, ideal, box, light)
        return self._sensor(frame, rng)

    def ideal(
        self,
        truth: Mapping[int, Pose] | Iterable[Row],
        obstacles: Sequence[Obstacle] = (),
        *,
        floor_markers: Sequence[tuple[int, float, float]] = (),
        floor_marker_size_m: float = 0.1,
        velocities: Mapping[int, tuple[float, float, float]] | None = None,
        floor_objects: Sequence[tuple[float, float, float, tuple[int, int, int]]] = (),
    ) -> np.ndarray:
        """The ideal pinhole canvas of the scene that `render` takes through the optics and the sensor
        (`render(...)` equals `finish(ideal(...), rng)`)."""
        light = self.options.light
        return self._draw(
            truth, obstacles, floor_markers, floor_marker_size_m, velocities, floor_objects, light
        )[1]

    def _draw(
        self,
        truth: Mapping[int, Pose] | Iterable[Row],
        obstacles: Sequence[Obstacle],
        floor_markers: Sequence[tuple[int, float, float]],
        floor_marker_size_m: float,
        velocities: Mapping[int, tuple[float, float, float]] | None,
        floor_objects: Sequence[tuple[float, float, float, tuple[int, int, int]]],
        light: str,
    ) -> tuple[_Scene, np.ndarray, list[tuple[int, int, int, int]]]:
        """The still scene, the ideal canvas with the robots drawn over it, and each robot's box."""
        key: _SceneKey = (
            tuple(obstacles),
            tuple((float(x), float(y), float(r), tuple(map(int, bgr))) for x, y, r, bgr in floor_objects),
            tuple((int(i), float(x), float(y)) for i, x, y in floor_markers),
            float(floor_marker_size_m),
            light,
        )
        scene = self._scene_of(key)
        ideal = scene.ideal.copy()
        moving = velocities or {}
        rows = rows_of(truth)
        for part in ("side", "top"):
            for row in rows:
                if row[0] in moving and self.options.exposure_s > 0:
                    self._draw_moving_robot(ideal, row, moving[row[0]], self.options.exposure_s, part)
                else:
                    self._draw_robot(ideal, *row, part=part)
        return scene, ideal, [self._robot_box(row, moving.get(row[0])) for row in rows]

    def render_board(
        self,
        rvec: np.ndarray,
        tvec: np.ndarray,
        pattern: tuple[int, int],
        square_m: float,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """A chessboard (`pattern` inner corners) held in front of the camera at board->camera pose
        (rvec, tvec); the board's origin is its first inner corner."""
        cols, rows = pattern[0] + 1, pattern[1] + 1
        px = 24
        border = px
        board = np.full((rows * px + 2 * border, cols * px + 2 * border), 255, np.uint8)
        for i in range(rows):
            for j in range(cols):
                if (i + j) % 2 == 0:
                    board[
                        border + i * px : border + (i + 1) * px, border + j * px : border + (j + 1) * px
                    ] = 0
        texture = cv2.cvtColor(board, cv2.COLOR_GRAY2BGR)
        # texture pixel (u, v) <-> board point ((u - border - px) / px * square, same for v)
        extent = np.array(
            [[0, 0], [board.shape[1], 0], [board.shape[1], board.shape[0]], [0, board.shape[0]]]
        )
        pts = (extent - border - px) / px * square_m
        rot = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
        cam = np.column_stack([pts, np.zeros(4)]) @ rot.T + np.asarray(tvec, np.float64).reshape(3)
        uv = cam @ self._k.T
        w, h = self._canvas_size
        ideal = np.empty((h, w, 3), np.uint8)
        ideal[:] = (90, 95, 92)
        self.warp_to_pixels(ideal, texture, uv[:, :2] / uv[:, 2:3])
        return self.finish(ideal, rng)


def disc_kernel(radius_px: float) -> np.ndarray:
    """A normalised disc (pillbox) kernel of `radius_px`, anti-aliased by 4x4 supersampling: the blur of
    a lens out of focus by a circle of confusion of that radius."""
    n = math.ceil(radius_px + 0.5)
    fine = (np.arange(-n * 4, n * 4 + 4) + 0.5) / 4.0 - 0.5
    xx, yy = np.meshgrid(fine, fine)
    inside = (np.hypot(xx, yy) <= radius_px).astype(np.float32)
    kernel = inside.reshape(2 * n + 1, 4, 2 * n + 1, 4).mean(axis=(1, 3))
    return kernel / kernel.sum()


def demosaiced(frame: np.ndarray) -> np.ndarray:
    """`frame` as a colour sensor sees it: each pixel keeps one channel of an RGGB Bayer mosaic, and the
    other two are interpolated back (OpenCV's bilinear demosaicing)."""
    h, w = frame.shape[:2]
    mosaic = np.empty((h, w), np.uint8)
    mosaic[0::2, 0::2] = frame[0::2, 0::2, 2]
    mosaic[0::2, 1::2] = frame[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = frame[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = frame[1::2, 1::2, 0]
    return cv2.cvtColor(mosaic, cv2.COLOR_BayerRGGB2BGR)


def random_scene(
    rng: np.random.Generator,
    count: int,
    bounds: tuple[float, float, float, float],
    ids: Sequence[int],
    *,
    body_radius_m: float = 0.1,
    obstacles: Sequence[Obstacle] = (),
    gap_m: float = 0.01,
) -> list[Row]:
    """`count` robots (ids taken in order) at random non-overlapping poses inside `bounds`, clear of the
    obstacles: ground truth for accuracy tests and benchmarks."""
    xmin, ymin, xmax, ymax = bounds
    lo = np.array([xmin + body_radius_m, ymin + body_radius_m])
    hi = np.array([xmax - body_radius_m, ymax - body_radius_m])
    placed: list[np.ndarray] = []
    for _ in range(200 * count):
        if len(placed) == count:
            break
        p = rng.uniform(lo, hi)
        if all(np.hypot(*(p - q)) > 2 * body_radius_m + gap_m for q in placed) and all(
            math.hypot(p[0] - o.x, p[1] - o.y) > o.radius_m + body_radius_m + gap_m for o in obstacles
        ):
            placed.append(p)
    if len(placed) < count:
        raise ValueError(f"cannot place {count} robots of radius {body_radius_m} m in {bounds}")
    return [
        (int(ids[i]), float(p[0]), float(p[1]), float(rng.uniform(-math.pi, math.pi)))
        for i, p in enumerate(placed)
    ]


def random_velocities(
    rng: np.random.Generator, truth: Iterable[Row], speed_mps: float, turn_radps: float = 1.0
) -> dict[int, tuple[float, float, float]]:
    """Every robot of `truth` moving at `speed_mps` in a random direction and turning at up to
    `turn_radps`: Renderer.render's `velocities`."""
    out = {}
    for rid, *_ in rows_of(truth):
        a = rng.uniform(-math.pi, math.pi)
        out[rid] = (speed_mps * math.cos(a), speed_mps * math.sin(a), rng.uniform(-turn_radps, turn_radps))
    return out


def random_floor_objects(
    rng: np.random.Generator, count: int, bounds: tuple[float, float, float, float]
) -> list[tuple[float, float, float, tuple[int, int, int]]]:
    """`count` strongly coloured discs of random hue, 20-60 mm across, lying anywhere on the floor (under
    robots too): distractors for Renderer.render's `floor_objects`."""
    out = []
    for _ in range(count):
        hsv = np.array([[[rng.integers(0, 180), rng.integers(150, 256), rng.integers(120, 256)]]], np.uint8)
        b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
        x, y = rng.uniform(bounds[0], bounds[2]), rng.uniform(bounds[1], bounds[3])
        out.append((float(x), float(y), float(rng.uniform(0.01, 0.03)), (int(b), int(g), int(r))))
    return out


def close_pairs(
    rng: np.random.Generator,
    bounds: tuple[float, float, float, float],
    ids: Sequence[int],
    gap_m: float = 0.165,
) -> list[Row]:
    """Robots in pairs `gap_m` apart (centre to centre), each pair at a random bearing, on a 0.5 x 0.45 m
    grid over `bounds`; the two of a pair head about the same way (the case that defeats nearest-first
    pairing)."""
    rows: list[Row] = []
    k = 0
    for gx in np.arange(bounds[0] + 0.3, bounds[2] - 0.2, 0.5):
        for gy in np.arange(bounds[1] + 0.3, bounds[3] - 0.2, 0.45):
            if k + 1 >= len(ids):
                return rows
            heading, bearing = rng.uniform(-math.pi, math.pi, 2)
            dx, dy = gap_m / 2 * math.cos(bearing), gap_m / 2 * math.sin(bearing)
            rows.append((int(ids[k]), float(gx + dx), float(gy + dy), float(heading)))
            rows.append(
                (int(ids[k + 1]), float(gx - dx), float(gy - dy), float(heading + rng.uniform(-0.5, 0.5)))
            )
            k += 2
    return rows


MATCH_GATE_M = 0.02
"""A detection farther than this from the truth of its id counts as a false robot."""


def match_truth(truth: Sequence[Row], found: Iterable[Row]) -> tuple[list[float], list[float], int]:
    """Score one frame's detections against its ground truth: (position errors m, heading errors rad)
    of the robots found where their id is, and the number of false robots (unknown id, or off by more
    than MATCH_GATE_M)."""
    by_id = {row[0]: row for row in truth}
    pos: list[float] = []
    head: list[float] = []
    false = 0
    for rid, x, y, theta in found:
        true = by_id.get(rid)
        error = math.inf if true is None else math.hypot(x - true[1], y - true[2])
        if error > MATCH_GATE_M:
            false += 1
            continue
        pos.append(error)
        assert true is not None
        head.append(abs(wrap(theta - true[3])))
    return pos, head, false


def wrong_ids(truth: Sequence[Row], found: Iterable[Row]) -> int:
    """How many detections sit on a robot (within MATCH_GATE_M) but carry another robot's id; match_truth
    counts them among its false robots."""
    wrong = 0
    for rid, x, y, _ in found:
        near = [row[0] for row in truth if math.hypot(x - row[1], y - row[2]) <= MATCH_GATE_M]
        wrong += bool(near) and rid not in near
    return wrong
