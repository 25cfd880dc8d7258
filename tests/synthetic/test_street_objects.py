"""The street objects: KITTI-sized, standing on the ground, their labelled box their exact bounds,
and built as a person is built (the head on top, the hands below the shoulders)."""
from __future__ import annotations

import numpy as np
import pytest

from synthetic import materials as M
from synthetic.street_objects import KINDS, build

# KITTI's label statistics (train split, roughly 2-98 %): h, w, l ranges per class, in metres.
KITTI_SIZE = {"Pedestrian": ((1.4, 2.0), (0.4, 0.9), (0.2, 1.2)), "Cyclist": ((1.4, 2.0), (0.4, 0.9), (1.4, 2.0)),
              "Van": ((1.8, 2.6), (1.8, 2.2), (4.2, 6.0)), "Truck": ((2.6, 3.8), (2.3, 2.7), (6.0, 11.0))}


@pytest.mark.parametrize("kind", KINDS)
def test_sizes_ground_contact_and_bounds(kind: str) -> None:
    for seed in range(12):
        obj = build(kind, seed)
        lo, hi = obj.vertices.min(axis=0), obj.vertices.max(axis=0)
        assert hi[1] == pytest.approx(0.0, abs=1e-12)  # standing on the ground (y down)
        np.testing.assert_allclose([-lo[0], -lo[2]], [hi[0], hi[2]], atol=1e-12)  # centred in x and z
        np.testing.assert_allclose(hi - lo, [obj.length, obj.height, obj.width], atol=1e-12)
        for value, (a, b) in zip((obj.height, obj.width, obj.length), KITTI_SIZE[kind]):
            assert a <= value <= b, (kind, seed, obj.height, obj.width, obj.length)
        assert len(obj.face_material) == len(obj.faces)


@pytest.mark.parametrize("kind", ["Pedestrian", "Cyclist"])
def test_a_person_has_the_head_on_top(kind: str) -> None:
    for seed in range(12):
        obj = build(kind, seed)
        y = obj.vertices[:, 1]
        head = np.unique(obj.faces[obj.face_material == M.SKIN])
        body = np.unique(obj.faces[obj.face_material != M.SKIN])
        assert y[head].min() == pytest.approx(y.min())  # the top of the object is the head
        assert y[head].max() < y[body].min() + 0.3  # and the head sits above the body, not beside it


def test_build_is_deterministic_and_checks_the_kind() -> None:
    a, b = build("Pedestrian", 3), build("Pedestrian", 3)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    with pytest.raises(ValueError, match="unknown street object"):
        build("Tram", 0)
