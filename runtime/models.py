"""Config → pure-core objects: the one place the robot's YAML becomes a CameraModel, LocalizerParams,
the controller's gains or its Lissajous path.

Drivers, the simulator and the localizer node all build their models here, so the sim camera and
the localizer's idea of that camera can never drift apart.
"""

from __future__ import annotations

from tileloc.camera import CameraModel
from tileloc.control import ControlParams, Lissajous
from tileloc.localizer import LocalizerParams
from tileloc.runtime.config import Config, ConfigError


def camera_model(config: Config) -> CameraModel:
    """The camera from camera.* (size, scale, intrinsics/distortion, mount in metres → tiles)."""
    c, size_m = config.camera, config.tiles.size_m
    kwargs: dict[str, object] = {}
    if c.intrinsics:
        if len(c.intrinsics) != 4:
            raise ConfigError(f"camera.intrinsics: expected [fx, fy, cx, cy], got {c.intrinsics}")
        fx, fy, cx, cy = c.intrinsics
        kwargs.update(fx=fx, fy=fy, cx=cx, cy=cy)
    if c.distortion:
        if len(c.distortion) not in (4, 5):
            raise ConfigError(f"camera.distortion: expected [k1, k2, p1, p2(, k3)], got {c.distortion}")
        kwargs["dist"] = tuple(c.distortion)
    try:
        return CameraModel(
            width=c.width,
            height=c.height,
            px_per_tile=c.px_per_tile,
            mount_offset_tiles=(c.mount_offset_m[0] / size_m, c.mount_offset_m[1] / size_m),
            mount_yaw_rad=c.mount_yaw_rad,
            **kwargs,  # type: ignore[arg-type]
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"camera: {exc}") from None


def localizer_params(config: Config) -> LocalizerParams:
    """Guaranteed bounds for the localizer from the sensor sections of the config."""
    lc, odo, robot = config.localizer, config.odometry, config.robot
    max_speed = robot.max_wheel_speed_m_s
    return LocalizerParams(
        tile_size_m=config.tiles.size_m,
        tile_size_tol_m=config.tiles.size_tol_m,
        # tiles.line_tol_m enters through the vision (TileObserver(line_tol_tiles=...)), whose fit
        # knows how a line off the lattice moves its estimate; widening here too would count it twice.
        line_tol_m=0.0,
        obs_latency_s=config.camera.latency_s,
        obs_latency_tol_s=config.camera.latency_tol_s,
        max_boxes=lc.max_boxes,
        window_n=lc.q_window,
        max_outliers_q=lc.q_outliers,
        speed_bound_m_s=odo.bound_abs_m_s,
        # A wheel-speed error b on each side is a turn-rate error of 2b / track, plus the
        # uncertainty of the effective track width itself (scaled per sample by the node).
        turn_rate_bound_rad_s=2 * odo.bound_abs_m_s / robot.track_width_eff_m,
        max_speed_m_s=1.5 * max_speed,
        max_accel_m_s2=robot.max_accel_m_s2,
        max_turn_rate_rad_s=3.0 * max_speed / robot.track_width_eff_m,
        slip_m_s=lc.slip_m_s,
        compass_bound_rad=config.compass.bound_rad,
        # A frame's view is older than its stamp by up to latency + tolerance: keep that in reach.
        max_latency_s=max(lc.max_latency_s, config.camera.latency_s + config.camera.latency_tol_s),
    )


def controller_params(config: Config) -> ControlParams:
    c, r = config.controller, config.robot
    return ControlParams(
        kp=c.kp,
        kd=c.kd,
        d_filter_s=c.d_filter_s,
        k_dist=c.k_dist,
        max_speed_m_s=c.max_speed_m_s,
        max_turn_rate_rad_s=c.max_turn_rate_rad_s,
        max_accel_m_s2=c.max_accel_m_s2,
        max_wheel_speed_m_s=r.max_wheel_speed_m_s,
        track_width_eff_m=r.track_width_eff_m,
    )


def lissajous_path(config: Config) -> Lissajous:
    c = config.controller
    return Lissajous(
        centre_m=c.centre_m, amplitude_m=c.amplitude_m, omega_rad_s=c.omega_rad_s, phase_rad=c.phase_rad
    )
