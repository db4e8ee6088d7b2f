"""A workdir whose config disagrees with the data is refused before anything is loaded or computed: a VO network
given as --loc, images of another width/height ratio than the network's input, runs the data does not have.

The workdirs here hold a config and no checkpoint: a check that came after loading would fail on that instead.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deepmel_jax import follow as follow_cli
from deepmel_jax.config import Config, load_config
from deepmel_jax.errors import ConfigError, DatasetError
from deepmel_jax.evaluation import evaluate, follow
from deepmel_jax.training import train

from conftest import make_loop_world, write_world

RUNNERS = {
    "evaluate": lambda vo, loc, data, **kw: evaluate.evaluate(vo, loc, data_root=data, progress=False, **kw),
    "follow": lambda vo, loc, data, **kw: follow.follow(
        vo, loc, data_root=data, progress=False, teach_run=kw.get("teach", 1), repeat_run=kw.get("repeat", 2)
    ),
}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The loop dataset (128x96 PNGs) with a dataset.json naming its camera and making runs 1 and 2 the test split."""
    root = tmp_path_factory.mktemp("mismatch") / "loop"
    W, loc = make_loop_world(n_teach=16, n_repeats=2, n_repeat_keyframes=14)
    write_world(root, W, loc, 16)
    (root / "dataset.json").write_text(
        json.dumps(
            {
                "camera": {"width": 128, "height": 96},
                "runs": [{"run": 0, "split": "teach"}, {"run": 1, "split": "test"}, {"run": 2, "split": "test"}],
            }
        )
    )
    return root


def workdir(path: Path, task: str, width: int = 128, height: int = 96, **data_fields) -> Path:
    """A workdir holding only config.json."""
    cfg = Config()
    cfg.name, cfg.train.task = "mismatch", task
    cfg.data.image_width, cfg.data.image_height = width, height
    for k, v in data_fields.items():
        setattr(cfg.data, k, v)
    path.mkdir(parents=True)
    (path / "config.json").write_text(cfg.to_json())
    return path


@pytest.mark.parametrize("command", sorted(RUNNERS))
def test_a_vo_network_given_as_loc_is_refused_before_loading(command, data, tmp_path):
    vo = workdir(tmp_path / "vo", "vo")
    with pytest.raises(ConfigError, match=r"--loc .*/vo: holds a 'vo' network \(train.task\), not a 'loc' one"):
        RUNNERS[command](vo, vo, data)
    loc = workdir(tmp_path / "loc", "loc")
    with pytest.raises(ConfigError, match=r"--vo .*/loc: holds a 'loc' network"):
        RUNNERS[command](loc, loc, data)


@pytest.mark.parametrize("command", sorted(RUNNERS))
def test_images_of_another_aspect_ratio_are_refused_the_same_ratio_resized(command, data, tmp_path):
    vo = workdir(tmp_path / "vo", "vo")
    square = workdir(tmp_path / "square", "loc", 128, 128)
    with pytest.raises(
        ConfigError,
        match=r"--loc .*/square takes 128x128 images \(data.image_width/height\) but "
        r".*dataset.json \(camera\) says the images are 128x96: resizing would "
        r"stretch them",
    ):
        RUNNERS[command](vo, square, data)
    # 4x the size, the same ratio: resized as in training (the paper config on the 128x96 default preset). Past
    # the checks, what stops it is the empty workdir.
    big = workdir(tmp_path / "big", "loc", 512, 384)
    with pytest.raises(ConfigError, match="holds no checkpoint yet"):
        RUNNERS[command](vo, big, data)


def test_runs_missing_from_the_data_are_refused_before_loading(data, tmp_path):
    vo, loc = workdir(tmp_path / "vo", "vo"), workdir(tmp_path / "loc", "loc")
    with pytest.raises(DatasetError, match=r"run 7 is not in the dataset \(runs: \[0, 1, 2\]\)"):
        RUNNERS["evaluate"](vo, loc, data, runs=[7])
    with pytest.raises(DatasetError, match="run 9 is not in the dataset"):
        RUNNERS["follow"](vo, loc, data, teach=9)
    listed = workdir(tmp_path / "listed", "loc", test_runs=[5])
    with pytest.raises(ConfigError, match=r"data.test_runs: run 5 is not in the dataset"):
        RUNNERS["evaluate"](vo, listed, data)


def test_training_refuses_images_of_another_aspect_ratio_before_any_step(data, tmp_path):
    cfg = load_config("tiny", ["data.image_height=128", "data.train_runs=[1]", "data.val_runs=[2]"])
    with pytest.raises(ConfigError, match=r"the config takes 128x128 images .* says the images are 128x96"):
        train.train_and_evaluate(cfg, tmp_path / "wd", data_root=data, progress=False)
    assert not (tmp_path / "wd" / "checkpoints").exists()


def test_the_cli_says_it_in_one_line(data, tmp_path, capsys):
    vo = workdir(tmp_path / "vo", "vo")
    rc = follow_cli.main(["--vo", str(vo), "--loc", str(vo), "--data", str(data), "--teach", "1", "--repeat", "2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip().splitlines() == [err.strip()] and "holds a 'vo' network" in err
