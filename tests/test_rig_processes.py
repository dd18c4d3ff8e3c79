"""No process of the rig outlives its parent, and no shared-memory segment outlives its creator."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from runtime.rig_processes import exit_reason
from runtime.shm_segment import NAME_PREFIX, RigShm, remove_orphans

WAIT_S = 30.0
ROOT = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


PARENT = textwrap.dedent(
    """
    import subprocess, sys, time
    child = '''
    import os, signal, sys, time
    from runtime.rt_loop import die_with_parent
    die_with_parent(int(sys.argv[1]), signal.SIGKILL)
    print(os.getpid(), flush=True)
    time.sleep(120)
    '''
    import os
    subprocess.Popen([sys.executable, "-c", child, str(os.getpid())])
    time.sleep(120)
    """
)


def test_a_child_dies_with_its_parent_after_a_kill_9():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        child = int(parent.stdout.readline())  # printed once die_with_parent has armed it
        assert _alive(child)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while _alive(child):
            assert time.monotonic() < deadline, "the child outlived its parent"
            time.sleep(0.01)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(WAIT_S)


def test_die_with_parent_when_the_parent_is_already_gone():
    # the parent died before the child armed it: the child's parent is no longer the one it was given
    code = "import signal; from runtime.rt_loop import die_with_parent; die_with_parent(1 << 30, signal.SIGTERM)"
    proc = subprocess.run(
        [sys.executable, "-c", code + "; print('survived')"], capture_output=True, text=True, cwd=ROOT, timeout=WAIT_S
    )
    assert proc.returncode == -signal.SIGTERM and "survived" not in proc.stdout


def test_orphaned_segments_of_dead_creators_are_removed_at_the_next_start(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(WAIT_S)
    orphan = tmp_path / f"{NAME_PREFIX}{dead.pid}-0badc0de"
    live = tmp_path / f"{NAME_PREFIX}{os.getpid()}-12345678"
    other = tmp_path / "someone-else"
    for p in (orphan, live, other):
        p.write_bytes(b"x")
    assert remove_orphans(tmp_path) == [orphan.name]
    assert not orphan.exists() and live.exists() and other.exists()


def test_a_segment_is_named_after_its_creator_and_gone_after_close():
    shm = RigShm.create(telemetry_capacity=16)
    name = shm.name
    assert name.startswith(f"{NAME_PREFIX}{os.getpid()}-") and (Path("/dev/shm") / name).exists()
    shm.close()
    assert not (Path("/dev/shm") / name).exists()


def test_exit_reasons_in_words():
    assert exit_reason("socketcand hub", -9) == "the socketcand hub process died (killed by SIGKILL)"
    assert exit_reason("rig loop", 2) == "the rig loop process exited with code 2"
    assert exit_reason("virtual actuator", None) == "the virtual actuator process is gone"


ENDS = textwrap.dedent(
    """
    import atexit, sys
    from runtime.rig_processes import end_without_teardown
    def target(how):
        atexit.register(print, "teardown ran")  # the interpreter's teardown would print this
        print("target ran")
        if how == "exit 2":
            raise SystemExit(2)
        if how == "raise":
            raise ValueError("broken")
    end_without_teardown(target, sys.argv[1])
    print("after os._exit")
    """
)


def test_a_rig_child_ends_with_its_exit_code_and_its_output_without_the_interpreters_teardown():
    for how, code in (("return", 0), ("exit 2", 2), ("raise", 1)):
        proc = subprocess.run(
            [sys.executable, "-c", ENDS, how], capture_output=True, text=True, cwd=ROOT, timeout=WAIT_S
        )
        assert proc.returncode == code, (how, proc.stderr)
        assert proc.stdout == "target ran\n", (how, proc.stdout)  # flushed though stdout is a pipe
        assert ("ValueError: broken" in proc.stderr) == (how == "raise"), proc.stderr
