"""The rig configuration: a TOML file (`runtime/config/rig.example.toml`), command-line overrides on top.

Every setting has a default except the CAN bus, which must be given explicitly (or `--virtual`): python-can
would otherwise merge its own configuration files and environment variables silently, which a process that
drives an actuator must not do. The resolved settings are logged at start (`RigConfig.to_dict`).

A bad value is a one-line `profiles.UserError` naming the file and the key (`rig.toml: loop.rate_hz: ...`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from physics.errors import ConfigError, FileError, suggest_names
from profiles.files import read_regular_file

from .dbc import protocol_limits
from .safety import AxisLimits

EXAMPLE_CONFIG = Path(__file__).with_name("config") / "rig.example.toml"
MAX_CONFIG_BYTES = 64 * 1024
"""Largest rig file read (the example is about 4 KiB)."""
MAX_SPIN_FRACTION = 0.5
"""Most of the period the loop may busy-wait before a deadline: the rest is for the tick and the sleep."""


@dataclass(frozen=True)
class CanSettings:
    """The bus, passed to `can.Bus(interface=..., channel=..., bitrate=..., **options)` as given, nothing else."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    options: dict[str, object] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return bool(self.interface) and self.channel not in (None, "")


@dataclass(frozen=True)
class AxisConfig:
    """Limits of one axis of this rig; they win over any profile's."""

    max_force_N: float = 200.0
    max_stiffness_N_per_m: float = 6.0e4
    max_damping_Ns_per_m: float = 150.0
    slew_N_per_s: float = 1.0e5  # 100 N per 1 ms tick: a synchronizer's release comes through
    travel_m: float = 0.1
    max_velocity_m_s: float = 3.0  # feedback faster than this is implausible (at most what the protocol carries)

    def limits(self) -> AxisLimits:
        return AxisLimits(self.max_force_N, self.max_stiffness_N_per_m, self.max_damping_Ns_per_m, self.slew_N_per_s)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = 1000.0
    spin_s: float = 3e-4
    max_catchup_ticks: int = 4
    realtime_priority: int = 80
    lock_memory: bool = True
    warm_renderer: bool = True  # a discarded renderer tick in each spin, ending at the deadline
    cpu: str = "auto"  # "auto" (the highest CPU when there are several), "none", or a CPU index as text
    wakeup_latency_us: int = 0  # PM QoS request for every CPU while the loop runs; -1: idle states left alone
    status_period_s: float = 0.02

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def cpu_index(self, auto: int | None) -> int | None:
        if self.cpu == "none":
            return None
        if self.cpu == "auto":
            return auto
        return int(self.cpu)


@dataclass(frozen=True)
class SafetyConfig:
    feedback_timeout_s: float = 0.05
    crossfade_s: float = 0.2
    ramp_in_s: float = 0.5
    ramp_down_s: float = 0.3
    fault_ramp_s: float = 0.1
    setup_timeout_s: float = 5.0
    enable_timeout_s: float = 1.0
    implausible_count: int = 5  # this many implausible feedback samples within the window are a FAULT
    implausible_window_s: float = 0.1
    position_step_tolerance_m: float = 0.005  # position step vs the reported velocity (runtime.safety)


@dataclass(frozen=True)
class RigConfig:
    """Everything the loop process needs besides the profile. Picklable (sent to the spawned loop)."""

    can: CanSettings = field(default_factory=CanSettings)
    loop: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    shift: AxisConfig = field(default_factory=AxisConfig)
    select: AxisConfig = field(default_factory=AxisConfig)
    drive_mode: str = "impedance"
    source: str = "defaults"

    def axis_limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self.shift.limits(), self.select.limits()

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


# The virtual drive runs on the same (possibly shared) machine as the loop: its feedback can pause for as long as
# the machine stalls (tens of ms and more on a shared machine: docs/performance.md, "Runtime"), so without a rig
# file it gets a longer watchdog than a real drive's default.
VIRTUAL_FEEDBACK_TIMEOUT_S = 0.25
VIRTUAL_SETUP_TIMEOUT_S = 120.0
VIRTUAL_SAFETY = {
    "safety.feedback_timeout_s": VIRTUAL_FEEDBACK_TIMEOUT_S,
    "safety.setup_timeout_s": VIRTUAL_SETUP_TIMEOUT_S,
}
"""What `shiftfeel rig --virtual` without `--config` runs with (overrides for `load_config`) on a shared machine: a watchdog that rides out its stalls, and
time for the virtual actuator's process (started once the loop is up) to import and connect on a loaded machine
(tens of seconds: docs/performance.md, "Runtime")."""


# name: (type, lower, upper); bounds inclusive; None = unbounded
_NUM = {
    "loop.rate_hz": (float, 50.0, 10_000.0),
    "loop.spin_s": (float, 0.0, 0.002),
    "loop.max_catchup_ticks": (int, 1, 50),
    "loop.realtime_priority": (int, 0, 99),
    "loop.wakeup_latency_us": (int, -1, 1_000_000),
    "loop.status_period_s": (float, 0.001, 1.0),
    "safety.feedback_timeout_s": (float, 0.002, 1.0),
    "safety.crossfade_s": (float, 0.05, 2.0),
    "safety.ramp_in_s": (float, 0.0, 10.0),
    "safety.ramp_down_s": (float, 0.0, 10.0),
    "safety.fault_ramp_s": (float, 0.0, 1.0),
    "safety.setup_timeout_s": (float, 0.01, 120.0),
    "safety.enable_timeout_s": (float, 0.01, 10.0),
    "safety.implausible_count": (int, 1, 1000),
    "safety.implausible_window_s": (float, 0.001, 10.0),
    "safety.position_step_tolerance_m": (float, 1e-5, 0.1),
}
_PROTOCOL = protocol_limits()  # the axis limits stay within what a frame of runtime/actuator.dbc carries
for _axis in ("shift", "select"):
    _NUM.update(
        {
            f"{_axis}.max_force_N": (float, 0.0, _PROTOCOL.max_force_N),
            f"{_axis}.max_stiffness_N_per_m": (float, 0.0, _PROTOCOL.max_stiffness_N_per_m),
            f"{_axis}.max_damping_Ns_per_m": (float, 0.0, _PROTOCOL.max_damping_Ns_per_m),
            f"{_axis}.slew_N_per_s": (float, 1.0, 1.0e6),
            f"{_axis}.travel_m": (float, 0.001, 0.13),  # inside Feedback_*.Position: beyond the travel reads beyond
            f"{_axis}.max_velocity_m_s": (float, 0.01, _PROTOCOL.max_velocity_m_s),
        }
    )
_BOOL = {"loop.lock_memory", "loop.warm_renderer"}
_TEXT = {"loop.cpu", "drive_mode", "can.interface", "can.channel"}
_SECTIONS = ("can", "loop", "safety", "shift", "select")
_TOP = ("drive_mode",)


def _check(where: str, key: str, value: object) -> object:
    if key in _NUM:
        kind, lo, hi = _NUM[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: {key}: expected a number, got {_short(value)}")
        if isinstance(value, int) and not -(2**53) <= value <= 2**53:  # beyond a float's whole numbers
            raise ConfigError(f"{where}: {key}: value {_short(value)} is outside [{lo:g}, {hi:g}]")
        if kind is int and (not float(value).is_integer()):
            raise ConfigError(f"{where}: {key}: expected a whole number, got {_short(value)}")
        if not math.isfinite(value) or not lo <= value <= hi:
            raise ConfigError(f"{where}: {key}: value {_short(value)} is outside [{lo:g}, {hi:g}]")
        return kind(value)
    if key in _BOOL:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key}: expected true or false, got {_short(value)}")
        return value
    if key == "can.bitrate":
        if isinstance(value, bool) or not isinstance(value, int) or not 1_000 <= value <= 10_000_000:
            raise ConfigError(f"{where}: {key}: expected a bit rate in [1000, 10000000] bit/s, got {_short(value)}")
        return value
    if key in _TEXT:
        if isinstance(value, int) and not isinstance(value, bool) and key in ("loop.cpu", "can.channel"):
            value = str(value)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{where}: {key}: expected text, got {_short(value)}")
        if key == "drive_mode" and value not in ("impedance", "force"):
            raise ConfigError(f"{where}: {key}: {_short(value)} is not one of impedance, force")
        # isdecimal alone accepts other scripts' digits ("٣"), isdigit superscripts ("²"): ASCII digits only
        digits = value.isascii() and value.isdecimal()
        if key == "loop.cpu" and value not in ("auto", "none") and not (digits and int(value) < 1024):
            raise ConfigError(f"{where}: {key}: {_short(value)} is not auto, none or a CPU index")
        return value
    raise ConfigError(f"{where}: {_printable(key)}: unknown setting{_suggest(key)}")


def _short(value: object) -> str:
    """A value for a message: its repr (control characters escaped), at most 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _printable(text: str) -> str:
    """A name from the file for a message: control characters escaped, at most 80 characters."""
    text = repr(text)[1:-1]
    return text if len(text) <= 80 else text[:77] + "..."


def _suggest(key: str) -> str:
    return suggest_names(key, [*_NUM, *_BOOL, *_TEXT, "can.bitrate", "can.options"], n=2)


def _flatten(data: Mapping[str, object], where: str) -> dict[str, object]:
    flat: dict[str, object] = {}
    for top, value in data.items():
        if top in _TOP:
            flat[top] = value
        elif top in _SECTIONS:
            if not isinstance(value, Mapping):
                raise ConfigError(f"{where}: [{_printable(top)}]: expected a table")
            for key, item in value.items():
                if top == "can" and key == "options":
                    if not isinstance(item, Mapping):
                        raise ConfigError(f"{where}: can.options: expected a table of python-can bus arguments")
                    flat["can.options"] = dict(item)
                else:
                    flat[f"{top}.{key}"] = item
        else:
            raise ConfigError(
                f"{where}: {_printable(top)}: unknown section (allowed: {', '.join((*_SECTIONS, *_TOP))})"
            )
    return flat


def load_config(path: str | Path | None = None, overrides: Mapping[str, object] | None = None) -> RigConfig:
    """The rig configuration from the defaults, then the TOML file at `path`, then `overrides`
    (dotted keys such as `loop.rate_hz` or `can.channel`; None values are ignored)."""
    values: dict[str, object] = {}
    source = "defaults"
    if path is not None:
        p = Path(path)
        try:
            text = read_regular_file(p, MAX_CONFIG_BYTES, f"--config {path}").decode("utf-8")
        except FileError as e:
            raise ConfigError(str(e)) from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"--config {path}: not UTF-8 text (byte {e.start})") from None
        data = parse_toml(text, p.name)
        for key, value in _flatten(data, p.name).items():
            values[key] = value if key == "can.options" else _check(p.name, key, value)
        source = str(p)
    for key, value in (overrides or {}).items():
        if value is not None:
            values[key] = _check("command line", key, value)
    return _build(values, source)


def parse_toml(text: str, where: str) -> dict[str, object]:
    """TOML text to a table; any failure of the parser is one `ConfigError` line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML: {' '.join(str(e).split())}") from None
    except RecursionError:  # tomllib recurses once per level of nested arrays or inline tables
        raise ConfigError(f"{where}: not valid TOML: arrays or tables nested too deeply") from None
    except (ValueError, TypeError, OverflowError) as e:  # values tomllib itself cannot represent
        raise ConfigError(f"{where}: not valid TOML: {type(e).__name__}: {' '.join(str(e).split())[:200]}") from None


def _build(values: Mapping[str, object], source: str) -> RigConfig:
    def section(prefix: str) -> dict[str, object]:
        return {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith(prefix + ".") and k != "can.options"}

    can = CanSettings(options=dict(values.get("can.options", {})), **section("can"))  # type: ignore[arg-type]
    cfg = RigConfig(
        can=can,
        loop=LoopConfig(**section("loop")),  # type: ignore[arg-type]
        safety=SafetyConfig(**section("safety")),  # type: ignore[arg-type]
        shift=AxisConfig(**section("shift")),  # type: ignore[arg-type]
        select=AxisConfig(**section("select")),  # type: ignore[arg-type]
        drive_mode=str(values.get("drive_mode", "impedance")),
        source=source,
    )
    if cfg.safety.feedback_timeout_s < 2.0 / cfg.loop.rate_hz:
        raise ConfigError(
            f"{source}: safety.feedback_timeout_s: {cfg.safety.feedback_timeout_s:g} s is shorter than two ticks "
            f"at {cfg.loop.rate_hz:g} Hz"
        )
    _check_combinations(cfg, source)
    return cfg


def _check_combinations(cfg: RigConfig, source: str) -> None:
    """Settings each in range that cannot run together."""
    period = cfg.loop.period_s
    at = f"at {cfg.loop.rate_hz:g} Hz"
    if cfg.loop.spin_s > MAX_SPIN_FRACTION * period:
        raise ConfigError(
            f"{source}: loop.spin_s: {cfg.loop.spin_s:g} s is more than {MAX_SPIN_FRACTION:g} of the period "
            f"{period:g} s {at} (the loop would busy-wait through its ticks)"
        )
    if cfg.safety.enable_timeout_s < 2.0 * period:
        raise ConfigError(
            f"{source}: safety.enable_timeout_s: {cfg.safety.enable_timeout_s:g} s is shorter than two ticks {at}"
        )


def with_can(cfg: RigConfig, can: CanSettings) -> RigConfig:
    """The configuration with another bus (the virtual actuator's)."""
    return replace(cfg, can=can)
