"""Key expressions: `tileloc/<robot_id>/<path>`, and the message type each path carries.

This table is the contract between nodes; the README's key table is generated from the same
facts (`tileloc keys`).
"""

from __future__ import annotations

from tileloc.runtime import messages as m

PREFIX = "tileloc"

# path → (message type, what it is)
KEYS: dict[str, tuple[type, str]] = {
    "camera/image": (m.Image, "downward camera frame, mono8 + JSON header"),
    "sensors/compass": (m.Compass, "absolute heading and its accuracy"),
    "sensors/odometry": (m.Odometry, "wheel speeds, speed u1 and turn rate u2"),
    "cmd/wheels": (m.WheelCommand, "wanted left/right wheel speeds"),
    "cmd/estop": (m.Estop, "emergency stop (stop=true) and resume (stop=false)"),
    "state/observation": (m.Observation, "tile parameters y ± bound from one frame"),
    "state/estimate": (m.Estimate, "guaranteed pose set (boxes, hull), point estimate, status"),
    "state/setpoint": (m.Setpoint, "the controller's moving Lissajous setpoint"),
    "sim/truth": (m.Truth, "simulated true pose (evaluation and viewer only)"),
    "health/*": (m.Health, "per-node health at 1 Hz: rates, counters, status"),
}


def key(robot_id: str, path: str) -> str:
    return f"{PREFIX}/{robot_id}/{path}"


def path_of(robot_id: str, full_key: str) -> str:
    head = f"{PREFIX}/{robot_id}/"
    if not full_key.startswith(head):
        raise ValueError(f"{full_key!r} is not under {head!r}")
    return full_key[len(head) :]


def message_type(path: str) -> type:
    """The message type of a concrete path (e.g. health/can → Health)."""
    if path in KEYS:
        return KEYS[path][0]
    head, _, _ = path.partition("/")
    wildcard = f"{head}/*"
    if wildcard in KEYS and path.count("/") == 1:
        return KEYS[wildcard][0]
    raise KeyError(f"no message type for key path {path!r}; known: {', '.join(KEYS)}")
