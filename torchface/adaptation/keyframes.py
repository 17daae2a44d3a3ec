"""Keyframes: the tracked frames the adaptation learns from.

A frame is worth keeping for what it adds: an expression or a view of the face the kept frames
do not cover yet. Identity learnt from one expression would absorb that expression (a face
always smiling reads as a wide mouth); learnt from many, only what they share is identity.

Novelty of a frame against the set: ``min_f sqrt(|x - x_f|^2 + (angle(R, R_f) / view_deg)^2)``
over the kept frames f (weights x in [0, 1], head rotations R). A frame is kept when its
novelty reaches ``min_novelty``; a full set replaces the member that covers least (the one
nearest to another member) when the frame is farther from the rest than that one is. A frame
near a kept one that was tracked with an older rig replaces it (``version``): the kept frames'
weights then come from the better rig, which is how identity and expressions alternate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged
from torchface.geometry.transforms import Rigid


@dataclass(frozen=True)
class KeyframeOptions:
    """capacity: frames kept; min_novelty: the distance (module docstring) a frame needs to be
    kept; view_deg: head rotation worth a distance of 1; margin_px: the depth crop's margin
    around the face's projected box; refresh: a frame near a kept one tracked with an older
    rig replaces it."""

    capacity: int = ranged(12, 1, 1000)
    min_novelty: float = ranged(0.3, 0.0, 100.0)
    view_deg: float = ranged(20.0, 0.0, 180.0, lo_open=True)
    margin_px: int = ranged(16, 0, 1000)
    refresh: bool = True


@dataclass(frozen=True)
class Keyframe:
    """One kept frame: depth (h, w) metres, the face's crop (0 = missing); K (3, 3) of the crop
    (the principal point shifted by the crop's origin); cam_from_head (1,) float32 as tracked;
    weights (m,) as tracked; index: the frame's index; version: the adaptation update the
    frame was tracked with; landmarks: (L, 2) the frame's landmarks in the crop's pixels, in the
    order of the rig's landmark embedding, and landmark_weight (L,)
    their prior weights (the expression fit's target: confidence x group; 0: left out or not
    observed), or None
    (the frame had none)."""

    depth: Tensor
    K: Tensor
    cam_from_head: Rigid
    weights: Tensor
    index: int
    version: int
    landmarks: Tensor | None = None
    landmark_weight: Tensor | None = None


def crop_keyframe(
    depth: Tensor,
    K: Tensor,
    box: tuple[int, int, int, int],
    cam_from_head: Rigid,
    weights: Tensor,
    index: int,
    version: int,
    landmarks: tuple[Tensor, Tensor] | None = None,
) -> Keyframe:
    """A keyframe of the frame's depth (H, W) inside ``box`` (u0, v0, u1, v1), clipped;
    ``landmarks``: the frame's (points (L, 2) full-image pixels, weights (L,)), or None."""
    H, W = depth.shape[-2:]
    u0, v0 = max(0, box[0]), max(0, box[1])
    u1, v1 = min(W, box[2]), min(H, box[3])
    crop = torch.nan_to_num(depth[v0:v1, u0:u1].float(), nan=0.0).clone()
    Kc = K.clone().float()
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    pose = Rigid(
        cam_from_head.rotation.float().reshape(1, 3, 3), cam_from_head.translation.float().reshape(1, 3)
    )
    points = weight = None
    if landmarks is not None:
        origin = torch.tensor([u0, v0], dtype=torch.float32)
        points = landmarks[0].detach().float().reshape(-1, 2) - origin
        weight = landmarks[1].detach().float().reshape(-1).clone()
    return Keyframe(crop, Kc, pose, weights.detach().float().clone(), index, version, points, weight)


def _angle_deg(Ra: Tensor, Rb: Tensor) -> float:
    c = (float(torch.trace(Ra.double().T @ Rb.double())) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))  # clamp: acos is undefined past +-1


class KeyframeSet:
    """The kept frames (module docstring); ``offer`` decides, ``frames`` lists them."""

    def __init__(self, options: KeyframeOptions | None = None) -> None:
        self.options = options or KeyframeOptions()
        self.frames: list[Keyframe] = []

    def distance(self, a_weights: Tensor, a_R: Tensor, b: Keyframe) -> float:
        dx = float((a_weights.float() - b.weights).norm())
        return math.hypot(dx, _angle_deg(a_R, b.cam_from_head.rotation[0]) / self.options.view_deg)

    def novelty(self, weights: Tensor, rotation: Tensor) -> float:
        """The frame's distance to the nearest kept frame (inf for an empty set)."""
        return min((self.distance(weights, rotation, f) for f in self.frames), default=math.inf)

    def wants(self, weights: Tensor, rotation: Tensor, version: int) -> bool:
        """Whether ``offer`` would keep a frame of these weights (m,) and head rotation (3, 3)
        tracked at adaptation ``version`` (cheap: call before making the keyframe)."""
        return self._slot(weights, rotation, version) is not None

    def offer(self, frame: Keyframe) -> bool:
        """Keep the frame if it adds coverage (module docstring); True if kept."""
        slot = self._slot(frame.weights, frame.cam_from_head.rotation[0], frame.version)
        if slot is None:
            return False
        if slot == len(self.frames):
            self.frames.append(frame)
        else:
            self.frames[slot] = frame
        return True

    def _slot(self, weights: Tensor, rotation: Tensor, version: int) -> int | None:
        """Where a frame would go: len(frames) (appended), a member's position (replaced) or None."""
        opt = self.options
        if not self.frames:
            return 0
        d = np.array([self.distance(weights, rotation, f) for f in self.frames])
        nearest = int(d.argmin())
        if d[nearest] < opt.min_novelty:
            # near a kept frame: replace it only if that one was tracked with an older rig
            stale = opt.refresh and self.frames[nearest].version < version
            return nearest if stale else None
        if len(self.frames) < opt.capacity:
            return len(self.frames)
        # full: the member nearest to another covers least; the frame replaces it if it is
        # farther from the others than that member is
        n = len(self.frames)
        D = np.full((n, n), np.inf)
        for i in range(n):
            fi = self.frames[i]
            for j in range(i + 1, n):
                D[i, j] = D[j, i] = self.distance(fi.weights, fi.cam_from_head.rotation[0], self.frames[j])
        weakest = int(D.min(1).argmin())
        others = np.delete(d, weakest)
        return weakest if others.min(initial=np.inf) > D[weakest].min() else None
