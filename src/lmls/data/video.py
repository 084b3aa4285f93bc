"""Video files with PyAV: encode RGB frames, decode them sequentially or at a timestamp.

lmls writes what LeRobot writes by default (AV1 through libsvtav1, yuv420p, a
keyframe every 2 frames so that random access decodes at most one extra frame)
and reads any codec FFmpeg decodes (LeRobot's AV1 through libdav1d, H.264, ...).
Several episodes share one file; each episode is a [from, to) timestamp range.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from lmls.errors import ConfigError, DatasetError

__all__ = [
    "ENCODER_STALL_S",
    "EncoderStalled",
    "VideoEncoder",
    "VideoReader",
    "VideoSettings",
    "decode_frames",
    "probe_video",
]

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr unless told not to


@dataclass(frozen=True)
class VideoSettings:
    """How videos are encoded."""

    codec: str = "libsvtav1"
    """FFmpeg encoder: libsvtav1 (AV1, LeRobot's default) or libx264 (H.264)."""
    crf: int = 30
    """Constant rate factor: lower is higher quality and larger files (LeRobot uses 30)."""
    gop: int = 2
    """Frames between keyframes; small values make random access cheap (LeRobot uses 2)."""
    pix_fmt: str = "yuv420p"
    """Pixel format of the stream; yuv420p plays everywhere and needs even sizes."""
    preset: int = 10
    """Encoder speed preset (libsvtav1: 0 slowest .. 13 fastest; ignored by libx264)."""

    def __post_init__(self) -> None:
        import av

        if self.codec not in av.codecs_available:
            raise DatasetError(f"video codec {self.codec!r} is not in this PyAV build; use libsvtav1 or libx264")
        if not 0 <= self.crf <= 63:
            raise ConfigError(f"crf must be in [0, 63], got {self.crf}")
        if self.gop < 1:
            raise ConfigError(f"gop must be >= 1, got {self.gop}")

    @property
    def codec_label(self) -> str:
        """The codec's name as LeRobot records it in info.json (av1, h264)."""
        return {"libsvtav1": "av1", "libaom-av1": "av1", "libx264": "h264"}.get(self.codec, self.codec)


ENCODER_STALL_S = 120.0
"""Seconds one frame's encoding (or the final flush) may take before the encoder is given up on. SVT-AV1 can
deadlock, every one of its threads waiting and no CPU used; without a limit the command would hang forever.
A frame takes milliseconds, so the limit is only ever reached by a stalled encoder."""


class EncoderStalled(DatasetError):
    """A video encoder made no progress for ENCODER_STALL_S; it was abandoned (its file is incomplete)."""


class _Done(threading.Event):
    result: object = None
    error: BaseException | None = None


class _EncoderThread:
    """Runs one encoder's calls on a thread of its own, so that a call that never returns (a deadlocked
    encoder) can be given up on while the caller goes on; the abandoned thread is a daemon and dies with the
    process."""

    def __init__(self, name: str) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (job := self._jobs.get()) is not None:
            work, done = job
            try:
                done.result = work()
            except BaseException as err:  # handed to the caller, who raises it
                done.error = err
            done.set()

    def call(self, work: Callable[[], object], timeout: float) -> object:
        """`work()`'s result (or its exception); TimeoutError when it has not returned within `timeout` s."""
        done = _Done()
        self._jobs.put((work, done))
        if not done.wait(timeout):
            raise TimeoutError
        if done.error is not None:
            raise done.error
        return done.result

    def stop(self) -> None:
        self._jobs.put(None)


class VideoEncoder:
    """Appends RGB uint8 frames of one size to an MP4 file at a constant frame rate.

    The encoder runs on a thread of its own: a frame (or the final flush) that takes longer than
    ENCODER_STALL_S raises EncoderStalled and the encoder is abandoned, rather than the command hanging."""

    def __init__(self, path: Path, fps: int, width: int, height: int, settings: VideoSettings) -> None:
        import av

        if width % 2 or height % 2:
            raise DatasetError(f"{path}: {settings.pix_fmt} video needs even frame sizes, got {width}x{height}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.width, self.height, self.fps = width, height, fps
        self.frames_written = 0
        self.bytes_written = 0
        """Compressed bytes handed to the file so far (lags the frames by the encoder's lookahead)."""
        # PyAV writes through a Python file: a write that fails (a full disk) raises OSError, where FFmpeg's own
        # file writer can crash the process while closing the file after a failed write
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._container = av.open(self._file, mode="w", format=self.path.suffix.lstrip(".") or "mp4")
        except BaseException:
            self._file.close()
            raise
        self._stream = self._container.add_stream(settings.codec, rate=fps)
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = settings.pix_fmt
        self._stream.time_base = Fraction(1, fps)
        self._stream.codec_context.gop_size = settings.gop
        options = {"crf": str(settings.crf), "g": str(settings.gop)}
        if settings.codec == "libsvtav1":
            options["preset"] = str(settings.preset)
        elif settings.codec == "libx264":
            options["preset"] = "veryfast"
        self._stream.options = options
        self._codec = settings.codec
        self._thread = _EncoderThread(f"encode {self.path.name}")

    def _call(self, work: Callable[[], object]) -> object:
        try:
            return self._thread.call(work, ENCODER_STALL_S)
        except TimeoutError:
            self._container = None  # abandoned with its thread: never flushed or closed
            self._file.close()
            raise EncoderStalled(
                f"{self.path}: the {self._codec} encoder made no progress for {ENCODER_STALL_S:g} s (SVT-AV1 can "
                "deadlock with all its threads waiting); it was abandoned and its file is incomplete"
            ) from None

    def write(self, frame: np.ndarray) -> None:
        """Encodes one (H, W, 3) uint8 RGB frame."""
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise DatasetError(
                f"{self.path}: frames must be ({self.height}, {self.width}, 3) uint8, got {frame.shape} {frame.dtype}"
            )
        if self._container is None:
            raise DatasetError(f"{self.path}: the encoder is closed")
        frame = np.ascontiguousarray(frame)
        self._call(lambda: self._encode(frame))
        self.frames_written += 1

    def _encode(self, frame: np.ndarray | None) -> None:
        """Runs on the encoder's thread: encodes `frame` (None: flushes) and muxes what the encoder gives back."""
        import av

        if frame is None:
            packets = self._stream.encode()
        else:
            video_frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
            video_frame.pts = self.frames_written
            packets = self._stream.encode(video_frame)
        for packet in packets:
            self.bytes_written += packet.size
            self._container.mux(packet)

    def _finish(self) -> None:
        try:
            self._encode(None)
        finally:
            try:
                self._container.close()
            finally:
                self._file.close()

    def close(self) -> None:
        """Flushes the encoder and closes the file (an abandoned encoder's file is left as it is)."""
        if self._container is None:
            self._thread.stop()
            return
        try:
            self._call(self._finish)
        finally:
            self._container = None
            self._thread.stop()

    def __enter__(self) -> VideoEncoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _decode_errors() -> tuple[type[BaseException], ...]:
    """What PyAV raises on a damaged file: FFmpeg's errors, and Python's where a damaged header decodes to junk
    (metadata that is not UTF-8, a frame without a timestamp, an impossible size)."""
    import av

    return (av.error.FFmpegError, UnicodeDecodeError, ValueError, TypeError, OverflowError, MemoryError)


def _open(path: Path):
    import av

    if not Path(path).is_file():
        raise DatasetError(f"{path}: video file is missing")
    try:
        container = av.open(str(path))
    except _decode_errors() as err:
        reason = getattr(err, "strerror", None) or f"{type(err).__name__}: {err}"
        raise DatasetError(f"{path}: cannot open video, truncated or corrupt? ({reason})") from None
    if not container.streams.video:
        container.close()
        raise DatasetError(f"{path}: has no video stream")
    codec = container.streams.video[0].codec_context
    if codec is None or not codec.width or not codec.height:  # PyAV would crash decoding such a stream
        container.close()
        raise DatasetError(f"{path}: its video stream names no decodable codec or frame size (a damaged header?)")
    return container


def probe_video(path: Path) -> dict[str, object]:
    """Codec, size, pixel format and frame rate of the first video stream."""
    with _open(path) as container:
        stream = container.streams.video[0]
        return {
            "codec": stream.codec_context.name,
            "width": stream.codec_context.width,
            "height": stream.codec_context.height,
            "pix_fmt": stream.codec_context.pix_fmt,
            "fps": float(stream.average_rate or stream.base_rate or 0),
            "frames": stream.frames,
        }


def decode_frames(path: Path, start_s: float = 0.0, end_s: float = float("inf")) -> Iterator[tuple[float, np.ndarray]]:
    """Yields (timestamp in seconds, (H, W, 3) uint8 RGB) for frames with start_s <= t < end_s."""
    with _open(path) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        try:
            tb = float(stream.time_base)
            if start_s > 0:
                container.seek(int(start_s / tb), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = frame.pts * tb
                if t < start_s - 1e-6:
                    continue
                if t >= end_s - 1e-6:
                    break
                yield t, frame.to_ndarray(format="rgb24")
        except _decode_errors() as err:
            raise DatasetError(f"{path}: video is truncated or corrupt ({type(err).__name__}: {err})") from None


class VideoReader:
    """Random access to frames of one video by timestamp.

    Keeps the file open and decodes forward from the nearest keyframe; reading
    frames in increasing order never seeks twice.
    """

    def __init__(self, path: Path, tolerance_s: float = 1e-4) -> None:
        self.path = Path(path)
        self._container = _open(self.path)
        self._stream = self._container.streams.video[0]
        try:
            self._tb = float(self._stream.time_base)
        except _decode_errors() as err:
            self._container.close()
            raise DatasetError(f"{path}: video has no usable time base ({type(err).__name__}: {err})") from None
        self._tolerance = tolerance_s
        self._iter: Iterator | None = None
        self._last_t = float("inf")

    def frame_at(self, timestamp_s: float) -> np.ndarray:
        """The (H, W, 3) uint8 RGB frame shown at `timestamp_s`."""
        try:
            if self._iter is None or timestamp_s <= self._last_t or timestamp_s - self._last_t > 1.0:
                self._container.seek(int(max(timestamp_s - self._tolerance, 0) / self._tb), stream=self._stream)
                self._iter = self._container.decode(self._stream)
            for frame in self._iter:
                t = frame.pts * self._tb
                self._last_t = t
                if t >= timestamp_s - self._tolerance:
                    if t > timestamp_s + self._tolerance:
                        break
                    return frame.to_ndarray(format="rgb24")
        except _decode_errors() as err:
            self._iter = None
            raise DatasetError(f"{self.path}: video is truncated or corrupt ({type(err).__name__}: {err})") from None
        self._iter = None
        raise DatasetError(f"{self.path}: no frame at t={timestamp_s:.4f} s (video truncated?)")

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
