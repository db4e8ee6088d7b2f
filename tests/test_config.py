"""Configs: every shipped TOML loads into the typed schema, also from an installed wheel; a config inherits from its
base; --set overrides; bad keys/types name the key."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from deepmel_jax.config import (
    CHOICES,
    RANGES,
    Config,
    ModelConfig,
    config_from_dict,
    config_names,
    for_task,
    load_config,
    resolve_config_path,
    validate,
)
from deepmel_jax.errors import ConfigError
from deepmel_jax.nets.model import DeepMEL, model_from_config

CONFIGS = [Path(str(resolve_config_path(name))) for name in config_names()]
REPO = Path(__file__).resolve().parent.parent


def test_the_shipped_configs_include_default_tiny_paper_multiseason_and_inthedark():
    assert {p.stem for p in CONFIGS} >= {"default", "tiny", "paper", "multiseason", "inthedark"}


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_each_config_loads_round_trips_and_opens_with_its_command_time_and_result(path):
    cfg = load_config(path.stem)  # its values pass the range and choice rules (tested below) or this raises
    assert cfg.name == path.stem
    assert config_from_dict(cfg.to_dict()) == cfg
    assert load_config(path) == cfg  # by path as well as by name
    first = path.read_text().lstrip().splitlines()[0]
    assert first.startswith("#"), f"{path.name} must open with a comment saying what it is for"
    header = " ".join(line for line in path.read_text().splitlines() if line.startswith("#")).lower()
    for needed in ("python -m deepmel_jax.train", "cpu cores", "reaches"):
        assert needed in header, f"{path.name}'s header comment must say {needed!r} (command, time, result)"


def test_paper_config_is_the_papers_setup():
    cfg = load_config("paper")
    assert (cfg.data.image_width, cfg.data.image_height) == (512, 384)
    assert cfg.model.conv_features == [96, 256, 384, 384, 256] and cfg.model.fc_features == [4096, 4096]
    assert cfg.model.spp_levels == [5, 3, 2, 1] and cfg.model.dropout_rate == 0.5
    assert cfg.train.batch_size == 64 and cfg.train.learning_rate == pytest.approx(1e-4)
    assert cfg.train.lr_schedule == "constant" and cfg.train.loss_weights == [1.0, 1.0, 10.0]
    assert cfg.train.patience > 0 and cfg.train.max_steps > cfg.train.eval_every  # early stopping can act
    assert (cfg.sampling.loc_train_size, cfg.sampling.loc_val_size) == (360000, 40000)
    # what departs from the paper is off: one W for both networks, no mirror, no test-time symmetry, no recovery
    assert cfg.train.vo_loss_weights == [] and not cfg.augment.mirror
    assert not cfg.eval.symmetric and not cfg.eval.follow_recovery


@pytest.mark.parametrize("name", ["multiseason", "inthedark"])
def test_real_data_configs_say_only_what_differs_from_paper(name):
    raw = tomllib.loads(Path(str(resolve_config_path(name))).read_text())
    assert raw["base"] == "paper" and set(raw) == {"base", "name", "data"}
    cfg, paper = load_config(name), load_config("paper")
    for section in ("sampling", "pipeline", "model", "train", "eval"):
        assert getattr(cfg, section) == getattr(paper, section), section


@pytest.mark.parametrize("name", ["multiseason", "inthedark"])
def test_real_data_configs_use_the_published_splits_at_paper_size(name):
    cfg = load_config(name)
    assert (cfg.data.image_width, cfg.data.image_height) == (512, 384) and cfg.data.drop_dangling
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
    cfg = load_config(
        name,
        [
            "train.max_steps=7",
            "data.val_runs=[1, 2]",
            "train.learning_rate=3e-4",
            "data.preset=tiny",
            "train.max_steps=9",
            "data.check_images=false",
        ],
    )
    assert cfg.train.max_steps == 9
    assert cfg.data.val_runs == [1, 2]
    assert cfg.train.learning_rate == pytest.approx(3e-4)
    assert cfg.data.preset == "tiny"
    assert cfg.data.check_images is False
    cfg = load_config(name, ["train.learning_rate=1"])  # an int where a float is expected is fine
    assert cfg.train.learning_rate == 1.0 and isinstance(cfg.train.learning_rate, float)


@pytest.mark.parametrize(
    "override, key",
    [
        ("train.max_stepz=3", "max_stepz"),
        ("nosuchsection.x=1", "nosuchsection"),
        ("train.max_steps=ten", "train.max_steps"),
        ("train.max_steps=1.5", "train.max_steps"),
        ("data.check_images=1", "data.check_images"),
        ('data.train_runs=[1, "a"]', "data.train_runs[1]"),
        ("data.train_runs=3", "data.train_runs"),
        ("train=3", "train"),
        ("train.max_steps", "train.max_steps"),
    ],
)
def test_bad_override_names_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(CONFIGS[0].stem, [override])
    assert key in str(e.value) and "\n" not in str(e.value)


def test_bad_file_names_the_key_or_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[train]\nbatch_size = "big"\n')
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


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_a_config_inherits_from_its_base_key_by_key(tmp_path):
    write(
        tmp_path / "mid.toml",
        """
        base = "paper"
        name = "mid-name"
        [train]
        max_steps = 7
        [model]
        fc_features = [16, 16]
        """,
    )
    leaf = write(
        tmp_path / "sub" / "leaf.toml",
        """
        base = "../mid.toml"
        [train]
        learning_rate = 3e-4
        """,
    )
    cfg, paper = load_config(leaf, ["train.batch_size=4"]), load_config("paper")
    assert cfg.name == "leaf"  # a config's name is its own, never its base's
    assert (cfg.train.max_steps, cfg.train.learning_rate, cfg.train.batch_size) == (7, 3e-4, 4)
    assert cfg.train.patience == paper.train.patience and cfg.train.loss_weights == paper.train.loss_weights
    assert cfg.model.fc_features == [16, 16] and cfg.model.conv_features == paper.model.conv_features
    assert cfg.data == paper.data and cfg.sampling == paper.sampling
    assert load_config(tmp_path / "mid.toml").name == "mid-name"


@pytest.mark.parametrize(
    "files, match",
    [
        ({"a": "b.toml", "b": "a.toml"}, r"b\.toml: base configs form a cycle: .*a\.toml -> .*b\.toml -> .*a\.toml"),
        ({"a": "a.toml"}, r"a\.toml: base configs form a cycle"),
        ({"a": "sub/../b.toml", "b": "./a.toml"}, r"base configs form a cycle"),
        ({"a": "no-such-base"}, r"a\.toml: base: config no-such-base: no such file \(configs available: .*paper"),
        ({"a": 3}, r"a\.toml: base: expected a config name or a \.toml path, got 3"),
    ],
    ids=["cycle", "itself", "cycle-spelled-otherwise", "missing", "not-a-name"],
)
def test_a_base_cycle_or_a_missing_base_names_the_file(tmp_path, files, match):
    (tmp_path / "sub").mkdir()
    for name, base in files.items():
        write(tmp_path / f"{name}.toml", f"base = {base!r}\n" if isinstance(base, str) else f"base = {base}\n")
    with pytest.raises(ConfigError, match=match):
        load_config(tmp_path / "a.toml")


def test_configs_load_by_name_from_a_non_editable_install(tmp_path):
    """Build the wheel from a copy of the tree, install it into a folder, and load `paper` from elsewhere with
    only that folder on the path (-S: no site-packages, so not the editable checkout)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for name in ("configs", "deepmel_jax"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist"), str(src)],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "dist").glob("deepmel_jax-*.whl")
    site = tmp_path / "site"
    subprocess.run(
        pip + ["install", "--no-deps", "--no-index", "--target", str(site), str(wheel)], check=True, capture_output=True
    )
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = (
        "import deepmel_jax, deepmel_jax.config as c; print(deepmel_jax.__file__); "
        "cfg = c.load_config('paper'); print(cfg.name, cfg.data.image_width, c.load_config('inthedark').name)"
    )
    proc = subprocess.run(
        [sys.executable, "-S", "-c", probe], cwd=work, env={"PYTHONPATH": str(site)}, text=True, capture_output=True
    )
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.split("\n")
    assert Path(out[0]).is_relative_to(site), out
    assert out[1] == "paper 512 inthedark"
    installed = {p.relative_to(site) for p in site.glob("deepmel_jax/**/*") if "__pycache__" not in p.parts}
    in_tree = {p.relative_to(REPO) for p in (REPO / "deepmel_jax").glob("**/*.py") if "__pycache__" not in p.parts}
    in_tree |= {
        Path("deepmel_jax/configs") / p.name for p in (REPO / "configs").iterdir() if p.suffix in (".toml", ".py")
    }
    assert in_tree <= installed, f"not in the wheel (add the package to pyproject.toml): {sorted(in_tree - installed)}"


def test_the_schema_defaults_are_the_papers_setup():
    # one source of defaults: a Config built in code is the paper's setup, as configs/paper.toml states it
    paper, schema = load_config("paper").to_dict(), Config().to_dict()
    paper.pop("name"), schema.pop("name")
    assert schema == paper


@pytest.mark.parametrize("key", sorted(CHOICES))
def test_every_choice_is_checked_when_the_config_loads_naming_the_key_and_the_allowed_values(key):
    with pytest.raises(ConfigError) as e:
        load_config("tiny", [f'{key}="nonsense"'])
    msg = str(e.value)
    assert key in msg and all(repr(a) in msg for a in CHOICES[key]) and "'nonsense'" in msg and "\n" not in msg


@pytest.mark.parametrize(
    "override, key",
    [
        ("model.dropout_rate=1.0", "model.dropout_rate"),
        ("model.conv_features=[8, 8, 8]", "model.conv_features"),
        ("model.spp_levels=[5, 0]", "model.spp_levels"),
        ("train.max_steps=0", "train.max_steps"),
        ("train.learning_rate=0", "train.learning_rate"),
        ("train.loss_weights=[1.0, 1.0]", "train.loss_weights"),
        ("train.vo_loss_weights=[1.0]", "train.vo_loss_weights"),
        ("train.final_eval_samples=-2", "train.final_eval_samples"),
        ("sampling.space_fraction=1.5", "sampling.space_fraction"),
        ("eval.follow_weight_loc=1.2", "eval.follow_weight_loc"),
        ("eval.follow_gate_m=0", "eval.follow_gate_m"),
        ("eval.follow_lost_after=0", "eval.follow_lost_after"),
        ("data.image_width=0", "data.image_width"),
    ],
)
def test_an_out_of_range_value_fails_at_load_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=rf"{key}: expected") as e:
        load_config("tiny", [override])
    assert "\n" not in str(e.value)


def test_every_range_rule_names_a_key_of_the_schema_and_accepts_the_shipped_configs():
    for key in list(RANGES) + list(CHOICES):
        section, name = key.split(".")
        assert name in getattr(Config(), section).__dataclass_fields__, key
    for name in config_names():
        validate(load_config(name))


def test_a_rule_between_two_keys_is_checked_after_every_override():
    cfg = load_config("default")
    assert cfg.eval.follow_fusion == "variance" and cfg.model.variance_head
    with pytest.raises(ConfigError, match=r'eval.follow_fusion = "variance" needs model.variance_head = true'):
        load_config("default", ["model.variance_head=false"])
    # the two overrides together make a valid config again, in either order
    for order in (
        ["model.variance_head=false", 'eval.follow_fusion="fixed"'],
        ['eval.follow_fusion="fixed"', "model.variance_head=false"],
    ):
        assert load_config("default", order).eval.follow_fusion == "fixed"


def test_the_refinement_trains_by_the_train_keys_with_its_own_values_in_train_refine(tmp_path):
    cfg = load_config("refine")
    net, ref = for_task(cfg, "loc").train, for_task(cfg, "refine").train
    assert net == dataclasses.replace(cfg.train, task="loc")  # the networks' [train], untouched
    # the refinement's values over it (the networks' warm-up is not its), the keys it does not set shared
    assert (ref.task, ref.batch_size, ref.max_steps, ref.learning_rate, ref.lr_schedule, ref.warmup_steps) == (
        "refine",
        12,
        160,
        1e-3,
        "cosine",
        0,
    )
    assert ref.seed == net.seed and (net.batch_size, net.warmup_steps) == (64, 100)
    assert for_task(for_task(cfg, "refine"), "refine") == for_task(cfg, "refine")
    assert load_config("refine", ['train.task="refine"']).train.task == "refine"
    assert config_from_dict(for_task(cfg, "refine").to_dict()).train.refine == cfg.train.refine  # its config.json
    # a config that still sets a moved key is refused in one line naming the new one
    old = tmp_path / "old.toml"
    old.write_text('base = "refine"\n[refine]\nmax_steps = 800\n')
    with pytest.raises(ConfigError, match=r"old\.toml: refine\.max_steps: moved to train\.refine\.max_steps") as e:
        load_config(old)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match=r"refine\.batch_size: moved to train\.refine\.batch_size"):
        load_config("refine", ["refine.batch_size=4"])
    # the table takes the keys the refinement trains by, and nothing else, each checked as [train]'s
    for override, match in (
        ("train.refine.patience=2", r"train\.refine: unknown key 'patience'"),
        ("train.refine.batch_size=0", r"train\.refine\.batch_size: expected a positive integer, got 0"),
        ("train.refine.max_steps=1.5", r"train\.refine\.max_steps: expected an integer"),
        ('train.refine.lr_schedule="step"', r"train\.refine\.lr_schedule: expected one of 'constant', 'cosine'"),
    ):
        with pytest.raises(ConfigError, match=match):
            load_config("refine", [override])


def test_a_mistyped_choice_stops_train_before_any_work_with_one_line():
    out = subprocess.run(
        [sys.executable, "-m", "deepmel_jax.train", "--set", "eval.follow_fusion=varience"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "eval.follow_fusion" in out.stderr and "'variance'" in out.stderr
    assert out.stdout == ""  # nothing started: no data generated, no workdir announced


def test_the_network_takes_every_model_option_under_its_name_with_the_schemas_default():
    schema = ModelConfig()
    for f in dataclasses.fields(ModelConfig):
        default = getattr(DeepMEL, f.name)
        assert (list(default) if isinstance(default, tuple) else default) == getattr(schema, f.name), f.name
    m = model_from_config(ModelConfig(conv_features=[4, 6, 8, 8, 5], variance_head=True, fusion="hybrid"))
    assert (m.conv_features, m.variance_head, m.fusion) == ((4, 6, 8, 8, 5), True, "hybrid")
