"""Text that is safe to show on a terminal.

Names, ids, reasons and metadata can come from any publisher on the bus or from any map
file; printed raw, ``"\\x1b]0;PWNED\\x07"`` retitles the terminal of whoever runs
``lensd status``. Every human-readable output goes through :func:`printable`; JSON
output does not need to (``json.dumps`` escapes control characters itself).
"""
from __future__ import annotations

import unicodedata

# Bidirectional overrides and isolates: they reorder what follows them on screen.
_BIDI = frozenset("\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069\u200e\u200f")


def _escape(ch: str) -> str:
    o = ord(ch)
    return f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}"


def printable(text: object, *, keep_newlines: bool = False) -> str:
    """``text`` with every control character (C0, DEL, C1, bidi controls) written as an
    escape (``\\x1b``), so nothing in it can move the cursor, retitle or recolour the
    terminal. Tabs become a space; newlines too unless ``keep_newlines``."""
    s = str(text)
    if s.isprintable() and not (_BIDI & set(s)):
        return s
    out = []
    for ch in s:
        if ch == "\n" and keep_newlines:
            out.append(ch)
        elif ch in "\t\n\r" and not keep_newlines or ch == "\t":
            out.append(" ")
        elif ch in _BIDI or unicodedata.category(ch) in ("Cc", "Cs"):
            out.append(_escape(ch))
        else:
            out.append(ch)
    return "".join(out)
