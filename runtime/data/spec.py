"""Data specs shared by every command: one string names a data source.

Accepted forms::

    synthetic[:N[:SEED]]   the procedural drive: N frames (default 6000), seed (default 0)
    udacity:PATH           a Udacity simulator driving_log.csv, or the folder holding it
    udacity-ch2:PATH       a Udacity challenge-2 folder (center/ + CH2_final_evaluation.csv or
                           interpolated.csv), or its label CSV
    comma:PATH             a comma.ai research dataset folder (camera/, log/) or one camera/*.h5

``parse_data_spec`` checks the form (DataError naming the spec and the accepted forms);
``load_drives`` returns the Drives (loaders raise DataError for bad files).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .base import DataError, Drive

KINDS = ("synthetic", "udacity", "udacity-ch2", "comma")
DEFAULT_SYNTHETIC_FRAMES = 6000
DEFAULT_SYNTHETIC_SEED = 0
ACCEPTED_FORMS = (
    "synthetic[:N[:SEED]], udacity:PATH (CSV or its folder), udacity-ch2:PATH "
    "(folder or its label CSV), comma:PATH"
)


@dataclass(frozen=True)
class DataSpec:
    """A parsed data spec. ``path`` is "" for synthetic; n_frames / seed apply to synthetic."""

    kind: str
    path: str = ""
    n_frames: int = DEFAULT_SYNTHETIC_FRAMES
    seed: int = DEFAULT_SYNTHETIC_SEED

    def __str__(self) -> str:
        """The canonical spec string (parse_data_spec(str(s)) == s)."""
        if self.kind == "synthetic":
            return f"synthetic:{self.n_frames}:{self.seed}"
        return f"{self.kind}:{self.path}"


def _bad(spec: str, why: str) -> DataError:
    return DataError(f"data spec {spec!r}: {why}; accepted forms: {ACCEPTED_FORMS}")


def _int_field(spec: str, name: str, text: str, minimum: int | None) -> int:
    try:
        value = int(text)
    except ValueError:
        raise _bad(spec, f"{name} must be an integer, found {text!r}") from None
    if minimum is not None and value < minimum:
        raise _bad(spec, f"{name} must be >= {minimum}, found {value}")
    return value


def parse_data_spec(spec: str) -> DataSpec:
    """Parse ``synthetic[:N[:SEED]]``, ``udacity:PATH``, ``udacity-ch2:PATH`` or ``comma:PATH``.
    Raises DataError."""
    if not isinstance(spec, str) or not spec.strip():
        raise _bad(str(spec), "empty")
    text = spec.strip()
    kind, sep, rest = text.partition(":")
    kind = kind.lower()
    if kind not in KINDS:
        raise _bad(spec, f"unknown kind {kind!r}")
    if kind == "synthetic":
        parts = rest.split(":") if sep else []
        if len(parts) > 2:
            raise _bad(spec, f"too many fields ({len(parts) + 1})")
        n = _int_field(spec, "N", parts[0], 1) if parts else DEFAULT_SYNTHETIC_FRAMES
        seed = _int_field(spec, "SEED", parts[1], 0) if len(parts) > 1 else DEFAULT_SYNTHETIC_SEED
        return DataSpec(kind, "", n, seed)
    if not rest.strip():
        raise _bad(spec, f"{kind} needs a PATH")
    return DataSpec(kind, rest.strip())


def resolved_spec(spec: str | DataSpec) -> DataSpec:
    """The spec with its PATH made absolute (against the current folder), so that two specs
    name the same data exactly when they are equal (``udacity:good`` run from two folders is
    two data sets). Raises DataError for a bad spec."""
    ds = parse_data_spec(spec) if isinstance(spec, str) else spec
    if ds.kind == "synthetic":
        return ds
    return DataSpec(ds.kind, str(Path(ds.path).expanduser().resolve()), ds.n_frames, ds.seed)


def load_drives(spec: str | DataSpec) -> list[Drive]:
    """The Drives a spec names. Raises DataError for a bad spec, missing or bad files."""
    ds = parse_data_spec(spec) if isinstance(spec, str) else spec
    if ds.kind == "synthetic":
        from .synthetic import synthetic_drives

        return synthetic_drives(n_frames=ds.n_frames, seed=ds.seed)
    if ds.kind == "udacity":
        from .udacity import load_udacity

        return load_udacity(ds.path)
    if ds.kind == "udacity-ch2":
        from .udacity_ch2 import load_udacity_ch2

        return load_udacity_ch2(ds.path)
    if ds.kind == "comma":
        from .comma import load_comma

        return load_comma(ds.path)
    raise _bad(str(ds), f"unknown kind {ds.kind!r}")
