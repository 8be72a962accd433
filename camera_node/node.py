"""`swarm camera`: frames in, poses out.

Each new frame is detected once and published as one PoseMsg per robot found (``robot/<id>/pose``, with
the frame's capture time and number) and one FrameMsg with every robot of that frame (what the peers
read their neighbours from).  Obstacles are detected and published once a second, and the node's health
(CameraMsg: fps, processing time, detections, dropped frames, errors) once a second and whenever the
status changes.  Asked to (`--image-hz`), it also publishes a small JPEG of a frame with where its
detections are in it (`ImageMsg`, camera_node/picture.py) for the operator's eyes.
The health names the robots it expects (the live set: their liveliness tokens) but
has not found for a while, and how large the tags and marker cells look at the far corner of its
floor; either makes the status "degraded".  A frame is published once or never: when the source
fails the node publishes no poses (the source retries with back-off and the health says "retrying"),
so a peer's pose-age watchdog sees the camera go quiet instead of a frozen pose.  The node also answers
queries on ``clock`` with its clock (`runtime.clock.serve_clock`): the capture times are on it, and the
peers estimate their offset to it.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from camera_node.calib import VIEW_MARGIN, Calibration, Coverage, coverage, load_calibration
from camera_node.detect import Detection, Detector, make_detector
from camera_node.picture import Picture
from camera_node.sources import Frame, FrameSource, open_source
from runtime.clock import serve_clock
from shared.control.limit_cycle import Obstacle
from shared.protocol import CameraMsg, FrameMsg, Keys, ObstaclesMsg, PoseMsg

log = logging.getLogger(__name__)

WAITING_AFTER_S = 1.0  # no frame for this long (and no failure): status "waiting"
MISSING_GRACE_S = 1.0
"""A live robot not found in any frame for this long is missing (status "degraded"): not one frame's miss
(a robot passing under an arm, a blurred frame), but a robot the camera cannot see."""


@dataclass(frozen=True, slots=True)
class NodeOptions:
    swarm: str = "demo"
    obstacles: bool = True
    safety_margin_m: float | None = None  # None: the calibration's obstacles.safety_margin_m
    robot_radius_m: float | None = None  # None: the calibration's robots.body_radius_m
    health_period_s: float = 1.0
    obstacle_period_s: float = 1.0
    missing_grace_s: float = MISSING_GRACE_S
    image_hz: float = 0.0  # the operator's picture (ImageMsg) this often; 0: never
    image_width: int = 640


class CameraNode:
    """The publisher loop around a source and a detector (one thread: the caller's)."""

    def __init__(
        self,
        session: zenoh.Session,
        source: FrameSource,
        detector: Detector,
        calib: Calibration,
        options: NodeOptions | None = None,
    ) -> None:
        self.session, self.source, self.detector, self.calib = session, source, detector, calib
        self.options = options or NodeOptions()
        self.keys = Keys(self.options.swarm)
        self._pose_pubs: dict[int, zenoh.Publisher] = {}
        self._frame_pub = session.declare_publisher(self.keys.frame)
        o = self.options
        self._picture = Picture(calib, source.name, o.image_width) if o.image_hz > 0 else None
        # The picture is for eyes only: it yields to the poses on a busy link, and is dropped, not queued.
        self._image_pub = session.declare_publisher(
            self.keys.image, priority=zenoh.Priority.DATA_LOW, congestion_control=zenoh.CongestionControl.DROP
        )
        self._next_image = 0.0
        # The capture times are on this host's clock: the peers ask it (the swarm's time base).
        self._clock_server = serve_clock(session, self.keys, source.name)
        self._recent: deque[tuple[float, float]] = deque()  # (monotonic time, processing s) of last 1 s
        self.last_frame = 0
        self.last_robots = 0
        self.last_obstacles = 0
        self.bad_frames = 0
        self.status = "waiting"
        self.detail = ""
        self._last_frame_at = time.monotonic()
        self._next_obstacles = 0.0
        self._next_health = 0.0
        self._next_error_log = 0.0
        camera = calib.camera
        # The floor the robots may use is the floor this camera sees whole: a robot's tag disc at the
        # edge of it is still inside the picture (the peers' barriers keep every body on it, S-27).
        margin = VIEW_MARGIN * camera.resolution[0]
        self.floor = camera.visible_floor(calib.robots.height_m, margin) if camera.has_pose else None
        # What it can resolve there, and whom it should see: the robots whose liveliness tokens are up.
        self.coverage: Coverage | None = None if self.floor is None else coverage(calib, self.floor)
        self._kind = getattr(detector, "kind", "tags")
        self._lock = threading.Lock()
        self._live: set[int] = set()
        self._unseen_since: dict[int, float] = {}  # live robot -> when last found (or when it came up)
        self._alive_sub = session.liveliness().declare_subscriber(
            self.keys.all_alive, self._on_alive, history=True
        )

    def close(self) -> None:
        """Stop listening for the robots' tokens (the session's owner closes the session)."""
        self._alive_sub.undeclare()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[1] is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(found[1])
            else:
                self._live.discard(found[1])

    def _track(self, seen: set[int], now: float) -> None:
        """Note which live robots this frame found: a robot's clock starts when it is last seen or when
        its token came up, whichever is later."""
        with self._lock:
            live = set(self._live)
        for rid in list(self._unseen_since):
            if rid not in live:
                del self._unseen_since[rid]
        for rid in live:
            if rid in seen:
                self._unseen_since[rid] = now
            else:
                self._unseen_since.setdefault(rid, now)

    def _live_count(self) -> int:
        with self._lock:
            return len(self._live)

    def missing(self, now: float | None = None) -> tuple[int, ...]:
        """The live robots not found for longer than the grace."""
        now = time.monotonic() if now is None else now
        grace = self.options.missing_grace_s
        return tuple(sorted(r for r, t in self._unseen_since.items() if now - t > grace))

    def process(self, frame: Frame) -> Detection | None:
        """Detect one frame and publish what it shows; None for a corrupt frame (nothing published)."""
        if frame.number <= self.last_frame:
            return None  # never republish an old frame
        image = frame.image
        w, h = self.calib.camera.resolution
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim != 3
            or image.shape[:2] != (h, w)
        ):
            self.bad_frames += 1
            shape = "x".join(map(str, image.shape[1::-1])) if isinstance(image, np.ndarray) else "nothing"
            self.detail = f"frame {frame.number}: {shape}, calibrated for {w}x{h}"
            return None
        now = time.monotonic()
        want_obstacles = self.options.obstacles and now >= self._next_obstacles
        started = time.perf_counter()
        found = self.detector.detect(image, obstacles=want_obstacles)
        elapsed = time.perf_counter() - started
        self.last_frame, self._last_frame_at = frame.number, now
        self._recent.append((now, elapsed))
        poses = [PoseMsg(rid, frame.t, frame.number, x, y, th) for rid, x, y, th in found.robots]
        for msg in poses:
            pub = self._pose_pubs.get(msg.id)
            if pub is None:
                pub = self._pose_pubs[msg.id] = self.session.declare_publisher(self.keys.pose(msg.id))
            pub.put(msg.encode())
        if poses:
            self._frame_pub.put(FrameMsg.of(self.source.name, frame.t, frame.number, poses).encode())
        self.last_robots = len(poses)
        self._track({msg.id for msg in poses}, now)
        if want_obstacles:
            self._next_obstacles = now + self.options.obstacle_period_s
            self.last_obstacles = len(found.obstacles)
            self._publish_obstacles(found, frame.t)
        if self._picture is not None and now >= self._next_image:
            self._next_image = now + 1.0 / self.options.image_hz
            picture = self._picture.message(frame, found)
            if picture is not None:
                self._image_pub.put(picture.encode())
        return found

    def _publish_obstacles(self, found: Detection, t: float) -> None:
        o = self.options
        margin = self.calib.obstacles.safety_margin_m if o.safety_margin_m is None else o.safety_margin_m
        robot = self.calib.robots.body_radius_m if o.robot_radius_m is None else o.robot_radius_m
        obstacles = tuple(Obstacle(x, y, r, r + margin, robot) for x, y, r in found.obstacles)
        self.session.put(self.keys.obstacles, ObstaclesMsg.of(t, obstacles, self.floor).encode())

    def health(self) -> CameraMsg:
        now = time.monotonic()
        while self._recent and self._recent[0][0] < now - 1.0:
            self._recent.popleft()
        proc = np.array([p for _, p in self._recent]) * 1000.0
        return CameraMsg(
            t=time.time(),
            source=self.source.name[:100],
            status=self.status,
            frame=self.last_frame,
            fps=float(len(self._recent)),
            proc_ms=float(np.median(proc)) if len(proc) else 0.0,
            proc_p95_ms=float(np.percentile(proc, 95)) if len(proc) else 0.0,
            robots=self.last_robots,
            obstacles=self.last_obstacles,
            dropped=self.source.dropped,
            errors=self.source.errors + self.bad_frames,
            detail=self.detail[:200],
            expected=min(self._live_count(), 4096),
            missing=self.missing(now)[:4096],
            tag_px=None if self.coverage is None else round(self.coverage.tag_px, 2),
            cell_px=None if self.coverage is None else round(self.coverage.cell_px, 2),
        )

    def _update_status(self) -> bool:
        """Status from the source's state; True when it changed.  The detail keeps the last problem."""
        failure = self.source.failure
        if failure:
            status, self.detail = "retrying", failure
        elif time.monotonic() - self._last_frame_at > WAITING_AFTER_S:
            status = "waiting"
        elif problem := self._degraded():
            status, self.detail = "degraded", problem
        else:
            status = "ok"
        changed = status != self.status
        self.status = status
        return changed

    def _degraded(self) -> str:
        """Why the camera cannot do its job although frames arrive: live robots it does not find, or
        targets too small at the far corner of its floor; '' when neither."""
        missing = self.missing()
        if missing:
            names = ", ".join(map(str, missing[:12])) + (", ..." if len(missing) > 12 else "")
            which = f"robot {names} is" if len(missing) == 1 else f"robots {names} are"
            return f"{which} live but not found for over {self.options.missing_grace_s:g} s"
        return "" if self.coverage is None else self.coverage.problem(self._kind)

    def run(self, stop: threading.Event) -> None:
        """Until `stop` is set or a replay ends.  Reads time out every 0.1 s, so a signal ends the loop
        well within 0.5 s."""
        while not stop.is_set():
            frame = self.source.read(timeout_s=0.1)
            if frame is not None:
                try:
                    self.process(frame)
                except Exception as exc:  # a frame the detector chokes on costs that frame, not the node
                    self.bad_frames += 1
                    self.detail = f"frame {frame.number}: {type(exc).__name__}: {exc}"[:200]
                    if time.monotonic() >= self._next_error_log:  # at most one traceback per 5 s
                        self._next_error_log = time.monotonic() + 5.0
                        log.exception("%s: frame %d could not be processed", self.source.name, frame.number)
            changed = self._update_status()
            now = time.monotonic()
            if changed or now >= self._next_health:
                self._next_health = now + self.options.health_period_s
                self.session.put(self.keys.camera, self.health().encode())
            if frame is None and self.source.finished:
                log.info("%s: end of the recording", self.source.name)
                return


def run_camera(args: argparse.Namespace) -> int:
    """`swarm camera --source SPEC --calib FILE --detector tags|markers`: until a signal or the end of
    a replay."""
    from runtime.net import net_options
    from runtime.program import Program

    calib = load_calibration(args.calib)
    detector = make_detector(args.detector, calib)
    with Program(net_options(args)) as program:
        source = open_source(
            args.source,
            calib,
            fps=args.fps,
            loop=args.loop,
            session=program.session,
            swarm=args.swarm,
            exposure=args.exposure,
            wb_kelvin=args.wb_kelvin,
        )
        program.defer(source.close)
        options = NodeOptions(
            swarm=args.swarm,
            obstacles=args.obstacles == "publish",
            safety_margin_m=args.safety_margin,
            robot_radius_m=args.robot_radius,
            image_hz=args.image_hz,
            image_width=args.image_width,
        )
        node = CameraNode(program.session, source, detector, calib, options)
        program.defer(node.close)
        log.info("camera %s -> swarm %s (%s)", source.name, args.swarm, args.detector)
        node.run(program.stop)
    return 0
