"""Place recognition for 2D laser keyframes: which older keyframes look like this one, anywhere
in the map, and at what heading.

A keyframe's descriptor is a polar grid in the style of Scan Context (Kim and Kim, IROS
2018), made for a planar laser: per angular sector (around the robot, 360 deg), the histogram
of the ranges of the sector's returns over log-spaced rings, so a column is the range
distribution of that sector (it sums to 1; sectors the laser does not see, or where nothing
returned, are masked). Log-spaced rings make the descriptor's tolerance to the robot's
displacement a constant fraction of the range, so it needs no notion of the building's size;
the outer ring is the sensor's range.

Retrieval has two stages, both vectorized over the whole map:

* the ring key, the scan's range histogram over its visible sectors (rotation invariant, as
  AMOS's range histograms are), shortlists the nearest keyframes by L1 distance;
* for the shortlist, every circular sector shift is scored at once by FFT (a masked cosine
  similarity of the two grids over the sectors both see): the best shift is the heading
  hypothesis, refined to a fraction of a sector.

The descriptor is computed once per keyframe; a query reads the stored arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import fft   # numpy's float32 FFTs are 5x slower than scipy's

__all__ = ["PlaceConfig", "PlaceDescriptor", "PlaceMatch", "PlaceRecognizer", "describe_place"]


class PlaceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = True
    sectors: int = Field(60, ge=8, description="angular sectors over 360 deg (6 deg each)")
    # Rings out to the sensor's usable range (PlaceRecognizer's max_range), so the rings
    # need no size of the building; their width is about half the displacement a place
    # should tolerate (the loop search's place window, 2 m).
    ring_width: float = Field(1.0, gt=0, description="m")
    shortlist: int = Field(40, ge=1, description="keyframes kept by the ring key for the shift search")
    candidates: int = Field(3, ge=1, description="places returned per query")
    min_similarity: float = Field(0.75, ge=0, le=1, description="masked cosine similarity of an alike place")
    min_overlap: float = Field(0.5, gt=0, le=1, description="fraction of the query's sectors both must see")
    spacing: int = Field(10, ge=1, description="returned places at least this many keyframes apart")
    heading_window: float = Field(1.5, gt=0, description="sectors each side of a heading hypothesis to search")


@dataclass(frozen=True)
class PlaceDescriptor:
    grid: np.ndarray      # (rings, sectors) float32: per sector, the histogram of its returns' ranges
    mask: np.ndarray      # (sectors,) bool: sectors with returns
    key: np.ndarray       # (rings,) float32: the range histogram over the visible sectors


@dataclass(frozen=True)
class PlaceMatch:
    row: int              # the older keyframe's row
    heading: float        # rad: the query's heading in the older keyframe's frame (hypothesis)
    similarity: float     # masked cosine similarity at that heading, in [0, 1]
    overlap: float        # fraction of the query's visible sectors the older one sees too
    heading_window: float  # rad each side of ``heading`` a verification should search


def describe_place(points: np.ndarray, config: PlaceConfig, max_range: float) -> PlaceDescriptor:
    """The descriptor of one scan (points (N, 2) in base_link); ``max_range``: the sensor's
    usable range, the outer edge of the rings (``config.ring_width`` each)."""
    S = config.sectors
    R = ring_count(config, max_range)
    grid = np.zeros((R, S), np.float32)
    mask = np.zeros(S, bool)
    if len(points):
        p = np.asarray(points, float)
        r = np.hypot(p[:, 0], p[:, 1])
        # Soft binning: each return shared between its two nearest rings and two nearest
        # sectors (linear in range and in angle), so a small displacement moves weight
        # smoothly instead of flipping bins; then a [1 2 1] / 4 blur along both.
        a = (np.arctan2(p[:, 1], p[:, 0]) + np.pi) * (S / (2 * np.pi)) - 0.5
        u = r / config.ring_width - 0.5
        keep = u < R - 0.5
        a, u = a[keep], np.maximum(u[keep], 0.0)
        s0, fs = np.floor(a).astype(np.int64), a - np.floor(a)
        r0, fr = np.floor(u).astype(np.int64), u - np.floor(u)
        r1 = np.minimum(r0 + 1, R - 1)
        counts = np.zeros(R * S, np.float64)
        for rr, wr in ((r0, 1.0 - fr), (r1, fr)):
            for ss, ws in ((s0 % S, 1.0 - fs), ((s0 + 1) % S, fs)):
                counts += np.bincount(rr * S + ss, weights=wr * ws, minlength=R * S)
        c = counts.reshape(R, S)
        c = 0.5 * c + 0.25 * (np.vstack([c[:1], c[:-1]]) + np.vstack([c[1:], c[-1:]]))
        c = 0.5 * c + 0.25 * (np.roll(c, 1, axis=1) + np.roll(c, -1, axis=1))
        mask = c.sum(axis=0) >= 0.5
        # occupancy, not density: a wall near the robot (many returns per cell) weighs like a far one
        grid[:, mask] = np.minimum(c[:, mask], 1.0)
    key = grid[:, mask].mean(axis=1) if mask.any() else np.zeros(R, np.float32)
    return PlaceDescriptor(grid, mask, key.astype(np.float32))


def ring_count(config: PlaceConfig, max_range: float) -> int:
    """Rings of ``ring_width`` out to the sensor's usable range (at least 8)."""
    return max(8, int(np.ceil(max_range / config.ring_width)))


class PlaceRecognizer:
    """The descriptors of a robot's keyframes (row i: keyframe i) and the queries on them."""

    def __init__(self, config: PlaceConfig | None = None, max_range: float = 40.0):
        self.config = config or PlaceConfig()
        self._n = 0
        self.max_range = max_range

    @property
    def max_range(self) -> float:
        """The sensor's usable range (m): the rings' outer edge. Set before the first descriptor."""
        return self._max_range

    @max_range.setter
    def max_range(self, value: float) -> None:
        if self._n:
            raise ValueError("the place descriptors' range is fixed once descriptors are stored")
        c = self.config
        self._max_range = float(value)
        R = ring_count(c, self._max_range)
        # stored as bytes (occupancy in 1/255 steps): 2.4 kB per keyframe at 40 rings
        self._grids = np.zeros((0, R, c.sectors), np.uint8)
        self._masks = np.zeros((0, c.sectors), bool)
        self._keys = np.zeros((0, R), np.float32)

    def __len__(self) -> int:
        return self._n

    def describe(self, points: np.ndarray) -> PlaceDescriptor:
        return describe_place(points, self.config, self.max_range)

    def add(self, d: PlaceDescriptor) -> int:
        """Store a keyframe's descriptor; returns its row."""
        if self._n == len(self._grids):   # grow by doubling: appends stay O(1)
            cap = max(64, 2 * self._n)
            self._grids = np.resize(self._grids, (cap,) + self._grids.shape[1:])
            self._masks = np.resize(self._masks, (cap,) + self._masks.shape[1:])
            self._keys = np.resize(self._keys, (cap,) + self._keys.shape[1:])
        self._grids[self._n] = np.rint(d.grid * 255.0).astype(np.uint8)
        self._masks[self._n], self._keys[self._n] = d.mask, d.key
        self._n += 1
        return self._n - 1

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` descriptors (a rolled-back scan's keyframe forgets its own)."""
        self._n = min(self._n, max(0, int(n)))

    def query(self, d: PlaceDescriptor, end: int) -> list[PlaceMatch]:
        """Up to ``candidates`` rows below ``end`` whose place looks like ``d``, best first, each
        with the heading of the query in that row's frame."""
        c = self.config
        end = min(end, self._n)
        if end <= 0 or not d.mask.any():
            return []
        # Stage 1: the ring key (the range histogram), L1, over every older keyframe.
        dist = np.abs(self._keys[:end] - d.key).sum(axis=1)
        k = min(c.shortlist, end)
        short = np.argpartition(dist, k - 1)[:k] if k < end else np.arange(end)
        sims, shifts, overlaps = self.shift_scores(d, short)
        best = np.argmax(np.where(overlaps >= c.min_overlap, sims, -1.0), axis=1)
        rows = np.arange(len(short))
        sim, ov = sims[rows, best], overlaps[rows, best]
        # Sub-sector heading: a parabola through the best shift and its neighbours.
        S = c.sectors
        left, right = sims[rows, (best - 1) % S], sims[rows, (best + 1) % S]
        den = left - 2 * sim + right
        frac = np.where(den < -1e-9, 0.5 * (left - right) / np.where(den < -1e-9, den, 1.0), 0.0)
        heading = (shifts[best] + np.clip(frac, -0.5, 0.5)) * (2 * np.pi / S)
        good = (sim >= c.min_similarity) & (ov >= c.min_overlap)
        out: list[PlaceMatch] = []
        for i in np.flatnonzero(good)[np.argsort(-sim[good], kind="stable")]:
            row = int(short[i])
            if all(abs(row - o.row) >= c.spacing for o in out):
                out.append(PlaceMatch(row, float((heading[i] + np.pi) % (2 * np.pi) - np.pi), float(sim[i]),
                                      float(ov[i]), c.heading_window * 2 * np.pi / S))
                if len(out) == c.candidates:
                    break
        return out

    def shift_scores(self, d: PlaceDescriptor, rows: np.ndarray):
        """(similarity, shifts, overlap) for every circular shift: sims[i, t] compares the query
        turned by shifts[t] sectors with row rows[i] (the query's sector s against the row's
        sector s + shift), over the sectors both see."""
        S = self.config.sectors
        G = self._grids[rows].astype(np.float32) * np.float32(1.0 / 255.0)   # (K, R, S)
        M = self._masks[rows].astype(np.float32)      # (K, S)
        q, qm = d.grid, d.mask.astype(np.float32)
        # Circular cross-correlation along sectors: corr[t] = sum_s a[s] b[s + t].
        fq, fqm, fqn = fft.rfft(q, axis=-1), fft.rfft(qm), fft.rfft((q * q).sum(axis=0))
        fG, fM, fGn = fft.rfft(G, axis=-1), fft.rfft(M, axis=-1), fft.rfft((G * G).sum(axis=1), axis=-1)
        dot = fft.irfft((np.conj(fq)[None] * fG).sum(axis=1), n=S, axis=-1)    # (K, S)
        nq = fft.irfft(np.conj(fqn)[None] * fM, n=S, axis=-1)                  # |q|^2 where the row sees
        ng = fft.irfft(np.conj(fqm)[None] * fGn, n=S, axis=-1)                 # |G|^2 where the query sees
        both = fft.irfft(np.conj(fqm)[None] * fM, n=S, axis=-1)
        sims = dot / np.sqrt(np.maximum(nq * ng, 1e-12))
        overlaps = both / max(float(qm.sum()), 1.0)
        return np.clip(sims, 0.0, 1.0), np.arange(S), overlaps
