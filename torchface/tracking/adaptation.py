"""The adaptation stage: the tracker's rig fitted to the person while tracking (``torchface.adaptation``).

After each tracked frame ``observe`` offers it as a keyframe; when an update is due it runs —
at once (``background: false``, the default: a batch run's results then do not depend on
timing), or in a worker thread (live mode: the frame loop does not wait for it). An update's
rig is taken up between frames (``take``), never in the middle of a frame's solve: the tracker
asks at the start of each frame.

With ``adapt.albedo.enabled`` the person's texture (``torchface.adaptation.albedo``) is learnt
the same way when the rig has none (or ``albedo.replace``: its texture is not the person's; tracking then
starts without it): ``observe`` keeps some of the first frames' colour, an update fits the
albedo and every rig the stage hands out from then on carries it as its texture, the adapted
identity's or the rig's own geometry alike.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchface.adaptation.albedo import AlbedoLearner
from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.registration.options import ExpressionOptions

log = logging.getLogger(__name__)


class AdaptationStage:
    """``observe`` per tracked frame, ``take`` between frames (module docstring). A rig with
    neither an identity basis nor correctives keeps its shape; one that has a texture (and no
    ``albedo.replace``) or no UVs keeps its texture; ``active`` is False when neither changes."""

    def __init__(self, rig: Rig, options: AdaptOptions, association: ExpressionOptions) -> None:
        identity = options.enabled and (rig.identity is not None or options.correctives.count > 0)
        if options.enabled and not identity:
            log.info("the rig has no identity basis (and correctives are off): its shape is tracked as it is")
        self._online = OnlineAdaptation(rig, options, association) if identity else None
        al = options.albedo
        learn = options.enabled and al.enabled and (rig.texture is None or al.replace)
        if learn and not AlbedoLearner.supported(rig):
            log.info("the rig has no UVs: no texture is learnt (the texture term aims at the previous frame)")
            learn = False
        self._template = rig
        self._albedo = AlbedoLearner(rig, al) if learn else None
        self.active = identity or learn
        self.background = options.background
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._ready: Rig | None = None
        self.errors: list[str] = []

    @property
    def updates(self) -> list[dict[str, Any]]:
        """The identity's updates so far (``OnlineAdaptation.update``'s records)."""
        return [] if self._online is None else list(self._online.updates)

    @property
    def albedo_updates(self) -> list[dict[str, Any]]:
        """The texture's updates so far (``AlbedoLearner.update``'s records)."""
        return [] if self._albedo is None else list(self._albedo.updates)

    def start_rig(self) -> Rig:
        """The rig to start tracking with: the rig itself, or without its texture when a texture
        is learnt to replace it (``albedo.replace``: the texture term must not aim at another
        person's texture meanwhile)."""
        if self._albedo is not None and self._template.texture is not None:
            return replace(self._template, texture=None, uvs=self._template.uvs)
        return self._template

    def rig(self) -> Rig | None:
        """The adapted rig as of the last update (None: not adapting)."""
        if not self.active:
            return None
        rig = self._online.rig() if self._online is not None else self.start_rig()
        return rig if self._albedo is None else self._albedo.textured(rig)

    def observe(
        self,
        index: int,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        weights: Tensor,
        color: np.ndarray | Tensor | None = None,
    ) -> None:
        """A tracked frame (``OnlineAdaptation.offer``; with its colour (H, W, 3) uint8 also
        ``AlbedoLearner.offer``); runs an update when one is due."""
        online, albedo = self._online, self._albedo
        if online is None and albedo is None:
            return
        if self._worker is not None and self._worker.is_alive():
            return  # the keyframes stay as the running update sees them
        if online is not None:
            online.offer(index, depth, K, cam_from_head, weights)
        if albedo is not None and color is not None:
            albedo.offer(index, color, depth, K, cam_from_head, weights)
        shape = online is not None and online.due(index)
        texture = albedo is not None and albedo.due()
        if not (shape or texture):
            return
        if self.background:
            self._worker = threading.Thread(
                target=self._update, args=(index, shape, texture), name="torchface-adapt", daemon=True
            )
            self._worker.start()
        else:
            self._update(index, shape, texture)

    def _update(self, index: int, shape: bool = True, texture: bool = False) -> None:
        online, albedo = self._online, self._albedo
        for part, due in (("identity", shape), ("albedo", texture)):
            if not due:
                continue
            try:
                with torch.inference_mode():
                    if part == "identity" and online is not None:
                        record = online.update(index)
                    elif albedo is not None:
                        if online is not None:  # the texture is sampled on the person's shape
                            albedo.set_geometry(online.rig())
                        record = albedo.update(index)
            except Exception as e:  # an update that fails leaves the rig as it was: tracking goes on
                log.warning("adaptation update (%s) at frame %d failed: %s", part, index, e)
                self.errors.append(f"frame {index} ({part}): {e}")
                continue
            log.debug("adaptation update (%s) %d at frame %d: %s", part, record["version"], index, record)
        with torch.inference_mode():
            rig = self.rig()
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
