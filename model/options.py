"""Job options and scan limits: the one definition the CLI, the HTTP API and the pipeline share.

Light on purpose (pydantic and the standard library; never torch, numpy or trimesh): the API process
imports it to check a request's ``options`` and its upload caps, the pipeline to parse the same options
into :class:`model.pipeline.RegistrationOptions`, the CLI for its choices and defaults, and
``jobstore.settings`` for the default caps. A rule written here holds everywhere; nowhere else
restates one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from model.errors import ScanError

REFINEMENTS = ("none", "chamfer", "detail")
UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
UNITS = ("auto", "m", "cm", "mm")
KINDS = ("auto", "full", "partial", "cluttered")
DEVICES = ("auto", "cpu", "cuda")
NFICP_STEPS_MAX = 200

#: What an unset option means: the engine runs with these, and ``result.json`` records them.
DEFAULTS: dict[str, Any] = {"refinement": "chamfer", "up": "+y", "units": "auto", "kind": "auto",
                            "device": "auto", "nficp_steps": 20}
#: Options the engine takes; ``device`` is not one of them: it says where a job runs (a worker's queue).
ENGINE_OPTIONS = ("refinement", "up", "units", "kind", "nficp_steps")


# ``units: "auto"``: the unit a scan is in, from its largest side in its own units. A person measures 0.3 to
# 2.5 m in any pose, a room scanned round them up to ~10 m, so a largest side up to 20 is metres (a person in cm
# measures 30 or more), up to 500 centimetres, beyond that millimetres (a capture app's mm export of a 1.8 m
# person measures 1,800; of a child crouching, 600 or more). A scan in metres stays in the m band, so a stated
# "m" and "auto" register it the same.
AUTO_UNIT_BANDS = ((20.0, "m"), (500.0, "cm"))


def units_for_extent(extent: float) -> str:
    """The unit ``units: "auto"`` takes for a scan whose largest bounding-box side is ``extent`` (its own
    units): ``"m"``, ``"cm"`` or ``"mm"`` (``AUTO_UNIT_BANDS``)."""
    for most, unit in AUTO_UNIT_BANDS:
        if extent <= most:
            return unit
    return "mm"


def canonical(value: Any) -> Any:
    """Option words compare case-insensitively, surrounding blanks ignored (``" CM "`` is ``"cm"``)."""
    return value.strip().lower() if isinstance(value, str) else value


def canonical_up(value: Any) -> Any:
    """``"Z"``, ``" z "``, ``"+z"`` -> ``"+z"``: a bare axis means its positive direction. Anything that is
    not a string is returned as is (the schema then refuses it)."""
    if not isinstance(value, str):
        return value
    key = canonical(value)
    return "+" + key if len(key) == 1 else key


class JobOptions(BaseModel):
    """Options of a job (the JSON form field ``options``). Unset fields take the engine's defaults
    (``model.options.DEFAULTS``); unknown fields are refused."""

    model_config = ConfigDict(extra="forbid")

    refinement: Literal["none", "chamfer", "detail"] | None = Field(
        None, description="none: body-model fit only; chamfer: Chamfer refinement; detail: +D displacements "
        "(default chamfer).")
    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] | None = Field(
        None, description="Scan up axis (default +y; case-insensitive, a bare axis such as 'z' means '+z').")
    units: Literal["auto", "m", "cm", "mm"] | None = Field(
        None, description="Units of the scan's coordinates; auto (the default): metres unless the scan's largest "
        "side is over 20 units (then cm), or over 500 (then mm): a person is 0.3 to 2.5 m (model.options.units_for_extent).")
    kind: Literal["auto", "full", "partial", "cluttered"] | None = Field(
        None, description="full scan, single-view partial scan, or scan with clutter/outliers; auto: full, or "
        "partial when the scan is seen from one side only (model.views; default auto).")
    device: Literal["auto", "cpu", "cuda"] | None = Field(
        None, description="Where the job runs: auto/cpu on the default queue's workers, cuda on the GPU "
        "queue's (refused with 422 device_unavailable when no GPU queue is configured).")
    nficp_steps: int | None = Field(None, ge=0, le=NFICP_STEPS_MAX,
                                    description="NF-ICP test-time steps per scan (default 20).")

    @field_validator("up", mode="before")
    @classmethod
    def _up(cls, v):
        return canonical_up(v)

    @field_validator("refinement", "units", "kind", "device", mode="before")
    @classmethod
    def _lower(cls, v):
        return canonical(v)

    def sent(self) -> dict:
        """The options the client set, canonicalised (what a job record shows)."""
        return self.model_dump(exclude_none=True)

    def resolved(self) -> dict:
        """Every option with its default filled in: what runs."""
        return {**DEFAULTS, **self.sent()}

    def engine_options(self) -> dict:
        """What the pipeline takes (``device`` left out: it routed the job)."""
        return {k: v for k, v in self.sent().items() if k in ENGINE_OPTIONS}


def bad_option(message: str) -> ScanError:
    return ScanError("bad_option", message, 422)


def parse_options(data: Mapping | None) -> JobOptions:
    """A mapping of options -> :class:`JobOptions`, or ``ScanError("bad_option")`` naming what is wrong.
    ``None`` values mean unset."""
    if data is None:
        return JobOptions()
    if not isinstance(data, Mapping):
        raise bad_option("options must be a JSON object")
    try:
        return JobOptions.model_validate({k: v for k, v in data.items() if v is not None})
    except ValidationError as e:
        msgs = []
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            msgs.append(f"{loc}: {err.get('msg')}"[:300])
        raise bad_option("; ".join(msgs)) from None


def split_options(data: Mapping | None) -> tuple[dict, dict]:
    """(public engine options, checked, canonical; everything else) of a pipeline options mapping.

    The pipeline also takes internal tuning fields (benchmarks and tests set them); those are not part of
    the job schema and pass through untouched for its own checks. ``device`` is dropped: it chose the
    worker, not a setting of the run."""
    data = {k: v for k, v in (data or {}).items() if v is not None}
    public = {k: data.pop(k) for k in list(data) if k in JobOptions.model_fields}
    return parse_options(public).engine_options(), data


# --------------------------------------------------------------------------------------------------
# limits

#: Bytes of one scan file (decimal: 200 MB), points of one scan, and the fewest points worth fitting.
MAX_UPLOAD_BYTES = 200_000_000
MAX_POINTS = 2_000_000
MIN_POINTS = 100
#: The environment variables (the service's settings) that set each limit, for processes that have no
#: Settings object (the pipeline run by a worker reads the same variables the API does).
LIMIT_ENV = {"max_bytes": "NFICP_MAX_UPLOAD_BYTES", "max_points": "NFICP_MAX_POINTS",
             "min_points": "NFICP_MIN_POINTS"}


@dataclass(frozen=True)
class ScanLimits:
    """The caps every scan is checked against, by the API at submit time and by the worker's loader."""

    max_bytes: int = MAX_UPLOAD_BYTES
    max_points: int = MAX_POINTS
    min_points: int = MIN_POINTS

    def caps(self) -> dict[str, int]:
        """Keyword arguments of ``model.scan_io.load_scan`` / ``check_scan_file``."""
        return {"max_bytes": int(self.max_bytes), "max_points": int(self.max_points),
                "min_points": int(self.min_points)}

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "ScanLimits":
        env = os.environ if environ is None else environ
        values = {}
        for name, var in LIMIT_ENV.items():
            raw = env.get(var)
            if raw is not None and raw.strip():
                try:
                    values[name] = int(raw)
                except ValueError:
                    raise ValueError(f"{var} must be an integer, got {raw!r}") from None
        return cls(**values)
