"""Node `localizer`: camera frames, compass and odometry in; the guaranteed pose set out.

Each frame goes through vision (tileloc.vision) to the tile parameters y ± bound, published on
`state/observation`; the pure localizer (tileloc.localizer) integrates odometry and compass up to
each stamp and contracts with "x ~ y". An estimate is published after every frame, and, when no
frame has come for `localizer.predict_period_s`, from prediction alone (the set grows, the status
says so), so the controller sees a lost camera as a widening set, not as silence.

The state is persisted (atomic write, `localizer.state_file`, every `state_period_s` of input time)
and resumed on start: the first input after a restart predicts over the gap with the a-priori
bounds, so the truth stays enclosed across a crash.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from tileloc.localizer import Estimate as CoreEstimate
from tileloc.localizer import InputStatus, Localizer
from tileloc.runtime import messages as m
from tileloc.runtime.config import Config
from tileloc.runtime.models import camera_model, localizer_params
from tileloc.runtime.node import Context, Input, Node
from tileloc.vision import TileObserver

_INF = math.inf
GYRO_FRESH_NS = 100_000_000
IMAGE_HOLD_S = 0.1  # a held frame waits this long for odometry to arrive at all (node time)
IMAGE_HOLD_MAX_S = 0.5  # and never longer than this, odometry or not  # a compass turn rate this close to an odometry stamp checks it for slip


def _scale_out(iv: tuple[float, float], k: float) -> tuple[float, float]:
    """[iv]·k for k > 0, rounded outward so the metric box still encloses the tile-unit one."""
    return math.nextafter(iv[0] * k, -_INF), math.nextafter(iv[1] * k, _INF)


def to_message(est: CoreEstimate, size_m: float, image_stamp_ns: int, stamp_ns: int) -> m.Estimate:
    """The core's estimate (tile units) as the wire's (metres)."""

    def box(b: Any) -> m.Box:
        return (_scale_out(b[0], size_m), _scale_out(b[1], size_m), (b[2][0], b[2][1]))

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
    )


class LocalizerNode(Node):
    name = "localizer"
    inputs = {
        "camera/image": "on_image",
        "sensors/compass": "on_compass",
        # Odometry is integrated, not sampled: every sample narrows the inputs between two stamps, so
        # after a stall (link loss, a slow frame) the backlog is worked through in order, not
        # dropped for the newest (which would leave a long span to the a-priori bounds).
        "sensors/odometry": Input("on_odometry", latest=False, depth=1024),
    }
    outputs = ("state/observation", "state/estimate")
    tick_hz = 20.0

    def __init__(self, config: Config, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.size_m = config.tiles.size_m
        self.params = localizer_params(config)
        self.observer = TileObserver(camera_model(config), method=config.camera.vision_method)
        self.state_path = Path(config.localizer.state_file) if config.localizer.state_file else None
        self.loc = self._initial()
        self._last_estimate_ns: int | None = None
        self._last_saved_ns: int | None = None
        self._last_image_ns = 0
        self._last_pixels: Any = None
        self._gyro: tuple[int, float] | None = None  # (stamp_ns, rate_rad_s) of the newest compass
        # A clock step is assumed to hide at most this much real time (two periods of the slowest
        # input of a running node); that much is predicted, the rest of the step is a re-basing.
        rates_hz = (config.camera.fps, config.compass.rate_hz, config.odometry.rate_hz)
        self._step_gap_ns = int(2e9 / min(rates_hz))
        # A frame further ahead of the newest odometry than half the core's longest bracketed span
        # waits for it (beyond that span the prediction falls back to the a-priori bounds); normal
        # camera/odometry skew (tens of ms) is far below it, a stall's backlog (seconds) is not.
        self._hold_gap_ns = int(0.5 * self.params.max_prediction_gap_s * 1e9)
        self._held: tuple[m.Image, int] | None = None  # (frame, node time it was held at)
        self._last_odometry_ns: int | None = None
        self._odometry_absent = False  # a held frame was released without odometry: hold no more
        self._odometry_rx_ns = 0  # node time the last odometry sample arrived

    # -- start and persistence -------------------------------------------------------------------
    def _initial(self) -> Localizer:
        if self.state_path is not None and self.state_path.exists():
            try:
                saved = json.loads(self.state_path.read_text())
                loc = Localizer.from_dict(saved["localizer"])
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
        return Localizer.around(self.params, (x_m / L, y_m / L, heading), (bx / L, by / L, bh))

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
        delta = max(min(stamp_ns, now) - self._step_gap_ns, 0) - t
        self.loc.shift_time(delta)
        self._last_image_ns = max(self._last_image_ns + delta, 0)
        if self._last_estimate_ns is not None:
            self._last_estimate_ns += delta
        if self._last_saved_ns is not None:
            self._last_saved_ns += delta
        if self._last_odometry_ns is not None:
            self._last_odometry_ns += delta
        self.ctx.count("clock_steps")
        self.ctx.log.warning(
            "clock", f"localizer: the clock stepped back {-delta / 1e9:.3f} s: state re-based"
        )

    def on_compass(self, msg: m.Compass) -> None:
        self._clock_step(msg.stamp_ns)
        c = self.config.compass
        # The heading was sampled up to latency_s before its stamp: while turning it is that stale.
        bound = max(c.bound_rad, msg.accuracy_rad) + abs(msg.rate_rad_s) * c.latency_s
        self._gyro = (msg.stamp_ns, msg.rate_rad_s)
        self._account("compass", self.loc.on_compass(msg.stamp_ns, msg.heading_rad, bound))

    def on_odometry(self, msg: m.Odometry) -> None:
        self._clock_step(msg.stamp_ns)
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
        self._last_odometry_ns = max(msg.stamp_ns, self._last_odometry_ns or 0)
        self._odometry_absent = False
        self._odometry_rx_ns = self.ctx.now_ns()
        if self._held is not None and self._held[0].stamp_ns - self._last_odometry_ns <= self._hold_gap_ns:
            msg_held, self._held = self._held[0], None
            self._take_image(msg_held)

    def on_image(self, msg: m.Image) -> None:
        """Take a frame, or hold it while the odometry up to its stamp is still on its way.

        Zenoh keeps each publisher's order, not the order between publishers: after a stall (link
        loss) the newest frame can arrive before the odometry backlog of the same seconds. Taken at
        once, it would be predicted over the whole gap with the a-priori bounds and the backlog then
        refused as old. So a frame more than `_hold_gap_ns` ahead of the newest odometry waits for
        it: until `IMAGE_HOLD_S` of node time pass with no odometry arriving (then it is taken to be
        absent, a dropout, and frames are taken at once until odometry comes again), and never more
        than `IMAGE_HOLD_MAX_S`; a newer frame replaces a held one.
        """
        self._clock_step(msg.stamp_ns)
        held, self._held = self._held, None
        if held is not None:
            if not self._hold_expired(held[1]):
                # A burst (after a stall): the newer frame replaces the held one and waits in its place.
                self.ctx.count("image_superseded")
                self._held = (msg, held[1])
                return
            # Held for IMAGE_HOLD_S and the odometry did not come: it is absent (a dropout).
            self._odometry_absent = True
            self._take_image(held[0])
        last_odo = self._last_odometry_ns
        if not self._odometry_absent and last_odo is not None and msg.stamp_ns - last_odo > self._hold_gap_ns:
            self.ctx.count("image_held")
            self._held = (msg, self.ctx.now_ns())
            return
        self._take_image(msg)

    def _hold_expired(self, held_at_ns: int) -> bool:
        """Held for IMAGE_HOLD_S with no odometry arriving meanwhile (while a backlog is being worked
        through, odometry keeps arriving and the frame keeps waiting for it)."""
        now, hold_ns = self.ctx.now_ns(), IMAGE_HOLD_S * 1e9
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
        if previous is not None and previous.shape == pixels.shape and np.array_equal(previous, pixels):
            # Bit-identical to the last frame: a real sensor's noise never repeats, so this is a stuck
            # pipeline re-sending an old view with a new stamp, a wrong observation. Predict instead.
            self.ctx.count("image_frozen")
            self.loc.predict_to(max(msg.stamp_ns, self.loc.stamp_ns or 0))
            self._publish(msg.stamp_ns)
            return
        try:
            obs = self.observer.observe(pixels)
        except (TypeError, ValueError) as exc:  # a frame of the wrong size for this camera model
            self.ctx.count("image_unusable")
            self.ctx.log.warning("image", f"localizer: unusable frame: {exc}")
            return
        if obs is None:
            self.ctx.count("image_unreadable")
            self.loc.predict_to(max(msg.stamp_ns, self.loc.stamp_ns or 0))
        else:
            self.ctx.publish(
                "state/observation",
                m.Observation(
                    stamp_ns=msg.stamp_ns,
                    image_stamp_ns=msg.stamp_ns,
                    y=tuple(float(v) for v in obs.y),  # type: ignore[arg-type]
                    bound=tuple(float(v) for v in obs.bound),  # type: ignore[arg-type]
                    quality={k: float(v) for k, v in obs.quality.items() if _finite_number(v)},
                ),
            )
            self._account("observation", self.loc.on_observation(msg.stamp_ns, obs.y, obs.bound))
        self._publish(msg.stamp_ns)

    def tick(self) -> None:
        """Without frames, publish the predicted set at predict_period_s so consumers see it grow."""
        if self._held is not None and self._hold_expired(self._held[1]):
            msg_held, self._held = self._held[0], None
            self._odometry_absent = True
            self._take_image(msg_held)
        stamp = self.loc.stamp_ns
        if stamp is None:
            return
        period_ns = int(self.config.localizer.predict_period_s * 1e9)
        if self._last_estimate_ns is None or stamp - self._last_estimate_ns >= period_ns:
            self._publish(0)

    def _publish(self, image_stamp_ns: int) -> None:
        est = self.loc.estimate()
        stamp = est.stamp_ns if est.stamp_ns is not None else self.ctx.now_ns()
        self.ctx.set_status(est.status)
        self.ctx.set_detail("boxes", len(est.hypotheses))
        self.ctx.publish("state/estimate", to_message(est, self.size_m, image_stamp_ns, stamp))
        self._last_estimate_ns = stamp
        self._save()

    def stop(self) -> None:
        self._last_saved_ns = None
        self._save()


def _finite_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
