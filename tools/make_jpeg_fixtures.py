#!/usr/bin/env python3
"""Record how PIL and OpenCV decode every JPEG of the shared sample data.

For every `*.jpg` under ../shared/data (relative to the repository root; sorted by relative path) this
writes one row to tests/fixtures/jpeg/decoded.json:

    path      the path relative to ../shared/data
    w, h      width and height
    sampling  chroma subsampling as PIL reports it (0 = 4:4:4, 1 = 4:2:2, 2 = 4:2:0, -1 = other/grey)
    prog      1 for a progressive JPEG, else 0
    pil       sha256 of `Image.open(p).convert("RGB").tobytes()`
    cv2       sha256 of `cv2.imread(p, cv2.IMREAD_COLOR)` converted BGR->RGB, `.tobytes()`
    eq        1 when the two RGB buffers are byte-identical, else 0
    maxdiff   largest absolute difference of a byte between the two (0 when eq)

and, for the first 3 files, the first 12 RGB bytes (4 pixels) of row 0 from each decoder. It also
records the libjpeg-turbo versions each package links (PIL.features.version("libjpeg_turbo"), the
JPEG line of cv2.getBuildInformation()) and the package versions.

Run from the repository root with the venv of tools/requirements-vlm.txt plus opencv-python-headless:

    python tools/make_jpeg_fixtures.py

Deterministic: the output depends only on the data and the decoder builds. tests/fixtures/jpeg/README.md
says which versions made the committed file.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np
import PIL
from PIL import Image, JpegImagePlugin, features

REPO = Path(__file__).resolve().parent.parent
DATA_REL = Path("..") / "shared" / "data"  # relative to the repository root, like the Rust tests
OUT = REPO / "tests" / "fixtures" / "jpeg" / "decoded.json"
COLUMNS = ["path", "w", "h", "sampling", "prog", "pil", "cv2", "eq", "maxdiff"]
N_PREFIX = 3  # files for which the first row-0 bytes are recorded
PREFIX_BYTES = 12


def versions() -> dict:
    jpeg_lines = [" ".join(line.split()) for line in cv2.getBuildInformation().splitlines()
                  if line.strip().startswith("JPEG:")]
    return {
        "python": platform.python_version(),
        "pillow": PIL.__version__,
        "pillow_libjpeg_turbo": features.version("libjpeg_turbo"),
        "pillow_jpg_codec": features.version("jpg"),
        "opencv-python-headless": metadata.version("opencv-python-headless"),
        "cv2": cv2.__version__,
        "cv2_build_jpeg": jpeg_lines[0] if jpeg_lines else None,
        "numpy": np.__version__,
    }


def decode_pil(path: Path) -> tuple[np.ndarray, int, int]:
    with Image.open(path) as im:
        sampling = JpegImagePlugin.get_sampling(im) if im.mode != "L" else -1
        prog = int(bool(im.info.get("progressive") or im.info.get("progression")))
        rgb = np.asarray(im.convert("RGB"))
    return rgb, sampling, prog


def decode_cv2(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"OpenCV could not read {path}")
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def main() -> None:
    cv2.setNumThreads(1)
    data = REPO / DATA_REL
    paths = sorted(p.relative_to(data).as_posix() for p in data.rglob("*.jpg"))
    if not paths:
        raise SystemExit(f"no *.jpg under {DATA_REL} (run from the repository root, shared data beside it)")
    rows, prefixes = [], []
    for i, rel in enumerate(paths):
        p = data / rel
        pil, sampling, prog = decode_pil(p)
        ocv = decode_cv2(p)
        assert pil.shape == ocv.shape, (rel, pil.shape, ocv.shape)
        h, w, _ = pil.shape
        eq = bool(np.array_equal(pil, ocv))
        maxdiff = int(np.abs(pil.astype(np.int16) - ocv.astype(np.int16)).max())
        rows.append([rel, w, h, sampling, prog, sha(pil), sha(ocv), int(eq), maxdiff])
        if i < N_PREFIX:
            prefixes.append({"path": rel,
                             "pil": pil[0].reshape(-1)[:PREFIX_BYTES].tolist(),
                             "cv2": ocv[0].reshape(-1)[:PREFIX_BYTES].tolist()})
    n_eq = sum(r[7] for r in rows)
    doc = {
        "about": "JPEG decodes of ../shared/data/**/*.jpg by PIL (convert('RGB')) and OpenCV (imread "
                 "IMREAD_COLOR, BGR->RGB); sha256 of the packed RGB bytes, row-major, 3 bytes per pixel. "
                 "Made by tools/make_jpeg_fixtures.py.",
        "data_root": DATA_REL.as_posix(),
        "versions": versions(),
        "summary": {"files": len(rows), "pil_equals_cv2": n_eq, "pil_differs_from_cv2": len(rows) - n_eq,
                    "max_abs_diff": max(r[8] for r in rows)},
    }
    # Compact but readable and diffable: scalars and small objects indented, one list item per line.
    head = json.dumps(doc, indent=1, ensure_ascii=False)
    assert head.endswith("\n}")

    def block(name: str, items: list) -> str:
        return f' "{name}": [\n' + ",\n".join("  " + json.dumps(x, separators=(",", ":")) for x in items) + "\n ]"

    text = (head[:-2] + ",\n" + f' "columns": {json.dumps(COLUMNS)},\n' + block("row0_prefix_rgb", prefixes)
            + ",\n" + block("rows", rows) + "\n}\n")
    parsed = json.loads(text)
    assert parsed["rows"] == rows and parsed["row0_prefix_rgb"] == prefixes
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text, encoding="utf-8")
    size = OUT.stat().st_size
    print(f"{len(rows)} files, PIL == OpenCV for {n_eq}; {OUT.relative_to(REPO)}: {size / 1e3:.1f} kB")
    if size >= 200_000:
        raise SystemExit("decoded.json is 200 kB or more")


if __name__ == "__main__":
    main()
