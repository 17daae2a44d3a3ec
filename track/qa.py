"""QA overlay video (MP4) and summary picture of a tracking result.

``torchface-track qa --source SRC --result OUTDIR --rig RIG --out QA.mp4 [--summary SUMMARY.png]``

One video frame per frame of the result (``track.result.load_result``), laid out as::

    +--------------------------------+-----------------+
    | colour image, tracked mesh     | depth residual  |
    | over it (shaded, alpha, its    | (data - model), |
    | outline; optional wireframe)   | zoomed on it    |
    |                                +-----------------+
    |                                | weight bars     |
    +--------------------------------+-----------------+
    | status: frame, time, state, residual, tracker fps |
    +--------------------------------------------------+
    | curves of the main shapes over the last ~2 s     |
    +--------------------------------------------------+

Source frames are matched to the result's frames by timestamp. A result frame whose source
frame cannot be decoded (or is not in the source) gets a placeholder frame that says so, rather
than being dropped: the video keeps one frame per tracked frame, its presentation times follow
the take's timestamps (a gap in the take holds the previous frame), and the status line's frame
number is the result's. Frames of the source the result lacks are counted and logged.

Per frame: the source frame is decoded ahead on a reader thread, the model is rendered once at
the image's size (``torchface.render.overlay.ModelRenderer``: one OpenGL pass, buffers reused;
the work stays in the model's window of the image), everything is drawn in place into the buffer
of a video frame the encoder has finished with, and the frame is handed to the encoder
(on a thread of its own through a bounded queue where the process has a core for it; an
encoder error is raised here). Written with PyAV (H.264, yuv420p, the take's
frame rate, even dimensions) to a temporary file renamed onto ``--out`` at the end; the summary
PNG (matplotlib) likewise.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import MissingExtraError, TorchfaceError

log = logging.getLogger(__name__)

# the shapes whose recent curves are drawn, by their ARKit names (the rig's names are mapped)
MAIN_SHAPES = ("jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "mouthSmileRight", "browInnerUp")
STAGES = ("read", "render", "composite", "panels", "encode")


class QAError(TorchfaceError):
    """The QA inputs disagree (rig vs result, source vs result) or a setting is invalid."""


@dataclass(frozen=True)
class QAConfig:
    """source: the recording URI; result: a tracking result folder; rig: rig file or
    ``default`` (the rig that was tracked); out: the MP4; summary: the PNG (None = none);
    wireframe: draw the mesh's visible edges; outline: draw the silhouette's contour; shapes:
    weight bars for the N shapes most active over the take (0 = all, rig order); panel_width:
    pixels of the right-hand column; alpha: opacity of the shaded mesh; residual_range_mm:
    the colour map spans ±this; window_s: the curves' time span; crf / preset: libx264
    quality and speed; max_frames: stop early; encode_thread: see below."""

    source: str
    result: Path
    rig: str
    out: Path
    summary: Path | None = None
    wireframe: bool = False
    outline: bool = True
    shapes: int = 12
    panel_width: int = 320
    alpha: float = 0.55
    residual_range_mm: float = 10.0
    window_s: float = 2.0
    crf: int = 20
    # measured on 60 QA frames (synthetic take and sample-tum-ict, 960x624, crf 20): ultrafast
    # 4-5 ms of CPU per frame, 0.9 MB, PSNR 34.0-34.7 dB; superfast 11-13 ms, 1.9 MB, 33.6-34.3 dB;
    # veryfast 8-10 ms, 0.3 MB, 33.0-33.6 dB. Sensor noise defeats the cheap presets' prediction,
    # so superfast buys nothing over ultrafast; pass veryfast for the smallest files.
    preset: str = "ultrafast"
    max_frames: int | None = None
    # encode on a thread of its own (True) or on the frame loop's (False); None: a thread when
    # the process may use at least 3 CPUs (the reader, the frame loop and the encoder one each).
    # Measured on this 2-core machine beside another agent's benchmark (load 2.3-2.7), 3 runs
    # each interleaved: frame loop 24-38 fps with the thread, 37-39 without (and less CPU per
    # frame, 25-27 ms instead of 27-42): with both cores taken, a third busy thread only
    # time-slices with the other two and makes the loop wait for the GIL at each hand-over.
    encode_thread: bool | None = None

    def __post_init__(self) -> None:
        if self.shapes < 0:
            raise QAError(f"shapes: expected >= 0 (0 = all), got {self.shapes}")
        if self.panel_width < 160:
            raise QAError(f"panel_width: expected >= 160 pixels, got {self.panel_width}")
        if not 0.0 <= self.alpha <= 1.0:
            raise QAError(f"alpha: expected in [0, 1], got {self.alpha}")
        if not self.residual_range_mm > 0:
            raise QAError(f"residual_range_mm: expected > 0, got {self.residual_range_mm}")
        if not self.window_s > 0:
            raise QAError(f"window_s: expected > 0, got {self.window_s}")
        if self.max_frames is not None and self.max_frames < 1:
            raise QAError(f"max_frames: expected >= 1, got {self.max_frames}")


@dataclass
class QAResult:
    """video: the MP4; frames: video frames written (= result frames considered); size: (w, h);
    fps: its frame rate; placeholders: (result frame, why) for frames shown as placeholders;
    source_only: source frames the result lacks; residual_median_mm / residual_rms_mm: (T,)
    per frame from the QA render (NaN without a pose); timings_ms: per stage, median (wall; with
    an encoder thread, encode is timed there, overlapped with the next frames)."""

    video: Path
    summary: Path | None
    frames: int
    size: tuple[int, int]
    fps: float
    placeholders: list[tuple[int, str]]
    source_only: int
    residual_median_mm: np.ndarray
    residual_rms_mm: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    loop_s: float = 0.0  # wall time of the frame loop (render, composite, encode; no set-up)
    loop_cpu_s: float = 0.0  # CPU time of this process (all threads) over the frame loop
    incomplete: str = ""  # why the result is not whole (a killed or running run), or ""
    # CPU ms per frame (median) of each thread: "read" (decoding ahead), "loop" (render,
    # composite, panels), "encode" (libx264 on one thread, muxing): their sum is what one core
    # spends per frame
    thread_cpu_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Layout:
    """Pixel layout of a QA frame for a W×H source (see the module docstring)."""

    width: int  # of the source image
    height: int
    panel_width: int
    top_height: int  # of the image row: at least 400 pixels, so that small sources keep legible panels
    residual_height: int
    status_height: int
    curves_height: int

    @classmethod
    def for_image(cls, width: int, height: int, panel_width: int) -> Layout:
        top = max(height, 400)
        return cls(width, height, panel_width, top, top // 2, 24, max(height // 4, 80))

    @property
    def size(self) -> tuple[int, int]:
        """(w, h) of the frame, both even (H.264 with yuv420p halves the chroma planes)."""
        w = self.width + self.panel_width
        h = self.top_height + self.status_height + self.curves_height
        return w + w % 2, h + h % 2


def model_vertices(rig: Any, weights: np.ndarray, cam_from_head: np.ndarray) -> np.ndarray:
    """The rig posed in the camera frame: weights (m,) in rig order, cam_from_head (4, 4) ->
    (V, 3) float32 metres."""
    import torch

    w = torch.as_tensor(np.asarray(weights), dtype=rig.neutral.dtype)
    v = rig.evaluate(w).double().numpy()
    T = np.asarray(cam_from_head, np.float64)
    # v_cam[i, c] = sum_d R[c, d] v[i, d] + t[c]
    return (v @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def _rig_order(rig_names: tuple[str, ...], result_names: tuple[str, ...], where: Path) -> np.ndarray:
    """Columns of the result's weights in the rig's order; QAError naming differences."""
    missing = [n for n in rig_names if n not in result_names]
    extra = [n for n in result_names if n not in rig_names]
    if missing or extra:
        raise QAError(
            f"{where}: the result's shapes differ from the rig's (not in the result: {missing[:8]}, "
            f"not in the rig: {extra[:8]}); pass the rig that was tracked"
        )
    return np.array([result_names.index(n) for n in rig_names], dtype=np.int64)


def _match_source(source: Any, times: np.ndarray, where: str) -> np.ndarray:
    """For each result time, the source position with the same timestamp, or -1."""
    stamps = getattr(source, "timestamps", None)
    if stamps is None or not hasattr(source, "__getitem__"):
        raise QAError(f"{where}: QA needs a recording (random access by frame), not a live source")
    from track.result import match_times

    return match_times(stamps, times)


def _bar_shapes(weights: np.ndarray, names: tuple[str, ...], n: int) -> list[int]:
    """Rig positions of the ``n`` shapes most active over the take (95th percentile), rig order."""
    m = len(names)
    if n == 0 or n >= m:
        return list(range(m))
    posed = weights[np.isfinite(weights).all(1)]
    activity = np.percentile(posed, 95, axis=0) if len(posed) else np.zeros(m)
    top = np.argsort(-activity, kind="stable")[:n]
    return sorted(int(k) for k in top)


def _residual_of(entry: dict[str, Any]) -> float | None:
    """The tracker's residual RMS (metres) of a frame: the expression fit's, else ICP's."""
    expr = entry.get("expression")
    if isinstance(expr, dict) and expr.get("geometry_rms_m") is not None:
        return float(expr["geometry_rms_m"])
    value = entry.get("rmse_m")
    return float(value) if value is not None else None


def _tracker_fps(entry: dict[str, Any]) -> float | None:
    total = (entry.get("timings_ms") or {}).get("total")
    return 1000.0 / float(total) if total else None


def _open_video(path: Path, size: tuple[int, int], fps: float, cfg: QAConfig) -> tuple[Any, Any]:
    try:
        import av
    except ImportError as e:
        raise MissingExtraError("av", "video", "the QA video") from e
    container = av.open(str(path), mode="w", format="mp4")
    rate = Fraction(fps).limit_denominator(1001)
    stream = container.add_stream("libx264", rate=rate)
    stream.width, stream.height = size
    stream.pix_fmt = "yuv420p"
    stream.codec_context.time_base = 1 / rate
    stream.options = {"crf": str(cfg.crf), "preset": cfg.preset}
    # one libx264 thread: it runs beside the frame loop on a thread of its own already, and
    # frame threads cost more CPU in all than they save (measured: 4.0-4.8 vs 4.3-5.0 ms per
    # frame with ultrafast) on a machine whose cores are all taken
    stream.codec_context.thread_count = 1
    return container, stream


class FrameComposer:
    """Builds the QA frames of one result: the model render, the overlay and the panels.

    ``run`` drives it frame by frame; tests call ``model_view`` to check the overlay's
    alignment on the same path. Holds a ``ModelRenderer``: ``close()`` it (or use ``with``).
    """

    def __init__(self, cfg: QAConfig, result: Any, rig: Any, intrinsics: Any) -> None:
        from torchface.models.names import ARKIT52, mapping_for
        from torchface.render import overlay as ov

        self.cfg, self.result, self.rig, self.K = cfg, result, rig, intrinsics
        self._ov = ov
        self._cv2 = ov.import_cv2()
        order = _rig_order(tuple(rig.names), result.names, Path(result.dir))
        self.weights = result.weights[:, order]  # (T, m) in the rig's order
        mapping = mapping_for(rig.names)
        arkit = self.weights @ mapping.to_arkit.numpy().T  # (T, 52); rows without a pose stay NaN
        self.curves = {n: arkit[:, ARKIT52.index(n)] for n in MAIN_SHAPES if n not in mapping.missing}
        self.bars = _bar_shapes(self.weights, tuple(rig.names), cfg.shapes)
        self.layout = Layout.for_image(intrinsics.width, intrinsics.height, cfg.panel_width)
        L, pw = self.layout, cfg.panel_width
        title = (
            "weights" if len(self.bars) == len(rig.names) else f"weights (top {len(self.bars)} of the take)"
        )
        self._bars = ov.WeightBars(
            (pw, L.top_height - L.residual_height), [rig.names[k] for k in self.bars], title
        )
        self._curves = ov.CurvesPanel((self.layout.size[0], L.curves_height), list(self.curves), cfg.window_s)
        self._residual = ov.ResidualPanel((pw, L.residual_height), cfg.residual_range_mm)
        self._curve_values = list(self.curves.values())
        # the key to the image: what the blue shading, the yellow contour (and the edges) are
        self._legend = [(f"tracked model ({cfg.alpha:.0%} opaque)", ov.TINT_RGB, "fill")]
        if cfg.outline:
            self._legend.append(("model silhouette", ov.OUTLINE_RGB, "line"))
        if cfg.wireframe:
            self._legend.append(("visible edges", ov.WIREFRAME_RGB, "line"))
        self._tri = rig.triangles
        self._wireframe = ov.Wireframe(rig.triangles.numpy()) if cfg.wireframe else None
        self._Kmat = intrinsics.K().double().numpy()
        self.renderer = ov.ModelRenderer(intrinsics)
        T = result.frames
        self.residual_median_mm = np.full(T, np.nan)
        self.residual_rms_mm = np.full(T, np.nan)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> FrameComposer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def model_view(self, i: int) -> tuple[np.ndarray, Any]:
        """Frame ``i``'s tracked mesh: vertices (V, 3) in the camera frame and its ``ModelView``."""
        verts = model_vertices(self.rig, self.weights[i], self.result.cam_from_head[i])
        return verts, self.renderer.render_view(verts, self._tri)

    def compose(
        self, i: int, frame: Any, why: str = "", out: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict[str, float]]:
        """The QA frame (h, w, 3) uint8 of result frame ``i`` over source ``frame`` (None: a
        placeholder saying ``why``), drawn into ``out`` (``layout.size``; a new array if None),
        and the ms spent per stage (render, composite, panels)."""
        ov, cfg, result, L = self._ov, self.cfg, self.result, self.layout
        t1 = time.perf_counter()
        w, h = L.size
        if out is None:
            out = np.zeros((h, w, 3), np.uint8)
        elif out.shape != (h, w, 3) or out.dtype != np.uint8:
            raise QAError(f"compose: out must be ({h}, {w}, 3) uint8, got {out.shape} {out.dtype}")
        canvas = out
        entry = result.per_frame[i]
        H, Wd, pw = L.height, L.width, cfg.panel_width
        posed = bool(result.has_pose[i]) and frame is not None
        # every region below is overwritten whole each frame, so a reused canvas needs no clearing
        image = canvas[:H, :Wd]  # drawn in place: no copy of the source image per frame
        residual_area = canvas[: L.residual_height, Wd : Wd + pw]
        t2 = t3 = t1
        if frame is None:
            image[:] = 70
            ov.lost_mark(image, why, label="NO IMAGE")
            self._residual.draw(None, None, "no image", out=residual_area)
        elif posed:
            verts, view = self.model_view(i)
            t2 = time.perf_counter()
            ov.composite(frame.color, view, cfg.alpha, out=image)
            if self._wireframe is not None:
                self._wireframe.draw(image, verts, self._Kmat, view.box_depth, box=view.box)
            if cfg.outline:
                ov.draw_outline(image, view.box_mask, offset=view.box[:2])
            ov.draw_legend(image, self._legend)
            # the residual in the model's window only: outside it there is no model
            r = ov.depth_residual(view.crop(frame.depth), view.box_depth)
            stats = ov.residual_stats(r, view.box_mask)
            self.residual_median_mm[i], self.residual_rms_mm[i] = stats.median_abs_mm, stats.rms_mm
            self._residual.draw_view(r, view, out=residual_area)
            t3 = time.perf_counter()
        else:
            image[:] = frame.color
            ov.lost_mark(image, str(entry.get("reason") or result.status[i]))
            self._residual.draw(None, None, "no pose", out=residual_area)
            t2 = t3 = time.perf_counter()
        # the panels are drawn in their places in the canvas
        values = self.weights[i, self.bars] if posed else None
        self._bars.draw(values, out=canvas[L.residual_height : L.top_height, Wd : Wd + pw])
        text, colour = _status_text(i, result, entry, self.residual_median_mm[i], why)
        y = L.top_height
        ov.status_line(w, text, L.status_height, colour, out=canvas[y : y + L.status_height])
        y += L.status_height
        now = float(result.times[i])
        self._curves.draw(result.times, self._curve_values, now, out=canvas[y : y + L.curves_height])
        t4 = time.perf_counter()
        return canvas, {"render": (t2 - t1) * 1e3, "composite": (t3 - t2) * 1e3, "panels": (t4 - t3) * 1e3}


class _Encoder:
    """Encodes and muxes video frames, on a thread of its own fed through a bounded queue
    (``threaded``) or in ``put`` itself.

    libx264 and the muxer release the GIL, so a thread overlaps encoding with rendering the next
    frames where a core is free for it; the queue bounds the frames held in memory. An error in
    the thread is raised in the caller's thread by the next ``put`` or by ``finish``. ``stop``
    ends the thread (without flushing) and is safe to call after ``finish``; call it before
    closing the container.

    The frames are drawn in place: ``frame`` hands out an RGB video frame and its pixels as an
    array, one the thread has encoded (libx264 takes a converted copy, so its buffer is free
    again) or, while none is, a new black one; no canvas is copied into a frame per frame.
    """

    DEPTH = 4  # frames queued: enough to ride out a slow frame, few enough to hold little memory

    def __init__(self, container: Any, stream: Any, threaded: bool = True) -> None:
        import queue
        import threading

        self._container, self._stream = container, stream
        self._queue: queue.Queue[Any] = queue.Queue(self.DEPTH)
        self._free: queue.SimpleQueue[tuple[Any, np.ndarray]] = queue.SimpleQueue()
        self._full, self._empty = queue.Full, queue.Empty
        self._pixels: dict[int, np.ndarray] = {}  # of the frames handed out, by id
        self._error: BaseException | None = None
        self._abort = False
        self.encode_ms: list[float] = []  # per frame, in the thread
        self.encode_cpu_ms: list[float] = []
        self.threaded = threaded
        self._thread = threading.Thread(target=self._loop, name="qa-encode", daemon=True)
        if threaded:
            self._thread.start()

    def _encode(self, vf: Any) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self._free.put((vf, self._pixels[id(vf)]))
        self.encode_ms.append((time.perf_counter() - t0) * 1e3)
        self.encode_cpu_ms.append((time.thread_time() - c0) * 1e3)

    def _flush(self) -> None:
        for packet in self._stream.encode():  # the encoder's delayed frames
            self._container.mux(packet)

    def _loop(self) -> None:
        try:
            while True:
                vf = self._queue.get()
                if vf is None or self._abort:
                    break
                self._encode(vf)
            if not self._abort:
                self._flush()
        except BaseException as e:  # handed to the caller's thread
            self._error = e

    def _raise(self) -> None:
        if self._error is not None:
            raise QAError(f"encoding the QA video failed: {self._error}") from self._error

    def frame(self, size: tuple[int, int]) -> tuple[Any, np.ndarray]:
        """An rgb24 video frame of ``size`` (w, h) to draw into and its pixels (h, w, 3) uint8,
        a view of its buffer (what was drawn into it last time, or black)."""
        try:
            return self._free.get_nowait()
        except self._empty:
            import av

            w, h = size
            vf = av.VideoFrame(w, h, "rgb24")
            plane = vf.planes[0]
            rows = np.frombuffer(memoryview(plane), np.uint8).reshape(h, plane.line_size)
            pixels = rows[:, : 3 * w].reshape(h, w, 3)
            pixels[:] = 0
            self._pixels[id(vf)] = pixels  # vf holds its buffer: the id stays its own
            return vf, pixels

    def put(self, vf: Any) -> None:
        """Queue one frame (blocks while the queue is full; without a thread, encode it);
        raises the encoder's error if any."""
        if not self.threaded:
            self._raise()
            try:
                if vf is None:
                    self._flush()
                else:
                    self._encode(vf)
            except Exception as e:
                self._error = e
                self._raise()
            return
        while True:
            self._raise()
            if not self._thread.is_alive():
                raise QAError("encoding the QA video failed: the encoder thread ended early")
            try:
                self._queue.put(vf, timeout=0.1)
                return
            except self._full:
                continue

    def finish(self) -> None:
        """Encode what is queued, flush the encoder and wait for the thread; raises its error."""
        self.put(None)
        if self.threaded:
            self._thread.join()
        self._raise()

    def stop(self) -> None:
        if self._thread.is_alive():
            self._abort = True
            # wakes a thread waiting on an empty queue; a busy one sees the flag at its next frame
            with contextlib.suppress(self._full):
                self._queue.put_nowait(None)
            self._thread.join()


def _read_timed(source: Any, position: int, where: str, intrinsics: Any) -> tuple[Any, str, float]:
    """``_read`` and the CPU ms it took on the reader thread."""
    c0 = time.thread_time()
    frame, why = _read(source, position, where, intrinsics)
    return frame, why, (time.thread_time() - c0) * 1e3


def _read(source: Any, position: int, where: str, intrinsics: Any) -> tuple[Any, str]:
    """Source frame ``position`` (or None) and why it could not be used."""
    from torchface.render.overlay import check_image
    from torchface.sensors._images import FrameDecodeError

    if position < 0:
        return None, "not in the source"
    try:
        frame = source[position]
        check_image(f"{where} frame {position}", frame.color, intrinsics)
        if frame.depth.shape != frame.color.shape[:2]:
            raise QAError(f"{where} frame {position}: depth {frame.depth.shape} and colour differ in size")
    except FrameDecodeError as e:
        return None, f"unreadable {Path(e.file).name}: {e.reason}"
    except TorchfaceError as e:
        return None, f"unreadable: {e}"
    return frame, ""


def run(cfg: QAConfig, progress: Callable[[int, int], None] | None = None) -> QAResult:
    """Write the QA video (and the summary picture) of ``cfg.result`` over ``cfg.source``."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from torchface.io.atomic import atomic_path
    from torchface.models import open_rig
    from torchface.sensors.sources import open_source
    from track.result import load_result
    from track.rig_record import RigMismatchError, check_result_rig

    t_start = time.perf_counter()
    # llvmpipe's rasteriser threads cost more than they give here, where the reader and the
    # encoder threads already take the other cores (measured on this 2-core machine: 6.1-6.7
    # instead of 7.3-8.8 ms of CPU per model render, and less wall time). Mesa reads it once,
    # when the process creates its first OSMesa context; the caller's own setting wins.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    result = load_result(cfg.result)
    if result.frames == 0:
        raise QAError(f"{cfg.result}: the result has no frames")
    if not result.complete:  # QA of the frames so far is what one looks at while a run goes wrong
        log.warning("QA of an incomplete result: %s", result.incomplete_reason())
    rig = open_rig(cfg.rig)
    try:
        check_result_rig(result.meta, rig, cfg.rig, cfg.result, hint="pass the rig it was tracked with")
    except RigMismatchError as e:
        raise QAError(str(e)) from None
    source = open_source(cfg.source)
    T = result.frames if cfg.max_frames is None else min(result.frames, cfg.max_frames)
    placeholders: list[tuple[int, str]] = []
    stage: dict[str, list[float]] = {s: [] for s in STAGES}
    cpu: dict[str, list[float]] = {"read": [], "loop": [], "encode": []}
    threads_before = torch.get_num_threads()
    # per-frame tensors are small: a second intra-op thread only contends (measured: vertex
    # normals 2 ms on one thread, 100 ms on two on this loaded 2-core machine)
    torch.set_num_threads(1)
    pool = ThreadPoolExecutor(1, thread_name_prefix="qa-read")  # decode ahead while rendering
    try:
        positions = _match_source(source, result.times[:T], cfg.source)
        if T and not bool((positions >= 0).any()):
            raise QAError(
                f"{cfg.source}: none of the result's {T} frame times are in this source (the result "
                f"was tracked from {result.meta.get('source')!r})"
            )
        stamps = source.timestamps  # type: ignore[attr-defined]
        source_only = len(stamps) - len(set(positions[positions >= 0].tolist()))
        if source_only and cfg.max_frames is None:
            log.info("%s: %d source frames are not in the result (not shown)", cfg.source, source_only)
        K = source.intrinsics
        with FrameComposer(cfg, result, rig, K) as composer, atomic_path(cfg.out) as tmp:
            size = composer.layout.size
            container, stream = _open_video(tmp, size, result.fps, cfg)
            threaded = cfg.encode_thread
            if threaded is None:
                threaded = len(os.sched_getaffinity(0)) >= 3
            encoder = _Encoder(container, stream, threaded)
            try:
                rate = float(stream.codec_context.rate)
                loop_t0, loop_c0 = time.perf_counter(), time.process_time()
                last_pts = -1
                ahead = 3

                def read_ahead(j: int) -> Any:
                    return pool.submit(_read_timed, source, int(positions[j]), cfg.source, K)

                pending = [read_ahead(j) for j in range(min(ahead, T))]
                for i in range(T):
                    t0 = time.perf_counter()
                    frame, why, read_cpu = pending.pop(0).result()
                    cpu["read"].append(read_cpu)
                    if i + ahead < T:
                        pending.append(read_ahead(i + ahead))
                    stage["read"].append((time.perf_counter() - t0) * 1e3)
                    if frame is None:
                        placeholders.append((i, why))
                        log.warning("QA frame %d (source index %d): %s", i, int(result.indices[i]), why)
                    c0 = time.thread_time()
                    # drawn straight into a video frame's buffer: compose overwrites every
                    # region it draws, and a new frame's others stay black
                    vf, canvas = encoder.frame(size)
                    _, ms = composer.compose(i, frame, why, out=canvas)
                    for k, v in ms.items():
                        stage[k].append(v)
                    # presentation time from the take's clock; never two frames on one tick
                    pts = max(last_pts + 1, int(round((result.times[i] - result.times[0]) * rate)))
                    vf.pts, last_pts = pts, pts
                    vf.time_base = stream.codec_context.time_base
                    cpu["loop"].append((time.thread_time() - c0) * 1e3)
                    encoder.put(vf)
                    if progress is not None:
                        progress(i + 1, T)
                encoder.finish()
                loop_s, loop_cpu_s = time.perf_counter() - loop_t0, time.process_time() - loop_c0
                stage["encode"], cpu["encode"] = encoder.encode_ms, encoder.encode_cpu_ms
            finally:
                encoder.stop()  # before the container closes: the thread must not touch it after
                container.close()
        med, rms = composer.residual_median_mm[:T], composer.residual_rms_mm[:T]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        source.close()
        torch.set_num_threads(threads_before)
    timings = {k: float(np.median(v)) if v else 0.0 for k, v in stage.items()}
    thread_cpu = {k: float(np.median(v)) if v else 0.0 for k, v in cpu.items()}
    log.info("QA video %s: %d frames, per stage (median ms) %s", cfg.out, T, timings)
    summary = None
    if cfg.summary is not None:
        summary = write_summary(
            result, cfg.summary, composer.weights[:T], tuple(rig.names), composer.curves, med, rms, T
        )
    return QAResult(
        Path(cfg.out), summary, T, size, result.fps, placeholders, source_only, med, rms, timings,
        time.perf_counter() - t_start, loop_s, loop_cpu_s, result.incomplete_reason(), thread_cpu,
    )  # fmt: skip


def _status_text(
    i: int, result: Any, entry: dict[str, Any], stats_med: float, why: str
) -> tuple[str, tuple[int, int, int]]:
    status = result.status[i]
    head = f"frame {i + 1}/{result.frames} (#{int(result.indices[i])})  t {result.times[i]:.2f} s  "
    if why:
        return head + f"{status}, no image: {why}"[:160], (255, 190, 90)
    if not result.has_pose[i]:
        reason = entry.get("reason") or ""
        return head + f"LOST  {reason}"[:160], (255, 90, 90)
    parts = [status]
    res = _residual_of(entry)
    if res is not None:
        parts.append(f"tracker rms {res * 1000:.2f} mm")
    if np.isfinite(stats_med):
        parts.append(f"QA median |d-m| {stats_med:.2f} mm")
    fps = _tracker_fps(entry)
    if fps is not None:
        parts.append(f"tracker {fps:.0f} fps")
    return head + "  ".join(parts), (235, 235, 235)


def write_summary(
    result: Any,
    path: Path,
    weights: np.ndarray,
    names: tuple[str, ...],
    curves: dict[str, np.ndarray],
    qa_median_mm: np.ndarray,
    qa_rms_mm: np.ndarray,
    T: int,
) -> Path:
    """The take on one page: weights as a heat map (shapes that move) and the main shapes'
    curves, the residuals over time (the tracker's and the QA render's), lost frames shaded.

    weights: (T, m) rig order, NaN without a pose; curves: ARKit name -> (T_all,) values
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise MissingExtraError("matplotlib", "plots", "the QA summary picture") from e
    from torchface.io.atomic import atomic_path
    from torchface.render import overlay as ov

    t = result.times[:T]
    lost = ~result.has_pose[:T]
    step = 1.0 / result.fps
    posed = weights[~lost]
    active = np.flatnonzero(np.nanmax(posed, axis=0) > 0.05) if len(posed) else np.array([], int)
    fig, axes = plt.subplots(
        3,
        1,
        figsize=(12, 9),
        layout="constrained",
        sharex=True,
        gridspec_kw={"height_ratios": [max(len(active), 4) / 8 + 1, 1.2, 1]},
    )
    ax = axes[0]
    if len(active):
        heat = np.ma.masked_invalid(weights[:, active].T)
        cmap = plt.get_cmap("magma").with_extremes(bad=(0.55, 0.55, 0.55))
        im = ax.imshow(
            heat, aspect="auto", interpolation="nearest", cmap=cmap, vmin=0, vmax=1,
            extent=(t[0] - step / 2, t[-1] + step / 2, len(active) - 0.5, -0.5),
        )  # fmt: skip
        ax.set_yticks(range(len(active)))
        ax.set_yticklabels([names[k] for k in active], fontsize=max(4, min(8, 400 // max(len(active), 1))))
        # the subject's left and right shapes in the darker blue and vermillion of the same palette
        side_rgb = {"left": (0.0, 0.45, 0.70), "right": (0.84, 0.37, 0.0)}
        for label, k in zip(ax.get_yticklabels(), active):
            label.set_color(side_rgb.get(ov.side_of(names[k])[0], "black"))
        # the bar spans all rows: stealing width from the heat map alone would misalign its time axis
        fig.colorbar(im, ax=list(axes), pad=0.01, fraction=0.025, aspect=40, label="weight")
    ax.set_title(
        f"weights of the shapes that move (> 0.05), {len(active)} of {len(names)}; grey = no pose; "
        "names: subject's left blue, right vermillion"
    )
    ax = axes[1]
    # the video's colours: a left/right pair cool and warm (colour-blind safe), the right dashed
    for (name, values), style in zip(curves.items(), ov.series_styles(list(curves))):
        colour = tuple(c / 255 for c in style.colour)
        ax.plot(t, values[:T], lw=1.4, label=name, color=colour, ls="--" if style.dashed else "-")
    ax.set_facecolor((0.12, 0.12, 0.13))  # the palette is chosen for a dark ground, as in the video
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("weight")
    ax.legend(loc="upper right", fontsize=8, ncol=3, facecolor=(0.2, 0.2, 0.22), labelcolor="white")
    ax.set_title("main shapes (ARKit names; subject's left solid, right dashed)")
    ax = axes[2]
    tracker = np.array([(_residual_of(e) or np.nan) * 1000 for e in result.per_frame[:T]])
    tracker[lost] = np.nan
    ax.plot(t, tracker, lw=1.2, label="tracker geometry RMS")
    ax.plot(t, qa_median_mm, lw=1.2, label="QA median |data - model|")
    ax.plot(t, qa_rms_mm, lw=1.0, alpha=0.7, label="QA RMS (|r| < 30 mm)")
    ax.set_ylabel("mm")
    ax.set_xlabel("time (s)")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("depth residual")
    edges = np.flatnonzero(np.diff(np.concatenate(([0], lost.astype(np.int8), [0]))))
    for a, b in zip(edges[::2], edges[1::2]):
        for ax in axes:
            ax.axvspan(t[a] - step / 2, t[b - 1] + step / 2, color=(0.9, 0.2, 0.2), alpha=0.25, lw=0)
    n_lost = int(lost.sum())
    fig.suptitle(
        f"{Path(result.dir).name}: {T} frames at {result.fps:.1f} fps, {n_lost} lost (red)"
        + (f"; source {result.meta.get('source')}" if result.meta.get("source") else "")
    )
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    log.info("wrote %s", path)
    return Path(path)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, help="the recording that was tracked (tum:DIR, rec:DIR, ...)")
    p.add_argument("--result", required=True, help="the tracking result folder (torchface-track batch --out)")
    p.add_argument("--rig", required=True, help="the rig that was tracked (.npz or 'default')")
    p.add_argument("--out", required=True, help="the QA video (.mp4)")
    p.add_argument("--summary", default=None, help="also write the summary picture (.png)")
    p.add_argument("--wireframe", action="store_true", help="draw the mesh's visible edges")
    p.add_argument("--no-outline", action="store_true", help="do not draw the silhouette's contour")
    p.add_argument(
        "--shapes", type=int, default=12, help="weight bars for the N most active shapes (0 = all)"
    )
    p.add_argument("--panel-width", type=int, default=320, help="pixels of the right-hand panels")
    p.add_argument("--alpha", type=float, default=0.55, help="opacity of the shaded mesh (0-1)")
    p.add_argument("--range-mm", type=float, default=10.0, help="the residual colour map spans +-this")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")


def main(args: argparse.Namespace) -> None:
    from torchface.cli_common import Progress

    cfg = QAConfig(
        source=args.source, result=Path(args.result), rig=args.rig, out=Path(args.out),
        summary=None if args.summary is None else Path(args.summary), wireframe=args.wireframe,
        outline=not args.no_outline,
        shapes=args.shapes, panel_width=args.panel_width, alpha=args.alpha,
        residual_range_mm=args.range_mm, max_frames=args.max_frames,
    )  # fmt: skip
    with Progress("qa video") as bar:
        r = run(cfg, progress=bar)
    print(
        f"wrote {r.video}: {r.frames} frames {r.size[0]}x{r.size[1]} at {r.fps:.2f} fps "
        f"in {r.wall_s:.1f} s (frame loop {r.frames / max(r.loop_s, 1e-9):.1f} frames/s)"
    )
    if r.placeholders:
        print(f"  {len(r.placeholders)} frames shown as placeholders:")
        for i, why in r.placeholders[:10]:
            print(f"    frame {i}: {why}")
    med = r.residual_median_mm[np.isfinite(r.residual_median_mm)]
    if len(med):
        print(
            f"  QA depth residual: median |data - model| {np.median(med):.2f} mm over {len(med)} posed frames"
        )
    if r.summary is not None:
        print(f"wrote {r.summary}")
    if r.incomplete:
        print(f"warning: {r.incomplete}", file=sys.stderr)
