"""The localizer when the world is not the model: a floor whose period is known only to an
interval, grout lines off the lattice, late frames, frames the vision flags, a compass off by more
than its bound. Synthetic data: the truth is the world's, in metres, and the views are what a camera
on that floor would see (tile units of the world's own period)."""

from __future__ import annotations

import math
import random

from tileloc.contractors import box_contains_pose
from tileloc.geometry import canonicalize
from tileloc.localizer import InputStatus, Localizer, LocalizerParams, metric_interval

from .test_localizer import DT_NS, lissajous, noisy_view, params

TOL = 1e-12
CONFIG_L_M = 0.3  # the robot's belief (test_localizer's SIZE_M): the lissajous() poses are in these tiles


def world_pose(pose_cfg_tiles, world_L_m: float) -> tuple[float, float, float]:
    """A lissajous() pose (tiles of CONFIG_L_M) in tiles of the world's period."""
    k = CONFIG_L_M / world_L_m
    return (pose_cfg_tiles[0] * k, pose_cfg_tiles[1] * k, pose_cfg_tiles[2])


def metric_contains(loc: Localizer, x_m: float, y_m: float) -> bool:
    est = loc.estimate()
    for h in est.hypotheses:
        xb = metric_interval(h.box[0], est.period_m)
        yb = metric_interval(h.box[1], est.period_m)
        if xb[0] - TOL <= x_m <= xb[1] + TOL and yb[0] - TOL <= y_m <= yb[1] + TOL:
            return True
    return False


def drive(p: LocalizerParams, world_L_m: float, steps: int, seed: int = 1, offset=(4.0, 3.0)):
    """Odometry and compass in metres (the world's), views of the world's tiles; yields the
    localizer and the true pose (metres) after each step."""
    rng = random.Random(seed)
    samples = lissajous(steps, offset=offset)
    first = next(samples)
    w0 = world_pose(first.pose, world_L_m)
    loc = Localizer.around(p, w0, (0.05, 0.05, 0.05), stamp_ns=first.t_ns)
    for s in samples:
        loc.on_odometry(
            s.t_ns,
            s.speed_m_s + rng.uniform(-p.speed_bound_m_s, p.speed_bound_m_s),
            s.turn_rate_rad_s + rng.uniform(-p.turn_rate_bound_rad_s, p.turn_rate_bound_rad_s),
        )
        loc.on_compass(s.t_ns, s.pose[2] + rng.uniform(-0.01, 0.01))
        wp = world_pose(s.pose, world_L_m)
        loc.on_observation(s.t_ns, noisy_view(rng, wp, 0.005, 0.005), (0.005, 0.005, 0.005))
        yield loc, (s.pose[0] * CONFIG_L_M, s.pose[1] * CONFIG_L_M)


def test_a_period_inside_its_tolerance_keeps_the_metric_set_enclosing_the_truth() -> None:
    """World period 0.5 % off the configured one, configured tolerance covering it: the metric set
    (tile set × [L]) holds the truth everywhere, several metres from the origin."""
    world_L = CONFIG_L_M * 1.005
    p = params(tile_size_tol_m=CONFIG_L_M * 0.006)
    n_far = 0
    for loc, (x_m, y_m) in drive(p, world_L, 1500):
        assert metric_contains(loc, x_m, y_m), (x_m, y_m, loc.estimate().hull)
        n_far += math.hypot(x_m, y_m) > 1.0
    assert n_far > 1000
    est = loc.estimate()
    assert est.period_m[0] < world_L < est.period_m[1]


def test_a_period_outside_its_tolerance_is_wrong_in_metres_which_is_why_the_tolerance_exists() -> None:
    """The same floor believed exact: the tile set is right, its metres are not (the failure the
    tolerance removes; nothing the robot senses can reveal it, tile-math.md)."""
    world_L = CONFIG_L_M * 1.005
    misses = sum(not metric_contains(loc, x, y) for loc, (x, y) in drive(params(), world_L, 600))
    assert misses > 300


def test_the_metric_width_grows_with_the_distance_from_the_origin() -> None:
    """A box of w tiles at d tiles from the origin is about w·L0 + 2·d·δ wide in metres."""
    p = params(tile_size_tol_m=0.001)
    near = Localizer.around(p, (0.5, 0.5, 0.0), (0.01, 0.01, 0.01), stamp_ns=0).estimate()
    far = Localizer.around(p, (20.5, 0.5, 0.0), (0.01, 0.01, 0.01), stamp_ns=0).estimate()
    w_near = metric_interval(near.hull[0], near.period_m)
    w_far = metric_interval(far.hull[0], far.period_m)
    assert (w_far[1] - w_far[0]) - (w_near[1] - w_near[0]) > 2 * 20 * 0.001 * 0.99


def test_line_tolerance_widens_the_view_so_an_offset_line_keeps_the_truth() -> None:
    """A view off by a laid line's 1 mm (beyond the vision's own 0.1 mm bound): contracted on as is,
    it removes the truth; with line_tol_m 1.2 mm the bound covers it."""
    L = CONFIG_L_M
    pose = (2.3, 1.6, 0.2)
    off = 0.001 / L
    y = canonicalize(pose)
    y_off = (y[0] + off, y[1] - off, y[2])
    b = (0.0001 / L, 0.0001 / L, 0.001)
    plain = Localizer.around(params(), pose, (0.02, 0.02, 0.02), stamp_ns=0)
    plain.on_observation(0, y_off, b)
    assert not any(box_contains_pose(bx, *pose, tol=TOL) for bx in plain._boxes[:1])
    tol = Localizer.around(params(line_tol_m=0.0012), pose, (0.02, 0.02, 0.02), stamp_ns=0)
    assert tol.on_observation(0, y_off, b) is InputStatus.APPLIED
    assert box_contains_pose(tol._boxes[0], *pose, tol=TOL)


def test_late_frames_are_placed_at_stamp_minus_latency_within_its_tolerance() -> None:
    """Views exposed 50 ± 20 ms before their stamp: with obs_latency 0.05 ± 0.025 s every set holds
    the truth; believed on time, the set loses it."""

    def run(p: LocalizerParams) -> int:
        rng = random.Random(4)
        samples = list(lissajous(1500, offset=(3.0, 2.0)))
        loc = Localizer.around(p, samples[0].pose, (0.05, 0.05, 0.05), stamp_ns=samples[0].t_ns)
        misses = 0
        for k, s in enumerate(samples[1:], start=1):
            loc.on_odometry(s.t_ns, s.speed_m_s, s.turn_rate_rad_s)
            loc.on_compass(s.t_ns, s.pose[2])
            lag = round((0.05 + rng.uniform(-0.02, 0.02)) * 1e9)  # exposure → stamp
            e = samples[k - max(1, round(lag / DT_NS))] if k > 3 else s
            stamp = e.t_ns + lag if k > 3 else s.t_ns
            if stamp > s.t_ns:  # the frame has not arrived yet: it is a later step's
                continue
            loc.on_observation(stamp, noisy_view(rng, e.pose, 0.002, 0.002), (0.002, 0.002, 0.002))
            misses += not any(box_contains_pose(b, *s.pose, tol=TOL) for b in loc._boxes)
        return misses

    assert run(params(obs_latency_s=0.05, obs_latency_tol_s=0.025)) == 0
    assert run(params()) > 100


def test_a_flagged_frame_is_never_contracted_on_and_a_run_of_them_is_a_mismatch_not_lost() -> None:
    p = params(mismatch_window=10)
    pose = (2.3, 1.6, 0.2)
    loc = Localizer.around(p, pose, (0.02, 0.02, 0.02), stamp_ns=0)
    before = loc.boxes
    wrong = canonicalize((2.6, 1.1, 0.2))  # a view half a tile off
    for k in range(20):
        assert loc.on_observation(k, wrong, (0.001, 0.001, 0.001), mismatch=True) is InputStatus.MISMATCH
    est = loc.estimate()
    # Predicted over (with the a-priori inputs: no odometry here), never contracted towards the view.
    (box,) = loc.boxes
    assert all(box[d][0] <= before[0][d][0] and before[0][d][1] <= box[d][1] for d in range(3))
    assert est.status != "lost" and est.model_mismatch == 1.0
    assert est.counters.mismatch_observations == 20 and est.counters.contractions == 0
    loc.on_observation(21, canonicalize(pose), (0.001, 0.001, 0.001))
    assert loc.estimate().model_mismatch == 0.9


def compass_run(p: LocalizerParams, bias: float, steps: int, start_tile: bool = False):
    rng = random.Random(8)
    samples = lissajous(steps, offset=(3.0, 2.0))
    first = next(samples)
    if start_tile:
        loc = Localizer.known_tile(p, (math.floor(first.pose[0]), math.floor(first.pose[1])), first.t_ns)
    else:
        loc = Localizer.around(p, first.pose, (0.02, 0.02, 0.02), stamp_ns=first.t_ns)
    lost = enclosed = 0
    for s in samples:
        loc.on_odometry(s.t_ns, s.speed_m_s, s.turn_rate_rad_s)
        loc.on_compass(s.t_ns, math.remainder(s.pose[2] + bias + rng.uniform(-0.002, 0.002), math.tau))
        loc.on_observation(s.t_ns, noisy_view(rng, s.pose, 0.002, 0.002), (0.002, 0.002, 0.002))
        lost += loc.lost
        enclosed += any(box_contains_pose(b, *s.pose, tol=TOL) for b in loc._boxes)
    return loc, lost, enclosed


def test_compass_bias_inside_a_wide_bound_is_estimated_against_the_vision() -> None:
    loc, lost, enclosed = compass_run(params(compass_bound_rad=0.35), 0.2, 1500)
    est = loc.estimate()
    assert lost == 0 and enclosed == 1500
    assert est.compass_bias_rad is not None and abs(est.compass_bias_rad - 0.2) < 0.01


def test_a_compass_off_beyond_its_bound_is_set_aside_not_followed_into_lost() -> None:
    loc, lost, enclosed = compass_run(params(compass_bound_rad=0.02), 0.2, 1500)
    est = loc.estimate()
    assert lost == 0 and enclosed == 1500
    assert est.compass_set_aside and est.counters.compass_set_aside >= 1
    assert abs(est.compass_bias_rad - 0.2) < 0.01


def test_lost_with_a_compass_off_beyond_its_bound_relocks_from_the_vision() -> None:
    """Any heading at the start, a compass 0.2 rad off with a 0.02 bound: its narrow heading makes
    every view inconsistent; the localizer goes lost, takes only the compass's quadrant, re-locks."""
    loc, lost, enclosed = compass_run(params(compass_bound_rad=0.02), 0.2, 1500, start_tile=True)
    assert not loc.lost
    assert enclosed > 1400 and lost < 100


def test_state_round_trip_keeps_the_new_state() -> None:
    loc, _, _ = compass_run(params(compass_bound_rad=0.02, tile_size_tol_m=0.001), 0.2, 300)
    back = Localizer.from_dict(loc.to_dict())
    a, b = loc.estimate(), back.estimate()
    assert (a.compass_bias_rad, a.compass_set_aside, a.period_m) == (
        b.compass_bias_rad,
        b.compass_set_aside,
        b.period_m,
    )


def test_division_by_the_period_interval_encloses_every_quotient() -> None:
    from tileloc.intervals import div_posiv

    rng = random.Random(2)
    for _ in range(2000):
        a = sorted(rng.uniform(-3, 3) for _ in range(2))
        c_lo = rng.uniform(0.1, 0.3)
        c = (c_lo, c_lo + rng.uniform(0, 0.01))
        lo, hi = div_posiv(a[0], a[1], *c)
        for _ in range(5):
            q = rng.uniform(*a) / rng.uniform(*c)
            assert lo <= q <= hi
