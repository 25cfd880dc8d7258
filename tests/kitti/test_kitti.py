"""KITTI file formats: round trips through an independent plain parser, and bad input."""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from kitti.formats import (
    KittiFormatError,
    KittiLayout,
    LabelRecord,
    difficulty,
    format_label_line,
    parse_label_line,
    read_calib,
    read_calib_raw,
    read_disparity_png,
    read_image,
    read_label,
    read_png_uint16,
    read_split,
    read_velodyne,
    write_calib,
    write_disparity_png,
    write_image,
    write_label,
    write_png_uint16,
    write_split,
    write_velodyne,
)
from kitti.geometry import Calibration

CAR = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"
DONTCARE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
CALIB_TEXT = """\
P0: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0
P1: 7.215377e+02 0 6.095593e+02 -3.875744e+02 0 7.215377e+02 1.728540e+02 0 0 0 1 0
P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03
P3: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 0 0 1 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
Tr_imu_to_velo: 1 0 0 -8.086759e-01 0 1 0 3.195559e-01 0 0 1 -7.997231e-01
"""


# ---- an independent, deliberately plain reader ---------------------------------------------------


def plain_label(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def plain_calib(path: Path) -> dict[str, list[float]]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            key, *values = line.split()
            out[key.rstrip(":")] = [float(v) for v in values]
    return out


def assert_error(exc: pytest.ExceptionInfo, path: Path, line: int | None, field: str | None) -> None:
    err = exc.value
    assert isinstance(err, KittiFormatError)
    assert err.path == str(path) and err.line == line and err.field == field
    text = str(err)
    assert str(path) in text
    if line is not None:
        assert f"{path}:{line}:" in text
    if field is not None:
        assert f"field '{field}'" in text


# ---- labels -------------------------------------------------------------------------------------


def test_parse_kitti_lines() -> None:
    car = parse_label_line(CAR)
    assert car == LabelRecord(
        "Car", 0.0, 0, 1.85, (387.63, 181.54, 423.81, 203.12), (1.67, 1.87, 3.69), (-16.53, 2.39, 58.49), 1.57
    )
    assert car.score is None and car.height_2d == pytest.approx(21.58)
    assert car.difficulty is None  # 21.6 px is below KITTI's 25 px minimum
    dc = parse_label_line(DONTCARE)
    assert dc.is_dontcare and dc.occluded == -1 and dc.dimensions == (-1.0, -1.0, -1.0)
    assert dc.location == (-1000.0, -1000.0, -1000.0) and dc.difficulty is None
    det = parse_label_line("Car -1 -1 0.5 1 2 3 4 1.5 1.6 4.0 1 2 30 0.2 0.8731")
    assert det.score == pytest.approx(0.8731)


def test_difficulty_levels() -> None:
    def rec(height: float, occ: int, trunc: float) -> LabelRecord:
        return LabelRecord("Car", trunc, occ, 0.0, (0, 100, 50, 100 + height), (1.5, 1.6, 4), (0, 1, 20), 0.0)

    assert rec(40.5, 0, 0.15).difficulty == "easy" == difficulty(rec(40.5, 0, 0.15))
    assert rec(40, 0, 0.0).difficulty == "moderate"  # the devkit's test is height > 40, strictly
    assert rec(25, 0, 0.0).difficulty is None
    assert rec(30, 1, 0.3).difficulty == "moderate"
    assert rec(30, 2, 0.5).difficulty == "hard"
    assert rec(30, 3, 0.0).difficulty is None
    assert rec(24, 0, 0.0).difficulty is None
    assert rec(50, 0, 0.6).difficulty is None


def test_label_round_trip_against_plain_parser(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    records = [parse_label_line(CAR), parse_label_line(DONTCARE)]
    for k in range(4):
        x1, y1 = rng.uniform(0, 1000), rng.uniform(0, 300)
        records.append(
            LabelRecord(
                type=("Car", "Pedestrian", "Cyclist", "Van")[k],
                truncated=float(rng.uniform(0, 1)),
                occluded=int(rng.integers(0, 4)),
                alpha=float(rng.uniform(-np.pi, np.pi)),
                bbox=(x1, y1, x1 + rng.uniform(1, 200), y1 + rng.uniform(1, 70)),
                dimensions=tuple(rng.uniform(0.5, 5, 3)),
                location=(rng.uniform(-20, 20), rng.uniform(0, 3), rng.uniform(2, 70)),
                rotation_y=float(rng.uniform(-np.pi, np.pi)),
                score=None if k % 2 else float(rng.uniform(0, 1)),
            )
        )
    for precision in (2, 6):
        path = tmp_path / f"p{precision}" / "000007.txt"
        write_label(path, records, precision=precision)
        rows = plain_label(path)
        assert len(rows) == len(records)
        for rec, row in zip(records, rows):
            assert len(row) == (15 if rec.score is None else 16)
            assert row[0] == rec.type and int(row[2]) == rec.occluded
            nums = [float(row[1]), *map(float, row[3:15])]
            want = [rec.truncated, rec.alpha, *rec.bbox, *rec.dimensions, *rec.location, rec.rotation_y]
            np.testing.assert_allclose(nums, want, rtol=0, atol=0.5 * 10.0**-precision + 1e-12)
            assert all(len(t.split(".")[1]) == precision for t in row[3:15])
            if rec.score is not None:
                assert float(row[15]) == pytest.approx(rec.score, abs=0.5 * 10.0 ** -max(precision, 4))
        back = read_label(path)
        assert [r.score is None for r in back] == [r.score is None for r in records]
        if precision == 2:  # what KITTI's own lines say survives unchanged
            assert format_label_line(back[0]) == CAR
            assert back[0] == records[0]


def test_read_label_blank_lines_and_empty(tmp_path: Path) -> None:
    path = tmp_path / "a.txt"
    path.write_text(f"\n{CAR}\n   \n{DONTCARE}\n\n")
    assert [r.type for r in read_label(path)] == ["Car", "DontCare"]
    (tmp_path / "empty.txt").write_text("")
    assert read_label(tmp_path / "empty.txt") == []
    write_label(tmp_path / "none.txt", [])
    assert (tmp_path / "none.txt").read_text() == ""


def _line_with(index: int, value: str) -> str:
    tokens = CAR.split()
    tokens[index] = value
    return " ".join(tokens)


@pytest.mark.parametrize(
    "bad, field",
    [
        (" ".join(CAR.split()[:12]), "location.y"),  # too few fields: first missing one named
        (CAR + " 0.9 7", "<extra>"),
        (_line_with(8, "abc"), "dimensions.h"),
        (_line_with(13, "nan"), "location.z"),
        (_line_with(3, "inf"), "alpha"),
        (_line_with(9, "-1.87"), "dimensions.w"),
        (_line_with(2, "4"), "occluded"),
        (_line_with(2, "-1"), "occluded"),  # -1 only for DontCare and detections
        (_line_with(2, "0.5"), "occluded"),
        (_line_with(1, "1.5"), "truncated"),
        (_line_with(0, "Bus"), "type"),
        (_line_with(6, "300"), "bbox.x2"),
    ],
)
def test_bad_label_lines_name_file_line_field(tmp_path: Path, bad: str, field: str) -> None:
    path = tmp_path / "000001.txt"
    path.write_text(f"{CAR}\n{DONTCARE}\n{bad}\n{CAR}\n")
    with pytest.raises(KittiFormatError) as exc:
        read_label(path)
    assert_error(exc, path, 3, field)


def test_label_error_message_format(tmp_path: Path) -> None:
    path = tmp_path / "000001.txt"
    path.write_text(f"{CAR}\n\n{_line_with(8, 'abc')}\n")
    with pytest.raises(KittiFormatError) as exc:
        read_label(path)
    assert str(exc.value) == f"{path}:3: field 'dimensions.h': expected a number, got 'abc'"
    again = pickle.loads(pickle.dumps(exc.value))  # survives process-pool workers
    assert str(again) == str(exc.value) and again.field == "dimensions.h"


def test_record_construction_validates() -> None:
    with pytest.raises(ValueError, match="'type'"):
        LabelRecord("Lorry", 0, 0, 0, (0, 0, 1, 1), (1, 1, 1), (0, 0, 1), 0)
    # Class names are case-insensitive, as the devkit compares them, and stored canonically.
    assert LabelRecord("car", 0, 0, 0, (0, 0, 1, 1), (1, 1, 1), (0, 0, 1), 0).type == "Car"
    assert LabelRecord("person_sitting", 0, 0, 0, (0, 0, 1, 1), (1, 1, 1), (0, 0, 1), 0).type == "Person_sitting"
    # A 2D-only detection carries size -1 and location -1000; a GT line may not.
    two_d = LabelRecord("Car", -1, -1, -10, (0, 0, 1, 1), (-1, -1, -1), (-1000, -1000, -1000), -10, score=0.5)
    assert two_d.dimensions == (-1.0, -1.0, -1.0)
    with pytest.raises(ValueError, match="dimensions.h"):
        LabelRecord("Car", 0, 0, 0, (0, 0, 1, 1), (-1, -1, -1), (-1000, -1000, -1000), -10)
    with pytest.raises(ValueError, match="'score'"):
        LabelRecord("Car", 0, 0, 0, (0, 0, 1, 1), (1, 1, 1), (0, 0, 1), 0, score=float("nan"))


def test_missing_files_name_them(tmp_path: Path) -> None:
    for reader in (read_label, read_calib, read_velodyne, read_image, read_split, read_png_uint16):
        with pytest.raises(FileNotFoundError, match="nothere"):
            reader(tmp_path / "nothere.xyz")


# ---- calibration --------------------------------------------------------------------------------


def test_read_calib_and_round_trip(tmp_path: Path) -> None:
    src = tmp_path / "in.txt"
    src.write_text(CALIB_TEXT)
    calib = read_calib(src)
    assert round(calib.baseline, 4) == 0.5327 and calib.P0 is not None
    out = tmp_path / "calib" / "000001.txt"
    write_calib(out, calib)
    lines = out.read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == [
        "P0:", "P1:", "P2:", "P3:", "R0_rect:", "Tr_velo_to_cam:", "Tr_imu_to_velo:"
    ]  # fmt: skip
    assert lines[2].split()[1] == "7.215377000000e+02"  # KITTI's own %.12e
    plain_in, plain_out = plain_calib(src), plain_calib(out)
    assert plain_in == plain_out
    back = read_calib(out)
    for name in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(back, name), getattr(calib, name))


def test_write_calib_exact_for_arbitrary_doubles(tmp_path: Path) -> None:
    calib = Calibration.from_stereo(fu=700.123456789123, cu=611.1 / 3, cv=180.7 / 7, baseline=0.1 + 0.2 + 0.23)
    write_calib(tmp_path / "c.txt", calib)
    back = read_calib(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.P2, calib.P2)
    np.testing.assert_array_equal(back.P3, calib.P3)
    assert back.baseline == calib.baseline
    plain = plain_calib(tmp_path / "c.txt")
    assert plain["P3"] == calib.P3.ravel().tolist() and plain["P1"] == plain["P0"]  # placeholders


def test_calib_key_variants(tmp_path: Path) -> None:
    rows = dict(ln.split(":", 1) for ln in CALIB_TEXT.splitlines())
    # Reordered, no P0/P1, alternative key names, no colon, a spaced colon, tabs and blank lines.
    path = tmp_path / "variants.txt"
    path.write_text(
        f"\n  Tr_velo_cam :{rows['Tr_velo_to_cam']}\n"
        f"R_rect{rows['R0_rect']}\n\n"
        f"P3:\t{rows['P3']}   \n"
        f"P2{rows['P2']}\n"
        f"Tr_imu_velo:{rows['Tr_imu_to_velo']}\n"
    )
    calib = read_calib(path)
    ref = tmp_path / "ref.txt"
    ref.write_text(CALIB_TEXT)
    ref_calib = read_calib(ref)
    assert calib.P0 is None and calib.P1 is None
    for name in ("P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        np.testing.assert_array_equal(getattr(calib, name), getattr(ref_calib, name))
    r0 = tmp_path / "r0.txt"
    r0.write_text(CALIB_TEXT.replace("R0_rect:", "R0:"))
    np.testing.assert_array_equal(read_calib(r0).R0_rect, ref_calib.R0_rect)


def test_read_calib_raw(tmp_path: Path) -> None:
    lines = dict(ln.split(":", 1) for ln in CALIB_TEXT.splitlines())
    cam = tmp_path / "calib_cam_to_cam.txt"
    cam.write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        "S_02: 1.392000e+03 5.120000e+02\n"
        f"R_rect_00:{lines['R0_rect']}\nP_rect_00:{lines['P0']}\n"
        f"R_rect_02: 1 0 0 0 1 0 0 0 1\nP_rect_02:{lines['P2']}\nP_rect_03:{lines['P3']}\n"
    )
    tr = np.array(lines["Tr_velo_to_cam"].split(), dtype=float).reshape(3, 4)
    velo = tmp_path / "calib_velo_to_cam.txt"
    velo.write_text(
        "calib_time: 15-Mar-2012 11:37:16\nR: " + " ".join(map(str, tr[:, :3].ravel()))
        + "\nT: " + " ".join(map(str, tr[:, 3])) + "\ndelta_f: 0 0\ndelta_c: 0 0\n"
    )  # fmt: skip
    calib = read_calib_raw(cam, velo)
    np.testing.assert_array_equal(calib.Tr_velo_to_cam, tr)
    assert round(calib.baseline, 4) == 0.5327


def _calib_with(tmp_path: Path, key: str, values: str | None) -> Path:
    out = []
    for ln in CALIB_TEXT.splitlines():
        if ln.startswith(key + ":"):
            if values is None:
                continue
            ln = f"{key}: {values}"
        out.append(ln)
    path = tmp_path / "000003.txt"
    path.write_text("\n".join(out) + "\n")
    return path


def test_calib_missing_key(tmp_path: Path) -> None:
    for key in ("P2", "P3", "R0_rect", "Tr_velo_to_cam"):
        path = _calib_with(tmp_path, key, None)
        with pytest.raises(KittiFormatError) as exc:
            read_calib(path)
        assert_error(exc, path, None, key)
        assert "missing" in str(exc.value)


@pytest.mark.parametrize(
    "key, values, line, field, words",
    [
        ("P2", "1 2 3", 3, "P2", "expected 12 values, got 3"),
        ("R0_rect", "1 0 0 0 1 0 0 0 x", 5, "R0_rect", "expected a number, got 'x'"),
        ("Tr_velo_to_cam", "0 -1 0 0 0 0 -1 0 1 0 0 nan", 6, "Tr_velo_to_cam", "finite"),
        ("P3", "7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 0 0 0 1 0", 4, "P3", "baseline"),
    ],
)
def test_calib_bad_values(tmp_path: Path, key: str, values: str, line: int, field: str, words: str) -> None:
    path = _calib_with(tmp_path, key, values)
    with pytest.raises(KittiFormatError) as exc:
        read_calib(path)
    assert_error(exc, path, line, field)
    assert words in str(exc.value)


def test_calib_duplicate_key(tmp_path: Path) -> None:
    path = tmp_path / "dup.txt"
    path.write_text(CALIB_TEXT + CALIB_TEXT.splitlines()[4].replace("R0_rect:", "R_rect:") + "\n")
    with pytest.raises(KittiFormatError) as exc:
        read_calib(path)
    assert_error(exc, path, 8, "R0_rect")


# ---- LiDAR, images ------------------------------------------------------------------------------


def test_velodyne_round_trip_and_bad_size(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    path = tmp_path / "velodyne" / "000000.bin"
    write_velodyne(path, pts)
    assert path.stat().st_size == 1600
    np.testing.assert_array_equal(read_velodyne(path), pts)
    assert read_velodyne(path).dtype == np.float32
    bad = tmp_path / "000009.bin"
    bad.write_bytes(pts.tobytes()[:-6])
    with pytest.raises(KittiFormatError) as exc:
        read_velodyne(bad)
    assert_error(exc, bad, None, None)
    assert "multiple of 16" in str(exc.value)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        write_velodyne(path, pts[:, :3])


def _test_image(h: int = 40, w: int = 60) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_image_round_trip_is_rgb(tmp_path: Path) -> None:
    import cv2

    rgb = _test_image()
    path = tmp_path / "image_2" / "000000.png"
    write_image(path, rgb)
    np.testing.assert_array_equal(read_image(path), rgb)
    np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], rgb)  # stored as a normal PNG
    write_image(tmp_path / "gray.png", rgb[..., 0])
    assert read_image(tmp_path / "gray.png").shape == (40, 60, 3)


def test_truncated_and_corrupt_png(tmp_path: Path) -> None:
    good = tmp_path / "good.png"
    write_image(good, _test_image(120, 160))
    data = good.read_bytes()
    half = tmp_path / "000004.png"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(KittiFormatError) as exc:
        read_image(half)
    assert_error(exc, half, None, None)
    assert "truncated" in str(exc.value)
    no_end = tmp_path / "noend.png"
    no_end.write_bytes(data[:-12])  # everything but IEND
    with pytest.raises(KittiFormatError, match="truncated"):
        read_image(no_end)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(bytes(flipped))
    with pytest.raises(KittiFormatError, match="CRC"):
        read_image(corrupt)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(KittiFormatError, match="junk.png"):
        read_image(junk)


def test_png_uint16_and_disparity(tmp_path: Path) -> None:
    arr = np.random.default_rng(2).integers(0, 65536, (30, 50)).astype(np.uint16)
    write_png_uint16(tmp_path / "inst.png", arr)
    got = read_png_uint16(tmp_path / "inst.png")
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, arr)
    write_image(tmp_path / "rgb.png", _test_image())
    with pytest.raises(KittiFormatError, match="16-bit single-channel"):
        read_png_uint16(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match="0..65535"):
        write_png_uint16(tmp_path / "x.png", np.full((2, 2), 70000))
    disp = np.array([[0.0, 12.5, -3.0], [np.nan, 100.0 + 1 / 256, 255.0]])
    write_disparity_png(tmp_path / "disp.png", disp)
    back = read_disparity_png(tmp_path / "disp.png")
    np.testing.assert_allclose(back, [[0, 12.5, 0], [0, 100 + 1 / 256, 255]], atol=1e-6)


# ---- splits, layout, atomic writes --------------------------------------------------------------


def test_split_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "ImageSets" / "val.txt"
    write_split(path, ["000001", "000004", "007480"])
    assert path.read_text().split() == ["000001", "000004", "007480"]
    assert read_split(path) == ["000001", "000004", "007480"]
    for bad, field_line in (("000001\n12\n", 2), ("000001\n\n00000a\n", 3), ("000001\n000001\n", 2)):
        path.write_text(bad)
        with pytest.raises(KittiFormatError) as exc:
            read_split(path)
        assert_error(exc, path, field_line, "id")
    with pytest.raises(ValueError, match="six-digit"):
        write_split(path, ["1"])


def test_layout(tmp_path: Path) -> None:
    layout = KittiLayout(str(tmp_path))
    assert layout.root == tmp_path
    assert layout.image_2("000042") == tmp_path / "training" / "image_2" / "000042.png"
    assert layout.image_3("000042").parent.name == "image_3"
    assert layout.calib("000042").name == "000042.txt"
    assert layout.label_2("000042") == tmp_path / "training" / "label_2" / "000042.txt"
    assert layout.velodyne("000042").suffix == ".bin"
    assert layout.split_file("val") == tmp_path / "ImageSets" / "val.txt"
    assert layout.file("disp_gt_2", "000042", "png") == tmp_path / "training" / "disp_gt_2" / "000042.png"
    assert KittiLayout(tmp_path, "testing").calib("000001").parts[-3] == "testing"
    assert layout.ids() == []
    for i in ("000003", "000001"):
        write_image(layout.image_2(i), _test_image(4, 4))
    (layout.folder("image_2") / "notes.png").write_bytes(b"")
    assert layout.ids() == ["000001", "000003"]
    for bad in ("42", 42, "00004a"):
        with pytest.raises(ValueError, match="six-digit"):
            layout.calib(bad)  # type: ignore[arg-type]


def test_writers_are_atomic(tmp_path: Path) -> None:
    path = tmp_path / "000001.txt"
    path.write_text("old content\n")
    write_label(path, [parse_label_line(CAR)])
    assert path.read_text() == CAR + "\n"
    with pytest.raises(ValueError):
        write_image(tmp_path / "bad.png", np.zeros((3, 3, 3), dtype=np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000001.txt"]  # no temp files left


def test_read_stereo_pair_names_what_is_wrong(tmp_path) -> None:
    from kitti.formats import KittiLayout, StereoPairError, read_stereo_pair, write_image

    layout = KittiLayout(tmp_path)
    for folder in ("image_2", "image_3"):
        layout.folder(folder).mkdir(parents=True)
    image = np.full((20, 30, 3), 90, np.uint8)
    write_image(layout.image_2("000000"), image)
    with pytest.raises(StereoPairError, match="image_3/000000.png: no right image") as err:
        read_stereo_pair(layout, "000000")
    assert err.value.status == "no_right_image"
    write_image(layout.image_3("000000"), image[:18])
    with pytest.raises(StereoPairError, match="is 30x20") as err:
        read_stereo_pair(layout, "000000")
    assert err.value.status == "size_mismatch"
    layout.image_3("000000").write_bytes(layout.image_2("000000").read_bytes()[:40])  # truncated PNG
    with pytest.raises(StereoPairError) as err:
        read_stereo_pair(layout, "000000")
    assert err.value.status == "unreadable" and "image_3/000000.png" in str(err.value)
    write_image(layout.image_3("000000"), image)
    left, right = read_stereo_pair(layout, "000000")
    assert left.shape == right.shape == (20, 30, 3)
