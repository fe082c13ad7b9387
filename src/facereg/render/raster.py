"""CPU z-buffer renderer in numpy: textured or vertex-coloured, Lambert-lit previews of face meshes.

Camera model: a pinhole camera orbits the mesh centre. At ``yaw_deg = pitch_deg = 0`` it sits on the
+z axis of the face frame (+y up, +z toward the viewer) and looks along -z; positive yaw moves it toward
+x, positive pitch moves it up (looking down). Distance defaults to the one that fits the bounding
sphere into the vertical field of view. Lights are fixed to the camera, so a turntable stays lit.

Rasterisation is vectorised over triangles: triangles are grouped by the size of their screen
bounding box (powers of two), every group tests all pixel centres of its boxes at once, and the
nearest fragment per pixel wins (depth compared as 1/z, interpolated linearly in screen space).
Attributes are interpolated perspective-correctly.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from PIL import Image

from facereg import geometry
from facereg._validate import as_faces, as_points
from facereg.errors import FaceRegError
from facereg.io.image import write_png
from facereg.io.atomic import atomic_output

Progress = Callable[[int, int], None]

_FRAGMENT_BUDGET = 1 << 21   # pixel tests per batch: ~100 MB peak for the float64 temporaries


class Camera(NamedTuple):
    """Where the camera is: orbit centre (mm), distance (mm), angles (degrees), field of view."""

    center: NDArray[np.float64]      # (3,) point looked at, mm
    distance_mm: float
    yaw_deg: float
    pitch_deg: float
    fov_deg: float                   # vertical field of view

    @property
    def rotation(self) -> NDArray[np.float64]:
        """(3, 3) camera-to-world rotation; columns are the camera's right, up and back axes."""
        yaw, pitch = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        rx = np.array([[1, 0, 0], [0, np.cos(pitch), np.sin(pitch)], [0, -np.sin(pitch), np.cos(pitch)]])
        return ry @ rx

    @property
    def position(self) -> NDArray[np.float64]:
        return self.center + self.distance_mm * self.rotation[:, 2]


def fit_camera(vertices: ArrayLike, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0, fov_deg: float = 25.0,
               margin: float = 1.02, center: ArrayLike | None = None,
               distance_mm: float | None = None) -> Camera:
    """Camera looking at the bounding-box centre from far enough for the bounding sphere to fit.

    Parameters
    ----------
    vertices : (n, 3) float or (f, n, 3) float
        Positions in mm (all frames of an animation, to keep one framing for all of them).
    yaw_deg, pitch_deg : float
        Orbit angles in degrees (see the module docstring).
    fov_deg : float
        Vertical field of view in degrees.
    margin : float
        Bounding-sphere radius multiplier (1 = sphere touches the top and bottom edges).
    center : (3,) float, optional
        Point to look at (mm); default the bounding-box centre.
    distance_mm : float, optional
        Fixed camera distance instead of the fitted one.
    """
    points = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError("vertices must not be empty")
    center = (points.min(axis=0) + points.max(axis=0)) / 2 if center is None else np.asarray(center, float)
    if distance_mm is None:
        radius = float(np.linalg.norm(points - center, axis=1).max()) or 1.0
        distance_mm = radius * margin / np.sin(np.radians(fov_deg) / 2)
    return Camera(center, float(distance_mm), float(yaw_deg), float(pitch_deg), float(fov_deg))


class Fragments(NamedTuple):
    """Per-pixel result of rasterisation."""

    face_index: NDArray[np.int64]      # (h, w) nearest triangle, -1 for background
    barycentric: NDArray[np.float64]   # (h, w, 3) perspective-correct weights of its corners
    depth_mm: NDArray[np.float64]      # (h, w) distance along the view axis, inf for background


def _size(size: int | tuple[int, int]) -> tuple[int, int]:
    width, height = (size, size) if np.isscalar(size) else size
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"image size must be positive, got {size}")
    return int(width), int(height)


def project_points(points: ArrayLike, camera: Camera, *, size: int | tuple[int, int] = 512
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixel positions (k, 2) (x right, y down; pixel centres at +0.5) and depths (k,) mm of points.

    Points behind the camera's near plane get depth inf (and the image centre as pixel).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    width, height = _size(size)
    view = (points - camera.position) @ camera.rotation          # camera coordinates, looking along -z
    depth = -view[:, 2]
    focal = (height / 2) / np.tan(np.radians(camera.fov_deg) / 2)
    safe = np.where(depth > 1e-3 * camera.distance_mm, depth, np.inf)
    pixels = np.column_stack([width / 2 + focal * view[:, 0] / safe,
                              height / 2 - focal * view[:, 1] / safe])   # rows grow downward
    return pixels, safe


def rasterize(vertices: ArrayLike, faces: ArrayLike, camera: Camera, *, size: int | tuple[int, int] = 512
              ) -> Fragments:
    """Z-buffer rasterisation: the nearest triangle and its barycentric weights at every pixel centre.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions in mm.
    faces : (m, 3) int
        Triangles (both orientations are drawn: scans are open surfaces).
    camera : Camera
        From :func:`fit_camera`.
    size : int or (width, height)
        Image size in pixels.
    """
    vertices = as_points(vertices, name="vertices")
    faces = as_faces(faces, vertex_count=len(vertices))
    width, height = _size(size)
    near = 1e-3 * camera.distance_mm
    pixels, safe = project_points(vertices, camera, size=(width, height))
    depth = np.where(np.isfinite(safe), safe, -1.0)
    screen_x, screen_y = pixels[:, 0], pixels[:, 1]
    inv_depth = 1.0 / safe

    face_index = np.full(height * width, -1, dtype=np.int64)
    best = np.zeros(height * width)                                 # 1/z of the nearest fragment so far
    lam = np.zeros((height * width, 3))

    xs, ys = screen_x[faces], screen_y[faces]                       # (m, 3)
    x0 = np.ceil(xs.min(axis=1) - 0.5)
    x1 = np.floor(xs.max(axis=1) - 0.5)
    y0 = np.ceil(ys.min(axis=1) - 0.5)
    y1 = np.floor(ys.max(axis=1) - 0.5)
    in_front = (depth[faces] > near).all(axis=1)
    x0, y0 = np.maximum(x0, 0), np.maximum(y0, 0)
    x1, y1 = np.minimum(x1, width - 1), np.minimum(y1, height - 1)
    doubled_area = ((xs[:, 1] - xs[:, 0]) * (ys[:, 2] - ys[:, 0]) - (xs[:, 2] - xs[:, 0]) * (ys[:, 1] - ys[:, 0]))
    keep = in_front & (x1 >= x0) & (y1 >= y0) & (np.abs(doubled_area) > 1e-12)
    keep_index = np.flatnonzero(keep)
    if len(keep_index) == 0:
        return Fragments(face_index.reshape(height, width), lam.reshape(height, width, 3),
                         np.full((height, width), np.inf))
    box = np.maximum(x1 - x0, y1 - y0)[keep_index] + 1
    bucket = np.ceil(np.log2(box)).astype(np.int64)

    # Edge functions as affine maps of the pixel centre: lambda_i = a_i x + b_i y + c_i.
    xs_k, ys_k, area_k = xs[keep_index], ys[keep_index], doubled_area[keep_index]
    j, k = [1, 2, 0], [2, 0, 1]
    a = (ys_k[:, j] - ys_k[:, k]) / area_k[:, None]
    b = (xs_k[:, k] - xs_k[:, j]) / area_k[:, None]
    c = (xs_k[:, j] * ys_k[:, k] - xs_k[:, k] * ys_k[:, j]) / area_k[:, None]
    inv_k = inv_depth[faces[keep_index]]
    x0_k, y0_k = x0[keep_index].astype(np.int64), y0[keep_index].astype(np.int64)
    x1_k, y1_k = x1[keep_index].astype(np.int64), y1[keep_index].astype(np.int64)

    for level in np.unique(bucket):
        side = 1 << int(level)
        members = np.flatnonzero(bucket == level)
        offset_y, offset_x = np.divmod(np.arange(side * side), side)
        chunk = max(1, _FRAGMENT_BUDGET // (side * side))
        for start in range(0, len(members), chunk):
            t = members[start:start + chunk]
            px = x0_k[t, None] + offset_x[None, :]                  # (T, side^2)
            py = y0_k[t, None] + offset_y[None, :]
            inside = (px <= x1_k[t, None]) & (py <= y1_k[t, None])
            cx, cy = px + 0.5, py + 0.5
            l0 = a[t, 0, None] * cx + b[t, 0, None] * cy + c[t, 0, None]
            l1 = a[t, 1, None] * cx + b[t, 1, None] * cy + c[t, 1, None]
            l2 = 1.0 - l0 - l1
            eps = -1e-9    # shared edges: a pixel on both sides is drawn twice rather than dropped
            inside &= (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
            tri, slot = np.nonzero(inside)
            if len(tri) == 0:
                continue
            pixel = py[tri, slot] * width + px[tri, slot]
            weights = np.stack([l0[tri, slot], l1[tri, slot], l2[tri, slot]], axis=1)
            frag_inv = np.einsum("ij,ij->i", weights, inv_k[t[tri]])
            order = np.lexsort((-frag_inv, pixel))                  # per pixel, nearest first
            pixel, first = np.unique(pixel[order], return_index=True)
            winner = order[first]
            closer = frag_inv[winner] > best[pixel]
            pixel, winner = pixel[closer], winner[closer]
            best[pixel] = frag_inv[winner]
            face_index[pixel] = keep_index[t[tri[winner]]]
            lam[pixel] = weights[winner]

    covered = face_index >= 0
    perspective = lam[covered] * inv_depth[faces[face_index[covered]]]
    perspective /= perspective.sum(axis=1, keepdims=True)
    lam[covered] = perspective
    depth_image = np.full(height * width, np.inf)
    depth_image[covered] = 1.0 / best[covered]
    return Fragments(face_index.reshape(height, width), lam.reshape(height, width, 3),
                     depth_image.reshape(height, width))


def render_mesh(vertices: ArrayLike, faces: ArrayLike, *, uv: ArrayLike | None = None,
                face_uv: ArrayLike | None = None, texture: ArrayLike | None = None,
                vertex_colors: ArrayLike | None = None, camera: Camera | None = None, yaw_deg: float = 0.0,
                pitch_deg: float = 0.0, distance_mm: float | None = None, fov_deg: float = 25.0,
                size: int | tuple[int, int] = 512, light_dir: ArrayLike = (-0.35, 0.45, 1.0),
                ambient: float = 0.35, diffuse: float = 0.7, background: ArrayLike = (255, 255, 255),
                base_color: ArrayLike = (205, 190, 180), smooth: bool = True, lit: bool = True,
                antialias: int = 1) -> NDArray[np.uint8]:
    """Render a mesh to an RGB image with a z-buffer, Lambert key light plus ambient.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions in mm.
    faces : (m, 3) int
        Triangles.
    uv : (n, 2) or (k, 2) float, optional
        Texture coordinates in [0, 1], v up; per vertex, or per corner through `face_uv`.
    face_uv : (m, 3) int, optional
        UV index of each triangle corner.
    texture : (h, w, 3) uint8, optional
        Colour image (row 0 at the top); used when `uv` is given.
    vertex_colors : (n, 3) uint8, optional
        Per-vertex RGB, used when there is no texture.
    camera : Camera, optional
        Full camera; else one from :func:`fit_camera` with `yaw_deg`, `pitch_deg`, `distance_mm`, `fov_deg`.
    size : int or (width, height)
        Output size in pixels.
    light_dir : (3,) float
        Direction toward the key light in camera coordinates (x right, y up, z toward the camera).
    ambient, diffuse : float
        Light weights: colour x (ambient + diffuse x max(0, n . l)).
    background, base_color : (3,) uint8-like
        Background RGB, and the surface colour when there is neither texture nor vertex colour.
    smooth : bool
        Interpolate vertex normals (Phong normals) instead of flat face normals.
    lit : bool
        False shows the raw colour (texture check, false-colour maps).
    antialias : int
        Supersampling factor per axis (2 renders 4x the pixels and box-filters down).

    Returns
    -------
    (h, w, 3) uint8
    """
    vertices = as_points(vertices, name="vertices")
    faces = as_faces(faces, vertex_count=len(vertices))
    width, height = _size(size)
    factor = int(antialias)
    if factor < 1:
        raise ValueError(f"antialias must be >= 1, got {antialias}")
    if camera is None:
        camera = fit_camera(vertices, yaw_deg=yaw_deg, pitch_deg=pitch_deg, fov_deg=fov_deg,
                            distance_mm=distance_mm)
    fragments = rasterize(vertices, faces, camera, size=(width * factor, height * factor))
    face_index = fragments.face_index.ravel()
    covered = np.flatnonzero(face_index >= 0)
    hit = face_index[covered]
    bary = fragments.barycentric.reshape(-1, 3)[covered]
    corners = faces[hit]                                              # (p, 3)

    if uv is not None and texture is not None:
        uv = np.asarray(uv, dtype=np.float64)
        corner_uv = uv[np.asarray(face_uv, dtype=np.int64)[hit]] if face_uv is not None else uv[corners]
        pixel_uv = np.einsum("pi,pij->pj", bary, corner_uv)
        texture = np.asarray(texture)
        if texture.ndim == 2:
            texture = texture[:, :, None]
        color = geometry.sample_texture(texture, pixel_uv)[:, :3]
        if color.shape[1] == 1:
            color = np.repeat(color, 3, axis=1)
    elif vertex_colors is not None:
        colors = np.asarray(vertex_colors, dtype=np.float64)[:, :3] / 255.0
        color = np.einsum("pi,pij->pj", bary, colors[corners])
    else:
        color = np.broadcast_to(np.asarray(base_color, dtype=np.float64) / 255.0, (len(covered), 3))

    if lit:
        rotation = camera.rotation
        if smooth:
            normals = np.einsum("pi,pij->pj", bary, geometry.vertex_normals(vertices, faces)[corners])
        else:
            normals = geometry.face_normals(vertices, faces)[hit]
        normals = geometry.normalize_rows(normals @ rotation)          # camera coordinates
        # Two-sided: a normal facing away from the camera is flipped (open scans show their inside).
        view_points = (np.einsum("pi,pij->pj", bary, vertices[corners]) - camera.position) @ rotation
        facing = np.einsum("pj,pj->p", normals, -view_points)
        normals[facing < 0] *= -1
        light = np.asarray(light_dir, dtype=np.float64)
        light = light / np.linalg.norm(light)
        shade = ambient + diffuse * np.clip(normals @ light, 0.0, None)
        color = color * shade[:, None]

    image = np.empty((height * factor * width * factor, 3))
    image[:] = np.asarray(background, dtype=np.float64) / 255.0
    image[covered] = color
    image = image.reshape(height * factor, width * factor, 3)
    if factor > 1:
        image = image.reshape(height, factor, width, factor, 3).mean(axis=(1, 3))
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def turntable(vertices: ArrayLike, faces: ArrayLike, *, frame_count: int = 36, yaw_start_deg: float = 0.0,
              yaw_span_deg: float = 360.0, pitch_deg: float = 0.0, fov_deg: float = 25.0,
              progress: Progress | None = None, **render_options) -> list[NDArray[np.uint8]]:
    """Frames of the camera orbiting the mesh: `frame_count` yaws evenly over `yaw_span_deg`.

    A full 360 degree span leaves out the end angle, so the video loops without a repeated frame.
    `render_options` go to :func:`render_mesh` (uv, texture, size, ...). `progress(done, total)` is
    called after each frame.
    """
    if frame_count < 1:
        raise ValueError(f"frame_count must be >= 1, got {frame_count}")
    vertices = as_points(vertices, name="vertices")
    closed = abs(abs(yaw_span_deg) - 360.0) < 1e-9
    yaws = yaw_start_deg + np.linspace(0.0, yaw_span_deg, frame_count, endpoint=not closed and frame_count > 1)
    base = fit_camera(vertices, fov_deg=fov_deg, pitch_deg=pitch_deg,
                      distance_mm=render_options.pop("distance_mm", None))
    frames = []
    for i, yaw in enumerate(yaws):
        frames.append(render_mesh(vertices, faces, camera=base._replace(yaw_deg=float(yaw)), **render_options))
        if progress is not None:
            progress(i + 1, frame_count)
    return frames


def render_sequence(frames: ArrayLike, faces: ArrayLike, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0,
                    fov_deg: float = 25.0, progress: Progress | None = None, **render_options
                    ) -> list[NDArray[np.uint8]]:
    """Render each frame (f, n, 3) mm of an animation with one camera framing all frames."""
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames must have shape (f, n, 3), got {frames.shape}")
    camera = fit_camera(frames, yaw_deg=yaw_deg, pitch_deg=pitch_deg, fov_deg=fov_deg,
                        distance_mm=render_options.pop("distance_mm", None))
    images = []
    for i, frame in enumerate(frames):
        images.append(render_mesh(frame, faces, camera=camera, **render_options))
        if progress is not None:
            progress(i + 1, len(frames))
    return images


# ---- files -------------------------------------------------------------------------------------------
def _as_image(image: ArrayLike, name: str = "image") -> NDArray[np.uint8]:
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4) or array.dtype != np.uint8:
        raise ValueError(f"{name} must be (h, w, 3) uint8, got {array.shape} {array.dtype}")
    return np.ascontiguousarray(array[:, :, :3])


def save_png(path: str | os.PathLike, image: ArrayLike) -> Path:
    """Write an (h, w, 3) uint8 image as PNG, atomically (temporary file beside it, then ``os.replace``)."""
    return write_png(Path(path), _as_image(image))


VIDEO_SUFFIXES = (".mp4", ".gif")


def write_video(path: str | os.PathLike, frames: list[ArrayLike], *, fps: float = 24.0, quality: float = 8.0
                ) -> Path:
    """Write frames (each (h, w, 3) uint8, same size) as .mp4 (H.264, imageio-ffmpeg) or .gif (Pillow).

    MP4 frames with an odd width or height are padded by one edge pixel (yuv420p needs even sizes).
    GIF frame times are rounded to 10 ms, and Pillow merges identical consecutive frames into one
    longer frame. The file is written atomically.

    Raises
    ------
    FaceRegError
        When the suffix is neither .mp4 nor .gif.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise FaceRegError(f"unsupported video format {path.suffix!r}; use .mp4 or .gif", path=path)
    images = [_as_image(frame, name=f"frame {i}") for i, frame in enumerate(frames)]
    if not images:
        raise ValueError("frames must not be empty")
    if any(image.shape != images[0].shape for image in images):
        raise ValueError("all frames must have the same size")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    with atomic_output(path) as tmp:
        if suffix == ".mp4":
            import imageio.v2 as imageio

            height, width = images[0].shape[:2]
            pad = ((0, height % 2), (0, width % 2), (0, 0))
            with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=quality,
                                    pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error") as writer:
                for image in images:
                    writer.append_data(np.pad(image, pad, mode="edge") if any(p[1] for p in pad) else image)
        else:
            pictures = [Image.fromarray(image) for image in images]
            pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:],
                             duration=max(10, int(round(100.0 / fps)) * 10), loop=0, optimize=False)
    return path


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)     # scalable when Pillow has FreeType
    except TypeError:                                # Pillow < 10.1: fixed bitmap font
        return ImageFont.load_default()


def contact_sheet(images: list[list[ArrayLike | None]], *, row_labels: list[str] | None = None,
                  col_labels: list[str] | None = None, padding: int = 8, font_size: int = 16,
                  background: ArrayLike = (255, 255, 255), text_color: ArrayLike = (20, 20, 20)
                  ) -> NDArray[np.uint8]:
    """Grid of images with row labels on the left and column labels on top (Pillow's default font).

    Parameters
    ----------
    images : list of rows, each a list of (h, w, 3) uint8 or None
        Rows may have different lengths; None leaves a blank cell. Cells are as large as the largest
        image, and each image is centred in its cell.
    row_labels, col_labels : list of str, optional
        One label per row / column.

    Returns
    -------
    (H, W, 3) uint8
    """
    from PIL import ImageDraw

    rows = [[None if cell is None else _as_image(cell) for cell in row] for row in images]
    columns = max((len(row) for row in rows), default=0)
    cells = [cell for row in rows for cell in row if cell is not None]
    if not cells:
        raise ValueError("contact_sheet needs at least one image")
    if row_labels is not None and len(row_labels) != len(rows):
        raise ValueError(f"row_labels must have {len(rows)} entries, got {len(row_labels)}")
    if col_labels is not None and len(col_labels) != columns:
        raise ValueError(f"col_labels must have {columns} entries, got {len(col_labels)}")
    cell_h = max(cell.shape[0] for cell in cells)
    cell_w = max(cell.shape[1] for cell in cells)
    font = _font(font_size)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))

    def text_size(text: str) -> tuple[int, int]:
        left, top, right, bottom = measure.textbbox((0, 0), text, font=font)
        return right - left, bottom - top

    label_w = max((text_size(t)[0] for t in row_labels), default=0) + padding if row_labels else 0
    label_h = max((text_size(t)[1] for t in col_labels), default=0) + padding if col_labels else 0
    sheet_w = label_w + padding + columns * (cell_w + padding)
    sheet_h = label_h + padding + len(rows) * (cell_h + padding)
    sheet = Image.new("RGB", (sheet_w, sheet_h), tuple(int(v) for v in background))
    draw = ImageDraw.Draw(sheet)
    fill = tuple(int(v) for v in text_color)
    for c, text in enumerate(col_labels or []):
        w, _ = text_size(text)
        x = label_w + padding + c * (cell_w + padding) + (cell_w - w) // 2
        draw.text((x, padding // 2), text, font=font, fill=fill)
    for r, row in enumerate(rows):
        top = label_h + padding + r * (cell_h + padding)
        if row_labels:
            _, h = text_size(row_labels[r])
            draw.text((padding // 2, top + (cell_h - h) // 2), row_labels[r], font=font, fill=fill)
        for c, cell in enumerate(row):
            if cell is None:
                continue
            left = label_w + padding + c * (cell_w + padding)
            sheet.paste(Image.fromarray(cell), (left + (cell_w - cell.shape[1]) // 2,
                                                top + (cell_h - cell.shape[0]) // 2))
    return np.asarray(sheet).copy()


def rich_progress(description: str = "Rendering", *, console=None):
    """Context manager yielding a ``progress(done, total)`` callable that drives a rich progress bar on stderr.

    >>> with rich_progress("Turntable") as progress:        # doctest: +SKIP
    ...     frames = turntable(vertices, faces, progress=progress)
    """
    from contextlib import contextmanager

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeRemainingColumn

    @contextmanager
    def _bar():
        with RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                          console=console or Console(stderr=True), transient=True) as bar:
            task = bar.add_task(description, total=None)
            yield lambda done, total: bar.update(task, completed=done, total=total)

    return _bar()
