"""dlib's face detector and 68-point shape predictor, in this process or serving another over pipes.

``facereg landmark`` runs :func:`serve` in a child process before the structural matching
(:func:`facereg.landmarks.detect2d.require_detector` with ``prefetch``): loading the 100 MB shape
predictor (0.5-0.9 s here) then runs on the second core while the matching runs on the first, so
the first detection finds it loaded. A thread could not do that: dlib holds the GIL while it
reads the model (measured 0.8 s slower than loading first). Measured on this 2-core machine (90k
scan, CLI, quiet): ``landmark --detector none`` 2.30 / 2.39 / 2.20 / 1.71 s alone and 2.34 /
2.15 / 2.15 / 1.86 s beside a process loading the model, so the matching does not slow down.

Protocol (binary, little-endian): the child writes ``ready\\n`` once the model is loaded (``failed\\n``
if it could not be: the parent then loads it itself and reports the reason), then answers each
request ``<3I h, w, channels>`` + ``h*w*channels`` uint8 bytes with ``\\x00`` (no face) or ``\\x01`` +
68 x 2 float64 pixels + 4 float64 box + 1 float64 score. It exits when its stdin closes.
"""

from __future__ import annotations

import struct

import numpy as np

#: a request's header: image height, width, channels
HEADER = struct.Struct("<3I")
#: an answer's body after the found byte: 68 x 2 pixels, the box, the score
ANSWER_BYTES = (68 * 2 + 4 + 1) * 8


def best_face(detector, predictor, image: np.ndarray):
    """(pixels (68, 2) float, box (4,) float: left, top, right, bottom, score) of the highest-scoring
    face dlib's HOG detector finds in `image` ((h, w, 3) or (h, w) uint8), or None."""
    boxes, scores, _ = detector.run(image, 0, 0.0)
    if not len(boxes):
        return None
    best = int(np.argmax(scores))
    box = boxes[best]
    shape = predictor(image, box)
    pixels = np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)
    return (pixels, np.array([box.left(), box.top(), box.right(), box.bottom()], dtype=np.float64),
            float(scores[best]))


def read_exact(stream, size: int) -> bytes:
    """`size` bytes from `stream`; EOFError when it ends first."""
    chunks, left = [], size
    while left:
        chunk = stream.read(left)
        if not chunk:
            raise EOFError(f"the stream ended {left} bytes short")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def encode_answer(found) -> bytes:
    """The child's answer to one request: `found` as :func:`best_face` returns it."""
    if found is None:
        return b"\0"
    pixels, box, score = found
    return b"\1" + pixels.astype("<f8").tobytes() + box.astype("<f8").tobytes() + struct.pack("<d", score)


def decode_answer(stream):
    """The child's answer read from `stream`, as :func:`best_face` returns it."""
    if read_exact(stream, 1) == b"\0":
        return None
    values = np.frombuffer(read_exact(stream, ANSWER_BYTES), dtype="<f8").astype(np.float64)
    return values[:136].reshape(68, 2), values[136:140], float(values[140])


def serve(model_path: str, stdin, stdout) -> int:
    """The child's loop (see the module docstring); returns its exit status."""
    try:
        import dlib

        detector, predictor = dlib.get_frontal_face_detector(), dlib.shape_predictor(model_path)
    except Exception:   # the parent loads it itself and says what is wrong, in one line
        stdout.write(b"failed\n")
        stdout.flush()
        return 1
    stdout.write(b"ready\n")
    stdout.flush()
    while True:
        header = stdin.read(HEADER.size)
        if len(header) < HEADER.size:
            return 0
        height, width, channels = HEADER.unpack(header)
        shape = (height, width, channels) if channels > 1 else (height, width)
        image = np.frombuffer(read_exact(stdin, height * width * channels), dtype=np.uint8).reshape(shape)
        stdout.write(encode_answer(best_face(detector, predictor, image)))
        stdout.flush()

