"""The tracker's status machine: what the rigid stage's attempts on a frame mean for the track.

Statuses (``Status``; the same strings in ``FrameResult.status`` and diagnostics.json):

- ``init``: the first lock, from a detection;
- ``tracking``: ICP from the previous pose passed the loss tests;
- ``lost``: no pose this frame; the reason says why (the loss test that failed, no face
  detected — with the reason the track was lost before —, or a detection whose ICP failed);
- ``recovered``: locked again by re-detection after a loss (or a ``reset``).

``StatusMachine.update`` is a pure function of the frame's attempts and two facts it keeps:
whether the run ever tracked, and why the track was last lost.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal, get_args

from torchface.tracking.rigid import Acquisition, RigidStep

log = logging.getLogger(__name__)

Status = Literal["init", "tracking", "lost", "recovered"]
STATUSES: tuple[Status, ...] = get_args(Status)

_NO_FACE_YET = "no face found yet"  # the lost reason before any frame was tracked


@dataclass(frozen=True)
class StatusUpdate:
    """A frame's status and why (``reason``: "" when tracking, or what preceded a recovery)."""

    status: Status
    reason: str = ""


class StatusMachine:
    """``update(index, followed, acquired) -> StatusUpdate`` per frame (module docstring)."""

    def __init__(self) -> None:
        self.ever_tracked = False
        self.lost_reason = _NO_FACE_YET

    def update(self, index: int, followed: RigidStep | None, acquired: Acquisition | None) -> StatusUpdate:
        """The frame's status.

        followed: ICP from the previous pose, None when there was none to start from
        acquired: the detection and its ICP, None when ``followed`` was accepted
        """
        reason = ""
        if followed is not None:
            if followed.pose is not None:
                self.ever_tracked = True
                return StatusUpdate("tracking")
            reason = f"tracking lost: {followed.why}"
            log.info("frame %d: %s", index, reason)
            self.lost_reason = reason
        if acquired is None or acquired.detection is None:
            # lost_reason stays why the track was lost: a second frame without a face would
            # otherwise wrap the first one's reason, and so on, one level per frame
            return StatusUpdate("lost", reason or f"no face detected ({self.lost_reason})")
        if acquired.pose is None:
            why = acquired.step.why if acquired.step is not None else ""
            failed = f"detected ({acquired.detection.method}) but ICP failed: {why}"
            reason = f"{reason}; {failed}" if reason else failed
        else:
            status: Status = "recovered" if self.ever_tracked else "init"
            self.ever_tracked = True
            return StatusUpdate(status, reason + "; re-detected" if reason else "")
        self.lost_reason = reason
        return StatusUpdate("lost", reason)
