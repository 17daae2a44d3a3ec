"""Learned 2D facial landmarks (MediaPipe Face Landmarker's 478 points) and where they sit on a rig.

``types``: what the parts exchange, ``Landmarks`` (one frame's points) and ``LandmarkEmbedding``
(the points' places on a rig's surface). The embedding maker and the fit's landmark term
(``torchface.registration.terms.landmarks``) build on these two and nothing else.

The runtime that finds the points in a colour image: ``landmarker`` (``open_landmarker()`` ->
``Landmarker``, ``detect``/``track``), MediaPipe's model bundle (``bundle``) run by LiteRT
(``runtime``) with our own crops (``roi``) and face detector decoding (``detector``);
``source.LandmarkSource`` runs it in a thread ahead of the tracker.
"""

from typing import Any


def __getattr__(name: str) -> Any:
    # ``from torchface.landmarks import open_landmarker`` without importing the runtime (and
    # OpenCV) for everything that only needs the types (every frame source does)
    if name in ("open_landmarker", "Landmarker"):
        from torchface.landmarks import landmarker

        return getattr(landmarker, name)
    raise AttributeError(f"module 'torchface.landmarks' has no attribute {name!r}")
