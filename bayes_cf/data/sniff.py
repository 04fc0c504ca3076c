"""What a data file is, from its first bytes: CSV text (plain or compressed), parquet, or something else.

The tabular and HighD loaders call :func:`sniff` before handing a file to pandas, so a binary file given as
a CSV (a disk image of NUL bytes, a picture, a PDF, a model file) is refused at once with what it is, instead
of being parsed as text at many times its size in memory. Compressed CSV (gzip, bz2, xz, zip with a
single member) is read as such whatever its file name; its decompressed start is checked the same way.
"""

from __future__ import annotations

import bz2
import gzip
import lzma
import zipfile
from pathlib import Path

from bayes_cf.errors import DataError

__all__ = ["HEAD_BYTES", "sniff"]

#: How much of a file (decompressed, for a compressed one) is looked at.
HEAD_BYTES = 64 * 1024
#: A CSV file's first line must end within this many bytes.
MAX_LINE = 1024 * 1024

#: Compressions pandas reads, by their magic number.
_COMPRESSED = ((b"\x1f\x8b", "gzip"), (b"BZh", "bz2"), (b"\xfd7zXZ\x00", "xz"), (b"PK\x03\x04", "zip"),
               (b"(\xb5/\xfd", "zstd"))
#: Formats that are no CSV text, by their magic number.
_KNOWN = (
    (b"PAR1", "a parquet file"),
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"%PDF-", "a PDF document"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF87a", "a GIF image"), (b"GIF89a", "a GIF image"),
    (b"\x7fELF", "an executable (ELF)"),
    (b"\x89HDF\r\n\x1a\n", "an HDF5 or netCDF-4 file"),
    (b"CDF\x01", "a netCDF file"), (b"CDF\x02", "a netCDF file"),
    (b"SQLite format 3\x00", "an SQLite database"),
    (b"ARROW1", "an Arrow IPC (feather) file"),
    (b"\x93NUMPY", "a NumPy array file (.npy)"),
    (b"7z\xbc\xaf\x27\x1c", "a 7-Zip archive"),
    (b"Rar!\x1a\x07", "a RAR archive"),
    (b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1", "a Microsoft Office document (.xls, .doc)"),
    (b"\xff\xfe", "UTF-16 text"), (b"\xfe\xff", "UTF-16 text"),
)


def _head(path: Path, n: int = HEAD_BYTES) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except IsADirectoryError:
        raise DataError(path, "is a folder, not a file") from None
    except OSError as exc:
        raise DataError(path, f"cannot be read: {exc.strerror or exc}") from None


def _known(head: bytes) -> str | None:
    for magic, what in _KNOWN:
        if head.startswith(magic):
            return what
    return None


def _compression(head: bytes) -> str | None:
    for magic, name in _COMPRESSED:
        if head.startswith(magic):
            return name
    return None


def _decompressed_head(path: Path, compression: str) -> bytes:
    """The first :data:`HEAD_BYTES` of a compressed file's content (of its one member, for zip)."""
    try:
        if compression == "zip":
            with zipfile.ZipFile(path) as zf:
                names = [i for i in zf.infolist() if not i.is_dir()]
                if any(i.filename == "xl/workbook.xml" for i in names):
                    raise DataError(path, "is an Excel workbook (.xlsx), not a CSV file: export the sheet as CSV")
                if len(names) != 1:
                    listed = ", ".join(repr(i.filename) for i in names[:3]) + (" ..." if len(names) > 3 else "")
                    raise DataError(path, f"is a zip archive of {len(names)} files ({listed}): a zipped CSV must "
                                          "be the archive's only file")
                with zf.open(names[0]) as fh:
                    return fh.read(HEAD_BYTES)
        if compression == "zstd":
            try:
                import zstandard
            except ImportError:
                raise DataError(path, "is zstd-compressed, which this installation cannot read: decompress it "
                                      "first (zstd -d)") from None
            with open(path, "rb") as raw, zstandard.ZstdDecompressor().stream_reader(raw) as fh:
                return fh.read(HEAD_BYTES)
        opener = {"gzip": gzip.open, "bz2": bz2.open, "xz": lzma.open}[compression]
        with opener(path, "rb") as fh:
            return fh.read(HEAD_BYTES)
    except DataError:
        raise
    except (OSError, EOFError, lzma.LZMAError, zipfile.BadZipFile, ValueError) as exc:
        raise DataError(path, f"is {compression}-compressed but damaged ({type(exc).__name__}): "
                              f"{str(exc).splitlines()[0] if str(exc) else 'cannot be decompressed'}") from None


def _check_text(path: Path, head: bytes, compressed: str | None, size: int) -> None:
    """Refuse a start of file that is no UTF-8 CSV text: NUL bytes, control bytes, invalid UTF-8, no line
    break where the header should end."""
    inside = f" (inside its {compressed} compression)" if compressed else ""
    what = _known(head)
    if what is not None:
        raise DataError(path, f"is {what}{inside}, not a CSV file"
                        + (": pass --format parquet (format='parquet') or name it .parquet"
                           if what == "a parquet file" and not compressed else
                           ": save it as UTF-8" if what == "UTF-16 text" else ""))
    if b"\x00" in head:
        if head.count(b"\x00") == len(head):
            raise DataError(path, f"holds nothing but NUL bytes (zeros) in its first {len(head) // 1024 or 1} KB"
                                  f"{inside}: not a CSV file (a damaged, preallocated or unfinished copy?)")
        raise DataError(path, f"holds NUL bytes{inside}: a binary file, not CSV text")
    controls = sum(1 for b in head if b < 32 and b not in (9, 10, 13, 12))
    if controls > max(2, len(head) // 100):
        raise DataError(path, f"holds binary bytes{inside} ({controls} control bytes in its first "
                              f"{len(head)} bytes): not CSV text")
    text = head[3:] if head.startswith(b"\xef\xbb\xbf") else head
    try:
        text.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(text) - 3:  # not merely a character cut at the end of the sample
            raise DataError(path, f"is not UTF-8 text{inside} (byte 0x{text[exc.start]:02x} at offset "
                                  f"{exc.start}): save it as UTF-8") from None
    if b"\n" in head or b"\r" in head or len(head) < HEAD_BYTES or (not compressed and size <= len(head)):
        return
    seen = len(head)
    if not compressed:   # a long header: look further, within MAX_LINE
        with open(path, "rb") as fh:
            more = fh.read(MAX_LINE)
        if b"\n" in more or b"\r" in more:
            return
        seen = len(more)
    raise DataError(path, f"has no line break in its first {seen // 1024} KB{inside}: not a CSV table")


def sniff(path, fmt: str = "csv") -> dict:
    """Check that ``path`` can be what ``fmt`` says (``"csv"`` or ``"parquet"``) from its first bytes.

    Returns the options for pandas: ``{"compression": ...}`` for a CSV file (``None`` for plain text, else
    the compression found, whatever the file's name). Raises :class:`~bayes_cf.errors.DataError` saying
    what the file is when it is not that: a parquet file given as CSV, a CSV given as parquet, an image, an
    archive of several files, NUL bytes, text in another encoding.
    """
    path = Path(path)
    head = _head(path)
    size = path.stat().st_size
    if fmt == "parquet":
        if head.startswith(b"PAR1"):
            return {}
        what = _known(head) or (f"{_compression(head)}-compressed" if _compression(head) else None)
        if what is None:
            if b"\x00" in head:
                what = ("nothing but NUL bytes (zeros) at its start" if head.count(b"\x00") == len(head)
                        else "binary data of no known format")
            else:
                what = "text (a CSV file?)"
                raise DataError(path, f"is {what}, not a parquet file: pass --format csv (format='csv') or name "
                                      "it .csv")
        raise DataError(path, f"is {what}, not a parquet file")
    compression = _compression(head)
    if compression is not None:
        _check_text(path, _decompressed_head(path, compression), compression, size)
        return {"compression": compression}
    _check_text(path, head, None, size)
    return {"compression": None}
