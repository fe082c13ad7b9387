"""CPU rendering for previews: z-buffer rasteriser, turntables, videos (.mp4/.gif), contact sheets."""

from facereg.render.raster import (
    Camera,
    Fragments,
    contact_sheet,
    fit_camera,
    rasterize,
    render_mesh,
    render_sequence,
    rich_progress,
    save_png,
    turntable,
    write_video,
)

__all__ = ["Camera", "Fragments", "contact_sheet", "fit_camera", "rasterize", "render_mesh", "render_sequence",
           "rich_progress", "save_png", "turntable", "write_video"]
