"""Shared-memory records: rings detect overwritten records, seqlocks never hand out torn ones, clean unlink."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import pytest

from runtime.shm import (
    CMD_ESTOP,
    CMD_FAULT_RESET,
    MAX_PARAMS,
    STATUS_INTS,
    TELEMETRY_WIDTH,
)
from runtime.shm_blocks import MailboxMessage, event_dict
from runtime.shm_segment import RigShm


@pytest.fixture
def shm():
    with RigShm.create(telemetry_capacity=64, command_capacity=8, event_capacity=16) as s:
        yield s


def _telemetry(shm: RigShm, value: float) -> None:
    n, i = shm.telemetry.slot_for_write()
    shm.telemetry.slots["data"][i] = value
    shm.telemetry.commit(n, i)


def test_ring_reads_in_order_and_counts_overwritten_records(shm):
    ring = shm.telemetry
    recs, cursor, lost = ring.read(0)
    assert len(recs) == 0 and cursor == 0 and lost == 0
    for k in range(10):
        _telemetry(shm, k)
    recs, cursor, lost = ring.read(0)
    assert list(recs["seq"]) == list(range(10)) and cursor == 10 and lost == 0
    assert np.all(recs["data"][:, 0] == np.arange(10))
    for k in range(10, 110):  # 100 more into a ring of 64: 36 of them are gone before we read
        _telemetry(shm, k)
    recs, cursor, lost = ring.read(cursor)
    assert lost == 36 and cursor == 110
    assert list(recs["seq"]) == list(range(46, 110))
    assert np.all(recs["data"][:, -1] == recs["seq"])
    recs, cursor2, lost = ring.read(cursor, max_records=5)
    assert len(recs) == 0 and cursor2 == cursor and lost == 0


def test_ring_max_records_pages_through(shm):
    for k in range(30):
        _telemetry(shm, k)
    cursor, seen = 0, []
    while True:
        recs, cursor, lost = shm.telemetry.read(cursor, max_records=7)
        assert lost == 0
        if len(recs) == 0:
            break
        seen += list(recs["seq"])
    assert seen == list(range(30))


def test_ring_drops_a_slot_being_written(shm):
    for k in range(64):
        _telemetry(shm, k)
    n, i = shm.telemetry.slot_for_write()  # writer now overwrites the oldest slot (seq 0), not committed
    recs, cursor, lost = shm.telemetry.read(0)
    assert lost == 1 and recs["seq"][0] == 1 and cursor == 64
    shm.telemetry.commit(n, i)


def test_mailbox_round_trip_and_latest_value(shm):
    box = shm.mailbox
    assert box.take(box.seq) is None
    params = np.linspace(0, 1, 100)
    shm.post(MailboxMessage(7, "behavioural", params, 150.0, 4e4, 0.25, "ab" * 32, "fwd-midsize"))
    seq, msg = box.take(0)
    assert msg.request_id == 7 and msg.kind == "behavioural" and msg.profile_id == "fwd-midsize"
    assert np.array_equal(msg.params, params) and msg.content_hash == "ab" * 32
    assert (msg.max_force_N, msg.max_stiffness_N_per_m, msg.crossfade_s) == (150.0, 4e4, 0.25)
    assert box.take(seq) is None  # nothing new
    shm.post(MailboxMessage(8, "physical", params[:3], 1.0, 1.0, 0.1, "h", "a"))
    shm.post(MailboxMessage(9, "physical", params[:4], 1.0, 1.0, 0.1, "h", "b"))
    seq, msg = box.take(seq)
    assert msg.request_id == 9 and len(msg.params) == 4  # the latest value wins
    with pytest.raises(ValueError, match="exceeds"):
        shm.post(MailboxMessage(10, "physical", np.zeros(MAX_PARAMS + 1), 1.0, 1.0, 0.1, "h", "a"))


def test_seqlock_write_in_progress_is_not_read(shm):
    block = shm.mailbox._block
    shm.post(MailboxMessage(1, "physical", np.ones(3), 1.0, 1.0, 0.1, "h", "a"))
    seq = block.seq
    block._seq[0] = seq + 1  # a writer is in the middle of a write
    assert shm.mailbox.take(0) is None
    assert block.read(tries=3) is None
    block._seq[0] = seq + 2
    assert shm.mailbox.take(0) is not None


def test_status_info_commands_events(shm):
    assert shm.read_info() is None
    shm.write_info({"signal_names": ["a", "b"], "pid": 1})
    assert shm.read_info() == {"signal_names": ["a", "b"], "pid": 1}
    w = shm.status_writer()
    w.ints[STATUS_INTS.index("ticks")] = 1234
    w.ints[STATUS_INTS.index("state")] = 3
    w.floats[0] = 1.5
    w.set_text("fault_text", "feedback stale for 51 ms")
    w.publish()
    st = shm.read_status()
    assert st["ticks"] == 1234 and st["state_name"] == "FAULT" and st["time_s"] == 1.5
    assert st["fault_text"] == "feedback stale for 51 ms"
    shm.send_command(CMD_ESTOP, text="button")
    shm.send_command(CMD_FAULT_RESET)
    cmds, cursor, lost = shm.commands.read(0)
    assert [int(c) for c in cmds["code"]] == [CMD_ESTOP, CMD_FAULT_RESET] and lost == 0
    assert cmds["text"][0] == b"button"
    ev = shm.new_event_record()
    ev["t_s"], ev["code"], ev["a"], ev["b"], ev["text"] = 2.0, 1, 0, 1, b"feedback"
    shm.events.write(ev)
    recs, _, _ = shm.events.read(0)
    assert event_dict(recs[0]) == {"t_s": 2.0, "event": "state", "a": 0, "b": 1, "text": "feedback"}


def test_attach_and_clean_unlink():
    created = RigShm.create(telemetry_capacity=16)
    name = created.name
    other = RigShm.attach(name)
    _telemetry(created, 5.0)
    recs, _, _ = other.telemetry.read(0)
    assert recs["data"][0, 0] == 5.0
    other.close()
    created.close()
    with pytest.raises(FileNotFoundError):
        RigShm.attach(name)


def _writer(name: str, n: int, ready, go) -> None:
    shm = RigShm.attach(name)
    ready.set()
    go.wait(10)
    row = np.zeros(TELEMETRY_WIDTH)
    for k in range(n):
        row[:] = k
        seq, i = shm.telemetry.slot_for_write()
        shm.telemetry.slots["data"][i] = row
        shm.telemetry.commit(seq, i)
        if k % 50 == 0:
            shm.post(MailboxMessage(k, "physical", np.full(2000, float(k)), k, k, k, str(k), str(k)))
    shm.close()


def test_concurrent_writer_process_never_yields_torn_records():
    n = 20_000
    ctx = mp.get_context("spawn")
    with RigShm.create(telemetry_capacity=256) as shm:
        ready, go = ctx.Event(), ctx.Event()
        p = ctx.Process(target=_writer, args=(shm.name, n, ready, go))
        p.start()
        assert ready.wait(30)
        go.set()
        cursor, received, lost_total, mail_seq, mails = 0, 0, 0, 0, 0
        deadline = time.monotonic() + 60
        while cursor < n and time.monotonic() < deadline:
            recs, cursor, lost = shm.telemetry.read(cursor)
            lost_total += lost
            received += len(recs)
            # every record is whole: all its columns hold its own sequence number
            assert np.all(recs["data"] == recs["seq"][:, None].astype(float))
            got = shm.mailbox.take(mail_seq)
            if got is not None:
                mail_seq, msg = got
                assert np.all(msg.params == msg.request_id) and msg.content_hash == str(msg.request_id)
                mails += 1
        p.join(30)
        assert p.exitcode == 0
        assert received + lost_total == n
        assert received > 0 and mails > 0
