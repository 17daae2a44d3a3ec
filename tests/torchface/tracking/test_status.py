"""The status machine on its own: every path from the rigid stage's attempts to a status."""

from __future__ import annotations

import torch

from torchface.geometry.transforms import Rigid
from torchface.registration.detect import FaceDetection
from torchface.tracking.rigid import Acquisition, RigidStep
from torchface.tracking.status import STATUSES, StatusMachine

POSE = Rigid(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64))
FACE = FaceDetection(box=(10, 10, 50, 60), method="haar", depth_m=0.7)
OK = RigidStep(None, POSE)


def lost(why: str) -> RigidStep:
    return RigidStep(None, None, why)


def test_the_vocabulary() -> None:
    assert STATUSES == ("init", "tracking", "lost", "recovered")


def test_waiting_then_init_then_tracking() -> None:
    sm = StatusMachine()
    u = sm.update(0, None, Acquisition(None))
    assert (u.status, u.reason) == ("lost", "no face detected (no face found yet)")
    assert sm.update(1, None, Acquisition(FACE, OK)).status == "init"
    u = sm.update(2, OK, None)
    assert (u.status, u.reason) == ("tracking", "")


def test_a_loss_names_the_failed_test_and_later_frames_repeat_it() -> None:
    sm = StatusMachine()
    sm.update(0, None, Acquisition(FACE, OK))
    u = sm.update(1, lost("inlier ratio 0.10 < 0.3"), Acquisition(None))
    assert (u.status, u.reason) == ("lost", "tracking lost: inlier ratio 0.10 < 0.3")
    u = sm.update(2, None, Acquisition(None))
    assert u.reason == "no face detected (tracking lost: inlier ratio 0.10 < 0.3)"
    # frames without a face keep saying why the track was lost (the reason does not nest)
    assert sm.update(2, None, Acquisition(None)).reason == u.reason
    u = sm.update(3, None, Acquisition(FACE, lost("residual RMS 5.00 mm > 4.00 mm")))
    assert (u.status, u.reason) == ("lost", "detected (haar) but ICP failed: residual RMS 5.00 mm > 4.00 mm")
    u = sm.update(4, None, Acquisition(FACE, OK))
    assert (u.status, u.reason) == ("recovered", "")


def test_a_loss_and_a_redetection_in_one_frame_is_a_recovery_saying_both() -> None:
    sm = StatusMachine()
    sm.update(0, None, Acquisition(FACE, OK))
    u = sm.update(1, lost("implausible jump"), Acquisition(FACE, OK))
    assert (u.status, u.reason) == ("recovered", "tracking lost: implausible jump; re-detected")
    u = sm.update(2, lost("x"), Acquisition(FACE, lost("coarse pose failed: no depth")))
    assert u.status == "lost"
    assert u.reason == "tracking lost: x; detected (haar) but ICP failed: coarse pose failed: no depth"
