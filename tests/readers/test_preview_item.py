"""readers.outputs.preview_item: which frame a preview shows."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from readers.outputs import preview_item

ART = SimpleNamespace(ref="stage@v")
ROWS = [{"image_id": "a", "n": 2}, {"image_id": "b", "n": 5}, {"image_id": "c", "n": 5}]


def test_default_is_the_first_frame_with_the_largest_key() -> None:
    assert preview_item(ART, ROWS, None, lambda f: f["n"]) == "b"
    assert preview_item(ART, ROWS, None, lambda f: (f["n"], f["image_id"])) == "c"


def test_a_named_frame_must_be_known() -> None:
    assert preview_item(ART, ROWS, "a", lambda f: f["n"]) == "a"
    assert preview_item(ART, ROWS[:1], "z", lambda f: f["n"], known={"a", "z"}) == "z"
    with pytest.raises(ValueError, match=r"stage@v: no frame 'z'"):
        preview_item(ART, ROWS, "z", lambda f: f["n"])
    with pytest.raises(ValueError, match=r"stage@v: no frame to preview"):
        preview_item(ART, [], None, lambda f: f["n"])
