"""Configs: every TOML in configs/ loads into the typed schema; --set overrides; bad keys/types name the key."""

from __future__ import annotations

import pytest

from deepmel_jax.config import CONFIG_DIR, Config, config_from_dict, load_config
from deepmel_jax.errors import ConfigError

CONFIGS = sorted(CONFIG_DIR.glob("*.toml"))


def test_there_are_configs():
    assert {p.stem for p in CONFIGS} >= {"multiseason", "inthedark"}


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_each_config_loads_and_round_trips(path):
    cfg = load_config(path.stem)
    assert isinstance(cfg, Config)
    assert cfg.train.task in ("vo", "loc")
    assert cfg.data.image_width > 0 and cfg.data.image_height > 0
    assert cfg.train.batch_size > 0 and cfg.train.learning_rate > 0
    assert config_from_dict(cfg.to_dict()) == cfg
    assert load_config(path) == cfg  # by path as well as by name
    first = path.read_text().lstrip().splitlines()[0]
    assert first.startswith("#"), f"{path.name} must open with a comment saying what it is for"


@pytest.mark.parametrize("name", ["multiseason", "inthedark"])
def test_real_data_configs_use_the_published_splits_at_paper_size(name):
    cfg = load_config(name)
    assert (cfg.data.image_width, cfg.data.image_height) == (512, 384)
    assert cfg.data.path == ""
    assert cfg.train.batch_size == 64 and cfg.train.learning_rate == pytest.approx(1e-4)
    assert cfg.model == Config().model  # the paper's network is the model default
    d = cfg.data
    assert not set(d.train_runs) & set(d.val_runs) and not set(d.train_runs) & set(d.test_runs)
    assert not set(d.val_runs) & set(d.test_runs) and 0 not in d.train_runs + d.val_runs + d.test_runs
    if name == "inthedark":
        assert d.test_runs == [2, 11, 16, 17, 23, 28, 35] and len(d.val_runs) == 9 and len(d.train_runs) == 21
    else:
        assert d.test_runs == [3, 5, 29, 43, 64, 105, 125] and len(d.val_runs) == 24 and d.train_runs == []


def test_set_overrides_apply_in_order():
    name = CONFIGS[0].stem
    cfg = load_config(name, ["train.max_steps=7", "data.val_runs=[1, 2]", "train.learning_rate=3e-4",
                             "data.preset=tiny", "train.max_steps=9", "data.check_images=false"])
    assert cfg.train.max_steps == 9
    assert cfg.data.val_runs == [1, 2]
    assert cfg.train.learning_rate == pytest.approx(3e-4)
    assert cfg.data.preset == "tiny"
    assert cfg.data.check_images is False
    cfg = load_config(name, ["train.learning_rate=1"])  # an int where a float is expected is fine
    assert cfg.train.learning_rate == 1.0 and isinstance(cfg.train.learning_rate, float)


@pytest.mark.parametrize("override, key", [
    ("train.max_stepz=3", "max_stepz"),
    ("nosuchsection.x=1", "nosuchsection"),
    ("train.max_steps=ten", "train.max_steps"),
    ("train.max_steps=1.5", "train.max_steps"),
    ("data.check_images=1", "data.check_images"),
    ("data.train_runs=[1, \"a\"]", "data.train_runs[1]"),
    ("data.train_runs=3", "data.train_runs"),
    ("train=3", "train"),
    ("train.max_steps", "train.max_steps"),
])
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(CONFIGS[0].stem, [override])
    assert key in str(e.value) and "\n" not in str(e.value)


def test_bad_file_names_the_key_or_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[train]\nbatch_size = \"big\"\n")
    with pytest.raises(ConfigError, match="train.batch_size"):
        load_config(p)
    p.write_text("[data]\nimage_widht = 5\n")
    with pytest.raises(ConfigError, match="image_widht"):
        load_config(p)
    p.write_text("[data\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(p)
    with pytest.raises(ConfigError, match="no such file"):
        load_config("surely-not-a-config")
