"""Global image ids, normalized in one place: ``{image_source}.{id}``.

The same photo reaches the corpus through several sources (a COCO image through
GuessWhat?!, RefCOCO, VisDial and LLaVA), so leakage control compares images by one
canonical id. An id that does not have the form of its image source is
``image_id_malformed``, never used verbatim.
"""

from __future__ import annotations

import re
from collections.abc import Callable

_INT_RE = re.compile(r"^[0-9]{1,20}$")
_HEX16_RE = re.compile(r"^[0-9a-fA-F]{16}$")


class ImageIdError(ValueError):
    """An image id that does not have the form of its image source."""

    code = "image_id_malformed"


def _integer(raw: str) -> str:
    if not _INT_RE.match(raw):
        raise ImageIdError(f"expected a non-negative integer id, got {raw[:40]!r}")
    return str(int(raw))


def _hex16(raw: str) -> str:
    if not _HEX16_RE.match(raw):
        raise ImageIdError(f"expected 16 hexadecimal digits, got {raw[:40]!r}")
    return raw.lower()


IMAGE_SOURCES: dict[str, Callable[[str], str]] = {
    "coco": _integer,
    "openimages": _hex16,
    "visdial": _integer,
    "cc_sbu_align": _integer,
}


def global_image_id(image_source: str, raw: object) -> str:
    """The canonical global id of ``raw`` (an int, a bare id string, or an already
    prefixed id) for images of ``image_source``. Raises :class:`ImageIdError`.

    Forms (the canonical spelling on the right):

    * ``coco``: a non-negative integer, leading zeros or not -> ``coco.527572`` (COCO 2014
      and 2017 share ids: one photo, one id);
    * ``openimages``: 16 hexadecimal digits, any case -> ``openimages.0cebb6e70884dc6d``;
    * ``visdial``: a non-negative integer (VisDial's own val2018/test2018 images);
    * ``cc_sbu_align``: a non-negative integer (the file name's stem).

    The prefix is matched case-insensitively (``COCO.12`` is ``coco.12``) and must be the
    image source the caller expects."""
    normalize = IMAGE_SOURCES[image_source]  # a KeyError here is a bug in the caller
    if isinstance(raw, bool) or not isinstance(raw, int | str):
        raise ImageIdError(f"an image id must be an integer or a string, got {type(raw).__name__}")
    text = str(raw).strip()
    prefix, dot, rest = text.partition(".")
    if dot:
        if prefix.lower() != image_source:
            raise ImageIdError(f"image id {text[:60]!r} is not a {image_source} id")
        text = rest
    return f"{image_source}.{normalize(text)}"


_WHOLE_RE = re.compile(r"^\s*([0-9]{1,20})\.0*\s*$")
_NUMBER_IN_NAME_RE = re.compile(r"(?:^|_)([0-9]{1,20})(?:_[0-9]{1,9})?\.[A-Za-z]+$")


def lenient_global_id(image_source: str, raw: object) -> str:
    """:func:`global_image_id`, reading ``raw`` as leniently as an id can be read: a whole
    float (``900000589.0``, as a JSON or pickle writer may give an integer) or its string
    is that integer. Only for what a *rejected* record says about its image (its image
    stays an evaluation image); a record is never accepted on a lenient id. Raises
    :class:`ImageIdError`."""
    if isinstance(raw, float) and raw.is_integer() and 0 <= raw < 1e20:
        raw = int(raw)
    elif isinstance(raw, str) and (m := _WHOLE_RE.match(raw)):
        raw = m.group(1)
    return global_image_id(image_source, raw)


def id_in_file_name(image_source: str, name: object) -> str:
    """The id a COCO-style file name carries (``COCO_train2014_000000581857.jpg``, or a
    RefCOCO ref's ``COCO_train2014_000000581857_16.jpg``): the last number before the
    extension (the ``_16`` of a ref's name is the ref's number, skipped). Raises
    :class:`ImageIdError`."""
    if not isinstance(name, str):
        raise ImageIdError(f"a file name must be a string, got {type(name).__name__}")
    m = _NUMBER_IN_NAME_RE.search(name.rsplit("/", 1)[-1])
    if m is None:
        raise ImageIdError(f"the file name {name[:60]!r} carries no image id")
    return global_image_id(image_source, m.group(1))


def parse_global_id(text: object) -> str:
    """A prefixed global id from a user's list (``coco.123``, ``OpenImages.0CEB...``),
    normalized. Raises :class:`ImageIdError` for an unknown prefix or a malformed id."""
    if not isinstance(text, str):
        raise ImageIdError(f"a global image id must be a string, got {type(text).__name__}")
    prefix, dot, _ = text.strip().partition(".")
    if not dot or prefix.lower() not in IMAGE_SOURCES:
        known = ", ".join(sorted(IMAGE_SOURCES))
        raise ImageIdError(f"{text[:60]!r} is not '{{source}}.{{id}}' with a source in {known}")
    return global_image_id(prefix.lower(), text)
