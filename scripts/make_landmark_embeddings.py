"""Make the project's landmark embeddings (torchface/landmarks/data/) for the rigs it knows.

    python scripts/make_landmark_embeddings.py [--ict ../shared/data/ict-facekit] [--detector M:F]

- ``torchface-default.npz``: the embedded default rig (``torchface.models.default_rig``);
- ``ict-facekit-whole_head.npz``: ICT-FaceKit imported whole (rendered with its eyeballs, so
  the irises have a surface; its see-through eye parts are left out of the renders);
- ``ict-facekit-face.npz``: the same embedding restricted to the face part's vertices (the skin
  comes first in the kit's vertex order: the face import's indices are the whole head's), checked
  against a face import.

The files hold triangle indices and barycentric weights on the rigs (the project's own
measurements), not the kit's geometry. Needs the ``render`` and ``landmarks`` extras (or a
detector given as ``--detector MODULE:FACTORY``, see ``embedding.detector_from_spec``).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from torchface.landmarks.embedding import (
    DATA_DIR,
    check_for_rig,
    detector_from_spec,
    make_embedding,
    restricted_to,
    save_embedding,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ict", type=Path, help="ICT-FaceKit folder (skip the kit without it)")
    ap.add_argument("--detector", help="MODULE:FACTORY (default: the landmark runtime)")
    ap.add_argument("--out", type=Path, default=DATA_DIR)
    ap.add_argument("--only", choices=("default", "ict"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    detect = detector_from_spec(args.detector)
    meta = {"detector": args.detector or "torchface.landmarks (open_landmarker)"}
    if args.only in (None, "default"):
        from torchface.models.default_rig import build_default_rig

        made = make_embedding(build_default_rig(), detect)
        made.meta.update(meta)
        print("wrote", save_embedding(made, args.out / "torchface-default.npz"))
    if args.ict and args.only in (None, "ict"):
        from torchface.io.ict import FACE_VERTICES, import_ict

        head = import_ict(args.ict, whole_head=True, max_identity_modes=0)
        made = make_embedding(head, detect)
        made.meta.update(meta)
        print("wrote", save_embedding(made, args.out / "ict-facekit-whole_head.npz"))
        face_made = restricted_to(made, FACE_VERTICES)
        check_for_rig(face_made, import_ict(args.ict, max_identity_modes=0), "ict-facekit-face")
        print("wrote", save_embedding(face_made, args.out / "ict-facekit-face.npz"))


if __name__ == "__main__":
    main()
