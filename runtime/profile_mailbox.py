"""The supervisor's side of the mailbox: a profile becomes a packed parameter vector for the loop, and the loop's
acknowledgement (or refusal, with its reason) comes back through the status block.

Packing needs `physics.render.Renderer.pack` only (plain numpy); the renderer is never compiled or run here.
Several threads (Zenoh callbacks, the CLI) may post: request numbers and the pending profiles are guarded by a
lock, the mailbox itself by `RigShm.writer_lock`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from physics.errors import RigError
from profiles import Profile

from .shm_blocks import MailboxMessage
from .shm_segment import RigShm

log = logging.getLogger(__name__)


class ProfileMailbox:
    """Posts profiles to the loop and knows which one is active.

    **Arguments:**

    - `kinds`: the renderer kinds the loop compiles (a profile of another kind is refused here).
    - `rig_force_N`: the rig's force limit (a profile's higher `limits.max_force` is reported; the rig's wins).
    - `ack_timeout_s`: how long `post(..., wait=True)` waits for the loop's answer.
    """

    def __init__(self, kinds: tuple[str, ...], rig_force_N: float, ack_timeout_s: float):
        self.kinds = kinds
        self.rig_force_N = rig_force_N
        self.ack_timeout_s = ack_timeout_s
        self.active: Profile | None = None
        self._lock = threading.Lock()
        self._request = 0
        self._pending: dict[int, Profile] = {}
        self._renderers: dict[str, Any] = {}

    def packer(self, kind: str) -> Any:
        """The (uncompiled) renderer that packs profiles of `kind`, made on first use."""
        r = self._renderers.get(kind)
        if r is None:
            from physics.render import Renderer  # packing only: never compiled or ticked here

            r = self._renderers[kind] = Renderer(kind)
        return r

    def post(self, shm: RigShm, profile: Profile, *, wait: bool, crossfade_s: float = 0.0) -> None:
        """Hand `profile` to the loop; with `wait`, return once the loop applied it (it is then `active`) and raise
        `RigError` with the reason when the loop refuses it, stops, or does not answer within `ack_timeout_s`.
        Without `wait` it is `active` at once (the first profile, taken at the loop's start-up)."""
        if profile.kind not in self.kinds:
            raise RigError(f"kind {profile.kind!r} is not compiled on this rig (compiled: {', '.join(self.kinds)})")
        packed = self.packer(profile.kind).pack(profile)
        limits = profile.limits
        max_force = float(limits["limits.max_force"])
        max_stiffness = float(limits["limits.max_stiffness"])
        if max_force > self.rig_force_N:
            log.info(
                "profile %s: limits.max_force %g N is above the rig's %g N; the rig's limit wins",
                profile.id,
                max_force,
                self.rig_force_N,
            )
        with self._lock:
            self._request += 1
            request = self._request
            self._pending[request] = profile
        shm.post(
            MailboxMessage(
                request, profile.kind, packed, max_force, max_stiffness, crossfade_s, profile.content_hash, profile.id
            )
        )
        if not wait:
            self.active = profile
            return
        self._wait_for_answer(shm, request, profile)

    def _wait_for_answer(self, shm: RigShm, request: int, profile: Profile) -> None:
        timeout_s = self.ack_timeout_s
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = shm.read_status()
            if st is not None:
                if st["mailbox_applied"] >= request:
                    self.active = self._pending.get(st["mailbox_applied"], profile)
                    self._forget(st["mailbox_applied"])
                    return
                if st["mailbox_rejected"] == request:
                    self._forget(request)
                    raise RigError(f"rig refused the profile: {st['reject_text']}")
                if st["finished"]:
                    raise RigError("the rig loop has stopped")
            time.sleep(0.002)  # polling shared memory for the loop's acknowledgement, bounded above
        raise RigError(f"the rig loop did not take the profile within {timeout_s:.1f} s")

    def _forget(self, upto: int) -> None:
        with self._lock:
            for k in [k for k in self._pending if k <= upto]:
                del self._pending[k]
