"""Numbers written as text (NRRD ``ascii``, VTK ``ASCII`` and XML ``ascii`` data), parsed a
piece at a time into a preallocated array: :class:`AsciiSink` takes the text in chunks of
any size, :func:`text_values` converts one chunk's words, refusing words that are not
numbers of the array's type and integers outside its range."""

from __future__ import annotations

import numpy as np

from ..errors import CvrInputError

__all__ = ["AsciiSink", "text_values", "MAX_TOKEN"]

MAX_TOKEN = 4096  # longest number word accepted


class AsciiSink:
    """Whitespace-separated numbers parsed into ``out`` (flat) a piece at a time.

    ``what`` names the data in messages.  :meth:`feed` takes text in pieces of any
    size and returns True once every value is in; with ``strict_end`` any further
    word is refused (XML data arrays), without it the rest is ignored (legacy
    files, where other sections follow).
    """

    def __init__(self, out: np.ndarray, what: str, strict_end: bool = False) -> None:
        self.out = out.reshape(-1)
        self.what = what
        self.strict_end = strict_end
        self.got = 0
        self.carry = b""

    def feed(self, chunk: bytes) -> bool:
        """Parse ``chunk`` (b"" marks the end of the text); True when all values are in."""
        n = self.out.size
        tokens = (self.carry + chunk).split()
        self.carry = tokens.pop() if chunk and tokens and not chunk[-1:].isspace() else b""
        if len(self.carry) > MAX_TOKEN:
            raise CvrInputError(
                f"{self.what}: the text data holds a word longer than {MAX_TOKEN} characters"
            )
        take = tokens[: n - self.got]
        if take:
            self.out[self.got : self.got + len(take)] = text_values(take, self.out.dtype, self.what)
            self.got += len(take)
        if self.strict_end and (len(tokens) > len(take) or (self.got == n and self.carry)):
            raise CvrInputError(
                f"{self.what}: the text data holds more than the {n:,} values declared"
            )
        return self.got == n

    def finish(self) -> None:
        """Refuse text that ended before every declared value."""
        self.feed(b"")
        if self.got < self.out.size:
            raise CvrInputError(
                f"{self.what}: the text data holds only {self.got:,} of the {self.out.size:,} "
                "values declared; the file is truncated or its header is corrupt"
            )


def text_values(tokens: list[bytes], dtype: np.dtype, what: str) -> np.ndarray:
    """Convert number words to ``dtype``, refusing non-numbers and out-of-range integers."""
    try:
        text = np.array(tokens)
        if dtype.kind == "f":
            return text.astype(np.float64).astype(dtype)
        wide = text.astype(np.uint64 if dtype == np.uint64 else np.int64)
    except (ValueError, OverflowError):
        raise CvrInputError(
            f"{what}: the text data holds a word that is not a {dtype.name} number"
        ) from None
    info = np.iinfo(dtype)
    if wide.size and (wide.min() < info.min or wide.max() > info.max):
        raise CvrInputError(f"{what}: the text data holds a value outside {dtype.name}")
    return wide.astype(dtype)
