"""The image a labelling tool's export names, found in the images folder the person gives.

Tools rewrite names: CVAT keeps the uploaded file name (sometimes with the folder it came in),
Label Studio gives a URL (``/data/local-files/?d=images/x.png`` for local storage, or
``/data/upload/3/1a2b3c4d-x.png`` for an upload, a random prefix before the name). The lookup
tries the name as a path inside the folder, then its last component, then that without Label
Studio's upload prefix. Names are untrusted: perception_common.samples.member_path keeps every
candidate inside the folder.
"""
from __future__ import annotations

import re
from pathlib import Path, PurePosixPath
from urllib.parse import parse_qs, unquote, urlparse

import numpy as np

from fleet.labelling.errors import LabellingError
from perception_common.samples import SampleError, member_path, read_image_file

__all__ = ["UPLOAD_PREFIX", "name_from_url", "find_image", "load_image"]

UPLOAD_PREFIX = re.compile(r"^[0-9a-f]{8}-(.+)$")


def name_from_url(url: str) -> str:
    """A Label Studio image reference -> the file's relative path (the ``d=`` of a local-files
    URL, else the URL's path)."""
    parsed = urlparse(url)
    d = parse_qs(parsed.query).get("d")
    return unquote(d[0]) if d else unquote(parsed.path)


def find_image(images: Path, name: str, where: str) -> Path:
    """The file under ``images`` that ``name`` means; LabellingError("missing_image") if none."""
    rel = PurePosixPath(name.replace("\\", "/"))
    base = rel.name
    candidates = [str(rel).lstrip("/"), base]
    m = UPLOAD_PREFIX.match(base)
    if m:
        candidates.append(m.group(1))
    for cand in candidates:
        if not cand:
            continue
        try:
            path = member_path(images, cand, where)
        except SampleError:
            continue
        if path.is_file():
            return path
    raise LabellingError("missing_image", f"{where}: image {base!r:.80} is not in the images folder {images.name}/")


def load_image(images: Path, name: str, where: str, size: tuple[int, int] | None = None) -> tuple[np.ndarray, str]:
    """(BGR image, its file stem) of ``name``; with ``size`` (width, height) the image must have it."""
    path = find_image(images, name, where)
    try:
        image = read_image_file(path, path.name)
    except SampleError as e:
        raise LabellingError("missing_image", f"{where}: {e}") from None
    if size is not None and size != (image.shape[1], image.shape[0]):
        raise LabellingError("missing_image", f"{where}: says {size[0]}x{size[1]} but {path.name} is "
                             f"{image.shape[1]}x{image.shape[0]}")
    return image, path.stem
