"""Training configuration: one pydantic model, YAML in, YAML out (saved with every run).

Defaults follow the paper (Sec. IV) except ``epochs`` (paper: 50; default 10 for a first run)
and where noted. Every setting is read by :func:`pr_model.train.trainer.train`; an unknown key
is an error, never silently ignored. In YAML the model's own settings sit under
``model_config`` (the Python attribute is ``model_settings``: pydantic reserves the other name).
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pr_model import strict_yaml
from pr_model.data.tuples import TupleParams
from pr_model.errors import PRModelError


class TrainConfigError(PRModelError, ValueError):
    """A training or cross-validation configuration is invalid (one line, names the key)."""


class TrainConfig(BaseModel):
    """How to train one model. Distances in metres, indices in scans of a sequence."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=(), populate_by_name=True, frozen=True,
                              allow_inf_nan=False)

    model: str = Field("spvsoap3d", description="registered model name (pr_model.models.REGISTRY)")
    model_settings: dict[str, Any] = Field(
        default_factory=dict, alias="model_config", description="keyword arguments of build_model(model, ...)"
    )
    mode: Literal["lazy", "batch_hard"] = Field(
        "lazy",
        description="lazy: the paper's tuples (anchor, closest positive, num_negatives negatives, hardest "
        "negative counts); batch_hard: B (anchor, positive) pairs per step, the other pairs' clouds are "
        "the negatives (2 forwards per tuple instead of 2 + num_negatives)",
    )
    epochs: int = Field(10, ge=1, description="passes over the training tuples (paper: 50)")
    batch_size: int = Field(8, ge=1, description="tuples per optimiser step (per process under torchrun)")
    lr: float = Field(1e-4, gt=0, description="AdamW learning rate")
    weight_decay: float = Field(5e-4, ge=0, description="AdamW weight decay (paper 5e-4; the reference code had 5e-8)")
    margin: float = Field(0.5, gt=0, description="triplet margin m on non-squared L2 distances")
    num_negatives: int = Field(20, ge=1, description="negatives per tuple in lazy mode (and when building tuples)")
    pos_radius: float = Field(2.0, gt=0, description="m; positives within this 2-D distance of the anchor")
    neg_radius: float = Field(
        10.0, ge=0, description="m; negatives farther than this AND in another segment (0: any scan of another segment)"
    )
    anchor_spacing: float = Field(0.5, ge=0, description="m; anchors at least this far from the previous anchor")
    revisit_gap: int = Field(100, ge=1, description="scans; a positive is at least this many scans earlier")
    augment_rotation: bool = Field(True, description="rotate each cloud about z by a random multiple of 90 degrees")
    max_tuples_per_epoch: int | None = Field(
        None, ge=1, description="draw at most this many training tuples per epoch (all when None)"
    )
    val_fraction: float = Field(
        0.2, ge=0, lt=1, description="fraction of each training sequence's segments held out for validation"
    )
    val_stride: int = Field(1, ge=1, description="describe every n-th database scan during validation")
    val_r_th: float = Field(10.0, gt=0, description="m; validation recall threshold (as the evaluation's r_th)")
    freeze_backbone: bool = Field(
        False, description="train only what follows the backbone (pooling gains, log, power norm, FC); the backbone "
        "keeps its initial weights and BatchNorm statistics")
    init_backbone: Path | None = Field(
        None, description="checkpoint (of pr-model train) whose backbone weights and BatchNorm statistics this "
        "model's backbone starts from, the rest starting as built: training in two stages, the backbone first")
    seed: int = Field(0, description="seed of the split, the sampling, the augmentation and the weights")
    device: str = Field("auto", description="'auto' (cuda if available), 'cpu', 'cuda', 'cuda:1', ...")
    workers: int = Field(0, ge=0, description="DataLoader worker processes")
    checkpoint_every: int = Field(1, ge=1, description="write last.pt every n epochs (and after the last)")

    @field_validator("device")
    @classmethod
    def _check_device(cls, value: str) -> str:
        from pr_model.device import resolve_device

        try:
            resolve_device(value)
        except PRModelError as e:
            raise ValueError(str(e)) from None
        return value

    @model_validator(mode="after")
    def _check_model(self) -> TrainConfig:
        from pr_model.models import build_model

        try:
            build_model(self.model, **self.model_settings)
        except PRModelError as e:
            raise ValueError(str(e)) from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"model_config does not build {self.model!r}: {e}") from None
        return self

    # -- derived -----------------------------------------------------------------------------
    def tuple_params(self) -> TupleParams:
        return TupleParams(
            pos_radius=self.pos_radius, neg_radius=self.neg_radius, anchor_spacing=self.anchor_spacing,
            revisit_gap=self.revisit_gap, num_negatives=self.num_negatives,
        )

    def build_model(self):
        from pr_model.models import build_model

        return build_model(self.model, **self.model_settings)

    # -- input / output ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain types, YAML keys (``model_config``)."""
        return self.model_dump(mode="json", by_alias=True)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def parse(cls, data: Any, source: str = "config") -> TrainConfig:
        """Validate a mapping; errors become one :class:`TrainConfigError` line."""
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise TrainConfigError(f"{source}: expected a mapping of settings, got {type(data).__name__}")
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            raise TrainConfigError(f"{source}: {_one_line(e)}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        return cls.parse(read_yaml(path), str(path))

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with ``changes`` (YAML key names allowed)."""
        return type(self).parse({**self.to_dict(), **changes}, "config")


class CheckpointEntry(BaseModel):
    """A cross-validation entry evaluated as it is (no training): a saved checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    checkpoint: Path


class CrossValidationConfig(BaseModel):
    """Leave-one-out cross-validation (paper Table III): models by row name, evaluation settings.

    YAML::

        models:
          scancontext: {model: scancontext}
          spvsoap3d: {model: spvsoap3d, epochs: 50}      # a TrainConfig
          pretrained: {checkpoint: weights/best.pt}      # evaluated as is
        r_th: 10
        window: 100

    :meth:`from_yaml` reads relative paths in the file from the file's folder.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    models: dict[str, TrainConfig | CheckpointEntry] = Field(min_length=1)
    r_th: float = Field(10.0, gt=0, description="m; recall threshold")
    window: int = Field(100, ge=0, description="scans; the database of query q is scans < q - window")

    @model_validator(mode="before")
    @classmethod
    def _entries(cls, data: Any) -> Any:
        # Pick the entry type by its keys, so that errors name the right settings.
        if isinstance(data, dict) and isinstance(data.get("models"), dict):
            models = {}
            for name, entry in data["models"].items():
                check_folder_name(str(name), "model name")
                try:
                    if isinstance(entry, dict) and "checkpoint" in entry:
                        models[name] = CheckpointEntry.model_validate(entry)
                    elif isinstance(entry, (TrainConfig, CheckpointEntry)):
                        models[name] = entry
                    else:
                        models[name] = TrainConfig.model_validate(entry if entry is not None else {})
                except ValidationError as e:
                    raise ValueError(f"models.{name}: {_one_line(e)}") from None
            data = {**data, "models": models}
        return data

    @classmethod
    def parse(cls, data: Any, source: str = "cross-validation config") -> CrossValidationConfig:
        if not isinstance(data, dict):
            raise TrainConfigError(f"{source}: expected a mapping with 'models', got {type(data).__name__}")
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            raise TrainConfigError(f"{source}: {_one_line(e)}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> CrossValidationConfig:
        """Read a YAML file. Every relative path in it (``checkpoint``, ``init_backbone``) is
        relative to the file's folder, not to the working directory."""
        cv = cls.parse(read_yaml(path), str(path))
        base = Path(path).parent
        models = {name: m.model_copy(update={k: base / v for k, v in m if isinstance(v, Path)})
                  for name, m in cv.models.items()}
        return cv.model_copy(update={"models": models})


# --- helpers ---------------------------------------------------------------------------------


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise TrainConfigError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise TrainConfigError(f"{path}: not a UTF-8 text file") from None
    try:
        return strict_yaml.load(text)
    except yaml.YAMLError as e:
        raise TrainConfigError(f"{path}: not valid YAML ({_first_line(str(e))})") from None


def check_folder_name(name: str, what: str, *, nested: bool = False) -> None:
    """A :class:`TrainConfigError` unless ``name`` can name a folder inside an output folder (not
    empty, ``.`` or ``..``, no path separator; ``nested``: such names joined by ``/``)."""
    parts = name.split("/") if nested else [name]
    if "\\" in name or any(p in ("", ".", "..") or "/" in p for p in parts):
        raise TrainConfigError(f"{what} {name!r} cannot name a folder (it is empty, '.' or '..', or holds a path "
                               "separator)")


def apply_assignments(data: dict[str, Any], assignments: list[str]) -> dict[str, Any]:
    """``data`` with each ``key=value`` (dotted keys for nested mappings) applied; values are YAML."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for item in assignments:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise TrainConfigError(f"--set {item!r}: expected key=value")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            value = raw
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            child = node.get(p)
            if child is None:
                child = node[p] = {}
            if not isinstance(child, dict):
                raise TrainConfigError(f"--set {key}: {p!r} is not a section")
            node = child
        node[leaf] = value
    return out


def _first_line(text: str) -> str:
    return " ".join(text.split())


def _one_line(error: ValidationError) -> str:
    parts = []
    for err in error.errors():
        loc = ".".join(str(x) for x in err.get("loc", ()))
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            msg = "unknown setting"
            known = [f.alias or n for n, f in TrainConfig.model_fields.items()]
            close = difflib.get_close_matches(str(err["loc"][-1]), known, n=1) if err.get("loc") else []
            if close:
                msg += f" (did you mean {close[0]!r}?)"
        msg = msg.removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return _first_line("; ".join(parts))


__all__ = ["CheckpointEntry", "CrossValidationConfig", "TrainConfig", "TrainConfigError", "apply_assignments",
           "check_folder_name"]
