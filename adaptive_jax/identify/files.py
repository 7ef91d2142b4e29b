"""Reading a record from a file (.npz, .npy, text tables), and the data folder."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np


def _read_text_table(path: Path) -> np.ndarray:
    """A numeric table from a text file (CSV, TSV, whitespace): the delimiter is read from the
    first data line (',' ';' or tab, else whitespace); leading lines that are not numbers
    (a header) and '#' comments are skipped; 'nan' or an empty field is a missing sample."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = fh.readlines()
    body = [(i, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]

    def split(ln, sep):
        return [f.strip() for f in (ln.split(sep) if sep else ln.split())]

    def numeric(fields):
        try:
            [float(f) if f else math.nan for f in fields]
        except ValueError:
            return False
        return bool(fields)

    first = next((k for k, (_, ln) in enumerate(body) if numeric(split(ln, _sniff(ln)))), None)
    if first is None:
        raise ValueError(f"{str(path)!r} is not an .npz/.npy file and holds no numeric text table")
    sep = _sniff(body[first][1])
    try:  # the fast reader, where every field is a number
        arr = np.loadtxt(path, delimiter=sep, skiprows=body[first][0], comments="#", ndmin=2)
        return arr[:, 0] if arr.shape[1] == 1 else arr
    except ValueError:
        pass  # empty fields, ragged rows: read line by line below, naming the line
    rows, width = [], None
    for i, ln in body[first:]:
        fields = split(ln, sep)
        try:
            row = [float(f) if f else math.nan for f in fields]
        except ValueError as err:
            raise ValueError(f"{str(path)!r} line {i + 1}: not a number ({err})") from None
        if width is None:
            width = len(row)
        elif len(row) != width:
            raise ValueError(
                f"{str(path)!r} line {i + 1}: {len(row)} fields, the table has {width}"
            )
        rows.append(row)
    arr = np.asarray(rows, dtype=float)
    return arr[:, 0] if width == 1 else arr


def _sniff(line: str):
    for sep in (",", ";", "\t"):
        if sep in line:
            return sep
    return None


def load_record(path, key: str = "gyro", column: int | None = 0) -> np.ndarray:
    """One column of a record file, as float64: an array `key` of an .npz, an .npy array, or
    a text table (CSV/TSV/whitespace-separated; a header line of names is skipped, `key` is
    not used; see `_read_text_table`). The format is told by the file's content (the numpy
    magic bytes), not by its name. Clear errors for a missing file/key, a column out of
    range, an array of objects, complex or non-numeric values, a record without finite
    values."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"data file {str(path)!r} does not exist")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"PK") or magic == b"\x93NUMPY":
        try:
            obj = np.load(path, allow_pickle=False)
        except ValueError as err:
            if "pickle" not in str(err):
                raise ValueError(f"cannot read {str(path)!r} as .npz/.npy: {err}") from err
            raise ValueError(
                f"{str(path)!r} holds an array of Python objects (dtype object, stored "
                "pickled), which is not read for safety: save the record as a numeric array "
                "(np.save(path, np.asarray(y, dtype=float)))"
            ) from err
        except Exception as err:
            raise ValueError(f"cannot read {str(path)!r} as .npz/.npy: {err}") from err
        if isinstance(obj, np.lib.npyio.NpzFile):
            with obj:
                if key not in obj.files:
                    raise ValueError(f"{str(path)!r} has no array {key!r}; it holds {obj.files}")
                try:
                    arr = np.asarray(obj[key])
                except ValueError as err:
                    raise ValueError(
                        f"array {key!r} of {str(path)!r} holds Python objects (pickled), "
                        "which are not read: save it as a numeric array"
                    ) from err
        else:
            arr = np.asarray(obj)
    else:
        arr = _read_text_table(path)
    if np.iscomplexobj(arr):
        raise ValueError(
            f"array {key!r} is complex (dtype {arr.dtype}): a sensor record is real; save "
            "its real part"
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"array {key!r} is not numeric (dtype {arr.dtype})")
    arr = arr.astype(float)
    if arr.ndim == 2:
        if column is None:
            column = 0
        if not -arr.shape[1] <= column < arr.shape[1]:
            raise ValueError(
                f"column {column} is out of range: {key!r} has shape {arr.shape} "
                f"(columns 0..{arr.shape[1] - 1})"
            )
        arr = arr[:, column]
    elif arr.ndim != 1:
        raise ValueError(f"array {key!r} must be 1-D or 2-D, got shape {arr.shape}")
    if not np.any(np.isfinite(arr)):
        raise ValueError(f"array {key!r} has no finite values")
    return arr


def data_folder() -> Path | None:
    """The ADIS16405 folder: $ADAPTIVE_JAX_DATA, else ../shared/data/adis16405 from the repo
    root; None when absent."""
    env = os.environ.get("ADAPTIVE_JAX_DATA")
    cands = [Path(env)] if env else []
    root = Path(__file__).resolve().parent.parent.parent
    cands.append(root.parent / "shared" / "data" / "adis16405")
    for c in cands:
        if c.is_dir() and any(c.glob("imu*_gyro.npz")):
            return c
    return None
