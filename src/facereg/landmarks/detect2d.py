"""iBUG-68 landmarks from a 2-D face-landmark detector run on renders of the scan.

The scan is rendered orthographically from a frontal direction (textured where it has a texture,
Lambert-shaded geometry otherwise), by one embree ray per pixel (:meth:`FaceMesh.cast_rays`; no
import of :mod:`facereg.render`, which sits above the landmarks in the pipeline). dlib's HOG
frontal face detector finds the face and dlib's 68-point shape predictor (trained on iBUG 300-W,
shipped in the ``face_recognition_models`` package) places the points; each point is cast back
onto the scan along the same camera's ray. A point whose ray misses the scan, lands on a surface
facing away from the camera, or lands far behind the face (a jaw contour pixel just outside the
cheek, whose ray goes on to the neck or the shoulder) is *not found* (NaN, ``found`` False).

The 2-D detector follows the iBUG 300-W image convention: the jaw is the face's visible contour
in the view and the brows their upper edge, which is also how 2-D-annotated real scans (the
menpo3d sample's james) are marked, and where the structural matcher, which carries the model's
3-D convention, is worst. See :mod:`facereg.landmarks.match` for how and where it is used.

Licence: dlib's ``shape_predictor_68_face_landmarks.dat`` is trained on the iBUG 300-W data set,
whose licence excludes commercial use; the detector is an optional extra (``facereg[detector]``).

Views
-----
:func:`detect_landmarks_2d` searches the face in the view given (e.g. the run's alignment,
:func:`frame_from_alignment`), takes the face plane of what it finds (eyes and outer lips,
:func:`plane_frame`) as the frontal view, and pools three views about it (frontal, +-10 deg
yaw; :data:`VIEWS_DEG`, five with +-10 deg pitch before session 10) by a per-point median.
Measured on james (template -> james's alignment): the
alignment's own frame looked from 30 deg below (the template's mean normal near its landmarks
points down); from it, one view gave brows 4.1, nose 5.3, eyes 2.8 mm; each of nine views of a
+-10 deg grid about it gave brows 2.5-9.5, nose 3.6-5.7 mm (the detector is view-sensitive); the
face-plane frame plus the five-view median: brows 2.7-2.8, nose 2.7, eyes 2.2-2.4, mouth 2.9 mm.
0.7 mm per pixel (a face ~210 px) measured as good as 0.5 (0.35: jaw worse, 18 mm); 1.0 mm and
three views are the default since session 10 (see "Cost" below); the HOG detector finds the face
without upsampling. Shaded geometry instead of james's texture: brows 7.0, eyes 4.3, jaw 18.7 mm (so a textured scan is rendered
with its texture), but on the geometry-only MeshMonk demo face the shaded views still put its eye
corners within 0.9 mm.

Contour points: a jaw pixel just outside the cheek sends its ray to the neck (6-7 of james's 17
were "not found"); moving such pixels onto the nearest face pixel within 6 mm (the silhouette)
finds all 17 (jaw 13.6 mm from james's namesakes, 11 mm from james's contour polyline). The jaw
stays the detector's weakest group everywhere: a 2-D contour point's depth is ill-defined (a
1 mm shift in the image moves it several mm along the cheek), and james's beard shifts the chin.

Fusion with the structural result (session 9, before the calibration), measured on template -> james
(68 / inner 51 mm), james -> demo face (5 points), and 7 pairs of the widened synthetic database
(mean over the visible truth; structural alone 7.63 / 4.42, 3.46, 3.32):

==============================================  =============  =====  =========
fusion                                          james          demo   synthetic
==============================================  =============  =====  =========
replace every found point                       5.40 / 2.67    2.07   6.33
replace where the two differ by > 4 mm          5.50 / 2.80    1.77   5.96
replace where the two differ by > 8 mm          5.67 / 3.12    3.46   5.38
> 4 mm and the views agree (spread < 2 mm)      7.04 / 3.63    1.77   4.93
replace where the structural confidence < 0.2   7.53 / 4.29    3.46   4.92
replace jaw + brows                             5.67 / 3.03    3.46   --
halfway, every found point                      4.77 / 2.84    2.35   4.08
brows replaced, the rest halfway (kept)         4.52 / 2.51    2.35   4.47
pin the detector's jaw + brows, match again     6.79 / 4.53    --     --
==============================================  =============  =====  =========

End to end with that fusion (``detector="dlib"`` of session 9, now ``"dlib-ibug"``; points put
back on the scan): james 4.50 / 2.51 mm, demo 2.33 mm; the first 2 people of
``bench/landmarks_wide.py --quick`` (19 pairs): 1.98 -> 2.60 mm, mismatch 1.35 -> 1.96 %. The
synthetic ground truth is ICT's 3-D landmark convention, which the model carries and the
structural matcher follows to 1-2 mm; the detector run on the synthetic models themselves is
15-17 mm from their jaw and 3.7-8 mm from their brows, so no per-point gate *on the input*
separates "the structural point is wrong" (james's brows) from "the detector follows another
convention" (the synthetic brows and jaw).

Calibration on the model (session 10)
-------------------------------------
The model's landmarks are known, so :func:`calibrate_on_model` runs the detector on the model
itself, from the model's own face frame (the view an input gets through
:func:`frame_from_alignment`, with the identity alignment), in the rendering the input gets
(texture when both have real colour, shaded geometry when the input has none), and keeps per
iBUG point the offset from the detector's point to the model's landmark (model frame, mm) and
its length (the *gap*: the two conventions' difference plus the detector's error on that face).
It depends only on the model mesh, its landmarks and the views, so it is memoised on the model
(:func:`facereg.landmarks.memo.memoised`): `facereg landmark` keeps it in the model's cache entry,
keyed by the model file's content hash (computed once per model: 0.18-0.42 CPU s measured). Gaps measured
(0.7 mm, 5 views): james, textured: jaw 13.2, brows 3.0, nose 2.9, eyes 2.3, mouth 3.1 mm; the
menpo3d template, shaded (it has no colour): 14.4 / 7.0 / 4.9 / 4.2 / 1.6 mm.

Fusions tried (one code, one run: structural once per pair, each fusion on the same detection;
"quick": ``--quick``, 4 people, 45 pairs, 44 plausible; "first 2": its first 2 people, the 18
plausible of 19 pairs (the bench's former subset); mean mm / mismatch %; 0.7 mm, 5 views unless
said; "w": the pull towards the detector, brows / the rest):

=========================================================  ===========  ===========  ===========  =====
fusion                                                     quick        first 2      james 68/51  demo
=========================================================  ===========  ===========  ===========  =====
structural alone                                           1.83 / 0.31  1.72 / 0.12  6.95 / 4.37  3.46
uncalibrated, w 1 / 0.5 (session 9's, ``"dlib-ibug"``)     2.59 / 2.16  2.50 / 1.84  4.44 / 2.51  2.33
(a) offset, w 1 / 0.5                                      --           2.07 / 1.10  4.44 / 2.51  2.73
(a) offset, w 0.5 / 0.3                                    --           1.75 / 0.25  5.07 / 2.97  3.00
(b) gate 3 mm, no offset, w 1 / 0.5                        --           1.86 / 0.37  4.44 / 2.51  2.80
(b) gate 5 mm, no offset, w 1 / 0.5                        --           2.09 / 0.49  4.44 / 2.51  2.33
(a)+(b) gate 3 mm, w 1 / 0.5                               --           1.81 / 0.37  4.44 / 2.51  2.91
(a)+(b) gate 3 mm, w 0.5 / 0.3 (**chosen**)                1.82 / 0.31  1.69 / 0.12  5.07 / 2.97  3.11
  the same, gate 5 mm                                      1.85 / 0.31  1.70 / 0.12  5.07 / 2.97  3.00
  the same, no offset (gate only)                          1.83 / 0.31  1.71 / 0.12  5.07 / 2.97  3.05
  the same, uncalibrated pairs with w 1 / 0.5              1.92 / 0.77  1.74 / 0.37  4.44 / 2.51  3.11
  the same, uncalibrated pairs with w 1 / 0.3              1.88 / 0.46  1.75 / 0.37  4.83 / 2.64  3.11
  the same, colourless models calibrated shaded            1.81 / 0.31  1.70 / 0.12  6.75 / 4.08  3.11
  chosen, gate 2 / 4 mm, or w 0.5 / 0.2-0.4 (uncal. 1/0.5) 1.92 / 0.77  1.72-1.75    4.44 / 2.51  3.0-3.2
=========================================================  ===========  ===========  ===========  =====

What they show: the gate (b) does the work; the offset (a) adds 0-0.05 mm on the synthetic set
with the 3 mm gate (0.2 mm with a 5 mm gate and w 1 / 0.5) and costs 0.06-0.4 mm on james ->
demo face (james's offsets are the detector's error on that one face, which does not carry to
another). On the synthetic models only the points the detector already puts within 3 mm of the
ICT landmarks fuse (the 90k scan of bench/perf.py as the model: 30 of its 51 visible ones; jaw 1,
brows 5, nose 7, eyes 8, mouth 9; james, textured: 27 of 68); the rest keep the structural point. A colourless model for a
textured input (the template for james; a quarter of the synthetic models) cannot be calibrated
in the input's rendering: calibrating it shaded instead gates nearly everything out on james
(the shaded gaps above), so such a model is assumed to follow the detector's iBUG-68 convention
(no offset, no gate). That assumption is right for the template (iBUG-annotated) and wrong for
the colourless ICT models, and the weight is the trade-off: w 1 / 0.5 there gives james 4.44 but
the quick set 1.92 / 0.77 (worse than structural), w 0.5 / 0.3 everywhere keeps the quick set
level. Held out (people 3-4 of the quick set, 26 pairs, not in the "first 2" the weights were
first looked at on): structural 1.92 / 0.44, chosen 1.91 / 0.44.

Cost (``MM_PER_PIXEL``, ``VIEWS_DEG``; same run, detector CPU s per pair on the quick set including
the calibration of each new model; quick mean / mismatch; james 68 / 51; demo):
0.7 mm, 5 views 1.00 s, 1.82 / 0.31, 5.07 / 2.97, 3.11; 1.0 mm, 5 views 0.47 s, 1.86 / 0.41, 4.90 /
2.80, 3.10; 0.7 mm, 3 views 0.58 s, 1.84 / 0.31, 4.98 / 2.95, 3.11; **1.0 mm, 3 views** 0.33 s,
1.83 / 0.31, 4.83 / 2.78, 3.09; 0.7 mm, 1 view 0.32 s, 1.83 / 0.31, 5.03 / 2.85, 3.10. The
differences in accuracy are within the run-to-run spread of these choices; 1.0 mm and three
views (four renders with the search view) cost a third. Components (idle machine, james): dlib's
shape predictor load 0.84 CPU s (once per process, the largest part), one 260 x 260 mm render
0.11-0.14 s at 0.7 mm (ray casting; half the rays at 1.0 mm), HOG 0.01 s, the predictor 0.003 s.
End to end through the CLI (``facereg landmark`` with the template as the model, warm model
cache, ``--detector none`` and ``dlib`` alternated, 4 runs each, median; load 4.0-4.4): james
(6.4k vertices, textured) 1.24 -> 2.49 CPU s (1.46 -> 2.80 s wall), the 90k-vertex synthetic
scan of bench/perf.py 2.00 -> 3.32 CPU s (2.20 -> 3.62 s wall); an earlier run at load 5.8 (3
each): james 1.96 -> 3.52, 90k 2.26 -> 4.11 CPU s; with 0.7 mm and five views (load 3.5): james
1.41 -> 3.28, 90k 2.24 -> 4.39 CPU s. In-process at load 6.5: the fusion itself 0.24-0.28 CPU s
on james, 0.34-0.68 s on the 90k scan, dlib's model load 1.5 s (0.84 idle).
So the detector costs ~1.3 CPU s per call, most of it loading dlib's 100 MB shape predictor
(0.85 s) and building its HOG face detector (0.40 s); ``--detector none`` skips it. ``facereg
landmark`` has both done in a child process (:mod:`facereg.landmarks.dlib_process`, started by
``require_detector(prefetch=True)`` before the structural matching, which then runs beside it on
the other core): 90k scan, 5 alternated CLI runs, load 1.1-1.4, 3.37 -> 2.86 s wall (the child's
own interpreter start and imports: 3.72 -> 4.38 CPU s), the landmark files byte-identical (90k
scan, james). A thread instead was tried first: dlib holds the GIL while it reads the model, so
no gain at load 5.5 (90k: 3.3-3.6 s wall either way) and a loss on a quiet machine (4.86 s against
4.06 loaded first).

Decision rule (the task's, set before the final measurement): the calibrated detector becomes the
default of ``facereg landmark`` (``--detector auto``: ``dlib`` when ``facereg[detector]`` is
installed, else ``none``) if it is at least as good as structural alone on the quick synthetic
set (mean and mismatch) and better on both real cases; otherwise ``none`` stays the default.
Measured with the final code (``bench/landmarks_wide.py --quick --no-peers --no-real --detector
X`` and ``--real-only --no-peers``, 1.0 mm, three views):

================================  =============  =============  =============
                                  none           dlib           dlib-ibug
================================  =============  =============  =============
quick (45 pairs): mean / mism.    1.834 / 0.31   1.834 / 0.31   2.75 / 3.29
  textured (34) / untextured (11) 1.88 / 1.70    1.88 / 1.69    --
  jaw/brows/nose/eyes/mouth mm    2.76/1.93/     2.91/2.02/     --
                                  1.17/1.35/1.89 1.15/1.29/1.79
  catastrophic / refused          0 / 1          0 / 1          0 / 1
template -> james 68 / 51 mm      6.95 / 4.37    4.83 / 2.78    4.32 / 2.36
  jaw/brows/nose/eyes/mouth mm    14.7/9.6/4.2/  11.0/4.4/3.4/  10.2/3.3/3.2/
                                  1.9/3.3        1.6/2.4        1.5/2.0
  mismatch 68 / 51 %              26.5 / 5.9     16.2 / 2.0     13.2 / 0.0
james -> demo face, 5 points mm   3.46           3.09           2.29
================================  =============  =============  =============

(the quick set's groups: the same code in-process, structural once per pair and each fusion on
the same detection; the bench reports no per-group table.) The rule holds (level on the synthetic set: 1.8338 against 1.8343 mm, the
same mismatches; better on both real cases), so ``auto`` is ``facereg landmark``'s default.
:func:`facereg.landmarks.match.match_landmarks` keeps ``detector="none"`` as its default (the
batch pipeline, the benchmarks and the correction tool stay bit for bit), and ``dlib-ibug`` is
for scans whose landmarks should follow the iBUG 300-W image convention (best on james, worst
on the synthetic set).

Not done: the detector as a global-initialisation hypothesis (three detected points -> a
similarity start) and as an independent plausibility check; both need views from directions
the alignment has not given yet (the detector is frontal-only), and no scan here fails the
current global search.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg.errors import FaceRegError
from facereg.landmarks.patches import FrontalView, frontal_view
from facereg.mesh import FaceMesh

#: What to run when the detector is missing (printed by :func:`require_detector`).
INSTALL_HINT = 'pip install "facereg[detector]" (dlib-bin and face-recognition-models)'
_BEHIND_MM = 45.0       # a hit this far behind the face's frontmost point near it is not the face
_SNAP_MM = 6.0         # a contour pixel off the face moves this far at most onto it
_AGREE_MM = 15.0        # fuse only when the median inner point is this close to the structural one
_FACING_MIN = 0.05      # cosine between the hit's normal and the view direction (grazing / back side)
_GATE_MM = 3.0          # calibrated fusion: only points the detector put this close to the model's own


class DetectorMissingError(FaceRegError):
    """dlib or its 68-point model file is not installed."""


class Detection2D(NamedTuple):
    """68 points found by the 2-D detector, cast back onto the scan."""

    positions: NDArray[np.float64]   # (68, 3) mm on the scan, NaN where not found
    found: NDArray[np.bool_]         # (68,)
    pixels: NDArray[np.float64]      # (68, 2) (x, y) in the rendered view
    box: NDArray[np.float64]         # (4,) left, top, right, bottom of the detected face, px
    score: float                     # the face detector's score (HOG: > 0 is a face)
    view: FrontalView                # the camera
    yaw_deg: float                   # the search yaw that first found the face
    spread_mm: NDArray[np.float64]   # (68,) median distance of the pooled views' points from the result
    views: int                       # views that found the face (pooled)


def model_path():
    """Path of dlib's 68-point model file in the installed ``face_recognition_models`` package,
    found without importing it (its ``__init__`` needs ``pkg_resources``, which new setuptools
    no longer ship); DetectorMissingError with the install line when absent."""
    from importlib.util import find_spec
    from pathlib import Path

    spec = find_spec("face_recognition_models")
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        path = Path(folder) / "models" / "shape_predictor_68_face_landmarks.dat"
        if path.is_file():
            return path
    raise DetectorMissingError(f"the dlib 68-point model file is not installed: {INSTALL_HINT}")


def _models():
    """(face detector, shape predictor) or DetectorMissingError with the install line."""
    global _CACHE
    if _CACHE is None:
        dlib = _import_dlib()
        path = model_path()
        try:
            predictor = dlib.shape_predictor(str(path))
        except RuntimeError as error:   # a truncated or foreign file
            raise DetectorMissingError(f"{path}: dlib cannot read its 68-point model ({str(error).strip()}); "
                                       f"reinstall it: {INSTALL_HINT}") from None
        _CACHE = (dlib.get_frontal_face_detector(), predictor)
    return _CACHE


_CACHE = None


def _import_dlib():
    try:
        import dlib
    except ImportError:
        raise DetectorMissingError(f"the dlib face-landmark detector is not installed: {INSTALL_HINT}") from None
    return dlib


def require_detector(*, prefetch: bool = False) -> None:
    """Raise :class:`DetectorMissingError` (one line: what to install, or which model file is
    unreadable) unless dlib and its model are there.

    Without `prefetch` the model is loaded here. With it (``facereg landmark``), dlib's import and
    the model's load run in a child process (:mod:`facereg.landmarks.dlib_process`) on the other
    core while the caller goes on; this process's detections are then answered by the child. A
    model the child cannot load is loaded here at the first detection instead (whose error is
    the one line). Measured (CLI, 90k scan, template model, quiet machine, medians of 5 alternated):
    see the README's landmarking section; a thread instead of a process measured 0.8 s slower than
    loading first (dlib holds the GIL while it reads the model).
    """
    global _PROCESS
    if _CACHE is not None or _PROCESS is not None:   # loaded, or loading in the child
        return
    if not prefetch:
        _models()
        return
    from importlib.util import find_spec

    if find_spec("dlib") is None:
        _import_dlib()   # its one line
    path = model_path()
    try:
        _PROCESS = _DetectorProcess(path)
    except OSError:   # no child process: loaded here at the first detection
        _PROCESS = None


class _DetectorProcess:
    """The child process of :func:`require_detector` (``prefetch``) and its pipes."""

    def __init__(self, path):
        import atexit
        import subprocess
        import sys

        from pathlib import Path

        # this process's facereg, wherever sys.path found it
        package_parent = str(Path(__file__).resolve().parents[2])
        code = ("import sys; sys.path.insert(0, sys.argv[1]); from facereg.landmarks.dlib_process import serve; "
                "sys.exit(serve(sys.argv[2], sys.stdin.buffer, sys.stdout.buffer))")
        self.process = subprocess.Popen([sys.executable, "-c", code, package_parent, str(path)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.ready = None
        atexit.register(self.close)

    def detect(self, image: NDArray[np.uint8]):
        """As :func:`facereg.landmarks.dlib_process.best_face`; OSError / EOFError when the child
        failed or is gone."""
        from facereg.landmarks.dlib_process import HEADER, decode_answer

        if self.ready is None:
            self.ready = self.process.stdout.readline() == b"ready\n"
        if not self.ready:
            raise EOFError("the detector process could not load the model")
        image = np.ascontiguousarray(image, dtype=np.uint8)
        channels = image.shape[2] if image.ndim == 3 else 1
        self.process.stdin.write(HEADER.pack(image.shape[0], image.shape[1], channels) + image.tobytes())
        self.process.stdin.flush()
        return decode_answer(self.process.stdout)

    def close(self) -> None:
        if self.process.poll() is None and self.ready is None:   # never used (a refused face): no wait for its load
            self.process.kill()
            self.process.wait()
        elif self.process.poll() is None:
            try:
                self.process.stdin.close()   # the child's loop ends on EOF
                self.process.wait(timeout=2)
            except Exception:
                self.process.kill()
        for stream in (self.process.stdin, self.process.stdout):
            try:
                stream.close()
            except OSError:
                pass


_PROCESS: _DetectorProcess | None = None


def _detect(image: NDArray[np.uint8]):
    """(pixels (68, 2), box (4,), score) of the best face dlib finds in `image`, or None: by the
    prefetched child process when there is one, else in this process."""
    global _PROCESS
    from facereg.landmarks.dlib_process import best_face

    if _PROCESS is not None:
        try:
            return _PROCESS.detect(image)
        except (OSError, EOFError, ValueError):   # gone or failed: this process from now on
            _PROCESS.close()
            _PROCESS = None
    detector, predictor = _models()
    return best_face(detector, predictor, image)


def resolve_detector(detector: str) -> str:
    """`detector` (:data:`facereg.landmarks.match.DETECTORS`) with ``"auto"`` decided: ``"dlib"``
    when :func:`detector_installed`, else ``"none"``; any other name as it is."""
    if detector != "auto":
        return detector
    return "dlib" if detector_installed() else "none"


def detector_installed() -> bool:
    """True when dlib and its 68-point model file are installed (found without loading the
    model: ``--detector auto`` decides with it before any work)."""
    from importlib.util import find_spec

    if find_spec("dlib") is None:
        return False
    try:
        model_path()
    except DetectorMissingError:
        return False
    return True


def render_scan(mesh: FaceMesh, view: FrontalView, *, use_color: bool = True
                ) -> tuple[NDArray[np.uint8], NDArray[np.int64], NDArray[np.float64]]:
    """Orthographic image of `mesh` in `view`: texture colour where the mesh has a texture
    (vertex colour where it has real ones), Lambert-shaded geometry otherwise.

    Returns
    -------
    image : (h, w, 3) uint8
    face_index : (h, w) int64, -1 where no surface is seen
    depth : (h, w) float64, mm along the view's forward axis (larger = nearer the camera), NaN unseen
    """
    hits = _cast(mesh, view, _pixel_grid(view))
    height, width = view.shape
    image = np.zeros((height * width, 3), dtype=np.float64)
    seen = hits.hit
    face = hits.face_index[seen]
    forward = view.rotation[:, 2]
    if seen.any():
        bary = geometry.barycentric_coordinates(hits.points[seen], mesh.vertices[mesh.faces[face]])
        rgb = mesh.surface_rgb(face, bary) if use_color and mesh.has_real_color else None
        if rgb is None:
            normals = geometry.normalize_rows(np.einsum("kj,kjd->kd", bary, mesh.vertex_normals[mesh.faces[face]]))
            light = geometry.normalize_rows((view.rotation @ np.array([0.3, 0.4, 1.0]))[None])[0]
            shade = 0.12 + 0.88 * np.clip(normals @ light, 0.0, 1.0)
            rgb = np.repeat(shade[:, None], 3, axis=1) * np.array([0.93, 0.80, 0.72])   # skin-like grey
        image[seen] = rgb
    depth = np.full(height * width, np.nan)
    depth[seen] = hits.points[seen] @ forward
    image = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
    return image, hits.face_index.reshape(height, width), depth.reshape(height, width)


def _pixel_grid(view: FrontalView) -> NDArray[np.float64]:
    height, width = view.shape
    y, x = np.mgrid[0:height, 0:width]
    return np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64)


def _cast(mesh: FaceMesh, view: FrontalView, pixels: NDArray):
    """First hits of the view's rays through `pixels` (k, 2) (x, y)."""
    right, up, forward = view.rotation.T
    front = float((mesh.vertices @ forward).max()) + 10.0
    a = view.corner_mm[0] + pixels[:, 0] * view.mm_per_pixel
    b = view.corner_mm[1] - pixels[:, 1] * view.mm_per_pixel
    origins = a[:, None] * right + b[:, None] * up + front * forward
    return mesh.cast_rays(origins, np.broadcast_to(-forward, origins.shape))


def _turned(rotation: NDArray, yaw_deg: float, pitch_deg: float) -> NDArray[np.float64]:
    """`rotation` (columns right, up, forward) turned by `yaw_deg` about its up axis, then by
    `pitch_deg` about its right axis."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    yaw = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(b), -np.sin(b)], [0.0, np.sin(b), np.cos(b)]])
    return rotation @ yaw @ pitch


def plane_frame(positions: ArrayLike) -> NDArray[np.float64] | None:
    """(3, 3) columns right, up, forward of the face plane through the eyes and the mouth of
    iBUG-68 `positions` (68, 3) mm (NaN = not found); None when an eye or the mouth is missing.

    Right is from the subject's right eye to the left one, up from the outer lips to the eyes,
    forward their cross product: the view a frontal photograph is taken from.
    """
    positions = np.asarray(positions, dtype=np.float64)
    right_eye, left_eye, mouth = positions[36:42], positions[42:48], positions[48:60]
    if any(not np.isfinite(part).all(axis=1).any() for part in (right_eye, left_eye, mouth)):
        return None
    right = np.nanmean(left_eye, axis=0) - np.nanmean(right_eye, axis=0)
    up = (np.nanmean(left_eye, axis=0) + np.nanmean(right_eye, axis=0)) / 2.0 - np.nanmean(mouth, axis=0)
    right = right / np.linalg.norm(right)
    forward = np.cross(right, up)
    forward = forward / np.linalg.norm(forward)
    up = np.cross(forward, right)
    return np.stack([right, up, forward], axis=1)


def _detect_view(mesh: FaceMesh, view: FrontalView, use_color: bool = True):
    """(pixels (68, 2), box (4,), score) of the best face in the rendered view, or None; and the depth image."""
    image, _, depth = render_scan(mesh, view, use_color=use_color)
    return _detect(image), depth


def _view(centre: NDArray, rotation: NDArray, size_mm: float, mm_per_pixel: float) -> FrontalView:
    half = size_mm / 2.0
    corners = centre + np.array([[sx * half, sy * half, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) @ rotation.T
    return frontal_view(corners, rotation, mm_per_pixel=mm_per_pixel, margin_mm=0.0)


#: The views whose detections are pooled (yaw, pitch) degrees about the face plane's frame.
VIEWS_DEG = ((0.0, 0.0), (-10.0, 0.0), (10.0, 0.0))
#: Resolution of the renders, mm per pixel (a 150 mm face is ~150 px).
MM_PER_PIXEL = 1.0


def detect_landmarks_2d(mesh: FaceMesh, *, rotation: ArrayLike, centre: ArrayLike | None = None,
                        size_mm: float = 260.0, mm_per_pixel: float = MM_PER_PIXEL,
                        search_deg: tuple[float, ...] = (0.0, -20.0, 20.0),
                        views_deg: tuple[tuple[float, float], ...] = VIEWS_DEG,
                        use_color: bool = True) -> Detection2D | None:
    """The 68 iBUG points of the face seen from about `rotation`'s forward axis, on the scan.

    The face is first searched in views turned by `search_deg` (yaw) from `rotation`; the face
    plane of what that view finds (:func:`plane_frame`) then defines the frontal view, and the
    points are the per-point median, on the scan, over the views `views_deg` about it (a point
    counts as found when at least half of the views that saw the face found it).

    Parameters
    ----------
    mesh : FaceMesh
        The scan, mm.
    rotation : (3, 3) float
        Columns right, up, forward of the face in the scan's frame (the camera looks along
        -forward, image up = up), e.g. :func:`frame_from_alignment`.
    centre : (3,) float, optional
        Centre of the view (e.g. the aligned model landmarks' centroid); default the centre of
        the mesh's bounding box.
    size_mm : float
        Side of the square view, mm (a whole face with margin: dlib's detector needs some).
    mm_per_pixel : float
        Resolution (1.0: a 150 mm face is ~150 px).
    search_deg : tuple of float
        Yaws tried in turn for the first detection.
    views_deg : tuple of (float, float)
        (yaw, pitch) of the pooled views about the face plane's frame.
    use_color : bool
        Render the scan's texture (or real vertex colours) when it has one; False: shaded
        geometry always.

    Returns
    -------
    Detection2D or None
        None when no view finds a face. ``pixels``, ``box``, ``score`` and ``view`` are those of
        the first pooled view; ``spread_mm`` the per-point median distance of the views' points
        from the pooled one.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if centre is None:
        centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2.0
    centre = np.asarray(centre, dtype=np.float64)
    first = None
    for yaw in search_deg:
        view = _view(centre, _turned(rotation, yaw, 0.0), size_mm, mm_per_pixel)
        detected, depth = _detect_view(mesh, view, use_color)
        if detected is not None:
            first = (view, detected, depth, yaw)
            break
    if first is None:
        return None
    view, detected, depth, yaw = first
    positions, found = _back_project(mesh, view, detected[0], depth)
    frame = plane_frame(positions)
    if frame is None:
        frame = view.rotation
    else:
        centre = np.nanmean(positions[17:], axis=0)
    pooled, reference = [], None
    for view_yaw, view_pitch in views_deg:
        view = _view(centre, _turned(frame, view_yaw, view_pitch), size_mm, mm_per_pixel)
        detected, depth = _detect_view(mesh, view, use_color)
        if detected is None:
            continue
        points, _ = _back_project(mesh, view, detected[0], depth)
        pooled.append(points)
        if reference is None:
            reference = (view, detected)
    if reference is None:
        return None
    stack = np.array(pooled)                                     # (v, 68, 3), NaN = not found
    counted = np.isfinite(stack).all(axis=2).sum(axis=0)
    found = 2 * counted >= len(stack)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median = np.nanmedian(stack, axis=0)
            spread = np.nanmedian(np.linalg.norm(stack - median, axis=2), axis=0)
    median[~found] = np.nan
    spread[~found] = np.nan
    view, (pixels, box, score) = reference
    return Detection2D(median, found, pixels, box, score, view, float(yaw), spread, len(stack))


def _back_project(mesh: FaceMesh, view: FrontalView, pixels: NDArray, depth: NDArray
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Cast `pixels` (k, 2) back onto the scan.

    A pixel whose ray misses the face (no hit, or a hit more than ``_BEHIND_MM`` behind the
    frontmost surface within 15 mm of it in the image: a contour point just outside the cheek,
    whose ray goes on to the neck) moves to the nearest face pixel within ``_SNAP_MM`` first (the
    contour is the face's silhouette). Not found: still no face there, or a hit on a surface
    facing away (grazing or back side).
    """
    height, width = depth.shape
    radius = int(round(15.0 / view.mm_per_pixel))
    snap = int(round(_SNAP_MM / view.mm_per_pixel))
    pixels = np.array(pixels, dtype=np.float64)
    front = np.full(len(pixels), np.nan)
    for i, (x, y) in enumerate(np.rint(pixels).astype(np.int64)):
        x0, y0 = max(0, x - radius), max(0, y - radius)
        x1, y1 = min(width, x + radius + 1), min(height, y + radius + 1)
        window = depth[y0:max(y0, y1), x0:max(x0, x1)]
        if not (window.size and np.isfinite(window).any()):
            continue
        front[i] = np.nanmax(window)
        # nearest face pixel (within _SNAP_MM) when the pixel itself is not on the face
        face = np.isfinite(window) & (front[i] - np.nan_to_num(window, nan=-np.inf) <= _BEHIND_MM)
        yy, xx = np.nonzero(face)
        if not len(yy):
            continue
        d2 = (xx + x0 - pixels[i, 0]) ** 2 + (yy + y0 - pixels[i, 1]) ** 2
        j = int(np.argmin(d2))
        if 0.0 < d2[j] <= snap ** 2:
            pixels[i] = (xx[j] + x0, yy[j] + y0)
    hits = _cast(mesh, view, pixels)
    forward = view.rotation[:, 2]
    found = hits.hit.copy()
    facing = np.full(len(pixels), -1.0)
    facing[found] = mesh.face_normals[hits.face_index[found]] @ forward
    along = np.where(found, hits.points @ forward, np.nan)
    found &= (facing >= _FACING_MIN) & (np.nan_to_num(front - along, nan=np.inf) <= _BEHIND_MM)
    positions = np.where(found[:, None], hits.points, np.nan)
    return positions, found


def model_face_frame(model_mesh: FaceMesh, model_landmarks) -> NDArray[np.float64]:
    """The model's face frame (3, 3), columns right, up, forward: forward is the mean normal of the
    model surface within 20 mm of its landmarks (not of the whole model: a whole head's normals
    cancel out)."""
    from facereg.landmarks.align import face_frame, face_region_mask

    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    near = face_region_mask(model_mesh, positions, margin_mm=20.0)
    faces = model_mesh.faces[near[model_mesh.faces].all(axis=1)]
    return face_frame(model_landmarks.names, positions, model_mesh.vertices,
                      faces if len(faces) else model_mesh.faces)


def frame_from_alignment(model_mesh: FaceMesh, model_landmarks, alignment
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The model's face frame (:func:`model_face_frame`: columns right, up, forward) and landmark
    centroid (mm), carried into the input's frame by `alignment` (model -> input similarity): the
    frontal view of the input the way the model's face looks."""
    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    rotation = model_face_frame(model_mesh, model_landmarks)
    linear = np.asarray(alignment.matrix, dtype=np.float64)[:3, :3] / alignment.scale
    return linear @ rotation, geometry.transform_points(positions, alignment.matrix).mean(axis=0)


class Calibration(NamedTuple):
    """How the detector's points sit relative to the model's own landmarks, on the model."""

    offset_mm: NDArray[np.float64]     # (68,) x 3: model landmark - detector point, model frame, NaN = not calibrated
    distance_mm: NDArray[np.float64]   # (68,) its length (the two conventions' gap plus the detector's error)
    spread_mm: NDArray[np.float64]     # (68,) the pooled views' spread on the model (the detector's own noise)


#: Part of the calibration's memo key: raise it when the detector's views or rendering change.
CALIBRATION_VERSION = 1


def calibrate_on_model(model_mesh: FaceMesh, model_landmarks, *, use_color: bool) -> Calibration:
    """The detector run on the model itself, from the model's own face frame (as
    :func:`fuse_with_detector` looks at an input from the alignment's carried frame), rendered
    with the model's texture (`use_color`, when it has real colour) or shaded: per iBUG-68 point
    the offset from the detector's point to the model's landmark of that name, in the model's
    frame (mm). NaN where the model has no landmark of that name, its landmark is not finite, or
    the detector did not find it (all NaN when no view finds a face).

    Memoised on the model (:func:`facereg.landmarks.memo.memoised`): a model from
    :func:`facereg.landmarks.memo.load_model` keeps it in its cache entry (keyed by the model
    file's content hash), so it is computed once per model, landmarks and rendering mode.
    """
    from facereg.landmarks.memo import landmarks_key, memoised, points_key
    from facereg.schemes import IBUG68_NAMES

    use_color = bool(use_color and model_mesh.has_real_color)

    def compute():
        positions = np.asarray(model_landmarks.positions, dtype=np.float64)
        visible = np.asarray(model_landmarks.extras.get("visible", np.ones(len(positions), dtype=bool)), dtype=bool)
        truth = np.full((len(IBUG68_NAMES), 3), np.nan)
        where = {n: i for i, n in enumerate(model_landmarks.names)}
        for j, name in enumerate(IBUG68_NAMES):
            if name in where and visible[where[name]]:
                truth[j] = positions[where[name]]
        # the view an input gets (frame_from_alignment), with the identity alignment
        detection = detect_landmarks_2d(model_mesh, rotation=model_face_frame(model_mesh, model_landmarks),
                                        centre=positions.mean(axis=0), use_color=use_color,
                                        mm_per_pixel=MM_PER_PIXEL, views_deg=VIEWS_DEG)
        if detection is None:
            nan = np.full(len(IBUG68_NAMES), np.nan)
            return np.full((len(IBUG68_NAMES), 3), np.nan), nan, nan.copy()
        offset = truth - detection.positions
        return offset, np.linalg.norm(offset, axis=1), np.asarray(detection.spread_mm, dtype=np.float64)

    views = points_key(np.array(VIEWS_DEG + ((MM_PER_PIXEL, 0.0),)))
    mode = "colour" if use_color else "shaded"
    key = f"detcal:v{CALIBRATION_VERSION}:{landmarks_key(model_landmarks)}:{views}:{mode}"
    return Calibration(*memoised(model_mesh, key, compute))


def _pull_weights(names, convention: str) -> NDArray[np.float64]:
    """How far each landmark moves from the structural matcher's position towards the detector's.

    ``"ibug"``: brows all the way (iBUG's upper brow edge, where a 3-D convention differs most),
    the jaw contour and the inner points halfway (two estimates of about equal error on james).
    ``"model"``: brows halfway, the rest 0.3 (the structural point, which follows the model's
    convention, weighs more). See the module docstring's measurements."""
    brows = np.array([n.startswith("brow_") for n in names])
    if convention == "ibug":
        return np.where(brows, 1.0, 0.5)
    return np.where(brows, 0.5, 0.3)


#: Conventions the fused landmarks follow (:func:`fuse_with_detector`).
CONVENTIONS = ("model", "ibug")


def fuse_with_detector(result, input_mesh: FaceMesh, *, model_mesh: FaceMesh, model_landmarks,
                       convention: str = "model", detection: Detection2D | None | bool = False):
    """`result` (a :class:`facereg.landmarks.match.MatchResult` on `input_mesh`) with its visible,
    unpinned iBUG-named landmarks moved towards the 2-D detector's and put back on the scan; the
    others unchanged. On a scan without real colour the brows are left alone: they are hair, not
    shape, and the detector only guesses them on shaded geometry.

    The detector looks at the input from the frontal direction of the run's alignment
    (:func:`frame_from_alignment`).

    ``convention="model"`` (the default; ``--detector auto`` / ``dlib``): the landmarks keep the
    model's convention. The detector is calibrated on the model (:func:`calibrate_on_model`,
    rendered the way the input is: the model's texture when both have real colour, shaded
    geometry when the input has none): a point fuses only where the detector on the model came
    within ``_GATE_MM`` of the model's own landmark (elsewhere the two conventions differ, or the
    detector cannot see the point: the structural point stays), after moving by that
    calibration offset (carried to the input by the alignment's linear part); brows then move
    halfway, the rest 0.3 of the way. A model without real colour for a textured input cannot be
    calibrated in the input's rendering: it is assumed to follow the detector's iBUG-68 2-D
    convention (no offset, no gate, the same weights).

    ``convention="ibug"`` (``--detector dlib-ibug``): the landmarks follow the detector's iBUG
    300-W image convention, as 2-D-annotated real scans are marked: no calibration, brows
    replaced, the rest halfway.

    Adds extras ``detector_found`` (k,) bool (the detector found that landmark and it was fused)
    and ``detector_distance_mm`` (k,) (detector to structural position before fusing, -1 where
    not found). The landmarks are unchanged and ``detector_found`` is all False when no view
    finds a face, or when the detector's inner points (not the jaw) are more than ``_AGREE_MM``
    from the structural ones in the median (measured 2.2-4.9 mm on james, the demo face and 7
    synthetic pairs): the two did not find the same face, and the structural run's own checks
    decide. `detection`: a detection of the input made before (bench use; ``False``: detect now).
    """
    from facereg.schemes import IBUG68_NAMES

    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    landmarks = result.landmarks
    names = tuple(landmarks.names)
    k = len(names)
    if not set(names) & set(IBUG68_NAMES):   # another scheme: nothing to fuse, nothing to detect
        detection = None
    if detection is False:
        rotation, centre = frame_from_alignment(model_mesh, model_landmarks, result.alignment)
        detection = detect_landmarks_2d(input_mesh, rotation=rotation, centre=centre, mm_per_pixel=MM_PER_PIXEL,
                                        views_deg=VIEWS_DEG)
    found = np.zeros(k, dtype=bool)
    distance = np.full(k, np.nan)
    positions = np.array(landmarks.positions, dtype=np.float64)
    vertex_index = None if landmarks.vertex_index is None else np.array(landmarks.vertex_index)
    if detection is not None:
        ibug = {name: i for i, name in enumerate(IBUG68_NAMES)}
        index = np.array([ibug.get(n, -1) for n in names])
        detected = np.full((k, 3), np.nan)
        detected[index >= 0] = detection.positions[index[index >= 0]]
        distance = np.linalg.norm(detected - positions, axis=1)
        visible = np.asarray(landmarks.extras.get("visible", np.ones(k, dtype=bool)), dtype=bool)
        pinned = np.zeros(k, dtype=bool) if landmarks.pinned is None else np.asarray(landmarks.pinned, dtype=bool)
        found = np.isfinite(distance) & visible & ~pinned
        inner = np.array([not n.startswith("jaw_") for n in names]) & found
        if inner.any() and np.median(distance[inner]) > _AGREE_MM:   # another face, or another place
            found[:] = False
        if convention == "model" and found.any() and (model_mesh.has_real_color or not input_mesh.has_real_color):
            calibration = calibrate_on_model(model_mesh, model_landmarks, use_color=input_mesh.has_real_color)
            offset = np.full((k, 3), np.nan)
            gap = np.full(k, np.inf)
            offset[index >= 0] = calibration.offset_mm[index[index >= 0]]
            gap[index >= 0] = np.nan_to_num(calibration.distance_mm[index[index >= 0]], nan=np.inf)
            trusted = np.isfinite(offset).all(axis=1) & (gap <= _GATE_MM)
            linear = np.asarray(result.alignment.matrix, dtype=np.float64)[:3, :3]
            detected[trusted] += offset[trusted] @ linear.T
            found &= trusted   # elsewhere the structural point (the model's convention) stays
        if not input_mesh.has_real_color:   # shaded geometry: the brows are not in the picture
            found &= ~np.array([n.startswith("brow_") for n in names])
        if found.any():
            weight = _pull_weights(names, convention)[found, None]
            moved = (1.0 - weight) * positions[found] + weight * detected[found]
            positions[found] = input_mesh.closest_points(moved).points
            if vertex_index is not None:
                vertex_index[found] = input_mesh.kdtree.query(positions[found])[1]
    extras = {**landmarks.extras, "detector_found": found,
              "detector_distance_mm": np.where(np.isfinite(distance), distance, -1.0)}
    fused = landmarks.__class__(landmarks.scheme, names, positions, vertex_index, landmarks.pinned, extras)
    return result._replace(landmarks=fused)
