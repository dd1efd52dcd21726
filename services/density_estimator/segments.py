"""Drive segments from poses, commands and the grid (pure numpy; docs/selfcal.md).

- :func:`footprint_areas`: the time-mean area (m²) of each class under the footprint at a set of body
  poses, read off a grid's ``class``, ``density_kg_m2`` and ``known`` layers. A cell counts for its class
  when something stands above the ground there (density > 0); bare ground (density 0) counts for no class;
  unknown cells and cells of classes that do not adapt with density > 0 count as ``other``. This is the
  footprint at each pose (what the robot is pushing through at that moment), not the union sweep of the
  path scorer: the physics keeps ``alpha`` of the speed while in contact.
  A raised column without spectral evidence (``classified`` 0) under the footprint takes the class mix of
  the raised columns WITH evidence within ``fill_radius_m`` of it (the same plant, seen by the camera from
  farther away; docs/selfcal.md "Borrowed evidence"); with none there, or denser than ``fill_max_kg_m2``
  (a column the grid's geometric cue calls solid), it stays ``other``.
- :class:`SegmentCutter`: accumulates (time, T_world_base) poses and the commanded forward speed and
  cuts a segment every ``segment_s`` seconds: measured speed = path length of the body positions (over
  0.5 s chords, :func:`path_length`) / time.

Frames: body poses ``T_world_base`` (world, metres, radians); grid cells (r, c) as common.frames.Grid.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def footprint_points(length_m: float, width_m: float, step_m: float = 0.1) -> np.ndarray:
    """Sample points (P, 2) of the footprint rectangle in base_link (x forward, centred), m."""
    nx, ny = max(int(round(length_m / step_m)), 1), max(int(round(width_m / step_m)), 1)
    gx = (np.arange(nx) + 0.5) * (length_m / nx) - length_m / 2
    gy = (np.arange(ny) + 0.5) * (width_m / ny) - width_m / 2
    X, Y = np.meshgrid(gx, gy)
    return np.column_stack([X.ravel(), Y.ravel()])


def _neighbour_classes(cls: np.ndarray, evidence: np.ndarray, r: np.ndarray, q: np.ndarray, n_classes: int,
                       k: int) -> np.ndarray:
    """(len(r), C) counts of the cells with ``evidence`` of each class within ``k`` cells (a square of side
    2k+1) of cells (r, q): box sums (OpenCV, unnormalised, zero outside the grid) of the class indicators
    over the samples' bounding box only."""
    H, W = cls.shape
    r0, r1 = max(int(r.min()) - k, 0), min(int(r.max()) + k + 1, H)
    c0, c1 = max(int(q.min()) - k, 0), min(int(q.max()) + k + 1, W)
    sub = np.where(evidence[r0:r1, c0:c1], cls[r0:r1, c0:c1], -1).astype(np.int64)
    rr, qq = r - r0, q - c0
    out = np.zeros((len(r), n_classes), np.int64)
    for c in range(n_classes):
        hit = sub == c
        if hit.any():  # counts up to (2k+1)², exact in float32
            box = cv2.boxFilter(hit.astype(np.float32), -1, (2 * k + 1, 2 * k + 1), normalize=False,
                                borderType=cv2.BORDER_CONSTANT)
            out[:, c] = np.rint(box[rr, qq]).astype(np.int64)
    return out


def footprint_areas(cls: np.ndarray, density: np.ndarray, known: np.ndarray, origin_xy, resolution_m: float,
                    poses_xy_yaw: np.ndarray, adapt: np.ndarray, length_m: float, width_m: float,
                    classified: np.ndarray | None = None, fill_radius_m: float = 0.0,
                    fill_max_kg_m2: float = np.inf, borrowed: list | None = None) -> tuple[np.ndarray, float, float]:
    """((C,) m² per class, other m², of which unknown m²): time-mean footprint areas at ``poses_xy_yaw`` (M, 3)
    (module docstring).

    ``cls`` (rows, cols) class ids (−1 unknown), ``density`` kg/m², ``known`` 1/0; ``adapt`` (C,) bool;
    ``classified`` 1/0 (None: every known cell has evidence). ``fill_radius_m`` > 0: unclassified raised cells
    borrow the class mix of raised cells with evidence within that radius (module docstring). ``borrowed``:
    a list the borrowed area (m², time mean) is appended to (diagnostics)."""
    fp = footprint_points(length_m, width_m)
    per = length_m * width_m / len(fp)
    P = np.asarray(poses_xy_yaw, np.float64).reshape(-1, 3)
    c, s = np.cos(P[:, 2:3]), np.sin(P[:, 2:3])
    wx = P[:, :1] + c * fp[:, 0] - s * fp[:, 1]
    wy = P[:, 1:2] + s * fp[:, 0] + c * fp[:, 1]
    col = np.floor((wx - origin_xy[0]) / resolution_m).astype(np.int64)
    row = np.floor((wy - origin_xy[1]) / resolution_m).astype(np.int64)
    H, W = cls.shape
    inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
    r, q = np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)
    k = cls[r, q]
    d = density[r, q]
    geo = inside & (known[r, q] > 0) & np.isfinite(d)
    kn = geo.copy()
    if classified is not None:  # a column without spectral evidence holds the unclassified density
        kn &= classified[r, q] > 0
    raised = kn & (d > 0)
    kk = np.where(raised & (k >= 0) & (k < adapt.size), k, -1).astype(np.int64)
    is_adapt = np.zeros(kk.shape, bool)
    ok = kk >= 0
    is_adapt[ok] = adapt[kk[ok]]
    n_poses = max(len(P), 1)
    areas = np.bincount(kk[is_adapt], minlength=adapt.size)[: adapt.size] * per
    other = float(np.count_nonzero(~kn | (raised & ~is_adapt))) * per
    # unknown: no map data (a cell known only from the robot's own trail, ``classified`` 0 at density 0, too)
    unknown = float(np.count_nonzero(~geo | (~kn & (d <= 0)))) * per
    lent = 0.0
    if classified is not None and fill_radius_m > 0:
        fill = geo & ~kn & (d > 0) & (d <= fill_max_kg_m2)
        if fill.any():
            ev = (known > 0) & (classified > 0) & (density > 0) & np.isfinite(density)
            nb = _neighbour_classes(cls, ev, r[fill], q[fill], adapt.size, int(round(fill_radius_m / resolution_m)))
            tot = nb.sum(axis=1)
            share = nb[tot > 0] / tot[tot > 0, None]  # each borrowing sample: its neighbours' class mix
            lend = share[:, adapt].sum(axis=0) * per
            areas[adapt] += lend
            lent = float(lend.sum())
            other -= lent
    if borrowed is not None:
        borrowed.append(lent / n_poses)
    return (areas / n_poses).astype(np.float64), max(other, 0.0) / n_poses, unknown / n_poses


def raised_by_class(cls: np.ndarray, density: np.ndarray, known: np.ndarray, p_plants: np.ndarray | None, origin_xy,
                    resolution_m: float, poses_xy_yaw: np.ndarray, n_classes: int, length_m: float, width_m: float
                    ) -> tuple[np.ndarray, float]:
    """Diagnostics: ((C,) m² of raised known cells per class, mean p_plants over them) at the poses."""
    fp = footprint_points(length_m, width_m)
    per = length_m * width_m / len(fp)
    P = np.asarray(poses_xy_yaw, np.float64).reshape(-1, 3)
    c, s = np.cos(P[:, 2:3]), np.sin(P[:, 2:3])
    col = np.floor((P[:, :1] + c * fp[:, 0] - s * fp[:, 1] - origin_xy[0]) / resolution_m).astype(np.int64)
    row = np.floor((P[:, 1:2] + s * fp[:, 0] + c * fp[:, 1] - origin_xy[1]) / resolution_m).astype(np.int64)
    H, W = cls.shape
    inside = (row >= 0) & (row < H) & (col >= 0) & (col < W)
    r, q = np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)
    d = density[r, q]
    raised = inside & (known[r, q] > 0) & np.isfinite(d) & (d > 0)
    k = cls[r, q][raised].astype(np.int64)
    k = k[(k >= 0) & (k < n_classes)]
    pp = float(np.nanmean(p_plants[r, q][raised])) if p_plants is not None and raised.any() else float("nan")
    return np.bincount(k, minlength=n_classes)[:n_classes] * per / max(len(P), 1), pp


@dataclass
class RawSegment:
    t0_ns: int
    t1_ns: int
    poses_xy_yaw: np.ndarray  # (M, 3) body poses in the segment
    length_m: float
    v_meas_m_s: float
    v_cmd_m_s: float
    cmd_change: float


def path_length(stamps_ns: np.ndarray, xy: np.ndarray, chord_s: float) -> float:
    """Length (m) of the path through positions ``xy`` (M, 2) at ``stamps_ns`` (M,): the sum of the
    chords between the poses ``chord_s`` apart (and the last). Not the sum of every step: the
    odometry's pose jitter (~1-2 cm at 10 Hz) adds to every step's length, about +1 % of a 1.5 m/s
    drive over 0.15 m steps, which reads as a density ~10 % low; over 0.5 s chords it is under 0.1 %,
    and a chord shortens a 3 m radius turn by ~0.3 % only (docs/selfcal.md, "Measured speed"). 0: every step."""
    xy = np.asarray(xy, np.float64)
    if chord_s > 0:
        t = (np.asarray(stamps_ns, np.int64) - int(stamps_ns[0])) * 1e-9
        k = np.floor(t / chord_s + 1e-9).astype(np.int64)
        pick = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])  # the first pose of every chord_s slice ...
        if pick[-1] != len(t) - 1:
            pick = np.r_[pick, len(t) - 1]  # ... and the last
        xy = xy[pick]
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


class SegmentCutter:
    """Cuts the drive into segments of ``segment_s`` seconds (module docstring). A pose gap longer than
    ``max_gap_s`` (lost odometry, a restart) drops the segment under way; the measured speed is the
    :func:`path_length` over ``chord_s`` chords / time."""

    def __init__(self, segment_s: float = 1.0, max_gap_s: float = 0.5, chord_s: float = 0.5):
        self.segment_s, self.max_gap_s, self.chord_s = float(segment_s), float(max_gap_s), float(chord_s)
        self._t: list[int] = []
        self._p: list[np.ndarray] = []
        self._cmd: list[tuple[int, float]] = []  # (stamp, forward speed), sorted
        self.dropped = 0

    def command(self, stamp_ns: int, v_m_s: float) -> None:
        if self._cmd and stamp_ns < self._cmd[-1][0]:
            return
        self._cmd.append((int(stamp_ns), float(v_m_s)))
        if len(self._cmd) > 4096:
            del self._cmd[:2048]

    def cmd_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """The command in force at each stamp (NaN before the first)."""
        if not self._cmd:
            return np.full(len(stamps_ns), np.nan)
        t = np.array([c[0] for c in self._cmd], np.int64)
        v = np.array([c[1] for c in self._cmd])
        i = np.searchsorted(t, np.asarray(stamps_ns, np.int64), side="right") - 1
        return np.where(i >= 0, v[np.maximum(i, 0)], np.nan)

    def pose(self, stamp_ns: int, xy_yaw: np.ndarray) -> RawSegment | None:
        """Add a body pose; returns a finished segment when one is complete."""
        if self._t and (stamp_ns <= self._t[-1] or (stamp_ns - self._t[-1]) * 1e-9 > self.max_gap_s):
            if stamp_ns <= self._t[-1]:
                return None
            self.dropped += 1
            self._t, self._p = [], []
        self._t.append(int(stamp_ns))
        self._p.append(np.asarray(xy_yaw, np.float64))
        if (self._t[-1] - self._t[0]) * 1e-9 < self.segment_s - 1e-6:
            return None
        t = np.array(self._t, np.int64)
        P = np.stack(self._p)
        self._t, self._p = [self._t[-1]], [self._p[-1]]
        length = path_length(t, P[:, :2], self.chord_s)
        dt = (t[-1] - t[0]) * 1e-9
        # the command over [t0, t1): sampled at the pose stamps of the intervals
        cmd = self.cmd_at(t[:-1])
        v_cmd = float(np.mean(cmd)) if cmd.size and np.isfinite(cmd).all() else float("nan")
        change = float((cmd.max() - cmd.min()) / max(abs(v_cmd), 1e-9)) if np.isfinite(v_cmd) else float("inf")
        return RawSegment(int(t[0]), int(t[-1]), P, length, length / dt, v_cmd, change)
