"""Training configuration: one TOML file per model size, read into dataclasses shared by train, evaluate and export.

    extends = "small"         # optional: a built-in name or a path relative to this file, overridden key by key
    size = "tiny"             # informative
    variant = "joint-gsv"     # adapointr | joint-gs | joint-gsv
    [model]  sizes of training.model.ModelConfig
    [train]  optimiser, schedule, batch, epochs, seed
    [loss]   the weight of every term
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

VARIANTS = ("adapointr", "joint-gs", "joint-gsv")
CONFIG_FOLDER = Path(__file__).resolve().parent / "configs"
# Radii from a true axis within which a point belongs to the primary branch's surface (the surface
# loss and training.evaluate's surface offset). At 1.5 the complete clouds of fb16 score 0.0003
# (normalised); at 3 the trunk around the junction reaches in (0.004).
SURFACE_REACH_RADII = 1.5
# How far along the true axis from the junction the radii count for the diameter: real2sim.traits
# reads it from the first ten 1 cm samples outside the trunk (its "base" method), and a trunk's
# radius is a few cm. skeleton_radius_junction_weight's reach, and training.evaluate's junction radii.
JUNCTION_REACH_M = 0.15


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class TrainSettings:
    """Optimiser and schedule (DESIGN 5): AdamW, lr x max(decay^(epoch/every), floor), gradient clip."""

    batch_size: int = 16
    epochs: int = 384
    lr: float = 1e-4
    weight_decay: float = 5e-4
    lr_decay: float = 0.9
    lr_decay_every_epochs: float = 21.0
    lr_floor: float = 0.02
    grad_clip: float = 10.0
    seed: int = 0
    num_workers: int = 0
    amp: bool = True  # on CUDA only
    # Each training item also turned about the vertical axis by a uniform angle (a scanner elsewhere
    # around the tree); off reproduces the runs before session 19.
    rotate_about_z: bool = False
    # With [model] dense_outside_skeleton: the training steps of earlier epochs do not push, so that the
    # dense points are not put onto the model's tube before its radii are right (docs/training.md, run 31).
    # Validation, the checkpoints and inference push from the start.
    dense_outside_skeleton_from_epoch: int = 0
    fscore_threshold_m: float = 0.01  # in normalised units for validation; evaluate reports metres
    # The share of training items whose partial view is first thinned to one random point per voxel, of an
    # edge drawn log-uniformly from thin_voxel_m (metres): a sparser scanner, or the same one farther away.
    # The simulated views lie 1.3-1.9 mm apart, and a real TLS tree scan 9 mm (docs/onnx.md, session 51). Fine-tunes
    # of the bundled model with half the views thinned read sparse scans no better (docs/training.md, session 52).
    thin_fraction: float = 0.0
    thin_voxel_m: tuple[float, float] = (0.004, 0.02)
    # With [model] skeleton_scan_circle: the circles are fitted to each view's own points, as the runtime fits a
    # format 3 model's, not to the resampled input, whose repeats count as points: a sparse view's few points,
    # repeated, pass the circle's 8-point floor and fit circles through two or three points, where the runtime
    # finds none and reads the radius head, which such a run never trained there (docs/training.md, session 52).
    circles_on_scan: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.thin_fraction <= 1.0:
            raise ValueError(f"thin_fraction must be in [0, 1], got {self.thin_fraction}")
        edges = tuple(self.thin_voxel_m)
        if len(edges) != 2 or not 0 < edges[0] <= edges[1]:
            raise ValueError(f"thin_voxel_m must be [smallest, largest] voxel edges > 0, got {list(edges)}")


@dataclass(frozen=True)
class LossSettings:
    """Weights of L_J = cd_coarse CD(coarse) + cd_dense CD(dense) + denoise + repulsion L_R + gan L_G + skeleton L_S
    + variance L_V + surface + balance + interior, and how many points the chamfer and repulsion terms see."""

    cd_coarse: float = 1.0
    cd_dense: float = 1.0
    denoise: float = 1.0
    repulsion: float = 1.0
    gan: float = 1.0  # 0: no discriminator is built or trained
    skeleton: float = 0.01
    # Stage 2: the skeleton term also matches each skeleton radius to its nearest true counterpart's, as the
    # published code does. Runs 1-18 (docs/training.md) trained the centres only, so their radii were never
    # supervised (run 3: 9.6 mm off on validation; runs 19-20 with it, 3.4-4.6); false reproduces them.
    skeleton_radii: bool = True
    # Stage 2: losses.skeleton_radius_loss on the model's radii at its own weight (0 keeps it off). At the
    # skeleton term's 0.01 the radii of runs 19-29 stayed 3.4-4.6 mm off, and the dense points cannot be
    # placed on the model's own tube (dense_outside_skeleton) before its radii are right. With
    # [model] skeleton_radius_head it trains the head only, and the skeleton term the published radius.
    skeleton_radius: float = 0.0
    # skeleton_radius's pairs whose true centre lies within skeleton_radius_junction_reach_m of the
    # junction, along the axis, weigh 1 + this (0: every pair alike). The diameter is read from the
    # radii of that stretch, and there thick branches' radii read thin (docs/training.md, session 29).
    # Measured at 4 (run 40, session 30): the thick bases' radii no less thin, diameters worse.
    skeleton_radius_junction_weight: float = 0.0
    skeleton_radius_junction_reach_m: float = JUNCTION_REACH_M
    # With [model] skeleton_scan_circle: skeleton_radius trains the radius head's own estimate at every
    # skeleton point, not the model's radii, which are the scan circles' wherever one fits. The head then
    # learns on every view, not only where no circle fits (rare on dense views), and it alone gives a sparse
    # view's radii. Measured as a fine-tune of the bundled model with circles on the scan (session 54): at
    # 8.7 mm apart it reads as the bundled model (the fine-tune without it 1.1 mm further off), at 2.4 mm apart
    # 0.25 mm [0.10, 0.34] further off, and validation 0.07 mm [0.06, 0.08] further, so it stays off.
    skeleton_radius_head_everywhere: bool = False
    variance: float = 10.0
    variance_from_epoch: int = 0  # in stage 2; stage 1 never uses the variance loss
    # The generator's adversarial term is 0 before this epoch (the discriminator trains from the start):
    # against a still random completion the discriminator wins at once and its gradient outweighs the
    # chamfer's (measured, docs/training.md).
    gan_from_epoch: int = 0
    variance_uses_radii: bool = True  # variance of distance minus radius: 0 for a correct tapered branch
    # Not in the paper: the variance over the points within surface_reach radii of the true axis only
    # (needs variance_uses_radii). Over every point, sub-branch points push the branch's own surface
    # outward (docs/training.md: what pushes the points off the surface; run 12).
    variance_near_only: bool = False
    # Stage 2, any variant: mean |distance to the true axis - radius| of the coarse and dense points
    # within surface_reach radii of it. Not in the paper (0 keeps it off): its variance term is blind
    # to a surface shifted inward or outward as a whole.
    surface: float = 0.0
    surface_reach: float = SURFACE_REACH_RADII
    # Stage 2, any variant: RMS of the mean perpendicular offset, per true-axis centre, of the dense
    # points near it (losses.balance_loss). Not in the paper (0 keeps it off): the completions sit
    # toward the scanned side of the axis, but at 2 (run 18, docs/training.md) they sat further
    # toward it and every trait measured worse.
    balance: float = 0.0
    # Stage 2, any variant: mean depth past (1 - interior_margin) radii inside the true surface of the
    # coarse and dense points near the axis (losses.interior_loss). Not in the paper (0 keeps it off):
    # one-sided, it pushes out the points that fill thick branches' tubes and leaves the surface alone.
    interior: float = 0.0
    interior_margin: float = 0.2
    # Points drawn at random (per step) from the dense output and the complete cloud for the chamfer
    # and repulsion terms; 0 = all. Chamfer on 16384 x 16384 is most of a CPU step.
    cd_points: int = 0
    repulsion_points: int = 0
    # Points drawn from the dense output and the complete cloud for the discriminator (one count for
    # both, so density tells nothing); 0 = the dense output's count.
    gan_points: int = 0

    def __post_init__(self) -> None:
        if self.variance_near_only and not self.variance_uses_radii:
            raise ValueError("variance_near_only needs variance_uses_radii = true (the offsets are from the radii)")
        if self.skeleton_radius_junction_weight < 0:
            raise ValueError("skeleton_radius_junction_weight must be >= 0, got "
                             f"{self.skeleton_radius_junction_weight}")
        if self.skeleton_radius_junction_reach_m <= 0:
            raise ValueError("skeleton_radius_junction_reach_m must be > 0, got "
                             f"{self.skeleton_radius_junction_reach_m}")
        if not 0.0 <= self.interior_margin < 1.0:
            raise ValueError(f"interior_margin must be in [0, 1), got {self.interior_margin}")


@dataclass(frozen=True)
class TrainingConfig:
    """A whole configuration: variant, model sizes, training settings, loss weights."""

    source: str
    size: str
    variant: str
    model: object  # training.model.ModelConfig
    train: TrainSettings = field(default_factory=TrainSettings)
    loss: LossSettings = field(default_factory=LossSettings)

    @property
    def uses_skeleton(self) -> bool:
        return self.variant != "adapointr"

    @property
    def uses_discriminator(self) -> bool:
        # With the adversarial weight at 0 a discriminator would train every step for a gradient nobody uses.
        return self.variant != "adapointr" and self.loss.gan > 0

    @property
    def uses_variance(self) -> bool:
        return self.variant == "joint-gsv"

    def to_dict(self) -> dict:
        """Plain types only, for checkpoints (weights_only loading) and ONNX metadata."""
        return {"source": self.source, "size": self.size, "variant": self.variant, "model": _plain(asdict(self.model)),
                "train": _plain(asdict(self.train)), "loss": _plain(asdict(self.loss))}


def _plain(value):
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def built_in_config_names() -> list[str]:
    """The names --config accepts without a path: the files of training/configs, sorted."""
    return sorted(p.stem for p in CONFIG_FOLDER.glob("*.toml"))


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A config file path, or the name of one of training/configs (built_in_config_names)."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        path = CONFIG_FOLDER / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(built_in_config_names())
        raise ConfigError(f"{name_or_path}: no such config file (built-in: {known})")
    return path


def load_config(name_or_path: str | Path, variant: str | None = None) -> TrainingConfig:
    """Read a TOML config (or a built-in name) into a TrainingConfig; variant overrides the file's."""
    path = resolve_config_path(name_or_path)
    return config_from_dict(read_config_document(path), str(path), variant)


def read_config_document(path: Path, extended_by: tuple[Path, ...] = ()) -> dict:
    """The parsed TOML at path with its `extends` chain resolved: each file's keys override its base's."""
    try:
        document = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: {error}") from None
    base_name = document.pop("extends", None)
    refuse_unknown_keys(document, str(path))
    if base_name is None:
        return document
    if not isinstance(base_name, str):
        raise ConfigError(f"{path}: extends must be a config name or path, got {base_name!r}")
    relative = path.parent / base_name
    try:
        base_path = resolve_config_path(relative if relative.is_file() else base_name).resolve()
    except ConfigError as error:
        raise ConfigError(f"{path}: extends {error}") from None
    chain = (*extended_by, path.resolve())
    if base_path in chain:
        raise ConfigError(f"{path}: extends {base_name!r}, which extends it back "
                          f"({' -> '.join(p.name for p in (*chain, base_path))})")
    return _overridden(read_config_document(base_path, chain), document)


def _overridden(base: dict, overrides: dict) -> dict:
    # One level deep: a section's keys override one by one, a list (a sizes tuple) is replaced whole.
    merged = dict(base)
    for key, value in overrides.items():
        both_sections = isinstance(value, dict) and isinstance(base.get(key), dict)
        merged[key] = {**base[key], **value} if both_sections else value
    return merged


def config_from_dict(document: dict, source: str, variant: str | None = None) -> TrainingConfig:
    """A TrainingConfig from the parsed TOML (or a checkpoint's to_dict); unknown keys are refused by name."""
    from training.model import ModelConfig

    refuse_unknown_keys(document, source)
    chosen = variant or document.get("variant", "joint-gsv")
    if chosen not in VARIANTS:
        raise ConfigError(f"{source}: variant {chosen!r} is not one of {', '.join(VARIANTS)}")
    model = _section(ModelConfig, document.get("model", {}), "model", source)
    model = replace(model, skeleton=chosen != "adapointr") if hasattr(model, "skeleton") else model
    train = _section(TrainSettings, document.get("train", {}), "train", source)
    if train.dense_outside_skeleton_from_epoch and not getattr(model, "dense_outside_skeleton", False):
        raise ConfigError(f"{source}: [train] dense_outside_skeleton_from_epoch needs [model] "
                          "dense_outside_skeleton = true")
    if train.circles_on_scan and not getattr(model, "skeleton_scan_circle", False):
        raise ConfigError(f"{source}: [train] circles_on_scan needs [model] skeleton_scan_circle = true")
    loss = _section(LossSettings, document.get("loss", {}), "loss", source)
    if loss.skeleton_radius_head_everywhere and not getattr(model, "skeleton_scan_circle", False):
        raise ConfigError(f"{source}: [loss] skeleton_radius_head_everywhere needs [model] skeleton_scan_circle = true")
    return TrainingConfig(
        source=source, size=str(document.get("size", Path(source).stem)), variant=chosen, model=model, train=train,
        loss=loss,
    )


# A setting whose default changed: a checkpoint saved before its key existed was trained with the old value.
_VALUE_BEFORE_THE_KEY = {"loss": {"skeleton_radii": False}}


def config_from_checkpoint(saved: dict, source: str = "checkpoint") -> TrainingConfig:
    """The TrainingConfig a checkpoint's saved to_dict() describes; a key it predates takes the value it trained with."""
    document = {k: v for k, v in saved.items() if k != "source"}
    for section, values in _VALUE_BEFORE_THE_KEY.items():
        document[section] = {**values, **document.get(section, {})}
    return config_from_dict(document, str(saved.get("source", source)))


def refuse_unknown_keys(document: dict, source: str) -> None:
    """Raise ConfigError naming source and every key of the document (top level or a section) no setting has."""
    from training.model import ModelConfig

    sections = {"model": ModelConfig, "train": TrainSettings, "loss": LossSettings}
    unknown = sorted(set(document) - {"source", "size", "variant", *sections})
    if unknown:
        raise ConfigError(f"{source}: unknown top-level key(s) {', '.join(unknown)}")
    for name, cls in sections.items():
        if not isinstance(document.get(name, {}), dict):
            raise ConfigError(f"{source}: {name} must be a [{name}] table, got {document[name]!r}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(document.get(name, {})) - names)
        if unknown:
            raise ConfigError(f"{source}: [{name}] has unknown key(s) {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(names))}")


def _section(cls, values: dict, name: str, source: str):
    converted = {k: tuple(_tuple(x) for x in v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return cls(**converted)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{source}: [{name}]: {error}") from None


def _tuple(value):
    return tuple(_tuple(v) for v in value) if isinstance(value, list) else value
