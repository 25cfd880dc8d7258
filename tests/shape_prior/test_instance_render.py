"""Instance rendering with occluders (shape_prior.render.render_instances): an occluder in front
takes exactly the pixels it covers of a car, which ``hidden`` names; one behind takes none; and
the proxy meshes of labelled non-car objects are closed and sit in their boxes."""
from __future__ import annotations

import numpy as np
import trimesh

from kitti.geometry import Boxes3D, Calibration
from shape_prior.render import occluder_mesh, render_instances

CALIB = Calibration.from_stereo(fu=700.0, cu=310.0, cv=95.0, baseline=0.54)
W, H = 620, 190


def box_row(x: float, z: float, h: float, w: float, l: float, kind: str = "Van", ry: float = 0.4) -> dict:
    return {"type": kind, "h": h, "w": w, "l": l, "loc_x": x, "loc_y": 1.6, "loc_z": z, "ry": ry}


def test_an_occluder_in_front_takes_the_pixels_it_covers_and_names_the_car() -> None:
    car = occluder_mesh(box_row(0.0, 20.0, 1.5, 1.8, 4.2))  # any closed mesh serves as the car
    front = occluder_mesh(box_row(0.6, 12.0, 1.7, 0.6, 0.6, "Pedestrian", 0.0))
    back = occluder_mesh(box_row(0.0, 30.0, 3.0, 2.5, 8.0, "Truck", 0.0))
    alone = render_instances([(*car, 3)], CALIB.P2, W, H)
    person = render_instances([(*front, 7)], CALIB.P2, W, H)  # the occluder as if it were an instance
    got = render_instances([(*car, 3)], CALIB.P2, W, H, occluders=[front, back])
    covered = (alone.instance == 3) & (person.instance == 7)
    assert covered.sum() > 50 and (alone.instance == 3).sum() > covered.sum() * 3
    np.testing.assert_array_equal(got.instance == 3, (alone.instance == 3) & ~covered)
    np.testing.assert_array_equal(got.hidden == 3, covered)
    assert np.all(got.depth[covered] == 0) and np.all(got.instance[got.hidden > 0] == 0)
    np.testing.assert_array_equal(got.depth[got.instance == 3], alone.depth[got.instance == 3])
    # the truck behind the car takes nothing, and nothing where no car is
    assert not (got.instance[person.instance == 7] > 0).any()


def test_a_car_wholly_behind_an_occluder_is_not_drawn_over_it() -> None:
    car = occluder_mesh(box_row(0.0, 25.0, 1.5, 1.8, 4.2))
    van = occluder_mesh(box_row(0.0, 12.0, 2.5, 2.2, 5.5))
    alone = render_instances([(*car, 2)], CALIB.P2, W, H)
    got = render_instances([(*car, 2)], CALIB.P2, W, H, occluders=[van])
    assert (alone.instance == 2).sum() > 100
    assert not (got.instance == 2).any() and (got.hidden == 2).sum() == (alone.instance == 2).sum()


def test_proxies_are_closed_and_inside_their_boxes() -> None:
    for kind in ("Van", "Cyclist"):
        row = box_row(1.0, 15.0, 1.8, 0.7, 1.9, kind, 0.7)
        vertices, faces = occluder_mesh(row)
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        assert mesh.is_watertight, kind
        obj = Boxes3D.from_rows([row]).rect_to_object(vertices, 0)
        assert np.all(np.abs(obj[:, 0]) <= row["l"] / 2 + 1e-9) and np.all(np.abs(obj[:, 2]) <= row["w"] / 2 + 1e-9)
        assert np.all((obj[:, 1] <= 1e-9) & (obj[:, 1] >= -row["h"] - 1e-9))
    # a person's prism fills pi/4 of the footprint its box does
    person = trimesh.Trimesh(*occluder_mesh(box_row(0, 10, 1.8, 0.6, 0.8, "Pedestrian", 0.0)))
    box = trimesh.Trimesh(*occluder_mesh(box_row(0, 10, 1.8, 0.6, 0.8, "Misc", 0.0)))
    assert 0.7 < person.volume / box.volume < np.pi / 4
