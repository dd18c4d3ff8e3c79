"""The typed views of the segment's blocks (layout: `runtime.shm`): the mailbox, the status block, events.

The supervisor posts a `MailboxMessage` (the latest value wins) and reads the status and the events as
dictionaries; the loop takes the message without blocking and publishes its status through a
`StatusWriter`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from profiles.rig_state import RIG_STATES

from .seqlock import SeqlockBlock
from .shm import (
    EVENT_NAMES,
    KINDS,
    MAILBOX_DTYPE,
    MAX_PARAMS,
    STATUS_DTYPE,
    STATUS_FLOATS,
    STATUS_INTS,
    STATUS_TEXTS,
    TEXT,
)


@dataclass(frozen=True)
class MailboxMessage:
    """A profile or parameter set for the loop: `params` is the renderer's packed vector, (n,) float64."""

    request_id: int
    kind: str
    params: np.ndarray
    max_force_N: float
    max_stiffness_N_per_m: float
    crossfade_s: float
    content_hash: str
    profile_id: str


class Mailbox:
    """Latest-value mailbox (seqlock) from the supervisor to the loop."""

    def __init__(self, block: SeqlockBlock):
        self._block = block
        self._record = np.zeros(1, MAILBOX_DTYPE)

    def post(self, msg: MailboxMessage) -> None:
        """Publish a message (supervisor side; callers serialise with `RigShm.writer_lock`)."""
        params = np.asarray(msg.params, np.float64).reshape(-1)
        if params.size > MAX_PARAMS:
            raise ValueError(f"packed parameter vector of {params.size} values exceeds the mailbox's {MAX_PARAMS}")
        r = self._record
        r["request_id"] = msg.request_id
        r["kind"] = KINDS.index(msg.kind)
        r["n_params"] = params.size
        r["max_force_N"] = msg.max_force_N
        r["max_stiffness_N_per_m"] = msg.max_stiffness_N_per_m
        r["crossfade_s"] = msg.crossfade_s
        r["content_hash"] = msg.content_hash.encode()[:64]
        r["profile_id"] = msg.profile_id.encode()[:64]
        r["params"][0, : params.size] = params
        r["params"][0, params.size :] = 0.0
        self._block.write(r)

    @property
    def seq(self) -> int:
        return self._block.seq

    def take(self, last_seq: int) -> tuple[int, MailboxMessage] | None:
        """Loop side, never blocks: (seq, message) when a new consistent message is there, else None."""
        rec = self._block.read_if_new(last_seq)
        if rec is None:
            return None
        r = rec[0]
        n = int(r["n_params"])
        msg = MailboxMessage(
            request_id=int(r["request_id"]),
            kind=KINDS[int(r["kind"])] if 0 <= int(r["kind"]) < len(KINDS) else "?",
            params=np.array(r["params"][: max(0, min(n, MAX_PARAMS))], np.float64),
            max_force_N=float(r["max_force_N"]),
            max_stiffness_N_per_m=float(r["max_stiffness_N_per_m"]),
            crossfade_s=float(r["crossfade_s"]),
            content_hash=bytes(r["content_hash"]).decode(errors="replace"),
            profile_id=bytes(r["profile_id"]).decode(errors="replace"),
        )
        return int(r["seq"]), msg


class StatusWriter:
    """The loop's side of the status block: set fields on a local record, `publish()` copies it under the seqlock."""

    def __init__(self, block: SeqlockBlock):
        self._block = block
        self.record = np.zeros(1, STATUS_DTYPE)
        self.ints = self.record["ints"][0]
        self.floats = self.record["floats"][0]

    def set_text(self, name: str, text: str) -> None:
        self.record[name] = text.encode("utf-8", errors="replace")[:TEXT]

    def publish(self) -> None:
        self._block.write(self.record)


def decode_status(rec: np.ndarray) -> dict[str, object]:
    """A status record as a dictionary of named ints, floats and texts; `state_name` added."""
    r = rec[0]
    out: dict[str, object] = {name: int(v) for name, v in zip(STATUS_INTS, r["ints"], strict=True)}
    out.update({name: float(v) for name, v in zip(STATUS_FLOATS, r["floats"], strict=True)})
    for name in STATUS_TEXTS:
        out[name] = bytes(r[name]).decode("utf-8", errors="replace")
    state = int(out["state"])
    out["state_name"] = RIG_STATES[state] if 0 <= state < len(RIG_STATES) else "?"
    return out


def event_dict(rec: np.void) -> dict[str, object]:
    """One event record as a dictionary: `t_s`, `event` (name), `a`, `b`, `text`."""
    return {
        "t_s": float(rec["t_s"]),
        "event": EVENT_NAMES.get(int(rec["code"]), str(int(rec["code"]))),
        "a": int(rec["a"]),
        "b": int(rec["b"]),
        "text": bytes(rec["text"]).decode("utf-8", errors="replace"),
    }
