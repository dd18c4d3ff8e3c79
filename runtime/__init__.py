"""The edge runtime: renders a profile on a two-axis force-feedback rig at 1 kHz.

The rig's loop process runs the renderer and the safety layer (`OutputStage`) at a fixed rate under the state
machine (`StateMachine`), speaks the actuator protocol of `runtime/actuator.dbc` over CAN (`ActuatorLink`,
`ActuatorCodec`), and is configured by a TOML file (`load_config`). A virtual actuator (`VirtualActuatorProcess`:
the simulated drive and a scripted driver hand on a socketcand hub) stands in for the hardware. The Zenoh side
(`RigNode`) takes profiles and parameter changes from the author side and publishes status and telemetry;
the two sides share only `profiles.wire`. `shiftfeel rig` is `runtime.rig_cli`.

The names below load on first use, so importing the package costs nothing (no JAX, no python-can, no Zenoh).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ActuatorCodec": "runtime.can_codec",
    "DriveFault": "runtime.can_codec",
    "DriveMode": "runtime.can_codec",
    "ActuatorLink": "runtime.can_link",
    "CanRecorder": "runtime.can_link",
    "open_bus": "runtime.can_link",
    "RigConfig": "runtime.config",
    "load_config": "runtime.config",
    "ProtocolLimits": "runtime.dbc",
    "protocol_limits": "runtime.dbc",
    "AxisPlant": "runtime.drive_plant",
    "DriverParams": "runtime.driver_hand",
    "AxisCommand": "runtime.interfaces",
    "DriveStatus": "runtime.interfaces",
    "Feedback": "runtime.interfaces",
    "loop_main": "runtime.loop_process",
    "LoopOptions": "runtime.rig_loop",
    "RigLoop": "runtime.rig_loop",
    "AxisLimits": "runtime.safety",
    "OutputStage": "runtime.safety",
    "TELEMETRY_COLUMNS": "runtime.shm",
    "RigShm": "runtime.shm_segment",
    "SignalRecorder": "runtime.signal_recording",
    "SocketcandHub": "runtime.socketcand_hub",
    "FaultCode": "runtime.states",
    "StateMachine": "runtime.states",
    "Rig": "runtime.supervisor",
    "VirtualOptions": "runtime.virtual_rig",
    "VirtualActuatorProcess": "runtime.virtual_actuator",
    "VirtualActuatorConfig": "runtime.virtual_drive",
    "RigNode": "runtime.zenoh_rig",
}
"""Public name -> the module that defines it."""

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'runtime' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
