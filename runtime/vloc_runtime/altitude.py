"""Scale sources for monocular odometry: the camera's height above the ground plane z = 0, in metres.

A monocular camera measures motion only up to scale; over (nearly) planar ground the height
of the camera above the plane fixes it. Two sources share one method,
``altitude_at(timestamp) -> float``:

- :class:`FixedAltitude`: a constant height (a flight plan that holds its altitude, the
  synthetic flights' 5 m);
- :class:`AltimeterCSV`: a barometric / laser altimeter log, ``timestamp,altitude_m`` with
  that header, timestamps strictly increasing, in the same time base (seconds) as the images;
  heights between two samples are interpolated linearly, and a timestamp outside the log is
  refused (extrapolating an altimeter would invent a scale).
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Protocol

import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError

ALTIMETER_COLUMNS = ("timestamp", "altitude_m")


class ScaleSource(Protocol):
    def altitude_at(self, timestamp: float) -> float: ...


class FixedAltitude:
    """The camera flies at a constant, known height above the ground plane."""

    def __init__(self, altitude_m: float):
        altitude_m = float(altitude_m)
        if not math.isfinite(altitude_m) or altitude_m <= 0:
            raise InputError(f"altitude {altitude_m} m: the height above the ground plane must be a positive number")
        self.altitude_m = altitude_m

    def altitude_at(self, timestamp: float) -> float:
        return self.altitude_m

    def __repr__(self) -> str:
        return f"FixedAltitude({self.altitude_m:g} m)"


class AltimeterCSV:
    """Altimeter samples (timestamp s, height m above the ground plane), linearly interpolated."""

    def __init__(self, timestamps: np.ndarray, altitudes_m: np.ndarray, source: str = "<memory>"):
        self.timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        self.altitudes_m = np.asarray(altitudes_m, dtype=np.float64).reshape(-1)
        self.source = source
        if len(self.timestamps) == 0 or len(self.timestamps) != len(self.altitudes_m):
            raise InputError(f"{source}: {len(self.timestamps)} timestamps and {len(self.altitudes_m)} altitudes; "
                             "expected the same non-zero number")
        if np.any(np.diff(self.timestamps) <= 0):
            raise InputError(f"{source}: timestamps must be strictly increasing")
        if np.any(~np.isfinite(self.altitudes_m)) or np.any(self.altitudes_m <= 0):
            raise InputError(f"{source}: altitudes must be positive finite numbers")

    @classmethod
    def read(cls, path: str | os.PathLike) -> AltimeterCSV:
        """Read ``timestamp,altitude_m`` (header required); every bad row is a FormatError naming its line."""
        path = Path(path)
        if not path.is_file():
            raise FormatError(path, "altimeter file not found")
        stamps: list[float] = []
        heights: list[float] = []
        with path.open(newline="") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            names = [name.strip() for name in header] if header else []
            if names != list(ALTIMETER_COLUMNS):
                raise FormatError(path, f"header {','.join(names) or '(empty file)'!s}; expected exactly "
                                  f"{','.join(ALTIMETER_COLUMNS)}", 1)
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) != 2:
                    raise FormatError(path, f"expected 2 fields (timestamp,altitude_m), found {len(row)}", line)
                try:
                    stamp, height = float(row[0]), float(row[1])
                except ValueError:
                    raise FormatError(path, f"non-numeric value in {','.join(row)!r}; expected timestamp,altitude_m",
                                      line) from None
                if not (math.isfinite(stamp) and math.isfinite(height)):
                    raise FormatError(path, "values must be finite", line)
                if height <= 0:
                    raise FormatError(path, f"field altitude_m: {row[1].strip()} must be positive (metres above the "
                                      "ground plane)", line)
                if stamps and stamp <= stamps[-1]:
                    raise FormatError(path, f"field timestamp: {row[0].strip()} does not follow {stamps[-1]:.9g}; "
                                      "timestamps must be strictly increasing", line)
                stamps.append(stamp)
                heights.append(height)
        if not stamps:
            raise FormatError(path, "no altitude samples found")
        return cls(np.asarray(stamps), np.asarray(heights), source=str(path))

    @property
    def time_range(self) -> tuple[float, float]:
        return float(self.timestamps[0]), float(self.timestamps[-1])

    def altitude_at(self, timestamp: float) -> float:
        timestamp = float(timestamp)
        first, last = self.time_range
        if not (first <= timestamp <= last):
            raise InputError(f"{self.source}: timestamp {timestamp:.9g} is outside the altimeter log "
                             f"[{first:.9g}, {last:.9g}]; the log must cover every image")
        return float(np.interp(timestamp, self.timestamps, self.altitudes_m))

    def __repr__(self) -> str:
        first, last = self.time_range
        return f"AltimeterCSV({self.source}, {len(self.timestamps)} samples, {first:.9g}..{last:.9g} s)"
