"""Learned 2D facial landmarks (MediaPipe Face Landmarker's 478 points) and where they sit on a rig.

``types``: what the parts exchange, ``Landmarks`` (one frame's points) and ``LandmarkEmbedding``
(the points' places on a rig's surface). ``landmarker``: ``open_landmarker()`` -> ``Landmarker``
(``detect``/``track`` a colour image), MediaPipe's model bundle (``bundle``) run by LiteRT
(``runtime``) with our own crops (``roi``) and face detector decoding (``detector``). The runtime that finds them in a colour image, the
embedding maker and the fit's landmark term (``torchface.registration.terms.landmarks``) build on
these two and nothing else.
"""
