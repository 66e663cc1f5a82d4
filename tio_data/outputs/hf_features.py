"""The Hugging Face ``datasets`` features of a shard sample, derived from the pydantic
:class:`~tio_data.core.schema.Sample` (one place: the model), so that nothing is inferred:
``datasets`` would type a field that is null in a shard's first samples ``null``, and the
first later value would fail to cast.
"""

from __future__ import annotations

import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel

from tio_data.core.schema import Sample

_SCALARS = {str: "string", int: "int64", float: "float64", bool: "bool"}


def _feature(annotation: Any) -> Any:
    import datasets

    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):  # X | None: nullable, typed as X
        (inner,) = [a for a in args if a is not type(None)]
        return _feature(inner)
    if origin is typing.Annotated:
        return _feature(args[0])
    if origin is Literal:
        return datasets.Value(_SCALARS[type(args[0])])
    if origin is tuple:  # a box: four floats (pixel xyxy)
        return datasets.List(_feature(args[0]), length=len(args))
    if origin is list:  # List, not Sequence: a Sequence of dicts is a dict of lists
        return datasets.List(_feature(args[0]))
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return {name: _feature(f.annotation) for name, f in annotation.model_fields.items()}
    if annotation in _SCALARS:
        return datasets.Value(_SCALARS[annotation])
    raise TypeError(f"no datasets feature for {annotation!r}")  # a new field type: add it


def sample_features() -> Any:
    """``datasets.Features`` of a shard: ``jpg`` an image, ``json`` a :class:`Sample`, plus
    the ``__key__`` and ``__url__`` the webdataset builder adds."""
    import datasets

    sample = {name: _feature(f.annotation) for name, f in Sample.model_fields.items()}
    return datasets.Features(
        {
            "__key__": datasets.Value("string"),
            "__url__": datasets.Value("string"),
            "jpg": datasets.Image(),
            "json": sample,
        }
    )
