"""``Content-Disposition`` for a download of any file name (RFC 6266).

A stored name may hold any Unicode text and quotes (``杯子.off``,
``evil.exe"; dummy=".off``). The header carries an ASCII ``filename=`` fallback in
which every character that is not plain printable ASCII, or that could end the
quoted string or the parameter (``"``, ``\\``, ``;``, ``%``), is ``_``; and the exact
name as ``filename*=UTF-8''…`` percent-encoded (RFC 8187), which browsers prefer.
Header values are Latin-1 on the wire, so both parts are pure ASCII.
"""

from __future__ import annotations

from urllib.parse import quote

__all__ = ["content_disposition"]

#: RFC 8187 ``attr-char`` besides letters and digits: left unencoded in ``filename*``.
_ATTR_CHARS = "!#$&+-.^_`|~"
_UNSAFE_IN_QUOTES = set('"\\;%')


def _ascii_fallback(name: str) -> str:
    out = "".join(
        ch if 0x20 <= ord(ch) < 0x7F and ch not in _UNSAFE_IN_QUOTES else "_" for ch in name
    )
    return out.strip() or "download"


def content_disposition(
    filename: str, disposition: str = "attachment", fallback: str | None = None
) -> str:
    """The header value for a download named ``filename`` (any Unicode string);
    ``fallback`` the ASCII name for clients without RFC 8187 (default: ``filename``
    with every unsafe character ``_``)."""
    encoded = quote(filename, safe=_ATTR_CHARS, encoding="utf-8", errors="strict")
    ascii_name = _ascii_fallback(fallback if fallback is not None else filename)
    return f"{disposition}; filename=\"{ascii_name}\"; filename*=UTF-8''{encoded}"
