"""The adaptation stage: the tracker's rig fitted to the person while tracking (``torchface.adaptation``).

After each tracked frame ``observe`` offers it as a keyframe; when an update is due after frame
k it runs in a worker thread while the next frames are tracked (``adapt.lag_frames``), and the
tracker takes its rig up between frames (``take``), never in the middle of a frame's solve:

- at frame k + ``lag_frames``, waiting for the update if it has not finished: which frame gets
  which rig does not depend on timing, so a batch run's results are reproducible;
- with ``background`` (live mode) at the first frame after it has finished: the frame loop never
  waits;
- with ``lag_frames: 0`` the update runs in the loop, and frame k + 1 has its rig.

The worker also prepares the rig for the tracker (``prepare``: the stages' models built from it),
so that taking it up is a swap: an update costs the tracking thread nothing but its keyframes.
Frames tracked while an update runs are offered when it has finished, in order: the keyframes an
update reads are never changed under it, and none is lost.

With ``adapt.albedo.enabled`` the person's texture (``torchface.adaptation.albedo``) is learnt
the same way when the rig has none (or ``albedo.replace``: its texture is not the person's; tracking then
starts without it): ``observe`` keeps some of the first frames' colour, an update fits the
albedo and every rig the stage hands out from then on carries it as its texture, the adapted
identity's or the rig's own geometry alike.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Generic, TypeVar

import numpy as np
import torch
from torch import Tensor

from torchface.adaptation.albedo import AlbedoLearner
from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import LandmarkEmbedding
from torchface.models.rig import Rig
from torchface.registration.options import ExpressionOptions, LandmarkOptions

log = logging.getLogger(__name__)

P = TypeVar("P")

MAX_QUEUED_FRAMES = 60
"""In live mode (``background``), frames tracked while an update runs that are kept to be offered
when it has finished (an update may take many frames on a loaded machine; older ones are
dropped, and counted in ``dropped_offers``). Batch keeps all of them: at most ``lag_frames``."""


@dataclass(frozen=True)
class _Tracked:
    """A tracked frame as ``observe`` gets it, and the identity update whose rig tracked it."""

    index: int
    depth: Tensor
    K: Tensor
    cam_from_head: Rigid
    weights: Tensor
    color: np.ndarray | Tensor | None
    version: int
    landmarks: tuple[Tensor, Tensor] | None = None


class AdaptationStage(Generic[P]):
    """``observe`` per tracked frame, ``take`` between frames (module docstring). A rig with
    neither an identity basis nor correctives keeps its shape; one that has a texture (and no
    ``albedo.replace``) or no UVs keeps its texture; ``active`` is False when neither changes.
    ``prepare``: what ``take`` hands out for an updated rig, made in the update's thread (the
    tracker's ``prepare_rig``)."""

    def __init__(
        self, rig: Rig, options: AdaptOptions, association: ExpressionOptions, prepare: Callable[[Rig], P]
    ) -> None:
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
        self._prepare = prepare
        self.active = identity or learn
        self.background = options.background
        self.lag_frames = options.lag_frames
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._take_at = 0  # the frame that takes the running update's rig up (not background)
        self._queued: list[_Tracked] = []  # frames tracked while it runs, to offer after
        self._ready: P | None = None
        self._ready_version = 0
        self._in_use = 0  # the identity update whose rig tracks the frames (its keyframes say so)
        self.errors: list[str] = []
        self.dropped_offers = 0  # frames not offered: more came while an update ran than are kept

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
        return self._without_replaced_texture(self._template)

    def _without_replaced_texture(self, rig: Rig) -> Rig:
        # a texture being learnt replaces the rig's (another person's): never aim at that one,
        # also before the first learnt texture
        return replace(rig, texture=None) if self._albedo is not None and rig.texture is not None else rig

    def rig(self) -> Rig | None:
        """The adapted rig as of the last update (None: not adapting)."""
        if not self.active:
            return None
        shape = self._online.rig() if self._online is not None else self._template
        rig = self._without_replaced_texture(shape)
        return rig if self._albedo is None else self._albedo.textured(rig)

    def observe(
        self,
        index: int,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        weights: Tensor,
        color: np.ndarray | Tensor | None = None,
        landmarks: tuple[Tensor, Tensor] | None = None,
    ) -> None:
        """A tracked frame (``OnlineAdaptation.offer``, with its landmarks (points (L, 2),
        weights (L,)) in ``use_landmarks``'s order if it has any; with its colour (H, W, 3) uint8
        also ``AlbedoLearner.offer``); starts an update when one is due (module docstring). The
        arrays are kept, not copied: the caller must not change them in place."""
        if self._online is None and self._albedo is None:
            return
        frame = _Tracked(index, depth, K, cam_from_head, weights, color, self._in_use, landmarks)
        if self._worker is not None:  # the keyframes stay as the running update sees them
            self._queued.append(frame)
            # batch: at most lag_frames wait, all kept; live: a slow update must not hoard frames
            if self.background and len(self._queued) > MAX_QUEUED_FRAMES:
                del self._queued[0]
                self.dropped_offers += 1
            return
        self._offer(frame)
        online, albedo = self._online, self._albedo
        shape = online is not None and online.due(index)
        texture = albedo is not None and albedo.due()
        if not (shape or texture):
            return
        if self.lag_frames == 0 and not self.background:
            self._update(index, shape, texture)
            return
        self._take_at = index + self.lag_frames
        self._worker = threading.Thread(
            target=self._update, args=(index, shape, texture), name="torchface-adapt", daemon=True
        )
        self._worker.start()

    def use_landmarks(self, embedding: LandmarkEmbedding, options: LandmarkOptions) -> None:
        """The frames' landmarks (``observe``) are in this embedding's order, with these settings:
        the identity fit uses them once the rig adapts (``OnlineAdaptation.use_landmarks``)."""
        if self._online is not None:
            self._online.use_landmarks(embedding, options)

    def _offer(self, f: _Tracked) -> None:
        if self._online is not None:
            self._online.offer(f.index, f.depth, f.K, f.cam_from_head, f.weights, f.version, f.landmarks)
        if self._albedo is not None and f.color is not None:
            self._albedo.offer(f.index, f.color, f.depth, f.K, f.cam_from_head, f.weights)

    def _update(self, index: int, shape: bool = True, texture: bool = False) -> None:
        online, albedo = self._online, self._albedo
        changed = False  # a held identity update (no evidence yet) leaves the rig as it is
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
            changed = changed or record.get("applied", True)
        if not changed:
            return
        try:
            with torch.inference_mode():
                rig = self.rig()
                ready = None if rig is None else self._prepare(rig)
        except Exception as e:  # the rig cannot be taken up: tracking goes on with the last one
            log.warning("adaptation update at frame %d: its rig cannot be used: %s", index, e)
            self.errors.append(f"frame {index} (prepare): {e}")
            return
        with self._lock:
            self._ready = ready
            self._ready_version = 0 if self._online is None else self._online.version

    def take(self, index: int) -> P | None:
        """Between frames, before frame ``index``: what ``prepare`` made of the rig of an update
        whose turn it is (module docstring), once; None: nothing new."""
        worker = self._worker
        if worker is not None:
            if self.background and worker.is_alive():
                return None
            if not self.background and index < self._take_at:
                return None
            worker.join()
            self._worker = None
        with self._lock:
            ready, self._ready = self._ready, None
            if ready is not None:
                self._in_use = self._ready_version
        # the frames tracked while it ran, as they were tracked (by the rig before it)
        queued, self._queued = self._queued, []
        for frame in queued:
            self._offer(frame)
        return ready

    def close(self) -> None:
        """Wait for a running update: ``rig`` is then the last update's (the frames tracked
        meanwhile are not offered: nothing more is learnt from them)."""
        if self._worker is not None:
            self._worker.join()
