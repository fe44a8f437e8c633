"""The turntable scanner's messages: frames (stripes or images), grid, plan, explore."""

import numpy as np
import pytest

from proto import (MapQuery, PlanQuery, TraversabilityMap, TurntableFrame, ValidationFailed, decode, encode,
                   parse_map_query, parse_plan_query)
from tests.test_proto_samples import frame_kwargs




def _bad(kw):
    from pydantic import ValidationError
    with pytest.raises(ValidationError):
        TurntableFrame(**kw)


def test_full_size_rgb_frame_round_trips_zero_copy():
    kw = frame_kwargs()
    kw.pop("stripe_rows"), kw.pop("stripe_columns"), kw.pop("stripe_peaks")
    kw["scanner"] = kw["scanner"].model_copy(update={"pu": 972, "pv": 1296})
    img = np.random.default_rng(0).integers(0, 256, (1296, 972, 3), dtype=np.uint8)
    data = encode(TurntableFrame(**kw, image=img))
    assert len(data) < 4 << 20            # under the service's default input limit
    back = decode(data, TurntableFrame)
    assert np.array_equal(back.image, img) and not back.image.flags.writeable


@pytest.mark.parametrize("change", [
    {"image": np.zeros((48, 64, 3), np.uint8)},                       # both payloads
    {"stripe_rows": None},                                            # half a stripe
    {"stripe_peaks": np.zeros(3, np.float32)},                        # lengths differ
    {"stripe_columns": np.full(6, np.nan, np.float32)},               # NaN
    {"stripe_columns": np.full(6, 64.0, np.float32)},                 # outside the image
    {"stripe_peaks": np.full(6, -1.0, np.float32)},                   # negative response
    {"step": 320},                                                    # step >= steps
    {"turntable_angle": float("inf")},
    {"extra": 1},
])
def test_bad_stripe_frames_are_refused(change):
    kw = frame_kwargs()
    kw.update(change)
    _bad(kw)


@pytest.mark.parametrize("image", [np.zeros((48, 64), np.float32), np.zeros((47, 64), np.uint8),
                                   np.zeros((48, 64, 2), np.uint8), np.zeros((48,), np.uint8)])
def test_bad_images_are_refused(image):
    kw = frame_kwargs()
    for k in ("stripe_rows", "stripe_columns", "stripe_peaks"):
        kw.pop(k)
    _bad(dict(kw, image=image))


def test_grid_and_queries():
    g = TraversabilityMap(robot="r1", stamp=1.0, origin_x=0, origin_y=0, resolution=0.05,
                          cells=np.zeros((200, 300), np.uint8))
    assert decode(encode(g)) == g
    assert parse_plan_query("x=1.5;y=-2") == PlanQuery(x=1.5, y=-2.0)
    assert parse_map_query("") == MapQuery() and parse_map_query("format=png").format == "png"
    for bad in ("x=1", "x=1;y=nan", "x=1;y=2;z=3", "format=jpeg"):
        with pytest.raises(ValidationFailed):
            (parse_map_query if bad.startswith("format") else parse_plan_query)(bad)
