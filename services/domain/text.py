"""Printable text: ids, names, choices and URIs hold no control characters.

A NUL byte or another C0 control character (or DEL) in an id or a name reaches PostgreSQL (which refuses NUL in
text: a 500) or a log line. `PrintableStr` refuses them during validation with the error type
`control_character`, so a request body answers 422 naming the field; the API's edge (`services.api.edge`) applies
the same rule to URL paths and query parameters.
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import AfterValidator
from pydantic_core import PydanticCustomError

CONTROL_CHARACTERS = re.compile(r"[\x00-\x1f\x7f]")
"""C0 controls and DEL."""


def control_character(text: str) -> str | None:
    """The first control character of `text` as `U+XXXX`, or None."""
    found = CONTROL_CHARACTERS.search(text)
    return None if found is None else f"U+{ord(found.group()):04X}"


def refuse_control_characters(value: str) -> str:
    """`value` unchanged; a `control_character` validation error when it holds one."""
    found = control_character(value)
    if found is not None:
        raise PydanticCustomError(
            "control_character",
            "the text holds the control character {character}; ids and names are printable text",
            {"character": found},
        )
    return value


PrintableStr = Annotated[str, AfterValidator(refuse_control_characters)]
"""A string without control characters; add length bounds with `Field`."""
