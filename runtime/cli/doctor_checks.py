"""The doctor's core: a `Snapshot` of what arrived, turned into one `Check` per link, without I/O.

`tileloc doctor` (runtime/cli/doctor.py) is the shell that listens and prints; every verdict here
is a pure function of the snapshot and the config, so each can be tested on made-up snapshots.
"""

from __future__ import annotations

import functools
import math
import operator
import statistics
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from tileloc.runtime.framework.config import Config
from tileloc.runtime.framework.messages import (
    Compass,
    Estimate,
    Health,
    Observation,
    Odometry,
)
from tileloc.units import NS
from tileloc.vision.types import Mismatch

CLOCK_TOLERANCE_S = 0.5  # stamp vs this machine's clock: delivery takes ms; a clock off by this is wrong
CAMERA_MIN_RATE = 0.5  # of camera.fps: fewer frames means a stalled camera or a saturated link
VISION_MIN_READ = 0.5  # of the frames: fewer observations means the vision cannot see the grid
NODE_OK_STATUS = frozenset({"ok"})
START_HINT = (
    "nothing answers: start the sim (`tileloc sim`), the robot's nodes with their router (`tileloc up`, "
    "or `sudo systemctl start tileloc.target` on an installed robot), or a router alone (`tileloc router`)"
)
NMT_OK = "operational"
SCALE_KEY = "scale_px_per_tile"  # the vision's measured scale, in an observation's quality


@dataclass(frozen=True, kw_only=True)
class Check:
    name: str
    ok: bool
    detail: str
    hint: str = ""


@dataclass
class Snapshot:
    """What arrived during the window, with this machine's receive time (ns) of each message."""

    window_s: float
    health: dict[str, list[tuple[int, Health]]] = field(default_factory=dict)
    estimates: list[tuple[int, Estimate]] = field(default_factory=list)
    observations: list[tuple[int, Observation]] = field(default_factory=list)
    compass: list[tuple[int, Compass]] = field(default_factory=list)
    odometry: list[tuple[int, Odometry]] = field(default_factory=list)
    images: list[tuple[int, int]] = field(default_factory=list)  # (receive ns, frame stamp ns)
    frame: Any = None  # the last frame's pixels (H×W uint8), for the focus figure
    frame_exposure_s: float = 0.0  # its header's exposure (the V4L2 driver: seconds; 0: unknown)
    undecodable: dict[str, int] = field(default_factory=dict)

    def last_health(self, node: str) -> Health | None:
        got = self.health.get(node)
        return got[-1][1] if got else None


# -- the core: snapshot -> checks ----------------------------------------------------------------
def rate_hz(times_ns: list[int]) -> float | None:
    if len(times_ns) < 2 or times_ns[-1] <= times_ns[0]:
        return None
    return (len(times_ns) - 1) * NS / (times_ns[-1] - times_ns[0])


def expected_nodes(snap: Snapshot) -> list[str]:
    """The supervisor's children (it reports `pid.<name>`), the supervisor, and every node heard."""
    names = set(snap.health)
    sup = snap.last_health("supervisor")
    if sup is not None:
        names |= {k[4:] for k in sup.detail if k.startswith("pid.")}
    return sorted(names, key=lambda n: (n != "supervisor", n))


def node_checks(snap: Snapshot) -> list[Check]:
    names = expected_nodes(snap)
    if not names:
        return [
            Check(
                name="nodes",
                ok=False,
                detail=f"no health/* heard in {snap.window_s:g} s",
                hint="the router runs but no node publishes under this robot.id (check --set robot.id=...); "
                + START_HINT,
            )
        ]
    sup = snap.last_health("supervisor")
    out = []
    for name in names:
        got = snap.health.get(name, [])
        if not got:
            restarts = sup.detail.get(f"restarts.{name}", 0) if sup else 0
            pid = sup.detail.get(f"pid.{name}", 0) if sup else 0
            out.append(
                Check(
                    name=f"node {name}",
                    ok=False,
                    detail=f"no health in {snap.window_s:g} s (supervisor: pid {pid}, restarts {restarts})",
                    hint=f"the supervisor restarts it; its log says why it stopped (`journalctl -u tileloc@{name}` "
                    f"on the robot); run it alone with `tileloc run {name} -v`",
                )
            )
            continue
        h = got[-1][1]
        hz = rate_hz([t for t, _ in got])
        rate = f"{hz:.1f} Hz" if hz is not None else "1 report"
        # The localizer's status is its estimate's: judged by the localizer check below.
        healthy = h.alive and (name == "localizer" or h.status in NODE_OK_STATUS)
        out.append(
            Check(
                name=f"node {name}",
                ok=healthy,
                detail=f"status {h.status}, health {rate}, up {h.uptime_s:.0f} s",
                hint=""
                if healthy
                else f"health/{name} says {h.status!r}: `tileloc echo health/{name}` shows its counters",
            )
        )
    return out


def _flag_names(v: Any) -> list[str]:
    """A `faults:<controller>` value as flag names: a list, or a comma-separated string."""
    if isinstance(v, list | tuple):
        return [str(x) for x in v if str(x)]
    if isinstance(v, str):
        return [s.strip() for s in v.split(",") if s.strip()]
    return [] if not v else [str(v)]


def can_link_check(interface: str, channel: str, link_up: bool | None) -> Check | None:
    """can0 up: only when the driver's config names a socketcan interface (the robot)."""
    if interface != "socketcan":
        return None
    if link_up:
        return Check(name=f"can link {channel}", ok=True, detail="up")
    return Check(
        name=f"can link {channel}",
        ok=False,
        detail="no such interface on this machine" if link_up is None else "down",
        hint=f"bring it up: `sudo ip link set {channel} up type can bitrate <can.bitrate>` "
        "(deploy/network/80-tileloc-can0.network does it at boot)",
    )


def can_controller_checks(snap: Snapshot) -> list[Check]:
    """Each controller's NMT state, heartbeat and fault flags, from health/can's detail keys."""
    h = snap.last_health("can")
    if h is None:
        return []  # the node check already says the driver is silent
    ctrls = sorted({k.split(":", 1)[1] for k in h.detail if k.startswith(("nmt:", "heartbeat:", "faults:"))})
    if not ctrls:
        return [
            Check(
                name="can controllers",
                ok=True,
                detail="NMT, heartbeat and faults not reported by this driver",
            )
        ]
    out = []
    for c in ctrls:
        nmt = h.detail.get(f"nmt:{c}")
        hb = h.detail.get(f"heartbeat:{c}")
        flags = _flag_names(h.detail.get(f"faults:{c}"))
        bad = []
        if nmt is not None and nmt != NMT_OK:
            bad.append(f"NMT {nmt}")
        if hb is not None and hb != "ok":
            bad.append(f"heartbeat {hb}")
        if flags:
            bad.append("faults " + ",".join(flags))
        detail = ", ".join(
            [
                f"NMT {nmt if nmt is not None else 'not reported'}",
                f"heartbeat {hb if hb is not None else 'not reported'}",
            ]
            + [f"faults {','.join(flags) or 'none'}"]
        )
        hint = ""
        if bad:
            hint = (
                "a controller not operational sends no PDOs: the driver starts it (NMT) at start and after a reboot; "
                "a lost heartbeat is power or wiring (CAN_H/CAN_L, termination); fault flags: see the Roboteq's "
                "status (overheat, short, under/over voltage, e-stop) and deploy/README.md"
            )
        out.append(Check(name=f"can {c}", ok=not bad, detail=detail, hint=hint))
    return out


def _truthy(v: Any) -> bool:
    return (
        v is True or (isinstance(v, int | float) and v == 1) or (isinstance(v, str) and v.lower() == "true")
    )


def compass_check(snap: Snapshot) -> Check:
    hz = rate_hz([t for t, _ in snap.compass])
    can = snap.last_health("can")
    valid = can.detail.get("compass_valid") if can is not None else None
    if not snap.compass:
        return Check(
            name="compass",
            ok=False,
            detail=f"no sensors/compass in {snap.window_s:g} s",
            hint="the CAN driver publishes it from the SBG: check health/can (compass_age_s, compass_silent) and the SBG's power and CAN wiring",
        )
    rate = f"{hz:.0f} Hz" if hz is not None else "1 message"
    last = snap.compass[-1][1]
    if valid is None:
        return Check(
            name="compass",
            ok=True,
            detail=f"{rate}, ±{last.accuracy_rad:.3f} rad; validity not reported by this driver",
        )
    ok = _truthy(valid)
    return Check(
        name="compass",
        ok=ok,
        detail=f"{rate}, solution {'valid' if ok else 'invalid'}, ±{last.accuracy_rad:.3f} rad",
        hint=""
        if ok
        else "the SBG reports no valid heading: let it align (keep still, then drive), check its mode and magnetic calibration",
    )


def camera_check(snap: Snapshot, fps: float) -> Check:
    hz = rate_hz([t for t, _ in snap.images])
    hint = (
        "frames come from the camera node (`tileloc run camera`, health/camera: no-device means no /dev/video*) "
        "or, in a sim, from the sim node"
    )
    if hz is None:
        return Check(
            name="camera",
            ok=False,
            detail=f"{len(snap.images)} camera/image in {snap.window_s:g} s",
            hint=hint,
        )
    ok = hz >= CAMERA_MIN_RATE * fps
    return Check(
        name="camera",
        ok=ok,
        detail=f"{hz:.1f} frames/s (camera.fps {fps:g})",
        hint="" if ok else "frames arrive slower than configured: a saturated link or CPU; " + hint,
    )


def _camera_detail(snap: Snapshot) -> dict[str, Any] | None:
    """The camera node's last health detail; None when no camera node runs (the sim renders)."""
    h = snap.last_health("camera")
    return None if h is None else dict(h.detail, _status=h.status)


def camera_device_check(snap: Snapshot, config: Config) -> Check:
    cam = config.camera
    detail = _camera_detail(snap)
    if detail is None:
        ok = bool(snap.images)
        return Check(
            name="camera device",
            ok=ok,
            detail="no camera node: frames from the sim" if ok else "no camera node and no frames",
            hint="" if ok else f"start the camera node (`tileloc run camera`, device {cam.device})",
        )
    status, error = detail["_status"], str(detail.get("error") or "")
    ok = status != "no-device"
    return Check(
        name="camera device",
        ok=ok,
        detail=f"{cam.device}: {status}" + (f" ({error})" if error else ""),
        hint=""
        if ok
        else f"{cam.device} does not open: is it plugged in (`ls /dev/video*`, `v4l2-ctl --list-devices`)? "
        "the right camera.device? the user in the `video` group?",
    )


def camera_format_check(snap: Snapshot, config: Config) -> Check | None:
    """Format, size and rate the device agreed to, against camera.*: only for a camera node."""
    cam = config.camera
    detail = _camera_detail(snap)
    if detail is None or "format" not in detail:
        return None
    fmt = str(detail["format"])
    fourcc, _, size = fmt.partition(" ")
    fps = detail.get("fps")
    problems = []
    if size != f"{cam.width}x{cam.height}":
        problems.append(f"size {size}, camera.width/height {cam.width}x{cam.height}")
    if cam.pixel_format != "auto" and fourcc != cam.pixel_format:
        problems.append(f"format {fourcc}, camera.pixel_format {cam.pixel_format}")
    if isinstance(fps, int | float) and abs(fps - cam.fps) > 0.01 * cam.fps:
        problems.append(f"{fps:g} fps, camera.fps {cam.fps:g}")
    differ = str(detail.get("controls_differ") or "")
    missing = str(detail.get("controls_missing") or "")
    parts = [fmt, f"{fps if isinstance(fps, str) else f'{fps:g} fps'}"]
    if differ:
        parts.append(f"controls changed by the device: {differ}")
    if missing:
        parts.append(f"controls the device lacks: {missing}")
    return Check(
        name="camera format",
        ok=not problems,
        detail=", ".join(problems or parts),
        hint=""
        if not problems
        else "the device gives another mode: set camera.width/height/fps/pixel_format to one it offers "
        "(`v4l2-ctl --list-formats-ext`); px_per_tile and the intrinsics are for one size",
    )


def camera_stamps_check(snap: Snapshot, fps: float) -> Check:
    stamps = [s for _, s in snap.images]
    if len(stamps) < 3:
        return Check(name="camera stamps", ok=False, detail="too few frames", hint="see the camera check")
    back = sum(b <= a for a, b in zip(stamps, stamps[1:], strict=False))
    gaps = sorted((b - a) / NS for a, b in zip(stamps, stamps[1:], strict=False) if b > a)
    med = gaps[len(gaps) // 2] if gaps else float("nan")
    source = (_camera_detail(snap) or {}).get("stamp", "sim")
    ok = back == 0
    return Check(
        name="camera stamps",
        ok=ok,
        detail=f"{'monotonic' if ok else f'{back} went backwards'}, median interval {med * 1e3:.1f} ms "
        f"(1/camera.fps {1e3 / fps:.1f} ms), stamped at {source}",
        hint=""
        if ok
        else "frame stamps go backwards: two cameras on one key, or a clock stepped (chrony slewing, "
        "not stepping, on the robot)",
    )


def motion_blur_px(config: Config, exposure_s: float) -> float:
    """The blur length (px) of the floor at controller.max_speed_m_s during one exposure."""
    return config.controller.max_speed_m_s * exposure_s * config.camera.px_per_tile / config.tiles.size_m


def camera_exposure_check(snap: Snapshot, config: Config) -> Check:
    from tileloc.robustness import MOTION_BLUR_MAX_PX

    detail = _camera_detail(snap)
    if detail is None:  # the sim's camera
        exposure, where = config.world.camera.exposure_s, "world.camera.exposure_s"
    elif snap.frame_exposure_s > 0:
        exposure, where = snap.frame_exposure_s, "as the device accepted it"
    elif config.camera.exposure_s is not None:
        exposure, where = config.camera.exposure_s, "camera.exposure_s (the device does not report it)"
    else:
        return Check(
            name="camera exposure",
            ok=False,
            detail="auto exposure: the blur changes with the light",
            hint=f"set camera.exposure_s (at most {_max_exposure_s(config, MOTION_BLUR_MAX_PX) * 1e3:.1f} ms "
            "keeps the blur inside the vision's limit) and light the floor for it",
        )
    blur = motion_blur_px(config, exposure)
    ok = blur <= MOTION_BLUR_MAX_PX
    limit_s = _max_exposure_s(config, MOTION_BLUR_MAX_PX)
    return Check(
        name="camera exposure",
        ok=ok,
        detail=f"{exposure * 1e3:.2f} ms ({where}): {blur:.1f} px blur at "
        f"{config.controller.max_speed_m_s:g} m/s, the vision's limit {MOTION_BLUR_MAX_PX:g} px",
        hint=""
        if ok
        else f"shorten camera.exposure_s to at most {limit_s * 1e3:.1f} ms (more light, more gain), or lower "
        "controller.max_speed_m_s",
    )


def _max_exposure_s(config: Config, blur_px: float) -> float:
    return blur_px / max(motion_blur_px(config, 1.0), 1e-12)


def sharpness(grey: Any) -> float:
    """Gradient energy over contrast, mean |∇I|² / var(I): falls as the image blurs, whatever its
    brightness or contrast."""
    import cv2
    import numpy as np

    img = np.asarray(grey, np.float32)
    var = float(img.var())
    if var <= 1e-6:
        return 0.0
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return float(np.mean(gx * gx + gy * gy)) / var


def reference_sharpness(config: Config) -> float:
    """The figure of this floor through this camera at the vision's worst validated defocus."""
    import numpy as np

    from tileloc.render import Effects, FloorModel, render
    from tileloc.robustness import DEFOCUS_MAX_SIGMA_PX
    from tileloc.runtime.framework.models import camera_model

    cam = camera_model(config)
    floor = FloorModel(grout_width_tiles=config.tiles.grout_m / config.tiles.size_m)
    fx = Effects(noise_sigma=config.world.camera.noise_std, blur_sigma_px=DEFOCUS_MAX_SIGMA_PX)
    return sharpness(render((0.3, 0.4, 0.2), cam, floor, fx, np.random.default_rng(0)))


def camera_focus_check(snap: Snapshot, config: Config) -> Check:
    from tileloc.robustness import DEFOCUS_MAX_SIGMA_PX

    if snap.frame is None:
        return Check(name="camera focus", ok=False, detail="no frame to judge", hint="see the camera check")
    got, ref = sharpness(snap.frame), reference_sharpness(config)
    ok = got >= ref
    return Check(
        name="camera focus",
        ok=ok,
        detail=f"sharpness {got:.4f} (this floor defocused by σ {DEFOCUS_MAX_SIGMA_PX:g} px: {ref:.4f})",
        hint=""
        if ok
        else "the frame is blurrier than the vision is validated for: focus the lens on the floor at the "
        "mounted height and lock it (camera.focus, autofocus off), clean the lens",
    )


def _counter_delta(snap: Snapshot, node: str, prefix: str) -> dict[str, int]:
    got = snap.health.get(node, [])
    if not got:
        return {}
    first, last = got[0][1].detail, got[-1][1].detail
    return {
        k[len(prefix) :]: int(v) - int(first.get(k, 0) if len(got) > 1 else 0)
        for k, v in last.items()
        if k.startswith(prefix) and isinstance(v, int | float) and not isinstance(v, bool)
    }


def measured_scale(obs: Iterable[Observation]) -> float | None:
    """The median of the px_per_tile the vision measured in each frame (`quality[SCALE_KEY]`)."""
    vals = [
        float(v) for o in obs if (v := o.quality.get(SCALE_KEY)) is not None and math.isfinite(v) and v > 0
    ]
    return statistics.median(vals) if vals else None


def vision_check(snap: Snapshot, px_per_tile: float, scale_tol: float) -> Check:
    frames = {stamp for _, stamp in snap.images}
    if not frames:
        return Check(name="vision", ok=False, detail="no frames to read", hint="see the camera check")
    # Observations of the frames heard (one per frame the vision read), and those the localizer
    # refused: it counts every observation it did not apply (outlier, lost, stale, invalid).
    read = len(frames & {o.image_stamp_ns for _, o in snap.observations})
    refused = sum(max(v, 0) for v in _counter_delta(snap, "localizer", "observation_").values())
    used = 1.0 - min(refused, read) / read if read else 0.0
    parts = [f"read {read}/{len(frames)} frames", f"{used:.0%} of those applied"]
    ok = read >= VISION_MIN_READ * len(frames) and used >= VISION_MIN_READ
    hint = ""
    if not ok:
        hint = (
            "the vision sees no grid in most frames: light, focus, the camera's height "
            "(camera.px_per_tile: `tileloc calibrate`), or the tiles config (tiles.size_m)"
        )
    scale = measured_scale(o for _, o in snap.observations)
    if scale is None:
        parts.append("px_per_tile not measured by this vision")
    else:
        off = scale / px_per_tile - 1.0
        parts.append(f"px_per_tile {scale:.1f} measured, {px_per_tile:g} configured ({off:+.1%})")
        if abs(off) > scale_tol:
            ok = False
            hint = (
                f"the camera sees tiles {off:+.1%} off camera.px_per_tile (tolerance {scale_tol:.0%}): "
                "recalibrate (`tileloc calibrate`) or check the camera's mount height"
            )
    mismatch = [o for _, o in snap.observations if o.mismatch]
    if mismatch:
        reasons = functools.reduce(operator.or_, (o.reasons for o in mismatch))
        parts.append(f"{len(mismatch)} frames flagged mismatch ({reasons.wire or 'no reason given'})")
        if Mismatch.PERSPECTIVE in reasons and 2 * len(mismatch) >= len(snap.observations):
            # Most frames beyond the model's geometry: the camera is not what its model says (a
            # wide lens uncalibrated, a tilted mount), and no frame of it will be read.
            ok = False
            hint = (
                "most frames show a lens or perspective beyond the camera model: calibrate the lens "
                "(`tileloc calibrate --intrinsics`) and the tilt (`tileloc calibrate --tilt`), or mount "
                "the camera looking straight down"
            )
    return Check(name="vision", ok=ok, detail=", ".join(parts), hint=hint)


def localizer_check(snap: Snapshot) -> Check:
    if not snap.estimates:
        return Check(
            name="localizer",
            ok=False,
            detail=f"no state/estimate in {snap.window_s:g} s",
            hint="the localizer publishes it (`tileloc run localizer`, part of `tileloc up` and `tileloc sim`)",
        )
    est = snap.estimates[-1][1]
    box = est.hypotheses[0].box if est.hypotheses else est.hull
    width_mm = 1e3 * max(box[0][1] - box[0][0], box[1][1] - box[1][0])
    detail = f"{est.status}, {len(est.hypotheses)} box(es), best {width_mm:.1f} mm wide"
    hints = {
        "ambiguous": "several tiles fit (identical tiles): it resolves as the robot moves with odometry; "
        "give robot.initial_pose if it starts at a known place",
        "lost": "no pose fits every measurement: check the compass (bias beyond compass.bound_rad) and "
        "odometry bounds, then restart the localizer from a known pose",
    }
    return Check(name="localizer", ok=est.status == "tracking", detail=detail, hint=hints.get(est.status, ""))


def clock_check(snap: Snapshot) -> Check:
    """Stamps against this machine's clock, per source: delivery takes milliseconds."""
    offsets: dict[str, float] = {}

    def add(name: str, pairs: Iterable[tuple[int, int]]) -> None:
        diffs = [(rx - stamp) / NS for rx, stamp in pairs if stamp > 0]
        if diffs:
            offsets[name] = statistics.median(diffs)

    for node, got in snap.health.items():
        add(f"health/{node}", ((t, h.stamp_ns) for t, h in got))
    add("camera/image", snap.images)
    add("sensors/compass", ((t, m.stamp_ns) for t, m in snap.compass))
    add("sensors/odometry", ((t, m.stamp_ns) for t, m in snap.odometry))
    add("state/estimate", ((t, m.stamp_ns) for t, m in snap.estimates))
    if not offsets:
        return Check(name="clock", ok=False, detail="no stamped message heard", hint="see the checks above")
    worst = max(offsets, key=lambda k: abs(offsets[k]))
    off = offsets[worst]
    ok = abs(off) <= CLOCK_TOLERANCE_S
    return Check(
        name="clock",
        ok=ok,
        detail=f"{len(offsets)} sources, largest offset {off * 1e3:+.0f} ms ({worst})",
        hint=""
        if ok
        else f"{worst} is stamped {off:+.1f} s from this machine's clock: sync the robot's clock "
        "(chrony/NTP: `timedatectl`), or a node runs on another time base",
    )


def evaluate(snap: Snapshot, config: Config, can_link_up: bool | None = None) -> list[Check]:
    """Every check after the router's, from what arrived (pure)."""
    checks = node_checks(snap)
    link = can_link_check(config.can.interface, config.can.channel, can_link_up)
    if link is not None:
        checks.append(link)
    checks += can_controller_checks(snap)
    checks += [
        compass_check(snap),
        camera_device_check(snap, config),
        *([fmt] if (fmt := camera_format_check(snap, config)) is not None else []),
        camera_check(snap, config.camera.fps),
        camera_stamps_check(snap, config.camera.fps),
        camera_exposure_check(snap, config),
        camera_focus_check(snap, config),
        vision_check(snap, config.camera.px_per_tile, config.camera.scale_tol),
        localizer_check(snap),
        clock_check(snap),
    ]
    if snap.undecodable:
        checks.append(
            Check(
                name="messages",
                ok=False,
                detail=f"undecodable: {snap.undecodable}",
                hint="a publisher speaks another message version: run the same tileloc release everywhere",
            )
        )
    return checks
