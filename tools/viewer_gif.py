"""Screen-capture GIF of the correction tool (the README's docs/viewer.gif), from procedural faces.

The faces are made by :mod:`facereg.viewer.demo_scene` (no scan data: james, the template and the
synthetic scans all derive from ../shared, which must never be committed), written to a temporary
folder and opened exactly as ``facereg correct scan.obj scan.landmarks.json --model model.obj
--model-landmarks model.landmarks.json --preview preview.glb`` would. Headless Chromium then does a
short review: N to the least confident point (ringed in both views), a linked rotation, a click that
moves it where it belongs, A to accept the next, the names, the morph preview's slider.

    PYTHONPATH=src python tools/viewer_gif.py [-o docs/viewer.gif] [--width 720]

Needs node, /usr/bin/chromium and playwright-core (tools/install_browser_deps.sh).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
from PIL import Image

from facereg.paths import cache_dir
from facereg.viewer.demo_scene import SCAN_FACE, procedural_face, write_demo_files
from facereg.viewer.server import serve
from facereg.viewer.session import open_session

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, default=HERE.parent / "docs" / "viewer.gif")
    parser.add_argument("--width", type=int, default=720, help="GIF width (px); the page is 1000 x 700")
    args = parser.parse_args()
    node_modules = Path(os.environ.get("FACEREG_NODE_DIR", cache_dir() / "node")) / "node_modules"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = write_demo_files(tmp / "scene")
        _, truth = procedural_face(**SCAN_FACE, n=120)
        (tmp / "truth.json").write_text(json.dumps(truth.positions.tolist()))
        session = open_session(paths["scan"], paths["landmarks"], out_path=tmp / "fixed.json",
                               model_path=paths["model"], model_landmarks_path=paths["model_landmarks"],
                               preview_path=paths["preview"])
        server = serve(session)
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        thread.start()
        frames_dir = tmp / "frames"
        frames_dir.mkdir()
        try:
            run = subprocess.run(["node", str(HERE / "viewer_gif.cjs"), server.url, str(frames_dir), str(tmp / "truth.json")],
                                 capture_output=True, text=True, timeout=600,
                                 env={**os.environ, "NODE_PATH": str(node_modules)})
        finally:
            server.shutdown()
            server.server_close()
        if run.returncode != 0:
            sys.exit(f"viewer_gif: the browser script failed:\n{run.stdout[-2000:]}{run.stderr[-2000:]}")
        timing = json.loads(run.stdout.strip().splitlines()[-1])      # [[file, milliseconds], ...]
        frames, durations = [], []
        for name, ms in timing["frames"]:
            image = Image.open(frames_dir / name).convert("RGB")
            image = image.resize((args.width, round(image.height * args.width / image.width)), Image.LANCZOS)
            frames.append(image)
            durations.append(ms)
        # One palette for all frames (no flicker between them), taken from a few of them together.
        sample = Image.fromarray(np.concatenate([np.asarray(f) for f in frames[::max(1, len(frames) // 6)]]))
        palette = sample.quantize(colors=255, method=Image.MEDIANCUT)
        quantized = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        staged = args.out.with_name(args.out.name + ".tmp")
        quantized[0].save(staged, format="GIF", save_all=True, append_images=quantized[1:], duration=durations,
                          loop=0, optimize=True, disposal=1)
        os.replace(staged, args.out)
    print(f"wrote {args.out} ({len(frames)} frames, {sum(durations) / 1000:.1f} s, {args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
