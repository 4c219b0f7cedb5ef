"""Validated configuration: shared base model and file loaders with clear errors.

Configs are frozen pydantic models that forbid unknown fields. `load_toml_model` reads a TOML
file and turns any problem (missing file, TOML syntax, a wrong or missing field, a NaN or
non-positive limit) into one `ConfigError` that names the file, the field and what is allowed.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationError

from robot_app.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class FrozenModel(BaseModel):
    """Base of every config: immutable, unknown keys rejected, NaN/inf rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def _positive(value: float) -> float:
    # Fail closed: a zero, negative or non-finite limit is a config error, never "no limit".
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"must be a finite number > 0, got {value!r}")
    return value


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {value!r}")
    return value


PositiveFloat = Annotated[float, AfterValidator(_positive)]
FiniteFloat = Annotated[float, AfterValidator(_finite)]


def format_validation_error(error: ValidationError, source: str) -> str:
    """One readable message for all problems pydantic found, each with its dotted field path."""
    lines = [f"{source}: invalid configuration ({error.error_count()} problem(s)):"]
    for problem in error.errors():
        field = ".".join(str(part) for part in problem["loc"]) or "<top level>"
        message = problem["msg"].removeprefix("Value error, ")
        if problem["type"] == "extra_forbidden":
            message = "unknown field (check its spelling; see the example files for allowed fields)"
        elif problem["type"] == "missing":
            message = "required field is missing"
        given = problem.get("input")
        scalar = isinstance(given, (str, int, float, bool)) or given is None
        hidden = problem["type"] in ("missing", "extra_forbidden") or not scalar
        shown = "" if hidden else f" (given: {given!r:.80})"
        lines.append(f"  - {field}: {message}{shown}")
    return "\n".join(lines)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; raise ConfigError naming the file on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc}); fix the syntax at that line") from None


def validate_model(model: type[M], data: Any, source: str, **context: Any) -> M:
    """Validate `data` as `model`; raise ConfigError naming `source` and each bad field."""
    try:
        return model.model_validate(data, context=context or None)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def load_toml_model(model: type[M], path: str | Path, **context: Any) -> M:
    """Read and validate a TOML config file as `model`."""
    return validate_model(model, read_toml(path), str(path), **context)
