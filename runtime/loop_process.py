"""The 1 kHz loop process's entry: `loop_main` is the target of a `multiprocessing` spawn.

At start-up (not real-time) it compiles the renderer of every kind, opens the CAN bus with the explicit
settings, takes the first profile from the mailbox and writes its start-up information; then it freezes the
garbage collector, applies the real-time settings that the system permits and runs `RigLoop` on the
absolute-deadline scheduler until TERMINATION ends. No other thread runs in this process (one busy Python
thread makes a 1 kHz loop run ms late: the GIL). Start-up failures are published as `exit_text`.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from typing import Any

from physics.errors import UserError
from runtime.can_link import ActuatorLink, open_bus

from .config import RigConfig
from .loop_commands import NanInjector, refusal
from .rig_loop import LoopOptions, RigLoop
from .rt_loop import GcControl, apply_realtime, auto_cpu, die_with_parent, pin_process
from .shm import STATUS_INT_INDEX
from .shm_blocks import StatusWriter
from .shm_segment import RigShm


def loop_main(shm_name: str, cfg: RigConfig, options: LoopOptions) -> None:
    """Target of the loop process (spawn). Start-up failures are published as `exit_text` with exit code 2."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor coordinates the stop
    if options.parent_pid:
        die_with_parent(options.parent_pid, signal.SIGTERM)  # TERMINATION (SIGTERM's handler) with the supervisor
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s rig-loop %(name)s: %(message)s")
    logging.getLogger("runtime").setLevel(options.log_level)  # ours (the resolved CAN settings); not JAX's
    shm = RigShm.attach(shm_name)
    status = shm.status_writer()
    status.ints[STATUS_INT_INDEX["pid"]] = os.getpid()
    status.publish()
    loop: RigLoop | None = None
    try:
        loop = _start(shm, cfg, options, status)
        if loop is None:
            raise SystemExit(2)

        def on_term(signum: int, frame: object) -> None:
            loop.stop_requested = "SIGTERM"

        signal.signal(signal.SIGTERM, on_term)
        loop.run()
    finally:
        if loop is not None:
            loop.finished = True
            loop.link.close()
            loop.bus.shutdown()
            loop.publish_status(time.perf_counter(), final=True)
            GcControl.restore()
        shm.close()


def _fail(status: StatusWriter, text: str) -> None:
    status.ints[STATUS_INT_INDEX["finished"]] = 1
    status.set_text("exit_text", text)
    status.publish()


def _start(shm: RigShm, cfg: RigConfig, options: LoopOptions, status: StatusWriter) -> RigLoop | None:
    # on the loop's CPU before JAX creates its runtime, which sizes its thread pool to the CPUs allowed then
    cpu = cfg.loop.cpu_index(auto_cpu())
    pin_process(cpu)
    import jax

    from physics.render import compile_renderer  # JAX: only in this process

    # run each renderer tick inline on this (real-time) thread instead of handing it to a worker thread and
    # waiting for it: two thread switches less per tick, and no worker at another priority in between
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    compile_s: dict[str, float] = {}
    renderers: dict[str, Any] = {}
    for kind in options.kinds:
        t0 = time.perf_counter()
        r = compile_renderer(kind)
        renderers[kind] = NanInjector(r) if options.test_hooks else r
        compile_s[kind] = round(time.perf_counter() - t0, 3)
    got = shm.mailbox.take(0)
    if got is None:
        _fail(status, "no profile in the mailbox at start-up")
        return None
    reason = refusal(renderers, got[1])
    if reason:
        _fail(status, f"first profile refused: {reason}")
        return None
    can = cfg.can
    try:
        bus = open_bus(can.interface, can.channel, can.bitrate, **can.options)
    except UserError as e:
        _fail(status, str(e))
        return None
    try:
        link = ActuatorLink(bus, log_path=options.can_log)
    except UserError as e:
        bus.shutdown()
        _fail(status, str(e))
        return None
    loop = RigLoop(cfg, shm, bus, link, renderers, got, options)
    realtime = apply_realtime(
        cfg.loop.realtime_priority,
        cfg.loop.lock_memory,
        cpu,
        all_threads=True,
        wakeup_latency_us=cfg.loop.wakeup_latency_us,
    )
    shm.write_info(
        {
            "pid": os.getpid(),
            "signal_columns": list(loop.signal_columns),
            "signal_names": {k: list(r.signal_names) for k, r in renderers.items()},
            "renderers": {
                k: {
                    "param_size": r.param_size,
                    "state_size": r.state_size,
                    "tick_s": r.tick_s,
                    "compile_s": compile_s[k],
                }
                for k, r in renderers.items()
            },
            "realtime": realtime.as_dict(),
            "config": cfg.to_dict(),
            "test_hooks": options.test_hooks,
        }
    )
    loop.gc.freeze()
    loop.publish_status(time.perf_counter())
    return loop
