"""Node `localizer`: camera frames, compass and odometry in; the guaranteed pose set out.

Each frame goes through vision (tileloc.vision) to the tile parameters y ± bound, published on
`state/observation`; the pure localizer (tileloc.localizer) integrates odometry and compass up to
each stamp and contracts with "x ~ y". An estimate is published after every frame, and, when no
frame has come for `localizer.predict_period_s`, from prediction alone (the set grows, the status
says so), so the controller sees a lost camera as a widening set, not as silence.

The state is persisted (atomic write, `localizer.state_file`, every `state_period_s` of input time)
and resumed on start. Over Zenoh the odometry input is a recovering subscription: the CAN driver's
cache supplies the samples of the downtime (and of a link loss), frames and compass fixes wait for
them (`_hold`), so the gap is integrated from odometry as if there had been none; without them it
is predicted with the a-priori bounds, which still keeps the truth enclosed. A fresh start holds
its first measurements until the first odometry sample too, and the initial pose holds from there:
nothing is published before it (up to HISTORY_WAIT_S), so nothing moves the robot before it.
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from tileloc.intervals import div_posiv
from tileloc.localizer import Estimate as CoreEstimate
from tileloc.localizer import InputStatus, Localizer, metric_interval
from tileloc.rolling_shutter import Unroll
from tileloc.runtime.framework import messages as m
from tileloc.runtime.framework.config import Config
from tileloc.runtime.framework.models import camera_model, localizer_params, tile_observer
from tileloc.runtime.framework.node import Context, Input, Node
from tileloc.vision import PosePrior

_INF = math.inf
GYRO_FRESH_NS = 100_000_000  # a compass turn rate this close to an odometry stamp checks it for slip
IMAGE_HOLD_S = 0.1  # a held frame waits this long for odometry to arrive at all (node time)
IMAGE_HOLD_MAX_S = 0.5  # and never longer than this, odometry or not
STALL_PERIODS = 5  # odometry silent this many of its periods (node time): a backlog may be on its way
HISTORY_WAIT_S = 2.0  # resumed: how long measurements wait for the driver's odometry history
#: Health says "model_mismatch" (not tracking, not lost) while at least this fraction of the recent
#: frames is flagged: the floor or the camera is not what the configuration says.
MISMATCH_STATUS_FRACTION = 0.5


def to_message(est: CoreEstimate, size_m: float, image_stamp_ns: int, stamp_ns: int) -> m.Estimate:
    """The core's estimate (tile units) as the wire's (metres): each box times the period interval
    [L] the core used (its width grows with the distance from the origin), the point times L0."""
    period = est.period_m if est.period_m[1] > 0 else (size_m, size_m)

    def box(b: Any) -> m.Box:
        return (metric_interval(b[0], period), metric_interval(b[1], period), (b[2][0], b[2][1]))

    x1, x2, x3 = est.point
    counters = {k: int(v) for k, v in vars(est.counters).items()}
    return m.Estimate(
        stamp_ns=stamp_ns,
        status=est.status,  # type: ignore[arg-type]
        hypotheses=[m.Hypothesis(box=box(h.box), support=h.support) for h in est.hypotheses],
        hull=box(est.hull),
        x_m=x1 * size_m,
        y_m=x2 * size_m,
        heading_rad=x3,
        image_stamp_ns=image_stamp_ns,
        counters=counters,
        period_m=period,
        model_mismatch=est.model_mismatch,
        compass_bias_rad=est.compass_bias_rad,
    )


class FrameTiming:
    """Where a frame's latency goes, in node time: stamp → arrival (camera and transport), arrival →
    estimate published (waiting, vision, localizer). Reported in health as p50/p99 over the last
    `window` frames, so a slow pipeline says which half is slow."""

    def __init__(self, window: int = 100, every: int = 30) -> None:
        self._arrived: dict[int, int] = {}  # frame stamp → node time it arrived
        self._age_ms: deque[float] = deque(maxlen=window)
        self._handle_ms: deque[float] = deque(maxlen=window)
        self._every = every
        self._n = 0

    def arrived(self, stamp_ns: int, now_ns: int) -> None:
        if len(self._arrived) > 64:  # frames dropped or refused never publish: forget the oldest
            self._arrived.pop(next(iter(self._arrived)))
        self._arrived[stamp_ns] = now_ns
        self._age_ms.append((now_ns - stamp_ns) / 1e6)

    def published(self, stamp_ns: int, now_ns: int) -> dict[str, float] | None:
        """Note a frame's estimate; every `every` frames, the figures to report."""
        rx = self._arrived.pop(stamp_ns, None)
        if rx is None:
            return None
        self._handle_ms.append((now_ns - rx) / 1e6)
        self._n += 1
        if self._n % self._every:
            return None
        age, handle = np.asarray(self._age_ms), np.asarray(self._handle_ms)
        return {
            "frame_age_ms_p50": round(float(np.percentile(age, 50)), 2),
            "frame_age_ms_p99": round(float(np.percentile(age, 99)), 2),
            "frame_handling_ms_p50": round(float(np.percentile(handle, 50)), 2),
            "frame_handling_ms_p99": round(float(np.percentile(handle, 99)), 2),
        }


class LocalizerNode(Node):
    name = "localizer"
    inputs = {
        "camera/image": "on_image",
        "sensors/compass": "on_compass",
        # Odometry is integrated, not sampled: every sample narrows the inputs between two stamps, so
        # after a stall (link loss, a slow frame) the backlog is worked through in order, not
        # dropped for the newest (which would leave a long span to the a-priori bounds).
        # recover: over Zenoh, what a link loss or a restart cost is fetched from the driver's cache.
        "sensors/odometry": Input("on_odometry", latest=False, depth=1024, recover=True),
    }
    outputs = ("state/observation", "state/estimate")
    tick_hz = 20.0

    def __init__(self, config: Config, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.size_m = config.tiles.size_m
        self.params = localizer_params(config)
        self.observer = tile_observer(config)
        # A rolling shutter (camera.readout_s): each frame is brought to its principal row's
        # instant with the newest odometry's speed and turn rate before the vision reads it.
        self._unroll = Unroll(camera_model(config), config.camera.readout_s) if config.camera.readout_s else None
        self._rates: tuple[float, float] | None = None  # (speed_m_s, turn_rate_rad_s), newest odometry
        self.state_path = Path(config.localizer.state_file) if config.localizer.state_file else None
        self._resumed = False
        self.loc = self._initial()
        self._last_estimate_ns: int | None = None
        self._last_saved_ns: int | None = None
        self._last_image_ns = 0
        self._last_pixels: Any = None
        self._gyro: tuple[int, float] | None = None  # (stamp_ns, rate_rad_s) of the newest compass
        # A clock step is assumed to hide at most this much real time (two periods of the slowest
        # input of a running node): the set grows by any motion in [0, it]; the rest is a re-basing.
        rates_hz = (config.camera.fps, config.compass.rate_hz, config.odometry.rate_hz)
        self._step_gap_ns = int(2e9 / min(rates_hz))
        # A frame further ahead of the newest odometry than half the core's longest bracketed span
        # waits for it (beyond that span the prediction falls back to the a-priori bounds); normal
        # camera/odometry skew (tens of ms) is far below it, a stall's backlog (seconds) is not.
        self._hold_gap_ns = int(0.5 * self.params.max_prediction_gap_s * 1e9)
        # kind ("image", "compass") → (measurement, node time it was held at); see `_hold`.
        self._held: dict[str, tuple[Any, int]] = {}
        # Resumed: the state's last odometry is where the recovered history must continue, and
        # measurements wait for it (the odometry has been silent since the crash).
        self._last_odometry_ns: int | None = self.loc.odometry_stamp_ns if self._resumed else None
        self._history_floor_ns: int | None = self._last_odometry_ns  # fresh start: set in start()
        self._odometry_absent = False  # a hold ran out without odometry: nothing waits any more
        self._odometry_rx_ns = 0  # node time the last odometry sample arrived
        # Until the first odometry sample after the start (or after the saved state): measurements
        # wait for it (`_hold`), up to HISTORY_WAIT_S. A fresh start anchors the prior at that sample:
        # taken before it, the first frames would predict the driver's start-up (hundreds of ms on a
        # busy machine) with the a-priori bounds, beyond a tile, and the controller would never move.
        self._awaiting_history = True
        self._stall_ns = int(STALL_PERIODS * 1e9 / config.odometry.rate_hz)
        self._timing = FrameTiming()
        self._mismatch_figure = ""
        # Frames whose camera was not tilted as calibrated (the vision then fits the tilt itself).
        self._tilt_off: deque[bool] = deque(maxlen=self.params.mismatch_window)
        # Frames whose lines were each corrected by the survey (tiles.survey), recent ones.
        self._surveyed: deque[bool] = deque(maxlen=self.params.mismatch_window)
        self.realtime_priority = config.localizer.realtime_priority

    # -- start and persistence -------------------------------------------------------------------
    def start(self) -> None:
        if not self._resumed:
            self._history_floor_ns = self.ctx.now_ns()

    def _initial(self) -> Localizer:
        if self.state_path is not None and self.state_path.exists():
            try:
                saved = json.loads(self.state_path.read_text())
                loc = Localizer.from_dict(saved["localizer"])
                self._resumed = True
                self.ctx.count("resumed")
                self.ctx.log.warning("resume", f"localizer: resumed from {self.state_path}")
                return loc
            except (OSError, ValueError, KeyError, TypeError) as exc:
                self.ctx.count("resume_failed")
                self.ctx.log.warning("resume", f"localizer: cannot resume from {self.state_path}: {exc}")
        r = self.config.robot
        L = self.size_m
        x_m, y_m, heading = r.initial_pose
        if r.start == "tile":
            return Localizer.known_tile(self.params, (math.floor(x_m / L), math.floor(y_m / L)))
        bx, by, bh = r.initial_bound
        # Metres → tiles through the period interval: the prior holds whatever L in [L] the floor has.
        tol = self.params.tile_size_tol_m
        x1 = div_posiv(x_m - bx, x_m + bx, L - tol, L + tol)
        x2 = div_posiv(y_m - by, y_m + by, L - tol, L + tol)
        return Localizer(self.params, [(x1, x2, (heading - bh, heading + bh))])

    def _save(self) -> None:
        stamp = self.loc.stamp_ns
        if self.state_path is None or stamp is None:
            return
        period_ns = int(self.config.localizer.state_period_s * 1e9)
        if self._last_saved_ns is not None and stamp - self._last_saved_ns < period_ns:
            return
        tmp = self.state_path.with_name(self.state_path.name + ".tmp")
        try:
            self.state_path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps({"stamp_ns": stamp, "localizer": self.loc.to_dict()}))
            os.replace(tmp, self.state_path)  # atomic: a crash leaves the old or the new state
            self._last_saved_ns = stamp
        except OSError as exc:
            self.ctx.count("save_failed")
            self.ctx.log.warning("save", f"localizer: cannot save state to {self.state_path}: {exc}")

    # -- inputs ------------------------------------------------------------------------------------
    def _account(self, kind: str, status: InputStatus) -> None:
        if status not in (InputStatus.APPLIED, InputStatus.DELAYED):
            self.ctx.count(f"{kind}_{status.value}")

    def _clock_step(self, stamp_ns: int) -> None:
        """Re-base the state when the robot's clock stepped back (not when one message is late).

        A late message is older than the state but the node's own clock is not; after a backward
        step both are (they are one clock on the robot), and every input would be refused as stale
        until the clock caught up again (for a step of an hour, an hour blind). Then the state moves
        to the new time base (`Localizer.shift_time`) with one `_step_gap_ns` to predict over.
        """
        t = self.loc.stamp_ns
        lag_ns = self.config.localizer.max_latency_s * 1e9
        if t is None or t - stamp_ns <= lag_ns:
            return
        now = self.ctx.now_ns()
        if t - now <= lag_ns:
            return
        delta = max(min(stamp_ns, now), 0) - t
        self.loc.shift_time(delta, hidden_ns=self._step_gap_ns)
        self._last_image_ns = max(self._last_image_ns + delta, 0)
        if self._last_estimate_ns is not None:
            self._last_estimate_ns += delta
        if self._last_saved_ns is not None:
            self._last_saved_ns += delta
        if self._last_odometry_ns is not None:
            self._last_odometry_ns += delta
        if self._history_floor_ns is not None:
            self._history_floor_ns += delta
        self.ctx.count("clock_steps")
        self.ctx.log.warning(
            "clock", f"localizer: the clock stepped back {-delta / 1e9:.3f} s: state re-based"
        )

    def on_compass(self, msg: m.Compass) -> None:
        self._clock_step(msg.stamp_ns)
        if not self._hold("compass", msg):
            self._take_compass(msg)

    def _take_compass(self, msg: m.Compass) -> None:
        c = self.config.compass
        # The heading was sampled up to latency_s before its stamp: while turning it is that stale.
        bound = max(c.bound_rad, msg.accuracy_rad) + abs(msg.rate_rad_s) * c.latency_s
        self._gyro = (msg.stamp_ns, msg.rate_rad_s)
        self._account("compass", self.loc.on_compass(msg.stamp_ns, msg.heading_rad, bound))

    def on_odometry(self, msg: m.Odometry) -> None:
        self._clock_step(msg.stamp_ns)
        floor = self._history_floor_ns
        if floor is not None:
            # The recovering subscription delivers the publisher's recent past first: what is older
            # than this node's start (or than the resumed state's last sample) is not ours to take.
            if msg.stamp_ns <= floor:
                self.ctx.count("odometry_before_start")
                return
            self._history_floor_ns = None
        self._awaiting_history = False
        odo = self.config.odometry
        speed_bound = msg.speed_bound_m_s or odo.bound_abs_m_s + odo.bound_rel * abs(msg.speed_m_s)
        turn_bound = (
            2 * speed_bound / self.config.robot.track_width_eff_m
            + self.config.localizer.turn_rate_bound_rel * abs(msg.turn_rate_rad_s)
        )
        gyro = self._gyro
        # rate_rad_s = 0.0 is the wire's "no gyro" (the field's default, and the CAN driver's when
        # the SBG rate is stale): no check then.
        if gyro is not None and gyro[1] != 0.0 and abs(msg.stamp_ns - gyro[0]) <= GYRO_FRESH_NS:
            # Wheel slip on one side shows as a turn rate the gyro does not see: a side spinning by dv
            # misreports the turn by dv/track and the speed by dv/2. Widen both bounds by what the
            # disagreement implies (never narrow them: the gyro is only trusted to reveal slip).
            slip_rad_s = abs(msg.turn_rate_rad_s - gyro[1])
            speed_bound += 0.5 * slip_rad_s * self.config.robot.track_width_eff_m
            turn_bound += slip_rad_s
        status = self.loc.on_odometry(
            msg.stamp_ns, msg.speed_m_s, msg.turn_rate_rad_s, speed_bound, turn_bound
        )
        self._account("odometry", status)
        self._rates = (msg.speed_m_s, msg.turn_rate_rad_s)
        self._last_odometry_ns = max(msg.stamp_ns, self._last_odometry_ns or 0)
        self._odometry_absent = False
        self._odometry_rx_ns = self.ctx.now_ns()
        last = self._last_odometry_ns
        self._release(lambda stamp_ns: stamp_ns <= last)

    def on_image(self, msg: m.Image) -> None:
        self._clock_step(msg.stamp_ns)
        self._timing.arrived(msg.stamp_ns, self.ctx.now_ns())
        if not self._hold("image", msg):
            self._take_image(msg)

    # -- measurements wait for the odometry up to their stamp ----------------------------------------
    def _hold(self, kind: str, msg: m.Image | m.Compass) -> bool:
        """Hold a frame or a compass fix while the odometry up to its stamp is still on its way.

        Zenoh keeps each publisher's order, not the order between publishers (nor between a live
        stream and a recovered history): after a stall (link loss, a restart) the newest frame can
        arrive before the odometry backlog of the same seconds. Taken at once, it would carry the
        state past the odometry with extrapolated inputs (0.2 s of them widen the set by about
        12 cm) that the late samples can no longer narrow. So a measurement waits when it is more
        than `_hold_gap_ns` ahead of the newest odometry, or ahead of it at all while the odometry
        has been silent for `_stall_ns`; it is taken once the odometry reaches its stamp, or once
        `IMAGE_HOLD_S` of node time pass with no odometry arriving (then the odometry is taken to
        be absent, a dropout, and nothing waits until it comes again), and never later than
        `IMAGE_HOLD_MAX_S`. A newer one of the same kind replaces a held one (counted superseded).
        """
        held = self._held.pop(kind, None)
        if held is not None:
            if not self._hold_expired(held[1]):
                self.ctx.count(f"{kind}_superseded")
                self._held[kind] = (msg, held[1])
                return True
            self._held[kind] = held
            self._expire()
        last_odo = self._last_odometry_ns
        if self._odometry_absent:
            return False
        if last_odo is None:
            wait = self._awaiting_history  # a fresh start, no odometry yet
        else:
            ahead_ns = msg.stamp_ns - last_odo
            stalled = self.ctx.now_ns() - self._odometry_rx_ns > self._stall_ns
            wait = ahead_ns > self._hold_gap_ns or (ahead_ns > 0 and stalled)
        if wait:
            self.ctx.count(f"{kind}_held")
            self._held[kind] = (msg, self.ctx.now_ns())
            return True
        return False

    def _release(self, ready: Any) -> None:
        """Take the held measurements whose stamp `ready` accepts, oldest first."""
        for kind, (msg, _) in sorted(self._held.items(), key=lambda kv: kv[1][0].stamp_ns):
            if ready(msg.stamp_ns):
                del self._held[kind]
                if kind == "image":
                    self._take_image(msg)  # type: ignore[arg-type]
                else:
                    self._take_compass(msg)  # type: ignore[arg-type]

    def _expire(self) -> None:
        """A hold ran out: the odometry is absent; take everything held, oldest first."""
        self._odometry_absent = True
        self._release(lambda _stamp_ns: True)

    def _hold_expired(self, held_at_ns: int) -> bool:
        """Held for IMAGE_HOLD_S with no odometry arriving meanwhile (while a backlog is being worked
        through, odometry keeps arriving and the measurement keeps waiting for it)."""
        now, hold_ns = self.ctx.now_ns(), IMAGE_HOLD_S * 1e9
        if self._awaiting_history:
            # No odometry yet since the start. Resumed: the history of the downtime is a query to
            # the driver's cache, slower than the next frame on a busy machine; taking the frame
            # first would predict the whole downtime with the a-priori bounds, for good (a CI run
            # stayed lost). Fresh: the driver may still be starting (see __init__).
            return now - held_at_ns >= HISTORY_WAIT_S * 1e9
        if now - held_at_ns >= IMAGE_HOLD_MAX_S * 1e9:
            return True  # odometry flows but never reaches the frame: do not starve the camera
        return now - held_at_ns >= hold_ns and now - self._odometry_rx_ns >= hold_ns

    def _take_image(self, msg: m.Image) -> None:
        if msg.stamp_ns <= self._last_image_ns:
            self.ctx.count("image_out_of_order")  # a replayed or duplicated frame
            return
        self._last_image_ns = msg.stamp_ns
        pixels, previous = msg.pixels, self._last_pixels
        self._last_pixels = pixels
        if previous is not None and previous.shape == pixels.shape and _same_pixels(previous, pixels):
            # Bit-identical to the last frame: a real sensor's noise never repeats, so this is a stuck
            # pipeline re-sending an old view with a new stamp, a wrong observation. Predict instead.
            self.ctx.count("image_frozen")
            self.loc.predict_to(max(msg.stamp_ns, self.loc.stamp_ns or 0))
            self._publish(msg.stamp_ns)
            return
        unroll = self._unroll
        if unroll is not None and self._rates is not None and pixels.shape == (unroll.camera.height, unroll.camera.width):
            pixels = unroll.apply(pixels, self._rates[0] / self.size_m, self._rates[1])
        try:
            obs = self.observer.observe(pixels, self._prior(msg.stamp_ns))
        except (TypeError, ValueError) as exc:  # a frame of the wrong size for this camera model
            self.ctx.count("image_unusable")
            self.ctx.log.warning("image", f"localizer: unusable frame: {exc}")
            return
        if obs is None:
            self.ctx.count("image_unreadable")
            # Why, one counter a reason (`tileloc.vision.types.UNREADABLE_REASONS`): what to fix.
            self.ctx.count(f"unreadable_{self.observer.unreadable_reason or 'unknown'}")
            self.loc.predict_to(max(msg.stamp_ns, self.loc.stamp_ns or 0))
        else:
            mismatch = bool(obs.mismatch)
            if mismatch:
                for reason in obs.mismatch:  # which tests flag the frames, one counter a test
                    self.ctx.count(f"mismatch_{reason.wire}")
                # Why, and the figures that flagged it (the vision names them), as one health string.
                self._mismatch_figure = " ".join(
                    [f"reason={obs.mismatch.wire}"]
                    + [
                        f"{k}={float(v):.6g}"
                        for k, v in sorted(obs.quality.items())
                        if _finite_number(v)
                        and any(w in k for w in ("mismatch", "scale", "tilt", "line_residual", "line_allowed", "geometry"))
                    ]
                )
            if self.observer.lines is not None:
                self._surveyed.append(bool(obs.quality.get("surveyed", False)))
            if self.observer.tilt is not None:
                off = bool(obs.quality.get("tilt_off", False))
                self._tilt_off.append(off)
                # A right calibration still falls back on ~1 % of frames (noise): only a camera that
                # does so on most of the recent ones is worth a warning.
                if off and sum(self._tilt_off) >= MISMATCH_STATUS_FRACTION * self._tilt_off.maxlen:
                    self.ctx.log.warning(
                        "tilt",
                        "localizer: the camera is not tilted as calibrated (camera.tilt_*, tilt excess "
                        f"{float(obs.quality['tilt_excess']):.2g} per tile): the vision fits the tilt in each "
                        "frame (wider sets); check the mount and run `tileloc calibrate --tilt`",
                    )
            self.ctx.publish(
                "state/observation",
                m.Observation.of(msg.stamp_ns, msg.stamp_ns, obs),
            )
            status = self.loc.on_observation(msg.stamp_ns, obs.y, obs.bound, mismatch=mismatch)
            self._account("observation", status)
        self._publish(msg.stamp_ns)

    def tick(self) -> None:
        """Without frames, publish the predicted set at predict_period_s so consumers see it grow."""
        if any(self._hold_expired(at) for _, at in self._held.values()):
            self._expire()
        stamp = self.loc.stamp_ns
        if stamp is None:
            return
        period_ns = int(self.config.localizer.predict_period_s * 1e9)
        if self._last_estimate_ns is None or stamp - self._last_estimate_ns >= period_ns:
            self._publish(0)

    def _prior(self, stamp_ns: int) -> PosePrior | None:
        """Where the robot certainly was while the frame stamped `stamp_ns` was exposed, for the
        vision to name the surveyed lines it sees: the set's hull now (the state is at the latest
        odometry, a few ms from the exposure), grown by the a-priori speed and turn-rate bounds over
        the time between the two; None unless tracking."""
        if self.observer.lines is None:
            return None
        est = self.loc.estimate()
        if est.status != "tracking" or est.stamp_ns is None:
            return None
        est_ns, hull = est.stamp_ns, est.hull
        p = self.params
        t_lo = stamp_ns - (p.obs_latency_s + p.obs_latency_tol_s) * 1e9
        t_hi = stamp_ns - (p.obs_latency_s - p.obs_latency_tol_s) * 1e9
        dt_s = max(abs(est_ns - t_lo), abs(est_ns - t_hi)) / 1e9
        (x1lo, x1hi), (x2lo, x2hi), (hlo, hhi) = hull
        pos = 0.5 * max(x1hi - x1lo, x2hi - x2lo) + p.max_speed_m_s * dt_s / (p.tile_size_m - p.tile_size_tol_m)
        heading = 0.5 * (hhi - hlo) + p.max_turn_rate_rad_s * dt_s
        return PosePrior((0.5 * (x1lo + x1hi), 0.5 * (x2lo + x2hi), 0.5 * (hlo + hhi)), pos, heading)

    def _publish(self, image_stamp_ns: int) -> None:
        est = self.loc.estimate()
        stamp = est.stamp_ns if est.stamp_ns is not None else self.ctx.now_ns()
        # A persistent model mismatch is what it is: not "lost" (the set is still guaranteed, from
        # prediction), not "tracking" (the views are not being used).
        mismatch = est.model_mismatch >= MISMATCH_STATUS_FRACTION
        self.ctx.set_status("model_mismatch" if mismatch else est.status)
        self.ctx.set_detail("boxes", len(est.hypotheses))
        self.ctx.set_detail("model_mismatch", round(est.model_mismatch, 3))
        if self._mismatch_figure:
            self.ctx.set_detail("model_mismatch_last", self._mismatch_figure)
        if self._tilt_off:
            self.ctx.set_detail("tilt_off_calibration", round(sum(self._tilt_off) / len(self._tilt_off), 3))
        if self._surveyed:
            self.ctx.set_detail("surveyed", round(sum(self._surveyed) / len(self._surveyed), 3))
        if est.compass_bias_rad is not None:
            self.ctx.set_detail("compass_bias_rad", round(est.compass_bias_rad, 4))
        self.ctx.set_detail("compass", "set aside" if est.compass_set_aside else "in use")
        self.ctx.set_detail("period_m", f"[{est.period_m[0]:.6f}, {est.period_m[1]:.6f}]")
        msg = to_message(est, self.size_m, image_stamp_ns, stamp)
        msg.published_ns = self.ctx.now_ns()
        self.ctx.publish("state/estimate", msg)
        if image_stamp_ns:
            for name, value in (self._timing.published(image_stamp_ns, msg.published_ns) or {}).items():
                self.ctx.set_detail(name, value)
        self._last_estimate_ns = stamp
        self._save()

    def stop(self) -> None:
        self._last_saved_ns = None
        self._save()


def _same_pixels(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit-identical frames. A sparse sample first: sensor noise makes every real frame differ
    there, so the full comparison (both frames read in full) runs only for a frame that is likely
    frozen."""
    fa, fb = a.reshape(-1), b.reshape(-1)
    step = max(1, fa.size // 512)
    return bool(np.array_equal(fa[::step], fb[::step]) and np.array_equal(a, b))


def _finite_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
