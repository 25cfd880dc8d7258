"""Profiles: typed sections, overrides, and errors that name the offending key."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.config import ConfigError, load_config, parse_override


@dataclass(frozen=True)
class Toy:
    n: int
    rate: float
    name: str
    flag: bool
    sizes: tuple[int, ...]


SCHEMA = {"toy": Toy}


@pytest.fixture()
def configs(tmp_path: Path) -> Path:
    (tmp_path / "base.toml").write_text(
        '[toy]\nn = 3\nrate = 1\nname = "a"\nflag = false\nsizes = [1, 2]\n'
    )
    (tmp_path / "child.toml").write_text('extends = "base"\n[toy]\nn = 5\n')
    return tmp_path


def test_values_are_typed_and_extends_overrides(configs: Path) -> None:
    cfg = load_config("child", [], SCHEMA, configs)
    assert cfg["toy"] == Toy(n=5, rate=1.0, name="a", flag=False, sizes=(1, 2))
    assert isinstance(cfg["toy"].rate, float)


def test_set_overrides_parse_toml_literals_and_bare_strings(configs: Path) -> None:
    cfg = load_config("base", ["toy.n=7", "toy.name=/data/kitti/object", "toy.flag=true", "toy.sizes=[4]"],
                      SCHEMA, configs)
    assert cfg["toy"] == Toy(n=7, rate=1.0, name="/data/kitti/object", flag=True, sizes=(4,))
    assert parse_override("a.b=0.5")[2].value == 0.5


def test_string_keys_get_the_text_as_typed(configs: Path) -> None:
    for text in ("2024-01-01", "inf", "true", "1234"):
        assert load_config("base", [f"toy.name={text}"], SCHEMA, configs)["toy"].name == text


def test_non_finite_floats_are_rejected(configs: Path) -> None:
    for text in ("nan", "inf", "-inf"):
        with pytest.raises(ConfigError, match=r"toy\.rate: expected a finite number"):
            load_config("base", [f"toy.rate={text}"], SCHEMA, configs)


def test_extends_resolves_beside_the_file_then_among_shipped_profiles(tmp_path: Path) -> None:
    from stages import SCHEMA as REAL

    sub = tmp_path / "mine"
    sub.mkdir()
    (sub / "base.toml").write_text('extends = "demo"\n[synth_data]\nseed = 11\n')
    (sub / "child.toml").write_text('extends = "base.toml"\n[synth_data]\nn_val = 3\n')
    cfg = load_config(str(sub / "child.toml"), [], REAL)
    assert cfg["synth_data"].seed == 11 and cfg["synth_data"].n_val == 3 and cfg["synth_data"].n_train == 300


def test_literal_types_are_exact() -> None:
    from typing import Literal

    from pipeline.config import coerce_value

    assert coerce_value(1, Literal[1.0, 2.0], "k") == 1.0 and type(coerce_value(1, Literal[1.0], "k")) is float
    with pytest.raises(ConfigError):
        coerce_value(True, Literal[0, 1], "k")
    assert coerce_value("pob", Literal["pob", "vob"], "k") == "pob"


def test_a_bool_or_literal_union_keeps_each_type_and_names_both_in_its_error() -> None:
    """train_smrcnn.bf16 is ``bool | Literal["auto"]``: true, false and "auto" pass as given; a
    number or another word is refused with both options named."""
    from typing import Literal

    from pipeline.config import coerce_value

    tp = bool | Literal["auto"]
    assert coerce_value(True, tp, "k") is True and coerce_value("auto", tp, "k") == "auto"
    for bad in (1, "yes"):
        with pytest.raises(ConfigError, match=r"k: expected bool or 'auto', got"):
            coerce_value(bad, tp, "k")


def test_bf16_auto_follows_the_hardware(monkeypatch) -> None:
    import torch

    import networks.training
    import stages.train_smrcnn as ts

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for native in (True, False, None):  # resolve_bf16 imports it when called: patch it at its source
        monkeypatch.setattr(networks.training, "cpu_has_native_bf16", lambda native=native: native)
        assert ts.resolve_bf16("auto") is (native is True)
        assert ts.resolve_bf16(True) is True and ts.resolve_bf16(False) is False


def test_fixed_length_tuples_check_each_element_against_its_type() -> None:
    from pipeline.config import coerce_value

    assert coerce_value([60, 40, 60], tuple[int, int, int], "k") == (60, 40, 60)
    mixed = coerce_value([1, "a"], tuple[float, str], "k")
    assert mixed == (1.0, "a") and type(mixed[0]) is float
    with pytest.raises(ConfigError, match=r"k\[1\]: expected an integer"):
        coerce_value([1, 2.5, 3], tuple[int, int, int], "k")
    with pytest.raises(ConfigError, match="expected 3 values"):
        coerce_value([1, 2], tuple[int, int, int], "k")


def test_unknown_key_names_it_and_the_valid_keys(configs: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("base", ["toy.rat=2"], SCHEMA, configs)
    msg = str(err.value)
    assert "toy.rat" in msg and "n, rate, name, flag, sizes" in msg


def test_wrong_type_names_the_key(configs: Path) -> None:
    with pytest.raises(ConfigError, match=r"toy\.n: expected an integer, got 'x'"):
        load_config("base", ["toy.n=x"], SCHEMA, configs)
    with pytest.raises(ConfigError, match=r"toy\.flag: expected a boolean"):
        load_config("base", ["toy.flag=1"], SCHEMA, configs)
    with pytest.raises(ConfigError, match=r"toy\.sizes\[1\]: expected an integer"):
        load_config("base", ['toy.sizes=[1, "b"]'], SCHEMA, configs)


def test_unknown_section_and_missing_key(configs: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown section 'tyo'.*valid sections: toy"):
        load_config("base", ["tyo.n=1"], SCHEMA, configs)
    (tmp_path / "partial.toml").write_text("[toy]\nn = 1\n")
    with pytest.raises(ConfigError, match=r"\[toy\] is missing key\(s\) rate, name, flag, sizes"):
        load_config("partial", [], SCHEMA, configs)


def test_shipped_profiles_load() -> None:
    from stages import SCHEMA as REAL

    for profile in ("tiny", "demo", "paper", "kitti"):
        cfg = load_config(profile, [], REAL)
        assert set(cfg.sections) == set(REAL)
    assert load_config("tiny", [], REAL)["synth_data"].n_train < load_config("demo", [], REAL)["synth_data"].n_train


def test_the_paper_profile_is_the_papers_fit_and_kitti_our_recipe() -> None:
    """paper = Disp R-CNN §3.3 (K = 5, w = 10/3, 1, 1, the plain prior, no extra terms); kitti
    extends it with the project's real-data fit."""
    from stages import SCHEMA as REAL

    paper = load_config("paper", [], REAL)["fit_shapes"]
    assert (paper.k, paper.w_pc, paper.w_dim, paper.w_z, paper.min_points) == (5, 10 / 3, 1.0, 1.0, 10)
    assert not paper.size_prior and paper.shift_rounds == 0 and paper.w_free_lidar == paper.w_free_stereo == 0
    assert not load_config("paper", [], REAL)["render_pseudo_gt"].clip_to_box
    kitti = load_config("kitti", [], REAL)
    assert kitti["fit_shapes"].k == 20 and kitti["fit_shapes"].size_prior and kitti["fit_shapes"].shift_rounds > 0
    assert kitti["train_idisp"] == load_config("paper", [], REAL)["train_idisp"]  # the paper's networks
