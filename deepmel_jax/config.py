"""The typed config schema (dataclasses), read from TOML files with `--set a.b=v` overrides.

A bare name ("tiny") is one of the configs shipped with the package (configs/ in the checkout, installed as
deepmel_jax.configs); a config may start from another with a top-level `base = "paper"` and restate only what
differs. One `Config` object flows everywhere; modules read their own section. Unknown keys, wrong types and values
that cannot work (a choice, a range, a rule between keys: `validate`) raise ConfigError naming the key, before any
work starts. Nothing here touches data or models.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from importlib.resources.abc import Traversable
from pathlib import Path

from .errors import ConfigError

# The defaults are the paper's setup (Gridseth & Barfoot, ICRA 2020), and configs/paper.toml states the same values
# (tests/test_config.py holds them equal): a config file, or a Config built in code, changes what departs from it.


@dataclass
class DataConfig:
    path: str = ""  # dataset root in the UTIAS layout; "" = generate `preset` into the cache folder
    preset: str = "default"  # synthetic preset used when path is ""
    synth_seed: int = 0
    cache_dir: str = ""  # where generated presets live; "" = ~/.cache/deepmel-jax (or $DEEPMEL_CACHE)
    # run ids per split; empty = take the splits from dataset.json (synthetic data)
    train_runs: list[int] = field(default_factory=list)
    val_runs: list[int] = field(default_factory=list)
    test_runs: list[int] = field(default_factory=list)
    include_teach_in_train: bool = True  # the teach run is an experience too (paper: all runs localize to it)
    image_width: int = 512  # the model's input size; images are resized with INTER_AREA when different
    image_height: int = 384
    check_images: bool = True
    drop_dangling: bool = False  # drop spatial edges to missing teach vertices (as the public tools do)
    # a corrupt, truncated or missing image drops its sample from the batch (mask False) and is counted in
    # Pipeline.bad_images, instead of stopping the run with a DatasetError naming the vertex and file
    skip_bad_images: bool = False


@dataclass
class SamplingConfig:
    loc_train_size: int = 360000  # localization training pairs (the paper's 360k)
    loc_val_size: int = 40000  # and validation pairs (the paper's 40k)
    space_k: int = 0  # localization sampled in space: +-k teach keyframes; 0 = sampled in time (paper)
    space_fraction: float = 1.0  # with space_k: the fraction of pairs moved in space, the rest in time
    seed: int = 0


@dataclass
class PipelineConfig:
    cache_mb: int = 16384  # decoded-image cache budget (a decoded 512x384 image is 0.6 MB)
    workers: int = 8  # decode threads
    prefetch: int = 8  # batches prepared ahead


@dataclass
class AugmentConfig:
    swap: bool = False  # swap source and target, invert the label
    photometric: bool = False  # brightness/contrast/colour jitter per image
    # mirror both stereo pairs (left and right swapped, each flipped horizontally; label y, theta negated): the
    # mirrored world, for a rig symmetric about the vehicle's x-z plane with a central principal point (pipeline.py)
    mirror: bool = False
    brightness: float = 0.2
    contrast: float = 0.2
    color: float = 0.05


@dataclass
class ModelConfig:
    conv_features: list[int] = field(default_factory=lambda: [96, 256, 384, 384, 256])
    fc_features: list[int] = field(default_factory=lambda: [4096, 4096])
    spp_levels: list[int] = field(default_factory=lambda: [5, 3, 2, 1])
    dropout_rate: float = 0.5
    use_lrn: bool = False
    dtype: str = "float32"  # compute dtype: "float32" or "bfloat16" (parameters stay float32)
    fast_dense_grad: bool = False  # Dense input gradient as (W g^T)^T: faster on CPU at 512x384 (see model.py)
    # "early" (paper: 12 channels into conv1), "correlation" (siamese conv1-2 + their correlation) or "hybrid" (both)
    fusion: str = "early"
    corr_max_disp: int = 3  # fusion="correlation": displacements up to this many conv2 cells each way
    # a second head predicting each DOF's log-variance, trained by Gaussian NLL on the detached features and
    # errors, so the pose head trains exactly as without it; eval.follow_fusion = "variance" fuses by it
    variance_head: bool = False


# [train.refine]: the refinement's own values of the [train] keys it trains by (REFINE_TRAIN_KEYS), put over
# [train]'s when it trains (for_task), so that one config trains the networks and the refinement (bin/demo).
REFINE_TRAIN_KEYS = (
    "batch_size",
    "learning_rate",
    "lr_schedule",
    "warmup_steps",
    "grad_clip_norm",
    "max_steps",
    "checkpoint_every",
    "log_every",
    "seed",
)


def _refine_train() -> dict:
    """[train.refine]'s defaults: 400 steps of 12 pairs, Adam at 1e-3 decayed by a cosine to 0 at max_steps."""
    return {
        "batch_size": 12,
        "learning_rate": 1e-3,
        "lr_schedule": "cosine",
        "warmup_steps": 0,
        "grad_clip_norm": 0.0,
        "max_steps": 400,
        "checkpoint_every": 100,
        "log_every": 25,
    }


@dataclass
class TrainConfig:
    task: str = "loc"  # "vo", "loc" or "refine" (the second stage: [refine], trained with [train.refine] over these)
    batch_size: int = 64
    learning_rate: float = 1e-4
    lr_schedule: str = "constant"  # "constant" (paper) or "cosine" (decay to 0 at max_steps, after warmup)
    warmup_steps: int = 0  # linear warm-up from 0 to learning_rate
    grad_clip_norm: float = 0.0  # clip the global gradient norm; 0 = off (paper: off)
    loss_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 10.0])
    vo_loss_weights: list[float] = field(default_factory=list)  # W of the VO network; empty = loss_weights (paper)
    max_steps: int = 56250  # 10 epochs of 360k pairs at batch 64; early stopping may end it sooner
    # a wall-clock budget for this session's training loop (compilation included): at the first step past it the
    # run validates, checkpoints and ends as at max_steps; 0 = none (the paper: max_steps and early stopping only)
    max_minutes: float = 0.0
    eval_every: int = 2000
    patience: int = 5  # evaluations without improvement before stopping
    checkpoint_every: int = 2000
    log_every: int = 100
    seed: int = 0
    max_eval_samples: int = 0  # validation rows used for model selection; 0 = the whole validation table
    # rows the summary's final figures are computed on: -1 = the selection's own (max_eval_samples), 0 = all of them
    final_eval_samples: int = -1
    # the refinement's values of REFINE_TRAIN_KEYS (a key not set here is [train]'s); it reads no other [train] key
    refine: dict[str, typing.Any] = field(default_factory=_refine_train)


@dataclass
class EvalConfig:
    batch_size: int = 64
    follow_window: int = 5  # candidate teach keyframes either side of the propagated one
    follow_weight_loc: float = 0.7  # weight of the localized estimate in the fusion (paper: 0.7)
    # "fixed" (the paper): every DOF fused at follow_weight_loc. "kalman": one weight per DOF, the steady-state
    # Kalman gain of a filter whose process noise is the VO network's validation RMSE per step (the lateral one
    # plus the step length times the fused heading error) and whose measurement noise is the localization
    # network's validation RMSE (follow.steady_state_gains; both from the workdirs' summary.json). "variance": a
    # Kalman filter per DOF on the networks' predicted variances, keyframe by keyframe (model.variance_head).
    follow_fusion: str = "fixed"
    # test-time symmetry (validation, evaluate, follow): average the prediction for (a, b) with the SE(2) inverse
    # of the prediction for (b, a); costs a second forward pass. Off = the paper.
    symmetric: bool = False
    # Loss-of-localization detection (always reported in follow.json; it changes no estimate unless
    # follow_recovery): a keyframe is bad when its localization is farther than these from the VO-propagated pose,
    # or from the last accepted localization carried by VO, or than follow_max_teach_distance_m from its teach
    # keyframe; follow_lost_after bad keyframes in a row are lost, fewer are uncertain.
    # The gates sit at ~3x the RMS gap between the two estimates of the default networks, so a working network is
    # rarely uncertain (docs/experiments.md, 2026-12-14, the gates).
    follow_gate_m: float = 0.3
    follow_gate_deg: float = 8.0
    follow_max_teach_distance_m: float = 1.0
    follow_lost_after: int = 3
    # Recovery (off = the paper: every localization is fused at follow_weight_loc, nothing is searched): a bad
    # localization is not fused (VO alone carries the estimate), and a lost keyframe searches the teach run for
    # the most self-consistent teach keyframe (follow.relocalize) to start again from.
    follow_recovery: bool = False
    follow_search_window: int = 0  # teach keyframes either side of the current one searched; 0 = the whole run
    follow_search_stride: int = 1  # every n-th teach keyframe of the search
    follow_relocalize_support: int = 1  # other candidates that must agree with the winner
    # Integrity (follow.json "integrity", evaluation/integrity.py): a keyframe is tracking only when the gates pass
    # and its protection level (the error bound it claims) is within these alert limits (a ground robot's); a
    # relocalization is accepted only then. The bound is kappa = Phi^-1(1 - risk / 6) predicted sigmas plus the
    # disagreements it observes, with risk = follow_integrity_risk.
    follow_alert_lateral_m: float = 0.3
    follow_alert_heading_deg: float = 3.0
    follow_alert_along_keyframes: float = 1.0  # teach keyframes between the chosen one and the true one
    follow_integrity_risk: float = 1e-3
    # the bound a status rests on (follow.bound_after): "fused", the smaller of the localization's own bound and
    # the one through the fusion (the previous keyframe's bound carried by VO and the localization's, by their
    # weights; needs both networks' variances, else the localization's alone), or "localization" (its own alone,
    # whatever the fusion did)
    follow_protection: str = "fused"
    # of "fused": the DOFs (x, y, theta) whose VO step errors it adds as independent ones (a random walk, kappa
    # sqrt(sum sigma^2)) instead of in the worst case (sum kappa sigma); the localizations' stay worst case. The
    # refined VO's heading errors add like independent ones on the validation runs, its x and y errors do not
    follow_vo_walk: list[str] = field(default_factory=lambda: ["theta"])
    # of "fused": also bound the estimate by a shadow estimate's bound plus the gap between the two, the shadow
    # fused only where the localization's bound is below its own (follow.shadow_after)
    follow_shadow: bool = True
    # of "fused": the gain matrix's cross-DOF terms act on the innovation (localization - prior), which is observed:
    # bound them as that known offset where it is smaller than both errors' worst cases (integrity.ChainBound.fused)
    follow_observed_coupling: bool = True

    # recall thresholds of evaluate, pairs (recall_translation_m[i], recall_heading_deg[i]): two tight VT&R ones,
    # then the Long-Term Visual Localization benchmark's three
    recall_translation_m: list[float] = field(default_factory=lambda: [0.05, 0.1, 0.25, 0.5, 5.0])
    recall_heading_deg: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0, 5.0, 10.0])


@dataclass
class DistributedConfig:
    """Multi-process training (docs/distributed.md): unset fields come from the cluster (SLURM, Open MPI) or
    JAX_COORDINATOR_ADDRESS, as jax.distributed.initialize finds them."""

    enabled: bool = False  # call jax.distributed.initialize (several processes: hosts, or one per GPU)
    coordinator_address: str = ""  # "host:port" of process 0; "" = from the cluster / JAX_COORDINATOR_ADDRESS
    num_processes: int = 0  # 0 = from the cluster
    process_id: int = -1  # -1 = from the cluster
    cpu_collectives: str = "gloo"  # cross-process collectives of the CPU backend: "gloo" or "mpi"
    initialization_timeout_s: int = 300  # how long a process waits for the others to join
    heartbeat_timeout_s: int = 100  # a process silent this long is dead: the others stop with an error
    shutdown_timeout_s: int = 300  # how long a finished process waits for the others at exit


@dataclass
class RefineConfig:
    """The second stage (nets/refine): feature-metric 3-DOF refinement of the first stage's pose. Off = the paper.
    How it trains (batch size, steps, learning rate, intervals) is [train.refine]'s."""

    enabled: bool = False  # evaluate (and the demo) refine the localization network's poses
    features: str = "learned"  # "learned" (U-Net) or "gradient" (unlearned: blurred log-grey gradient direction)
    widths: list[int] = field(default_factory=lambda: [16, 32, 64])
    out_features: list[int] = field(default_factory=lambda: [16, 16])  # channels at 1/4 and full size
    iterations: list[int] = field(default_factory=lambda: [8, 6])  # solver iterations per level, coarse first
    gradient_sigmas: list[float] = field(default_factory=lambda: [2.0, 1.0])  # features="gradient": blur per level
    grid_rows: int = 16  # taught points: one per cell of this grid (N = rows x cols), from stereo depth
    grid_cols: int = 16
    num_disparities: int = 32
    # initial poses in training: the true pose plus Gaussian noise of these std (x_m, y_m, theta_deg), about the
    # first stage's error
    init_noise: list[float] = field(default_factory=lambda: [0.05, 0.1, 2.0])
    vo_fraction: float = 0.25  # share of training pairs that are VO pairs (the rest localization pairs)
    val_pairs: int = 192
    # how the stage runs (taken from the caller's config, not the trained workdir's): from the first stage's pose
    # turned by each of these (deg), the lowest-cost answer kept; [0.0] = the first stage's pose only
    start_heading_deg: list[float] = field(default_factory=lambda: [0.0, -5.0, 5.0, -10.0, 10.0])
    # how many of those starts go on past the coarse level (the lowest-cost ones there); 0 = every start through
    # every level
    carry_starts: int = 2


@dataclass
class Config:
    name: str = "default"
    data: DataConfig = field(default_factory=DataConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _coerce(value, tp, where: str):
    """Check/convert a TOML value against a dataclass field type; raise ConfigError naming `where`."""
    origin = typing.get_origin(tp)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):  # TOML has nan and inf; no setting of ours means them
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")


# keys that moved: a config that still sets one is refused naming where it went
MOVED = {
    f"refine.{k}": f"train.refine.{k}"
    for k in ("batch_size", "max_steps", "learning_rate", "checkpoint_every", "log_every")
}


def _task_table(obj, current: dict, value, where: str) -> dict:
    """`current` (the [train.refine] table) updated by `value`: each key one of REFINE_TRAIN_KEYS, typed as in obj."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table [{where}], got {value!r}")
    hints = typing.get_type_hints(type(obj))
    out = dict(current)
    for key, v in value.items():
        if key not in REFINE_TRAIN_KEYS:
            raise ConfigError(
                f"{where}: unknown key {key!r} (the refinement trains by {', '.join(REFINE_TRAIN_KEYS)} only)"
            )
        out[key] = _coerce(v, hints[key], f"{where}.{key}")
    return out


def _apply(obj, updates: dict, where: str):
    hints = typing.get_type_hints(type(obj))
    for key, value in updates.items():
        sub = f"{where}.{key}" if where else key
        if key not in hints:
            if sub in MOVED:
                raise ConfigError(f"{sub}: moved to {MOVED[sub]} (the refinement's training keys are [train.refine])")
            known = ", ".join(sorted(hints))
            raise ConfigError(f"{where}: unknown key {key!r} (known: {known})")
        tp = hints[key]
        if typing.get_origin(tp) is dict:
            setattr(obj, key, _task_table(obj, getattr(obj, key), value, sub))
        elif dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{sub}: expected a table [{key}], got {value!r}")
            _apply(getattr(obj, key), value, sub)
        else:
            setattr(obj, key, _coerce(value, tp, sub))


def cache_root(explicit: str = "") -> Path:
    """Where generated files live (synthetic datasets, the XLA flag probe): `explicit` (data.cache_dir), else
    $DEEPMEL_CACHE, else ~/.cache/deepmel-jax."""
    return Path(explicit or os.environ.get("DEEPMEL_CACHE") or Path.home() / ".cache" / "deepmel-jax")


def _shipped_configs() -> Traversable:
    try:
        return importlib.resources.files("deepmel_jax.configs")
    except ModuleNotFoundError:
        raise ConfigError(
            "deepmel_jax.configs is not installed: reinstall the package (bin/setup, or pip install -e . in a checkout)"
        ) from None


def config_names() -> list[str]:
    """The names of the configs shipped with the package ("default", "paper", "tiny", ...)."""
    return sorted(p.name.removesuffix(".toml") for p in _shipped_configs().iterdir() if p.name.endswith(".toml"))


def resolve_config_path(name_or_path: str | Path) -> Traversable:
    """A path to a TOML file, or a bare name of a shipped config ("tiny" -> deepmel_jax/configs/tiny.toml)."""
    p: Traversable = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        p = _shipped_configs() / f"{name_or_path}.toml"
    if not p.is_file():
        raise ConfigError(f"config {name_or_path}: no such file (configs available: {', '.join(config_names())})")
    return p


def _merge(base: dict, over: dict) -> dict:
    """`over` on top of `base`: tables merge key by key, any other value replaces the base's."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _where(path: Traversable) -> str:
    """One spelling per file, so that a cycle through "../x.toml" and "x.toml" is still seen as one."""
    return str(path.resolve()) if isinstance(path, Path) else str(path)


def _read_config(path: Traversable, chain: tuple[str, ...] = ()) -> dict:
    """The TOML at `path` with its `base` config (and that one's base, ...) merged underneath."""
    chain = chain + (_where(path),)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e})") from None
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected a config name or a .toml path, got {base!r}")
    if base.endswith(".toml") and isinstance(path, Path):
        base = path.parent / base  # a relative path is relative to the file that names it
    try:
        base_path = resolve_config_path(base)
    except ConfigError as e:
        raise ConfigError(f"{path}: base: {e}") from None
    if _where(base_path) in chain:
        raise ConfigError(f"{path}: base configs form a cycle: {' -> '.join(chain + (_where(base_path),))}")
    inherited = _read_config(base_path, chain)
    inherited.pop("name", None)  # a config's name is its own, never its base's
    return _merge(inherited, raw)


def for_task(cfg: Config, task: str) -> Config:
    """cfg as `task` trains it: train.task = task and, for "refine", [train.refine]'s values over [train]'s (the
    table itself is kept, so applying it twice changes nothing). A new Config; cfg is not changed."""
    over = cfg.train.refine if task == "refine" else {}
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **over, task=task))


def parse_override(text: str) -> tuple[list[str], object]:
    """'train.max_steps=10' -> (['train', 'max_steps'], 10); the value is read as TOML, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, raw = text.split("=", 1)
    try:
        doc = tomllib.loads(f"v = {raw}")
    except (tomllib.TOMLDecodeError, RecursionError):
        doc = {}
    # "1\nname = 2" parses as two keys: that is one odd string, not a value plus a second, silent setting
    value = doc["v"] if len(doc) == 1 else raw
    return key.strip().split("."), value


def load_config(name_or_path: str | Path = "default", overrides: typing.Sequence[str] = ()) -> Config:
    """Read a TOML config (over its base, if it names one) into a Config, then apply `section.key=value` overrides
    in order."""
    path = resolve_config_path(name_or_path)
    raw = _read_config(path)
    cfg = Config()
    try:
        _apply(cfg, raw, "")
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    if "name" not in raw:
        cfg.name = Path(path.name).stem
    apply_overrides(cfg, overrides, check=False)
    try:  # once, after every override: a rule between two keys may need two --set to hold again
        return validate(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}{' with --set overrides' if overrides else ''}: {e}") from None


def apply_overrides(cfg: Config, overrides: typing.Sequence[str], check: bool = True) -> Config:
    """Apply `section.key=value` overrides to `cfg` in order (in place), then `validate` it (unless not `check`);
    returns it."""
    for text in overrides:
        keys, value = parse_override(text)
        nested: dict = value  # type: ignore[assignment]
        for k in reversed(keys):
            nested = {k: nested}
        try:
            _apply(cfg, nested, "")
        except ConfigError as e:
            raise ConfigError(f"--set {text!r}: {e}") from None
    if check and overrides:
        try:
            validate(cfg)
        except ConfigError as e:
            raise ConfigError(f"--set {' '.join(overrides)}: {e}") from None
    return cfg


def config_from_dict(raw: dict) -> Config:
    """Rebuild a Config from `Config.to_dict()` output (e.g. the copy stored in a checkpoint)."""
    cfg = Config()
    _apply(cfg, raw, "")
    return validate(cfg)


# ---------------------------------------------------------------------------------------------- validation
# Every value a config can hold wrongly is checked here, once, before any work starts: the modules that read a
# section trust it. Each rule names its key; a cross-field rule names both.

CHOICES: dict[str, tuple[str, ...]] = {
    "model.dtype": ("float32", "bfloat16"),
    "model.fusion": ("early", "correlation", "hybrid"),
    "train.task": ("vo", "loc", "refine"),
    "train.lr_schedule": ("constant", "cosine"),
    "eval.follow_fusion": ("fixed", "kalman", "variance"),
    "eval.follow_protection": ("localization", "fused"),
    "distributed.cpu_collectives": ("gloo", "mpi"),
    "refine.features": ("learned", "gradient"),
}

# key -> (predicate, what it must be)
RANGES: dict[str, tuple[typing.Callable[[typing.Any], bool], str]] = {
    "data.image_width": (lambda v: v >= 1, "a positive number of pixels"),
    "data.image_height": (lambda v: v >= 1, "a positive number of pixels"),
    "sampling.loc_train_size": (lambda v: v >= 1, "a positive count"),
    "sampling.loc_val_size": (lambda v: v >= 0, ">= 0"),
    "sampling.space_k": (lambda v: v >= 0, ">= 0 (0 = sampled in time)"),
    "sampling.space_fraction": (lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
    "pipeline.cache_mb": (lambda v: v >= 0, ">= 0"),
    "pipeline.workers": (lambda v: v >= 1, "a positive number of threads"),
    "pipeline.prefetch": (lambda v: v >= 0, ">= 0 batches (0: each batch made when it is asked for)"),
    "augment.brightness": (lambda v: v >= 0, ">= 0"),
    "augment.contrast": (lambda v: v >= 0, ">= 0"),
    "augment.color": (lambda v: v >= 0, ">= 0"),
    "model.conv_features": (lambda v: len(v) == 5 and min(v) >= 1, "5 positive widths (AlexNet conv1-5)"),
    "model.fc_features": (lambda v: all(w >= 1 for w in v), "positive widths"),
    "model.spp_levels": (lambda v: len(v) >= 1 and min(v) >= 1, "positive grid sizes"),
    "model.dropout_rate": (lambda v: 0.0 <= v < 1.0, "in [0, 1)"),
    "model.corr_max_disp": (lambda v: v >= 1, "a positive number of conv2 cells"),
    "train.batch_size": (lambda v: v >= 1, "a positive integer"),
    # lr=inf is a config error; a merely huge lr is allowed (it diverges and the NaN stop reports it)
    "train.learning_rate": (lambda v: v > 0, "a positive finite number"),
    "train.warmup_steps": (lambda v: v >= 0, ">= 0"),
    "train.grad_clip_norm": (lambda v: v >= 0, ">= 0 (0 = off)"),
    "train.loss_weights": (lambda v: len(v) == 3 and min(v) >= 0, "3 weights >= 0 (x, y, theta)"),
    "train.vo_loss_weights": (
        lambda v: len(v) in (0, 3) and min(v, default=0) >= 0,
        "3 weights >= 0 (x, y, theta) or [] (= train.loss_weights)",
    ),
    "train.max_steps": (lambda v: v >= 1, "a positive integer"),
    "train.max_minutes": (lambda v: 0 <= v < math.inf, ">= 0 minutes (0 = no time budget)"),
    "train.eval_every": (lambda v: v >= 1, "a positive integer"),
    "train.patience": (lambda v: v >= 0, ">= 0"),
    "train.checkpoint_every": (lambda v: v >= 1, "a positive integer"),
    "train.log_every": (lambda v: v >= 1, "a positive integer"),
    "train.max_eval_samples": (lambda v: v >= 0, ">= 0 (0 = the whole validation table)"),
    "train.final_eval_samples": (lambda v: v >= -1, "-1, 0 or a positive count"),
    "eval.batch_size": (lambda v: v >= 1, "a positive integer"),
    "eval.follow_window": (lambda v: v >= 0, ">= 0"),
    "eval.follow_weight_loc": (lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
    "eval.follow_gate_m": (lambda v: v > 0, "> 0"),
    "eval.follow_gate_deg": (lambda v: v > 0, "> 0"),
    "eval.follow_max_teach_distance_m": (lambda v: v > 0, "> 0"),
    "eval.follow_lost_after": (lambda v: v >= 1, ">= 1"),
    "eval.follow_search_window": (lambda v: v >= 0, ">= 0 (0 = the whole teach run)"),
    "eval.follow_search_stride": (lambda v: v >= 1, ">= 1"),
    "eval.follow_relocalize_support": (lambda v: v >= 0, ">= 0"),
    "eval.follow_alert_lateral_m": (lambda v: 0 < v < math.inf, "a positive, finite alert limit (m)"),
    "eval.follow_alert_heading_deg": (lambda v: 0 < v < math.inf, "a positive, finite alert limit (deg)"),
    "eval.follow_alert_along_keyframes": (lambda v: 0 < v < math.inf, "a positive, finite alert limit (keyframes)"),
    "eval.follow_integrity_risk": (lambda v: 0 < v < 1, "in (0, 1)"),
    "eval.follow_vo_walk": (
        lambda v: set(v) <= {"x", "y", "theta"} and len(set(v)) == len(v),
        'a list of distinct DOFs among "x", "y", "theta"',
    ),
    "eval.recall_translation_m": (lambda v: len(v) >= 1 and min(v) > 0, "one or more distances > 0 (metres)"),
    "eval.recall_heading_deg": (lambda v: len(v) >= 1 and min(v) > 0, "one or more angles > 0 (degrees)"),
    "distributed.num_processes": (lambda v: v >= 0, ">= 0 (0 = from the cluster)"),
    "distributed.process_id": (lambda v: v >= -1, ">= -1 (-1 = from the cluster)"),
    "distributed.initialization_timeout_s": (lambda v: v >= 1, "a positive number of seconds"),
    "distributed.heartbeat_timeout_s": (lambda v: v >= 1, "a positive number of seconds"),
    "distributed.shutdown_timeout_s": (lambda v: v >= 1, "a positive number of seconds"),
    "refine.widths": (lambda v: len(v) == 3 and min(v) >= 1, "3 positive U-Net widths"),
    "refine.out_features": (lambda v: len(v) == 2 and min(v) >= 1, "2 positive channel counts (1/4, full size)"),
    "refine.iterations": (lambda v: len(v) >= 1 and min(v) >= 1, "a positive count per level"),
    "refine.gradient_sigmas": (lambda v: len(v) >= 1 and min(v) > 0, "positive blur sigmas (px)"),
    "refine.grid_rows": (lambda v: v >= 1, "a positive integer"),
    "refine.grid_cols": (lambda v: v >= 1, "a positive integer"),
    "refine.num_disparities": (lambda v: v >= 16 and v % 16 == 0, "a positive multiple of 16"),
    "refine.init_noise": (lambda v: len(v) == 3 and min(v) >= 0, "3 stds >= 0 (x_m, y_m, theta_deg)"),
    "refine.vo_fraction": (lambda v: 0.0 <= v < 1.0, "in [0, 1)"),
    "refine.val_pairs": (lambda v: v >= 1, "a positive count"),
    "refine.carry_starts": (lambda v: v >= 0, "0 (every start) or a positive count"),
    "refine.start_heading_deg": (
        lambda v: len(v) >= 1 and all(abs(d) < 90 for d in v),
        "at least one heading offset, each within +-90 deg",
    ),
}


def check_section(section: str, values, name: str = "") -> None:
    """ConfigError naming the first key of one section (`"model"`, a ModelConfig) whose value cannot work: what
    `validate` checks of that section, for a library call given one section alone (`model_from_config`). `values`
    may be a dict of some of the section's keys (the [train.refine] table), its keys then named `name`.KEY."""
    given = values if isinstance(values, dict) else vars(values)
    for key, rule in [*CHOICES.items(), *RANGES.items()]:
        sec, k = key.split(".", 1)
        if sec != section or k not in given:
            continue
        v, shown = given[k], f"{name}.{k}" if name else key
        if isinstance(rule, tuple) and callable(rule[0]):
            if not rule[0](v):
                raise ConfigError(f"{shown}: expected {rule[1]}, got {v!r}")
        elif v not in rule:
            raise ConfigError(f"{shown}: expected one of {', '.join(repr(a) for a in rule)}, got {v!r}")


def validate(cfg: Config) -> Config:
    """ConfigError naming the first key whose value cannot work (a choice, a range, a rule between two keys);
    returns cfg."""
    for f in dataclasses.fields(cfg):
        if dataclasses.is_dataclass(section := getattr(cfg, f.name)):
            check_section(f.name, section)
    check_section("train", cfg.train.refine, "train.refine")
    if cfg.eval.follow_fusion == "variance" and not cfg.model.variance_head:
        raise ConfigError(
            'eval.follow_fusion = "variance" needs model.variance_head = true (the networks\' '
            "predicted variances are what it fuses)"
        )
    pairs = list(zip(cfg.eval.recall_translation_m, cfg.eval.recall_heading_deg))
    if len(cfg.eval.recall_translation_m) != len(cfg.eval.recall_heading_deg) or len(set(pairs)) != len(pairs):
        raise ConfigError(
            f"eval.recall_translation_m and eval.recall_heading_deg: expected one heading per "
            f"translation, no pair twice; got {cfg.eval.recall_translation_m} and "
            f"{cfg.eval.recall_heading_deg}"
        )
    return cfg
