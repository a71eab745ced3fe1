"""Config files: a config that extends another overrides it key by key, and a bad chain is refused by name."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")

from training.config import ConfigError, load_config  # noqa: E402


def write(path, text: str):
    path.write_text(text)
    return path


def test_an_extending_config_overrides_its_base_key_by_key(tmp_path):
    write(tmp_path / "base.toml", 'size = "base"\n[model]\nencoder_dim = 96\nheads = 4\n'
                                  "[train]\nepochs = 7\nlr = 3e-4\n[loss]\ngan = 0.5\n")
    child = write(tmp_path / "child.toml", 'extends = "base.toml"\n[model]\nheads = 2\n'
                                           "grouper_points = [64, 32]\n[train]\nepochs = 9\n")
    config = load_config(child)
    assert (config.model.encoder_dim, config.model.heads, config.model.grouper_points) == (96, 2, (64, 32))
    assert (config.train.epochs, config.train.lr, config.loss.gan) == (9, 3e-4, 0.5)
    assert config.size == "base" and config.source == str(child)


def test_a_chain_of_extends_resolves_the_nearest_override_last(tmp_path):
    write(tmp_path / "a.toml", "[train]\nepochs = 1\nlr = 1e-3\nbatch_size = 4\n")
    write(tmp_path / "b.toml", 'extends = "a.toml"\n[train]\nepochs = 2\nlr = 2e-3\n')
    config = load_config(write(tmp_path / "c.toml", 'extends = "b.toml"\n[train]\nepochs = 3\n'))
    assert (config.train.epochs, config.train.lr, config.train.batch_size) == (3, 2e-3, 4)


def test_a_built_in_name_can_be_extended_from_any_folder(tmp_path):
    tiny = load_config("tiny")
    config = load_config(write(tmp_path / "mine.toml", 'extends = "tiny"\n[train]\nseed = 5\n'))
    assert config.model == tiny.model and config.loss == tiny.loss
    assert config.train.seed == 5 and tiny.train.seed != 5
    assert config.size == tiny.size == "tiny"


def test_an_unknown_base_is_refused_naming_the_file(tmp_path):
    child = write(tmp_path / "child.toml", 'extends = "no_such_base"\n')
    with pytest.raises(ConfigError, match=r"child\.toml: extends no_such_base: no such config file "
                                          r"\(built-in: .*small"):
        load_config(child)


def test_a_cycle_of_extends_is_refused_with_the_chain(tmp_path):
    write(tmp_path / "a.toml", 'extends = "b.toml"\n')
    write(tmp_path / "b.toml", 'extends = "a.toml"\n')
    with pytest.raises(ConfigError, match=r"b\.toml: extends 'a\.toml', which extends it back "
                                          r"\(a\.toml -> b\.toml -> a\.toml\)"):
        load_config(tmp_path / "a.toml")


def test_a_non_string_extends_and_a_bad_base_key_are_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"child\.toml: extends must be a config name or path, got 3"):
        load_config(write(tmp_path / "child.toml", "extends = 3\n"))
    write(tmp_path / "base.toml", "[train]\nepoch = 3\n")
    with pytest.raises(ConfigError, match=r"base\.toml: \[train\] has unknown key\(s\) epoch;"):
        load_config(write(tmp_path / "child.toml", 'extends = "base.toml"\n'))


def test_a_section_that_is_not_a_table_is_refused_by_name(tmp_path):
    with pytest.raises(ConfigError, match=r"odd\.toml: train must be a \[train\] table, got 3"):
        load_config(write(tmp_path / "odd.toml", "train = 3\n"))


def test_the_thinning_settings_are_read_and_bad_ones_refused_by_name(tmp_path):
    config = load_config(write(tmp_path / "thin.toml", "[train]\nthin_fraction = 0.5\nthin_voxel_m = [0.003, 0.01]\n"))
    assert (config.train.thin_fraction, config.train.thin_voxel_m) == (0.5, (0.003, 0.01))
    with pytest.raises(ConfigError, match=r"bad\.toml: \[train\]: thin_fraction must be in \[0, 1\], got 1\.5"):
        load_config(write(tmp_path / "bad.toml", "[train]\nthin_fraction = 1.5\n"))
    with pytest.raises(ConfigError, match=r"bad\.toml: \[train\]: thin_voxel_m must be .* got \[0\.01\]"):
        load_config(write(tmp_path / "bad.toml", "[train]\nthin_voxel_m = [0.01]\n"))


def changed(a, b) -> dict:
    """{key: (a's value, b's value)} for the keys of two settings dataclasses whose values differ."""
    from dataclasses import asdict

    return {k: (asdict(a)[k], asdict(b)[k]) for k in asdict(a) if asdict(a)[k] != asdict(b)[k]}


def test_small_push_is_small_with_the_radius_head_and_the_straight_through_push_only():
    small, push = load_config("small"), load_config("small_push")

    assert changed(small.model, push.model) == {
        "skeleton_radius_head": (False, True), "dense_outside_skeleton": (False, True),
        "dense_outside_skeleton_gradient": ("full", "straight_through")}
    assert changed(small.train, push.train) == {"dense_outside_skeleton_from_epoch": (0, 8)}
    assert changed(small.loss, push.loss) == {"skeleton_radius": (0.0, 1.0)}
    assert (push.size, push.variant) == ("small", "joint-gsv")


def test_small_circle_is_small_push_with_the_scan_circles_for_the_fourteen_epochs_measured():
    push, circle = load_config("small_push"), load_config("small_circle")

    assert changed(push.model, circle.model) == {"skeleton_scan_circle": (False, True),
                                                 "skeleton_scan_circle_wider_reaches": ((), (0.09, 0.12))}
    assert changed(push.train, circle.train) == {"epochs": (20, 14)}
    assert changed(push.loss, circle.loss) == {}
    assert (circle.size, circle.variant) == ("small", "joint-gsv")


def test_the_built_in_names_are_the_shipped_files_and_the_cli_help_lists_them(capsys):
    from training.config import built_in_config_names
    from training.train import main

    assert built_in_config_names() == ["paper", "small", "small_circle", "small_push", "tiny"]
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "paper, small, small_circle, small_push, tiny" in " ".join(capsys.readouterr().out.split())


def test_a_configs_record_is_plain_types_that_read_back_the_same_through_json():
    import json

    from training.config import config_from_checkpoint

    config = load_config("small_circle")
    record = config.to_dict()
    assert json.loads(json.dumps(record)) == record  # no tuples: the ONNX metadata's copy compares equal
    assert config_from_checkpoint(record) == config
