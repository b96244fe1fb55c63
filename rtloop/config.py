"""Rig files: the pydantic models of a rig file's sections, loading, ``--set`` overrides, error lines.

A rig file is TOML with the sections ``loop``, ``driver``, ``controller``, ``reference``, ``safety``,
``telemetry`` and ``plant`` (the last for the simulated backend and for emulated hardware back-ends).
Every key carries its unit (``period_s``, ``u_max_v``, ``slew_v_per_s``). Unknown keys are errors.
The ``driver`` section is validated by the model of the driver kind it names (``drivers.registry``), so a
third-party driver brings its own settings.

Every failure to load is a :class:`rtloop.errors.BadInputError` whose message is one line naming the
file, the field and what was expected.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.base import DriverSettings
from drivers.registry import UnknownDriverKind, available_kinds, driver_class
from rtloop.errors import BadInputError, validation_error
from rtloop.signals.config import KINDS as WAVEFORM_KINDS
from rtloop.signals.config import ReferenceSpec, SineUm
from sim_backends.config import HYSTERESIS_KINDS, PlantConfig


class Section(BaseModel):
    """Base of every rig-file section: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, defer_build=True)


# --------------------------------------------------------------------------------------------- loop
class LoopConfig(Section):
    """The fixed-rate loop: period, duration, clock, overruns, real-time settings, live status."""

    period_s: float = Field(1e-3, gt=0.0, le=1.0, description="sample period T (s)")
    duration_s: float | None = Field(
        None,
        ge=0.0,
        description="run length (s); 0 or none runs until stopped (stop command, SIGINT/SIGTERM)",
    )
    clock: Literal["realtime", "virtual"] = Field(
        "realtime", description="realtime: monotonic clock; virtual: jumps to each deadline (tests)"
    )
    spin_s: float = Field(2e-4, ge=0.0, description="the last part of each period is spun, not slept (s)")
    min_sleep_s: float = Field(
        1e-5,
        ge=0.0,
        le=0.1,
        description="every tick really sleeps at least this long, even when late, so a SCHED_FIFO loop "
        "never starves the kernel (s)",
    )
    overrun_policy: Literal["skip", "catch_up"] = Field(
        "skip", description="skip: next deadline after now; catch_up: run the missed ticks at once"
    )
    max_consecutive_overruns: int = Field(
        20, ge=0, description="fault after this many overruns in a row; 0 never faults"
    )
    sched_fifo_priority: int = Field(0, ge=0, le=99, description="SCHED_FIFO priority; 0 leaves the policy")
    cpu_affinity: list[int] = Field(default_factory=list, description="CPUs to pin the loop thread to")
    mlockall: bool = Field(False, description="lock all pages in memory for the run")
    gc_freeze: bool = Field(True, description="hold the garbage collector off during the run")
    status_interval_s: float = Field(1.0, gt=0.0, description="live status period (s)")
    status_file: str | None = Field(None, description="JSON status file, mode 0600; none: no file")
    tick: Literal["auto", "python"] = Field(
        "auto",
        description="auto: the compiled tick where the driver, controller and reference have one "
        "(rtloop.runtime.compiled), else the Python loop; python: always the Python loop",
    )

    @model_validator(mode="after")
    def _spin_within_period(self) -> LoopConfig:
        if self.spin_s > self.period_s:
            raise ValueError(f"spin_s ({self.spin_s}) must not exceed period_s ({self.period_s})")
        return self


# --------------------------------------------------------------------------------------------- safety
class SafetyConfig(Section):
    """The safety supervisor between controller and driver."""

    u_min_v: float = Field(0.0, description="lowest voltage the rig may see (V)")
    u_max_v: float = Field(100.0, description="highest voltage the rig may see (V)")
    slew_v_per_s: float = Field(2.0e5, gt=0.0, description="largest voltage rate (V/s)")
    safe_v: float = Field(0.0, description="voltage a fault ramps to (V)")
    ramp_s: float = Field(0.05, ge=0.0, description="time to ramp to safe_v on a fault or stop (s)")
    x_min_um: float = Field(-math.inf, description="displacement envelope, low end (µm)")
    x_max_um: float = Field(math.inf, description="displacement envelope, high end (µm)")
    stale_ticks: int = Field(
        50, ge=0, description="fault after this many samples in a row flagged stale; 0 never"
    )
    stuck_ticks: int = Field(
        200, ge=0, description="fault when x is bit-identical this many ticks while u moves; 0 never"
    )
    stuck_min_du_v: float = Field(
        1.0, ge=0.0, description="voltage change over the stuck window that makes a frozen x suspicious (V)"
    )
    max_driver_timeouts: int = Field(
        3, ge=1, description="fault after this many lost samples in a row (timeouts or garbled replies)"
    )

    @model_validator(mode="after")
    def _ranges(self) -> SafetyConfig:
        if not self.u_max_v > self.u_min_v:
            raise ValueError(f"u_max_v ({self.u_max_v}) must be greater than u_min_v ({self.u_min_v})")
        if not self.u_min_v <= self.safe_v <= self.u_max_v:
            raise ValueError(f"safe_v ({self.safe_v}) must lie in [u_min_v, u_max_v]")
        if not self.x_max_um > self.x_min_um:
            raise ValueError("x_max_um must be greater than x_min_um")
        return self


# --------------------------------------------------------------------------------------------- telemetry
class TelemetryConfig(Section):
    """Recording of every tick."""

    record: str | None = Field(
        None, description="native recording path (relative to the rig file); none records nothing"
    )
    block_s: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        description="one recorded block spans this long (s); a kill -9 loses at most one",
    )
    ring_blocks: int = Field(
        32, ge=2, description="blocks the ring holds; a writer this far behind drops ticks and faults the run"
    )


# --------------------------------------------------------------------------------------------- control
class ControlConfig(Section):
    """The control endpoint of a running daemon (``rtloop ctl``, ``rtloop watch``, the dashboard)."""

    endpoint: str = Field(
        "unix",
        description="unix (the default socket, named after the rig), unix:PATH, tcp://HOST:PORT (needs "
        "token_file) or off",
    )
    token_file: str | None = Field(
        None, description="TCP only: a file of mode 0600 whose content clients must send first"
    )
    blend_s: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        description="a live reference change or controller switch fades in over this (s)",
    )


# --------------------------------------------------------------------------------------------- controller
class ReferenceModelConfig(Section):
    """The MRAC's reference model: (35) by default, any stable strictly proper transfer function of
    relative degree ≥ 2, or ``trajectory`` (x_m is the reference itself)."""

    kind: Literal["transfer_function", "trajectory"] = "transfer_function"
    num: list[float] = Field(default_factory=lambda: [3040.0], description="numerator of G(s)")
    den: list[float] = Field(default_factory=lambda: [1.0, 28.0, 3040.0], description="denominator of G(s)")

    @model_validator(mode="after")
    def _proper(self) -> ReferenceModelConfig:
        if self.kind == "transfer_function":
            from rtloop.control.reference import check_transfer_function

            check_transfer_function(self.num, self.den)  # raises ValueError with the reason
        return self


class ControllerConfig(Section):
    """Which controller runs at each tick and its parameters (see ``rtloop.control``)."""

    kind: Literal["mrac", "feedforward", "pid"] = Field("mrac", description="the Controller behind the seam")
    model: str | None = Field(None, description="hysteresis model JSON (relative to the rig file)")
    preset: Literal["quasistatic", "stage", "paper"] = Field(
        "quasistatic", description="design model of the MRAC law (see rtloop.control.mrac)"
    )
    k: float = Field(21.0, gt=0.0, description="backstepping gain k (1/s), the paper's 21")
    s: float = Field(2.8, gt=0.0, description="backstepping gain s (1/s), the paper's 2.8")
    k_s_n_per_um: float = Field(60.0, gt=0.0, description="stack stiffness k_s (N/µm), the paper's 60")
    mass_kg: float = Field(0.06, gt=0.0, description="equivalent mass m (kg) of the stage preset and (17)")
    damping_n_s_per_um: float = Field(0.0, ge=0.0, description="damping c (N·s/µm) of the stage preset")
    lag_s: float = Field(
        0.0,
        ge=-1e-3,
        le=1e-2,
        description="lead added to the model's input delay and the half-period hold (s); negative shortens "
        "it (the whole lead stays >= 0)",
    )
    lead: bool = Field(
        True, description="lead the target by the rig's delay; off for references with jumps (steps)"
    )
    inverse_rate: Literal["planned", "output"] = Field(
        "planned", description="rate of the inverse's weights: of the planned voltage, or of the output"
    )
    xdot_tau_s: float = Field(2e-4, ge=0.0, description="low-pass of the dx/dt estimate (s)")
    delay_compensation: Literal["none", "smith"] = Field(
        "none",
        description="quasistatic preset: the integrators take the error predicted without the loop's delay "
        "(the model's input delay + half a period + lag_s), a Smith predictor; not in the paper",
    )
    delay_lag_s: float = Field(
        0.0,
        ge=-1e-3,
        le=1e-2,
        description="delay compensation: added to the model's input delay and the half-period hold (s)",
    )
    delay_filter_s: float = Field(
        0.0, ge=0.0, le=1e-3, description="delay compensation: low-pass of the error in its lead (s)"
    )
    delay_filter_taps: int = Field(
        1,
        ge=1,
        le=2,
        description="delay compensation: 2 also averages the error in its lead over two ticks (a zero at "
        "the Nyquist frequency, where a resonance near half the loop rate aliases); 1: no average",
    )
    load_compensation: Literal["auto", "compliance", "none"] = Field(
        "auto", description="add F/k_s to H: auto = when the model has no load branch"
    )
    repetitive: Literal["off", "reference"] = Field(
        "off",
        description="quasistatic preset: a correction of the tracked reference, learnt over the periods of "
        "a periodic reference (sine, triangle): the error the model leaves at its harmonics; not in the "
        "paper",
    )
    repetitive_gain: float = Field(
        0.5, gt=0.0, le=1.0, description="repetitive correction: the share of a period's error it learns"
    )
    repetitive_max_um: float = Field(
        5.0, gt=0.0, le=100.0, description="repetitive correction: the bound of its output (µm)"
    )
    reference_model: ReferenceModelConfig = Field(default_factory=ReferenceModelConfig)
    kp_v_per_um: float = Field(0.0, description="PID proportional gain (V/µm)")
    ki_v_per_um_s: float = Field(0.0, description="PID integral gain (V/(µm·s))")
    kd_v_s_per_um: float = Field(0.0, description="PID derivative gain (V·s/µm)")
    d_filter_s: float = Field(1e-4, ge=0.0, description="PID derivative low-pass (s)")
    bias_v: float = Field(0.0, description="PID output bias (V)")

    @model_validator(mode="after")
    def _delay_compensation(self) -> ControllerConfig:
        if self.delay_compensation != "none" and self.preset != "quasistatic":
            raise ValueError(
                f"delay_compensation = {self.delay_compensation!r} needs preset = 'quasistatic' (the law "
                f"that integrates the error), not {self.preset!r}"
            )
        if self.repetitive != "off" and self.preset != "quasistatic":
            raise ValueError(
                f"repetitive = {self.repetitive!r} needs preset = 'quasistatic', not {self.preset!r}"
            )
        return self


# --------------------------------------------------------------------------------------------- driver
class DriverSection(Section):
    """``[driver]``: ``kind`` names the driver; every other key belongs to that driver's Settings."""

    model_config = ConfigDict(extra="allow", defer_build=True)
    kind: str = "sim"


class RigConfig(Section):
    """A whole rig file."""

    name: str = Field("", description="free text naming the rig")
    loop: LoopConfig = Field(default_factory=LoopConfig)
    driver: DriverSection = Field(default_factory=DriverSection)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    reference: ReferenceSpec = Field(default_factory=SineUm)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    plant: PlantConfig = Field(default_factory=PlantConfig)


class Rig:
    """A loaded rig file: the validated sections, the driver's own settings, where the file lives."""

    def __init__(
        self, config: RigConfig, driver_settings: DriverSettings, path: Path | None, raw: dict[str, Any]
    ):
        self.config = config
        self.driver_settings = driver_settings
        self.path = path
        self.raw = raw  # the merged TOML tree (after --set), recorded in a recording's header
        self.base_dir = path.parent if path is not None else Path.cwd()

    def resolve(self, relative: str) -> Path:
        """A path named in the rig file, relative to the rig file's folder."""
        return resolve_path(self.base_dir, relative)


EMBEDDED_RIGS = ("sim.toml", "paper.toml", "rig-pci1716.toml", "rig-gcs.toml", "rig-can.toml")
"""The rig files that ship inside the package (``rtloop/rigs``), with the default rig's model and the DBC
file; ``configs/`` in the repository holds the same files for people to start their own rigs from."""


def embedded_rig(name: str = "sim.toml") -> Path:
    """The path of a rig file shipped inside the package (default: the embedded default rig)."""
    from importlib.resources import files

    # a wheel installs rtloop as plain files, so the resource is a real path the rig's relative paths
    # (its model file, its DBC file) resolve against
    path = Path(str(files("rtloop") / "rigs" / name))
    if not path.is_file():
        raise BadInputError(name, None, f"no such embedded rig (expected one of {', '.join(EMBEDDED_RIGS)})")
    return path


def resolve_path(base_dir: Path, name: str) -> Path:
    """``name`` if absolute, else relative to ``base_dir``."""
    p = Path(name).expanduser()
    return p if p.is_absolute() else base_dir / p


# --------------------------------------------------------------------------------------------- loading
def parse_override(item: str) -> tuple[list[str], Any]:
    """``section.key=value`` → (["section", "key"], value); the value is read as a TOML literal
    (numbers, booleans, strings in quotes, arrays), and as a bare string when it is not one."""
    if "=" not in item:
        raise BadInputError("--set", item, "expected section.key=value")
    key, _, text = item.partition("=")
    path = [p.strip() for p in key.strip().split(".")]
    if not path or any(not p for p in path):
        raise BadInputError("--set", item, "expected section.key=value with a dotted key")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return path, value


def apply_overrides(tree: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``tree`` with each ``section.key=value`` of ``overrides`` set (sections created as needed)."""
    for item in overrides:
        path, value = parse_override(item)
        node = tree
        for part in path[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
                node[part] = child
            node = child
        node[path[-1]] = value
    return tree


def format_validation_error(source: str, err: ValidationError, prefix: str = "") -> BadInputError:
    """The first error of ``err`` in a rig file as one line (see :func:`rtloop.errors.validation_error`)."""
    return validation_error(
        source, err, prefix, tags=UNION_TAGS, missing_tag=f"one of {', '.join(WAVEFORM_KINDS)}"
    )


UNION_TAGS = frozenset(WAVEFORM_KINDS) | frozenset(HYSTERESIS_KINDS)
"""Tags of the discriminated unions of a rig file (waveform kinds, hysteresis kinds)."""


def load_rig(
    path: str | Path | None,
    overrides: list[str] | None = None,
    replace: dict[str, Any] | None = None,
) -> Rig:
    """Read, merge ``--set`` overrides into, and validate a rig file (``None``: all defaults).

    ``replace``: whole sections (top-level keys) that replace the file's before the overrides apply, for
    callers that swap a section of another kind in (tune's step reference).
    """
    overrides = overrides or []
    source = str(path) if path is not None else "<defaults>"
    tree: dict[str, Any] = {}
    p: Path | None = None
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise BadInputError(source, None, "no such rig file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise BadInputError(source, None, f"cannot read the rig file ({exc})") from None
        try:
            tree = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise BadInputError(source, None, f"TOML syntax error: {exc}") from None
    if replace:
        tree.update(replace)
    tree = apply_overrides(tree, overrides)
    try:
        config = RigConfig.model_validate(tree)
    except ValidationError as exc:
        raise format_validation_error(source, exc) from None
    driver_raw = dict(config.driver.model_extra or {})
    try:
        cls = driver_class(config.driver.kind)
    except UnknownDriverKind:
        raise BadInputError(
            source,
            "driver.kind",
            f"expected one of {', '.join(available_kinds())}, got {config.driver.kind!r}",
        ) from None
    try:
        settings = cls.Settings.model_validate(driver_raw)
    except ValidationError as exc:
        raise format_validation_error(source, exc, prefix="driver") from None
    return Rig(config, settings, p, tree)


def rig_schema() -> dict[str, Any]:
    """The JSON schema of a rig file, with the ``driver`` section as one alternative per built-in kind."""
    schema = RigConfig.model_json_schema()
    alternatives = []
    for kind in available_kinds():
        try:
            cls = driver_class(kind)
        except Exception:  # a kind whose module cannot import here still has a name
            continue
        sub = cls.Settings.model_json_schema()
        sub.setdefault("properties", {})["kind"] = {"const": kind}
        sub.setdefault("required", []).append("kind")
        sub["title"] = f"driver kind {kind!r}"
        alternatives.append(sub)
    if alternatives:
        schema.setdefault("properties", {})["driver"] = {"anyOf": alternatives}
    return json.loads(json.dumps(schema, default=str))
