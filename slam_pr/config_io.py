"""Load pydantic settings from YAML or dicts, turning validation failures into ConfigError."""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from pr_model import strict_yaml
from slam_pr.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every settings section: an unknown key, or a number that is NaN or infinite, is an
    error, not silently ignored. Assigning a field (``cfg.odometry.voxel_size = -1``) is checked
    as loading it is."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_assignment=True)


def read_yaml_mapping(path: str | Path) -> dict:
    """A YAML config file's top-level mapping (empty file: {}), or a ConfigError naming the file."""
    path = Path(path)
    try:
        data = strict_yaml.load(path.read_text(encoding="utf-8")) or {}
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a UTF-8 text file, so not a YAML config") from e
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}: {getattr(e, 'problem', None) or e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config must be a mapping of sections")
    return data


def load_model(model: type[M], source: str | Path | dict, *, name: str | None = None) -> M:
    """Validate ``source`` (a YAML file path or a dict) as ``model``. Unknown keys are errors.

    ``name`` says where a dict came from, for the error message."""
    name = name or (str(source) if not isinstance(source, dict) else "settings")
    data = source if isinstance(source, dict) else read_yaml_mapping(source)
    try:
        return model.model_validate(data)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors())
        raise ConfigError(f"{name}: invalid settings: {problems}") from e
