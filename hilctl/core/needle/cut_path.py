"""The tissue cut path u_t(z) of spec §2: where the tip was when it passed z, fixed in space,
growing as the needle advances."""

from __future__ import annotations

import numpy as np

from hilctl.core.needle.basis import FloatArray


class CutPath:
    """The tissue cut path u_t(z): where the tip was when it passed z (fixed in space).

    Stored as points (z, u) in increasing z, preallocated so that appending in a control
    loop does not allocate. Between points it is linear.
    """

    def __init__(self, start_z_mm: float, start_u_mm: float = 0.0, capacity: int = 4096) -> None:
        self._z = np.empty(capacity)
        self._u = np.empty(capacity)
        self._z[0] = start_z_mm
        self._u[0] = start_u_mm
        self._n = 1

    def __len__(self) -> int:
        return self._n

    @property
    def z_mm(self) -> FloatArray:
        return self._z[: self._n]

    @property
    def u_mm(self) -> FloatArray:
        return self._u[: self._n]

    @property
    def last(self) -> tuple[float, float]:
        return float(self._z[self._n - 1]), float(self._u[self._n - 1])

    def append(self, z_mm: float, u_mm: float) -> None:
        """Add the tip position at ``z_mm`` (must be beyond the last point)."""
        if z_mm <= self._z[self._n - 1]:
            raise ValueError("cut path must grow in z")
        if self._n == self._z.size:
            self._z = np.concatenate([self._z, np.empty(self._z.size)])
            self._u = np.concatenate([self._u, np.empty(self._u.size)])
        self._z[self._n] = z_mm
        self._u[self._n] = u_mm
        self._n += 1

    def truncated(self, n_points: int) -> CutPath:
        """A copy of the first ``n_points`` points (the path as it was back then)."""
        n = max(1, min(n_points, self._n))
        other = CutPath(float(self._z[0]), float(self._u[0]), capacity=n + 64)
        other._z[:n] = self._z[:n]
        other._u[:n] = self._u[:n]
        other._n = n
        return other

    def copy(self) -> CutPath:
        other = CutPath(float(self._z[0]), float(self._u[0]), capacity=max(self._n, 16))
        other._z[: self._n] = self.z_mm
        other._u[: self._n] = self.u_mm
        other._n = self._n
        return other
