"""Video decoding (PyAV) and segmentation of the subject into float silhouettes.

Modules: :mod:`~worker.video.types` (limits, probe results, frames, masks), :mod:`~worker.video.container`
(sniffing and bounded header parsing), :mod:`~worker.video.decode` (opening, probing, reading),
:mod:`~worker.video.segment` (silhouettes) and :mod:`~worker.video.stream` (a long video, one window
of frames at a time). This package exports the public names of the first four.

Three public steps, each typed and safe on untrusted files:

- :func:`probe_video` reads the container header (and, by default, decodes the first frame) and
  checks it against :class:`VideoLimits`; the service calls it before queueing a job.
- :func:`read_frames` decodes the first ``num_frames`` frames at or after ``start_s``, or resamples
  the span ``[start_s, start_s + span_s)`` into exactly ``num_frames`` frames; it probes first, so
  every probe error can come from it too.
- :func:`segment` turns decoded frames into float masks in [0, 1] (1 = subject).

Accepted containers, sniffed from the first bytes (the file name is never trusted): ISO base media
(``.mp4``, ``.mov``, ``.m4v``: ``ftyp``/``moov``/``mdat``/... box at offset 4), Matroska/WebM (EBML
magic ``1A 45 DF A3``) and GIF (``GIF87a``/``GIF89a``). The demuxer is forced from the sniffed family,
the file is given to FFmpeg as a Python file object (no protocols, no external references), probing
is capped (``probesize``/``analyzeduration``) and every decoder gets ``max_pixels``. Before FFmpeg sees
the file, a small bounded parser reads the frame size the container header claims (MP4 ``tkhd``
and visual ``stsd`` entries, Matroska ``PixelWidth``/``PixelHeight``, the GIF logical screen), so a
header claiming 20000×20000 is refused without decoding anything (FFmpeg itself would report such
a stream as 0×0).

VP9/VP8 in WebM with ``alpha_mode=1`` is decoded with an explicit ``libvpx-vp9``/``libvpx`` codec
context: FFmpeg's native VP9 decoder drops the alpha plane.

Timestamps are ``(pts - start) × time_base`` in seconds, where ``start`` is the stream's
``start_time`` (else the first decoded frame's pts), in presentation (decode output) order.

Error reasons (``code/reason``; stable, listed in docs/errors.md):

==========================================  =====================================================
``unsupported_media_type/empty_file``       the file has no bytes
``unsupported_media_type/unrecognized_format``  the bytes are not MP4/MOV, Matroska/WebM or GIF
                                            (text renamed ``.mp4``, random bytes, images, ...)
``unsupported_media_type/still_image``      an ISO-BMFF still image (HEIF/AVIF brand)
``invalid_video/corrupt_container``         the container cannot be parsed (FFmpeg refuses it, an
                                            MP4 without a ``moov`` box, broken box sizes)
``invalid_video/truncated``                 an MP4 box or the Matroska Segment runs past the end
                                            of the file (GIFs are left to the decoder)
``invalid_video/no_video_stream``           no video stream (audio-only file); cover art
                                            (attached pictures) does not count
``invalid_video/multiple_video_streams``    more than one video stream
``invalid_video/unsupported_codec``         no decoder for the video codec
``invalid_video/no_frames``                 a video stream without a single decodable frame
``invalid_video/decode_error``              the decoder failed on the stream's data
``invalid_video/bad_dimensions``            a decoded frame has a zero width or height
``video_too_long/too_many_pixels``          width × height above ``max_pixels`` (header or frame)
``video_too_long/side_too_large``           width or height above ``max_side``
``video_too_long/too_long``                 duration above ``max_duration_s`` (header, or a
                                            decoded frame's time)
``video_too_long/too_many_frames``          frame count above ``max_frames`` (header estimate, or
                                            frames decoded)
``no_foreground/empty``                     segmentation found no subject pixel in any frame
``no_foreground/tiny``                      mean subject area below ``MIN_AREA`` (0.1 %) of the frame
``no_foreground/fills_frame``               mean subject area above ``MAX_AREA`` (95 %) of the frame
``invalid_parameters/num_frames``           ``num_frames`` < 1 or above ``max_frames``
``invalid_parameters/start_s``              ``start_s`` negative or not finite
``invalid_parameters/span_s``               ``span_s`` not positive/finite
``invalid_parameters/start_past_end``       the video has frames, but none at or after ``start_s``
``invalid_parameters/mode``                 unknown segmentation mode
``invalid_parameters/no_alpha_channel``     ``mode="alpha"`` on frames without alpha
``invalid_parameters/chroma_rgb``           ``mode="chroma"`` without a valid ``chroma_rgb``
``invalid_parameters/threshold``            threshold or tolerance outside (0, 1)
==========================================  =====================================================

A missing path raises the usual ``FileNotFoundError`` (a caller bug, not user input).
"""

from worker.video.container import sniff_container
from worker.video.decode import probe_video, read_frames
from worker.video.segment import MAX_AREA, MIN_AREA, REC709, segment
from worker.video.types import Segmentation, VideoFrames, VideoInfo, VideoLimits

__all__ = [
    "MAX_AREA",
    "MIN_AREA",
    "REC709",
    "Segmentation",
    "VideoFrames",
    "VideoInfo",
    "VideoLimits",
    "probe_video",
    "read_frames",
    "segment",
    "sniff_container",
]
