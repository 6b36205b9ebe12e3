"""``Content-Disposition: attachment`` for a stored file name, per RFC 6266.

A stored name is the uploader's: any Unicode, quotes, semicolons. HTTP headers are
Latin-1, so a name like ``杯子.off`` made the download a 500, and a name with ``"`` could
add parameters to the header. :func:`attachment` sends an ASCII ``filename`` (every
other character, quotes, backslashes and controls replaced by ``_``) and the exact name
as ``filename*=UTF-8''…`` (RFC 5987 percent-encoding), which every current browser
prefers.
"""

from __future__ import annotations

import re
from urllib.parse import quote

__all__ = ["attachment"]

_UNSAFE = re.compile(r'[^\x20-\x7e]|["\\;]')


def attachment(filename: str) -> str:
    """The header value that offers ``filename`` as a download."""
    fallback = _UNSAFE.sub("_", filename) or "download"
    value = f'attachment; filename="{fallback}"'
    if filename and fallback != filename:
        value += f"; filename*=UTF-8''{quote(filename, safe='')}"
    return value
