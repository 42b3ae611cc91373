"""The CAN profile's TPDO keys: defaults for older profiles, and clear errors for bad values."""

from __future__ import annotations

import pytest
from can_rig import profile_copy

from tileloc.drivers.can_profile import ProfileError, load_profile_file


def test_the_packaged_profile_maps_both_speeds_into_tpdo1(tmp_path) -> None:
    p = load_profile_file(profile_copy(tmp_path))
    r = p.roboteq
    assert (r.feedback, r.tpdo_cob_base, r.tpdo_configured) == ("auto", 0x180, True)
    assert [(i, s, off) for i, s, _, off in p.tpdo_layout()] == [(0x2103, 1, 0), (0x2103, 2, 4)]


def test_a_profile_without_the_tpdo_keys_gets_auto_over_the_speed_objects(tmp_path) -> None:
    path = profile_copy(tmp_path)
    text = "\n".join(
        line for line in open(path).read().splitlines()
        if not line.strip().startswith(("feedback:", "tpdo_cob_base:", "tpdo_map:", "tpdo_configured:"))
    )  # fmt: skip
    (tmp_path / "old.yaml").write_text(text + "\n")
    r = load_profile_file(str(tmp_path / "old.yaml")).roboteq
    assert (r.feedback, r.tpdo_map, r.tpdo_configured) == ("auto", ((0x2103, 1), (0x2103, 2)), False)


@pytest.mark.parametrize(
    "keys, says",
    [
        ({"feedback": "pdo"}, "roboteq.feedback = 'pdo': choose one of auto, sdo, tpdo"),
        ({"tpdo_map": "[[0x2103, 1]]"}, "must carry the speed of both channels"),
        ({"tpdo_map": "[[0x2103, 1], [0x2103, 2], [0x2000, 1]]"}, "12 bytes, a TPDO carries at most 8"),
        ({"tpdo_map": "[[0x2999, 1], [0x2103, 2]]"}, "no object 0x2999 sub 1"),
        ({"tpdo_map": "0x2103"}, "a list of [index, subindex] pairs"),
        ({"tpdo_configured": "maybe"}, "roboteq.tpdo_configured = 'maybe' is not true or false"),
    ],
)
def test_bad_tpdo_keys_are_refused_with_the_key_named(tmp_path, keys: dict[str, str], says: str) -> None:
    with pytest.raises(ProfileError, match=r"profile\.yaml: .*") as err:
        load_profile_file(profile_copy(tmp_path, **keys))
    assert says in str(err.value)


def test_the_compass_missing_time_comes_from_the_profile_and_defaults_for_older_ones(tmp_path) -> None:
    assert load_profile_file(profile_copy(tmp_path, missing_s="3.0")).sbg.missing_s == 3.0
    path = profile_copy(tmp_path)
    text = "\n".join(line for line in open(path).read().splitlines() if not line.strip().startswith("missing_s:"))
    (tmp_path / "old.yaml").write_text(text + "\n")
    assert load_profile_file(str(tmp_path / "old.yaml")).sbg.missing_s == 0.5
