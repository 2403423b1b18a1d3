"""The one error of the labelling loop: a code a script can test, and a message naming the file
and the field (relative to the folder the person named, never a server path)."""
from __future__ import annotations

__all__ = ["CODES", "LabellingError"]

CODES = {
    "bad_recording": "the folder is not a readable recording",
    "bad_selection": "the selection file is malformed or names frames the recording lacks",
    "bad_format": "an unknown export / import format",
    "bad_coco": "a COCO file that cannot be read",
    "bad_label_studio": "a Label Studio JSON export that cannot be read",
    "bad_cvat": "a CVAT for images 1.1 XML file that cannot be read",
    "missing_image": "an annotation names an image that is not in the images folder",
    "bad_source": "a frame whose source the simulated labeller cannot render",
    "nothing_labelled": "the file has no labelled image",
}


class LabellingError(ValueError):
    """``code`` (one of CODES) and a message that names the file and the field."""

    def __init__(self, code: str, message: str):
        if code not in CODES:
            raise ValueError(f"unknown labelling error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
