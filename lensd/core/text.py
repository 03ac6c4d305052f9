"""One rule for text: every string lensd accepts (a config value, a map's names and metadata,
a bus payload's fields) must be encodable as UTF-8.

Python strings can hold lone surrogates (``"\\ud800"``: from a JSON ``\\ud800`` escape, from
msgpack-python's ``surrogateescape``-free decoding of nothing, or from ``os.fsdecode`` of a
non-UTF-8 command line). They pass ``isinstance(x, str)`` and then fail far away, when
msgpack or a file write encodes them. So validation checks them once, here.
"""
from __future__ import annotations

from typing import Any


def is_utf8(text: str) -> bool:
    """Whether ``text`` can be encoded as UTF-8 (it holds no lone surrogate)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def bad_text_path(obj: Any, path: str = "") -> str | None:
    """The dotted path of the first string (a value or a mapping key) in ``obj`` (nested
    dicts, lists, tuples) that is not valid UTF-8, or None. Iterative: a hostile payload
    may nest deeply."""
    stack: list[tuple[Any, str]] = [(obj, path)]
    while stack:
        o, p = stack.pop()
        if isinstance(o, str):
            if not is_utf8(o):
                return p or "(value)"
        elif isinstance(o, dict):
            for k, v in o.items():
                kp = f"{p}.{k}" if p else str(k)
                if isinstance(k, str) and not is_utf8(k):
                    return (p + "." if p else "") + ascii(k)
                stack.append((v, kp))
        elif isinstance(o, (list, tuple)):
            stack.extend((v, f"{p}[{i}]") for i, v in enumerate(o))
    return None
