"""A virtual rig's companion processes: the socketcand hub that stands in for the CAN bus, and the virtual
actuator (the simulated drive with its scripted driver hand) on it.

`Rig` (`runtime.supervisor`) starts them around its loop process when it is virtual: the hub before the loop
(the loop's CAN settings point at it), the actuator's process beside the loop's (its imports overlap the loop's
start-up) and on its bus once the loop runs. Both are watched by the rig's
`ProcessWatch` (a death is a FAULT) and run on the CPUs the loop does not use, below its real-time priority.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from typing import Any

from profiles import Profile

from .config import CanSettings, RigConfig
from .rig_processes import ProcessWatch, companion_cpus, end_process, realtime_process, start_hub

log = logging.getLogger(__name__)

ACTUATOR_START_TIMEOUT_S = 20.0
VIRTUAL_CHANNEL = "can0"


@dataclass(frozen=True)
class VirtualOptions:
    """A virtual rig: the virtual actuator process with an optional scripted driver hand.

    - `driver`: gear sequence such as `N-1-2-3` (None: nobody touches the knob).
    - `driver_force_N`: force limit of the hand (None: the hand's default).
    - `human`: the hand varies force and timing (seeded by `seed`).
    - `command_timeout_s`: the simulated drive's command watchdog. A real drive uses 10-20 ms; the virtual
      one shares the machine with the loop, and a machine that stalls for 100 ms would trip a short one,
      so it defaults to 0.25 s.
    """

    driver: str | None = None
    driver_force_N: float | None = None
    human: bool = False
    seed: int = 0
    command_timeout_s: float = 0.25


class VirtualCompanions:
    """The hub and the virtual actuator of one virtual rig, started and stopped by its `Rig`.

    `processes` is the rig's death watch; `cfg` the rig's configuration (its loop's priority and CPU, its
    safety set-up time).
    """

    def __init__(self, options: VirtualOptions, ctx: BaseContext, processes: ProcessWatch, cfg: RigConfig):
        self.options = options
        self._ctx = ctx
        self._processes = processes
        self._cfg = cfg
        self.hub: BaseProcess | None = None
        self._hub_stop: Any = None
        self.hub_port = 0
        self.actuator: Any = None  # VirtualActuatorProcess

    def start_hub(self) -> CanSettings:
        """Start the hub; the CAN settings that join the loop to it."""
        self.hub, self._hub_stop, self.hub_port = start_hub(self._ctx)
        self._processes.watch("socketcand hub", self.hub)
        how = realtime_process(self.hub.pid, self._cfg.loop.realtime_priority - 1, companion_cpus(self._cfg))
        log.info("socketcand hub on 127.0.0.1:%d, %s", self.hub_port, how)
        return CanSettings("socketcand", VIRTUAL_CHANNEL, None, {"host": "127.0.0.1", "port": self.hub_port})

    def spawn_actuator(self, profile: Profile) -> None:
        """Spawn the virtual actuator's process for the gate of `profile`: it imports its modules (seconds) while
        the loop loads its renderers, and opens its bus at `start_actuator`."""
        from .driver_hand import DriverParams, gate_positions
        from .virtual_actuator import VirtualActuatorProcess
        from .virtual_drive import VirtualActuatorConfig

        v = self.options
        kw: dict[str, object] = {"human": v.human, "seed": v.seed}
        if v.driver_force_N is not None:
            kw["force_limit_N"] = v.driver_force_N
        va_cfg = VirtualActuatorConfig(
            connect_port=self.hub_port,
            channel=VIRTUAL_CHANNEL,
            driver_sequence=v.driver,
            driver=DriverParams(**kw),  # type: ignore[arg-type]
            gate=gate_positions(profile.gate),
            seed=v.seed,
            command_timeout_s=v.command_timeout_s,
        )
        self.actuator = VirtualActuatorProcess(va_cfg, self._ctx)
        self.actuator.spawn()

    def start_actuator(self, profile: Profile) -> None:
        """Start the virtual actuator on the hub (spawned by `spawn_actuator`, or now), its hand driving the gate
        of `profile`; returns once it runs."""
        if self.actuator is None:
            self.spawn_actuator(profile)
        # as long as the loop waits for its first feedback: a loaded machine takes 20 s and more to start it
        self.actuator.start(timeout_s=max(ACTUATOR_START_TIMEOUT_S, self._cfg.safety.setup_timeout_s))
        self._processes.watch("virtual actuator", self.actuator)
        log.info(
            "virtual actuator %s",
            realtime_process(self.actuator.pid, self._cfg.loop.realtime_priority - 2, companion_cpus(self._cfg)),
        )

    def restart_actuator(self, profile: Profile) -> None:
        """A new virtual actuator on the same hub (after `actuator.kill()`, for fault tests)."""
        if self.actuator is not None and self.actuator.is_alive():
            self.actuator.stop()
        self.actuator = None
        self._processes.forget("virtual actuator")
        self.start_actuator(profile)
        self._processes.revived()

    def actuator_snapshot(self) -> dict[str, object] | None:
        """The actuator's counters for the run's summary (None without a running actuator)."""
        if self.actuator is None:
            return None
        try:
            snap = self.actuator.snapshot()
        except RuntimeError:
            return None
        return {
            "shifts_completed": snap.shifts_completed,
            "steps_done": snap.steps_done,
            "driver_finished": snap.driver_finished,
            "stalls": snap.stalls,
            "lost_time_s": round(snap.lost_time_s, 4),
            "bad_frames": snap.bad_frames,
            "cpu_fraction": round(snap.cpu_s / max(snap.wall_s, 1e-9), 3),
            "drive_state": snap.drive_state.name,
            "fault_code": snap.fault_code.name,
        }

    def stop_actuator(self) -> None:
        if self.actuator is not None:
            self.actuator.stop()
            self.actuator = None

    def stop_hub(self) -> None:
        """Stop the hub within 5 s (it reads the end of file on its stop pipe and ends)."""
        if self.hub is not None and self.hub.pid is not None:
            self._hub_stop.close()
            end_process(self.hub, "socketcand hub", 5.0)
            self.hub = None
