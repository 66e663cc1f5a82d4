"""The report's near-copies section: the closest (training image, evaluation image) pairs
of the manifest's ``exclusion.near_duplicates``, side by side.

Neither image need be in the build (the training one was excluded, the evaluation one may
belong to a split that is not an output), so the pictures are read from the sources folder
when the report is given one (``tio-data inspect --sources``): each path confined to it,
a regular file of bounded size, its header checked before any pixel is decoded. Without
it, or for an image that cannot be shown, the pair is listed without its picture.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from PIL import Image, ImageOps

from tio_data.core.images import ImageError, probe, read_image
from tio_data.io.safe_io import UnsafePathError, confine

PAIRS_SHOWN = 12  # the closest pairs the report shows (the manifest keeps 50)
SIDE = 192  # px: each picture fits a SIDE square
MAX_BYTES = 64 * 1024 * 1024
MAX_PIXELS = 200_000_000


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def thumbnail(sources: Path, relative: str) -> tuple[bytes | None, str]:
    """(JPEG thumbnail, why not) of a source image, in its viewed frame (EXIF applied)."""
    try:
        path = confine(sources, relative, [sources])
        data = read_image(path, max_bytes=MAX_BYTES)
        probe(data, max_pixels=MAX_PIXELS)  # a bomb is refused from its header
        with Image.open(io.BytesIO(data)) as im:
            im.draft("RGB", (SIDE, SIDE))
            rgb = ImageOps.exif_transpose(im).convert("RGB")
    except (ImageError, UnsafePathError, OSError, ValueError) as exc:
        return None, str(exc)
    thumb = ImageOps.contain(rgb, (SIDE, SIDE), method=Image.Resampling.BICUBIC)
    buf = io.BytesIO()
    thumb.save(buf, "JPEG", quality=85)
    return buf.getvalue(), ""


def _side(image: Mapping[str, Any], sources: Path | None) -> str:
    meta = f"{image['source']} · {image['split']} · record {image['uid']} · {image['image_id']}"
    path = image.get("path")
    picture = ""
    if sources is not None and path:
        jpeg, why = thumbnail(sources, path)
        if jpeg is not None:
            data = base64.b64encode(jpeg).decode("ascii")
            picture = f'<img src="data:image/jpeg;base64,{data}" alt="{_e(path)}">'
        else:
            picture = f'<div class="meta">not shown: {_e(why)}</div>'
    shown = path or f"embedded image sha256:{image['sha256'][:16]}…"
    return (
        f'<td class="near">{picture}<div class="meta">{_e(meta)}</div>'
        f'<div class="key">{_e(shown)}</div></td>'
    )


def near_copies_section(manifest: Mapping[str, Any], sources: Path | None) -> str:
    """The section's HTML (empty when the build did not look for near-copies)."""
    near = manifest.get("exclusion", {}).get("near_duplicates")
    if not near:
        return (
            "<p>Near-copies were not looked for (recipe <code>leakage.near_duplicates: "
            "off</code>).</p>"
        )
    done = "excluded from training" if near["mode"] == "exclude" else "listed only (report)"
    intro = (
        f"<p>{near['pairs']:,} pairs within {near['max_distance']} bits of 64 "
        f"({near['training_images']:,} training images against "
        f"{near['evaluation_images']:,} evaluation images); the training records are "
        f"{done}: {sum(near['records'].values()):,}.</p>"
    )
    pairs = near["top_pairs"][:PAIRS_SHOWN]
    if not pairs:
        return intro
    if sources is None:
        intro += (
            '<p class="meta">The pictures are read from the sources: '
            "<code>tio-data inspect OUT --sources DIR</code>.</p>"
        )
    rows = "".join(
        f'<tr><td class="n">{p["distance"]}</td>{_side(p["train"], sources)}'
        f"{_side(p['evaluation'], sources)}</tr>"
        for p in pairs
    )
    return (
        intro + '<table class="near-pairs"><thead><tr><th>bits</th><th>training image</th>'
        f"<th>evaluation image</th></tr></thead><tbody>{rows}</tbody></table>"
    )
