"""The adaptation stage: the tracker's rig fitted to the person while tracking (``torchface.adaptation``).

After each tracked frame ``observe`` offers it as a keyframe; when an update is due it runs —
at once (``background: false``, the default: a batch run's results then do not depend on
timing), or in a worker thread (live mode: the frame loop does not wait for it). An update's
rig is taken up between frames (``take``), never in the middle of a frame's solve: the tracker
asks at the start of each frame.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import torch
from torch import Tensor

from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.registration.options import ExpressionOptions

log = logging.getLogger(__name__)


class AdaptationStage:
    """``observe`` per tracked frame, ``take`` between frames (module docstring). A rig without
    an identity basis is not adapted (``active`` is False)."""

    def __init__(self, rig: Rig, options: AdaptOptions, association: ExpressionOptions) -> None:
        self.active = options.enabled and rig.identity is not None
        if options.enabled and rig.identity is None:
            log.info("the rig has no identity basis: it is tracked as it is (no adaptation)")
        self._online = OnlineAdaptation(rig, options, association) if self.active else None
        self.background = options.background
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._ready: Rig | None = None
        self.errors: list[str] = []

    @property
    def updates(self) -> list[dict[str, Any]]:
        """The updates so far (``OnlineAdaptation.update``'s records)."""
        return [] if self._online is None else list(self._online.updates)

    def rig(self) -> Rig | None:
        """The adapted rig as of the last update (None: not adapting)."""
        return None if self._online is None else self._online.rig()

    def observe(
        self,
        index: int,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        weights: Tensor,
    ) -> None:
        """A tracked frame (``OnlineAdaptation.offer``); runs an update when one is due."""
        online = self._online
        if online is None:
            return
        if self._worker is not None and self._worker.is_alive():
            return  # the keyframes stay as the running update sees them
        online.offer(index, depth, K, cam_from_head, weights)
        if not online.due(index):
            return
        if self.background:
            self._worker = threading.Thread(
                target=self._update, args=(index,), name="torchface-adapt", daemon=True
            )
            self._worker.start()
        else:
            self._update(index)

    def _update(self, index: int) -> None:
        online = self._online
        if online is None:
            return
        try:
            with torch.inference_mode():
                record = online.update(index)
                rig = online.rig()
        except Exception as e:  # an update that fails leaves the rig as it was: tracking goes on
            log.warning("adaptation update at frame %d failed: %s", index, e)
            self.errors.append(f"frame {index}: {e}")
            return
        log.debug("adaptation update %d at frame %d: %s", record["version"], index, record)
        with self._lock:
            self._ready = rig

    def take(self) -> Rig | None:
        """The rig of an update finished since the last call, once (None: nothing new)."""
        with self._lock:
            rig, self._ready = self._ready, None
        return rig

    def close(self) -> None:
        """Wait for a running update (its rig is then available from ``take``)."""
        if self._worker is not None:
            self._worker.join()
