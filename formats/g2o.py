"""Pose graphs in g2o / TORO files, read into and written from proto.posegraph.PoseGraphData.

``write_g2o`` writes the same structure back (g2o's own tags).

Supported lines: VERTEX_SE2 / EDGE_SE2 (g2o) and VERTEX2 / EDGE2 (TORO; iSAM's EDGE2 too, see
read_g2o) in 2D, VERTEX_SE3:QUAT / EDGE_SE3:QUAT (g2o) and VERTEX3 / EDGE3 (TORO: x y z roll
pitch yaw) in 3D; lines may come in any order, ids need not be contiguous; anything else
(comments, FIX, EQUIV, landmarks, parameters) is ignored. Information matrices are kept as
written, in the file's tangent order (translation block first). A file that cannot be a pose
graph raises G2oError (a ValueError) naming the line.
"""

from __future__ import annotations

import re
from dataclasses import replace
from itertools import takewhile
from pathlib import Path

import numpy as np

from proto.errors import DataError
from proto.posegraph import (PoseGraphData, _unique_rows, odometry_chain, quat_to_rot, rot2, rot_to_quat,  # noqa: F401
                             yaw)

# Where the upper triangle of the information matrix sits in each edge line (after the
# measurement), as (row, col) pairs of the full matrix.
_TRIU_G2O_SE2 = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
_TRIU_TORO = [(0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2)]
_TRIU_SE3 = [(r, c) for r in range(6) for c in range(r, 6)]


# ---------------------------------------------------------------- reading

class G2oError(DataError, ValueError):
    """A file that cannot be read as a pose graph; the message names the (1-based) line."""


_TAGS_2D = {"VERTEX_SE2": 4, "VERTEX2": 4, "EDGE_SE2": 11, "EDGE2": 11}
# VERTEX3 id x y z roll pitch yaw; EDGE3 i j x y z roll pitch yaw + 21 (TORO 3D, gtsam's readG2o)
_TAGS_3D = {"VERTEX_SE3:QUAT": 8, "EDGE_SE3:QUAT": 30, "VERTEX3": 7, "EDGE3": 29}


# Lines of these tags are skipped by the fast path (they carry no pose data we read).
_IGNORED_WIDTHS = {"EQUIV": 2, "FIX": 1}


def _tables_by_runs(text: str, widths: dict[str, int]) -> dict[str, np.ndarray] | None:
    """The fast path of _tables: one split of the whole file, then list slicing (C) per run of
    lines with the same tag; None when the file is not a few such runs of known tags."""
    tok = text.split()
    blocks: dict[str, list] = {t: [] for t in widths}
    pos, runs, chunk = 0, 0, 4096
    while pos < len(tok):
        tag = tok[pos]
        w = widths.get(tag, _IGNORED_WIDTHS.get(tag))
        runs += 1
        if w is None or runs > 1000:
            return None
        step, run = w + 1, 0
        while True:                        # lines of this tag from pos on, a chunk at a time
            col = tok[pos + run * step:pos + (run + chunk) * step:step]
            n = len(col) if col.count(tag) == len(col) else sum(1 for _ in takewhile(tag.__eq__, col))
            run += n
            if n < chunk:
                break
        block = tok[pos:pos + run * step]
        if len(block) < run * step:
            return None
        if tag in blocks:
            del block[::step]
            blocks[tag].append(block)
        pos += run * step
    # No further check is needed: every token was either a known tag at the stride its
    # width sets or one of the numbers after it, so a short or long line would have put a
    # number where a tag must be, and returned None above.
    return {t: _columns([x for b in blocks[t] for x in b] if len(blocks[t]) > 1 else (blocks[t] or [[]])[0],
                        widths[t], 2 if t.startswith("EDGE") else 1) for t in widths}


def _columns(flat: list[str], width: int, ints: int) -> np.ndarray:
    """Row-major number strings to a (rows, width) array, column by column.

    The first `ints` columns are vertex ids: integer parsing is ~3x cheaper than float
    parsing. A column with a few distinct strings (the zeros and constants of information
    matrices: 9 of 21 columns in sphere2500 and parking-garage, all 6 in city10000) converts
    each once and looks the rest up. float() on each string is the floor for the rest."""
    rows = len(flat) // width
    out = np.empty((rows, width))
    for c in range(width):
        col = flat[c::width]
        if c < ints:
            try:
                out[:, c] = np.array(col, dtype=np.int64)
                continue
            except (ValueError, OverflowError):
                pass
        if col and col.count(col[0]) == rows:            # a constant column (C-level compare)
            out[:, c] = float(col[0])
        elif len(set(col[:64])) <= 8 and len(distinct := set(col)) <= 64:
            lookup = {k: float(k) for k in distinct}
            out[:, c] = np.fromiter(map(lookup.__getitem__, col), float, rows)
        else:
            out[:, c] = np.array(col, dtype=float)
    return out


def _table(text: str, tag: str, width: int) -> np.ndarray:
    """The numbers of every `tag` line as a (lines, width) array (the general path of _tables).
    ValueError when a line has the wrong count or a token that is not a number."""
    if tag not in text:
        return np.zeros((0, width))
    # the tag, then whitespace or the line's end (a bare tag is a line with 0 numbers)
    rows = re.findall(r"^[ \t]*" + re.escape(tag) + r"(?![^ \t\r\n])([^\r\n]*)", text, re.M)
    if not rows:
        return np.zeros((0, width))
    flat = np.array(" ".join(rows).split(), dtype=float)
    if flat.size != len(rows) * width:
        raise ValueError(f"{tag}: expected {width} numbers per line")
    return flat.reshape(len(rows), width)


def _tables(text: str, widths: dict[str, int]) -> dict[str, np.ndarray]:
    """{tag: (lines, width) numbers} for the tags in widths, rows in file order; other lines are
    ignored. G2oError (naming the line) for a line of a known tag that is not `width` numbers.

    float() on each number is the floor (~0.15-0.2 us a number here; gtsam's C++ reader takes
    about as long per number), so nothing else may cost per number or per line: a file made of
    runs of known tags is split once and sliced; any other file (comments, unknown tags, many
    interleaved runs) goes through one regex pass per tag."""
    try:
        fast = _tables_by_runs(text, widths)
    except ValueError:                   # a token that is not a number where a number must be
        fast = None
    if fast is not None:
        return fast
    out = {}
    for t, w in widths.items():
        try:
            out[t] = _table(text, t, w)
        except ValueError:
            raise _bad_line(text, t, w) from None
    return out


def _bad_line(text: str, tag: str, width: int) -> G2oError:
    """The error for the first `tag` line that is not `width` numbers (error paths only)."""
    for n, line in enumerate(text.split("\n"), 1):
        tok = line.split()
        if not tok or tok[0] != tag:
            continue
        if len(tok) - 1 != width:
            return G2oError(f"line {n}: {tag} needs {width} numbers, found {len(tok) - 1}")
        for x in tok[1:]:
            try:
                float(x)
            except ValueError:
                return G2oError(f"line {n}: {tag}: {x!r} is not a number")
    return G2oError(f"{tag}: expected {width} numbers per line")


def _line_of(text: str, tag: str, k: int) -> int | None:
    """The (1-based) line number of the k-th `tag` line (error and note paths only)."""
    seen = -1
    for n, line in enumerate(text.split("\n"), 1):
        tok = line.split(None, 1)
        if tok and tok[0] == tag:
            seen += 1
            if seen == k:
                return n
    return None


class _Rows:
    """Rows stacked from several tags' tables, traced back to their lines."""

    def __init__(self, text: str, tables: dict[str, np.ndarray], tags: tuple[str, ...]):
        self.text, self.tags = text, tags
        self.counts = np.cumsum([0] + [len(tables[t]) for t in tags])

    def line(self, row: int) -> str:
        k = int(np.searchsorted(self.counts, row, "right") - 1)
        tag = self.tags[k]
        return f"line {_line_of(self.text, tag, row - int(self.counts[k]))} ({tag})"


def _check_numbers(text: str, tag: str, a: np.ndarray, ids: int) -> None:
    """Every number finite, the first `ids` columns whole non-negative ids (gtsam keys)."""
    if not len(a):
        return
    idv = a[:, :ids]
    if np.isfinite(a).all() and idv.min() >= 0 and idv.max() < 2.0 ** 53 and not np.mod(idv, 1).any():
        return                                          # the usual case: whole-array reductions only
    with np.errstate(invalid="ignore"):
        bad_id = ((idv < 0) | (idv != np.floor(idv)) | (idv >= 2.0 ** 53)).any(1)
    bad = ~np.isfinite(a).all(1) | bad_id
    if bad.any():
        k = int(np.argmax(bad))
        if not np.isfinite(a[k]).all():
            what = "a number is not finite"
        else:
            x = idv[k]
            what = f"id {x[(x < 0) | (x != np.floor(x)) | (x >= 2.0 ** 53)][0]:g} is not a non-negative integer"
        raise G2oError(f"line {_line_of(text, tag, k)}: {tag}: {what}")


def _first_not_psd(info: np.ndarray) -> int:
    """The index of the first information matrix that is not positive semidefinite, or -1.

    Eigenvalues down to -1e-6 of the largest entry count as rounding (files keep ~6 digits).
    Only the distinct non-diagonal matrices are decomposed (most files have a handful)."""
    if not len(info):
        return -1
    k = info.shape[1]
    r, c = np.triu_indices(k, 1)
    bad = (np.diagonal(info, axis1=1, axis2=2) < 0).any(1)
    full = np.flatnonzero(info[:, r, c].any(1) & ~bad)
    if len(full):
        first, inverse = _unique_rows(info[full])
        U = info[full][first]
        try:
            np.linalg.cholesky(U)                       # all positive definite: the usual case, fast
        except np.linalg.LinAlgError:
            low = np.linalg.eigvalsh(U).min(1) < -1e-6 * np.abs(U).max(axis=(1, 2))
            bad[full[low[inverse]]] = True
    return int(np.argmax(bad)) if bad.any() else -1


def _rpy_to_rot(roll: np.ndarray, pitch: np.ndarray, yaw_: np.ndarray) -> np.ndarray:
    """TORO's / gtsam's Rot3::Ypr: Rz(yaw) Ry(pitch) Rx(roll), (N, 3, 3)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw_), np.sin(yaw_)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def _information(vals: np.ndarray, triu: list[tuple[int, int]], k: int) -> np.ndarray:
    info = np.zeros((len(vals), k, k))
    for n, (r, c) in enumerate(triu):
        info[:, r, c] = info[:, c, r] = vals[:, n]
    return info


def _checked_information(rows: _Rows, parts: list[np.ndarray]) -> np.ndarray:
    """The information matrices of rows' tags (in order), checked and stacked."""
    offset = 0
    for a in parts:
        bad = _first_not_psd(a)
        if bad >= 0:
            raise G2oError(f"{rows.line(offset + bad)}: the information matrix is not positive semidefinite")
        offset += len(a)
    return np.concatenate(parts)


def _quaternions(rows: _Rows, q: np.ndarray) -> np.ndarray:
    """q: the first tag's rows of `rows`."""
    zero = np.linalg.norm(q, axis=1) < 1e-12
    if zero.any():
        raise G2oError(f"{rows.line(int(np.argmax(zero)))}: the quaternion is zero")
    return quat_to_rot(q)


def read_g2o(path: str | Path) -> PoseGraphData:
    """Read a 2D or 3D g2o (or TORO .graph) pose graph.

    Lines may come in any order (edges before vertices) and ids need not be contiguous: rows are
    the sorted ids. A vertex declared more than once takes its last line's pose. A vertex that
    edges use but no VERTEX line declares gets its initial guess composed along the edges from
    the nearest declared vertex (gtsam's readG2o likewise composes it from the edge's tail);
    without any VERTEX line the guess is the odometry chain (composed along a spanning tree of
    the edges from the lowest id). Vertices without edges are kept. FIX lines are ignored (the
    solver anchors each connected component itself).

    EDGE2 carries six numbers in two conventions: TORO's information (I11 I12 I22 I33 I13 I23)
    and iSAM's square-root information R (upper triangle, row by row; information R^T R, as in
    gtsam's Data/w20000.txt). TORO's is read unless a matrix read that way is not positive
    semidefinite; then the whole file is read as iSAM's, and a note says so.

    G2oError (a ValueError) names the line of the first thing wrong: a line of a known tag with
    the wrong count or a non-number, a non-finite number, an id that is not a non-negative
    integer, a zero quaternion, an information matrix that is not positive semidefinite, 2D and
    3D lines mixed, no pose-graph line at all. `notes` lists what the reader decided.
    """
    path = Path(path)
    text = path.read_text(errors="replace")
    tables = _tables(text, {**_TAGS_2D, **_TAGS_3D})
    for tag, a in tables.items():
        _check_numbers(text, tag, a, 2 if tag.startswith("EDGE") else 1)
    two = [t for t in _TAGS_2D if len(tables[t])]
    three = [t for t in _TAGS_3D if len(tables[t])]
    if two and three:
        raise G2oError(f"mixes 2D lines ({two[0]} on line {_line_of(text, two[0], 0)}) and 3D lines "
                       f"({three[0]} on line {_line_of(text, three[0], 0)})")
    if not two and not three:
        raise G2oError("no pose-graph lines (VERTEX_SE2 / EDGE_SE2, VERTEX2 / EDGE2, VERTEX_SE3:QUAT / "
                       "EDGE_SE3:QUAT, VERTEX3 / EDGE3)")
    notes = []
    if two:
        dim, vtags, etags = 2, ("VERTEX_SE2", "VERTEX2"), ("EDGE_SE2", "EDGE2")
        vrows, erows = _Rows(text, tables, vtags), _Rows(text, tables, etags)
        v = np.vstack([tables[t] for t in vtags])
        vR, vt = rot2(v[:, 3]), v[:, 1:3]
        eg, et_ = tables["EDGE_SE2"], tables["EDGE2"]
        e = np.vstack([eg, et_])
        toro = _information(et_[:, 5:], _TRIU_TORO, 3)
        bad = _first_not_psd(toro)
        if bad >= 0:
            R = _information(et_[:, 5:], _TRIU_G2O_SE2, 3) * np.triu(np.ones((3, 3)))
            toro = np.swapaxes(R, 1, 2) @ R
            notes.append(f"EDGE2 read as iSAM's (upper triangle of the square-root information): read as TORO's "
                         f"(information I11 I12 I22 I33 I13 I23), the matrix on line "
                         f"{_line_of(text, 'EDGE2', bad)} is not positive semidefinite")
        # (toro is positive semidefinite by now: checked above, or R^T R)
        info = np.concatenate([_checked_information(erows, [_information(eg[:, 5:], _TRIU_G2O_SE2, 3)]), toro])
        eR, et = rot2(e[:, 4]), e[:, 2:4]
    else:
        dim, vtags, etags = 3, ("VERTEX_SE3:QUAT", "VERTEX3"), ("EDGE_SE3:QUAT", "EDGE3")
        vrows, erows = _Rows(text, tables, vtags), _Rows(text, tables, etags)
        vq, v3 = tables["VERTEX_SE3:QUAT"], tables["VERTEX3"]
        eq, e3 = tables["EDGE_SE3:QUAT"], tables["EDGE3"]
        v = np.vstack([vq[:, :4], v3[:, :4]])
        vR = np.concatenate([_quaternions(vrows, vq[:, 4:8]), _rpy_to_rot(v3[:, 4], v3[:, 5], v3[:, 6])])
        vt = v[:, 1:4]
        e = np.vstack([eq[:, :5], e3[:, :5]])
        eR = np.concatenate([_quaternions(erows, eq[:, 5:9]), _rpy_to_rot(e3[:, 5], e3[:, 6], e3[:, 7])])
        et = e[:, 2:5]
        info = _checked_information(erows, [_information(eq[:, 9:], _TRIU_SE3, 6),
                                            _information(e3[:, 8:], _TRIU_SE3, 6)])
    vid = v[:, 0].astype(np.int64)
    ei, ej = e[:, 0].astype(np.int64), e[:, 1].astype(np.int64)
    uniq, last_rev = np.unique(vid[::-1], return_index=True)
    if len(uniq) < len(vid):
        last = len(vid) - 1 - last_rev                  # each id's last declaration, ids sorted
        of = last[np.searchsorted(uniq, vid)]           # per line: its id's last line
        differs = (np.abs(vt - vt[of]).max(1) > 0) | (np.abs(vR - vR[of]).max(axis=(1, 2)) > 0)
        if differs.any():
            k = int(np.argmax(differs))
            ids_differ = np.unique(vid[differs])
            notes.append(f"{len(ids_differ)} vertices are declared more than once with different poses "
                         f"(first: id {vid[k]}, {vrows.line(k)} and {vrows.line(int(of[k]))}): the last "
                         "declaration is used")
        vid, vR, vt = vid[last], vR[last], vt[last]
    ids = np.unique(np.concatenate([vid, ei, ej]))
    d = dim
    R0 = np.broadcast_to(np.eye(d), (len(ids), d, d)).copy()
    t0 = np.zeros((len(ids), d))
    rows_v = np.searchsorted(ids, vid)
    R0[rows_v], t0[rows_v] = vR, vt
    g = PoseGraphData(dim=d, ids=ids, rotations=R0, translations=t0, has_initial=len(vid) == len(ids),
                      i=np.searchsorted(ids, ei), j=np.searchsorted(ids, ej),
                      rel_rotations=eR, rel_translations=et, information=info, name=path.stem)
    if not g.has_initial:
        declared = np.zeros(len(ids), bool)
        declared[rows_v] = True
        R0, t0 = odometry_chain(g, known=declared if declared.any() else None)
        g = replace(g, rotations=R0, translations=t0)
        if declared.any():
            m = ids[~declared][0]
            k = int(np.flatnonzero((ei == m) | (ej == m))[0])
            notes.append(f"{int((~declared).sum())} of {len(ids)} vertices have no VERTEX line (first: id {m}, "
                         f"used on {erows.line(k)}): their initial guess is composed along the edges from the "
                         "declared ones")
    return replace(g, notes=tuple(notes)) if notes else g


# ---------------------------------------------------------------- writing

def write_g2o(path: str | Path, g: PoseGraphData, precision: int = 15) -> None:
    """Write ``g`` as a g2o file: VERTEX_SE2 / EDGE_SE2 (2D) or VERTEX_SE3:QUAT / EDGE_SE3:QUAT
    (3D), each edge with the upper triangle of its information matrix (file order, translation
    first, as read_g2o keeps it). Every vertex is written (an odometry-chain initial estimate
    too). 15 significant digits give back the numbers of a file written with up to 15."""
    num = f" %.{precision}g"
    ids = g.ids.astype(float)
    if g.dim == 2:
        vtag, etag, triu = "VERTEX_SE2", "EDGE_SE2", _TRIU_G2O_SE2
        vert = np.column_stack([ids, g.translations, yaw(g.rotations)])
        meas = np.column_stack([g.rel_translations, yaw(g.rel_rotations)])
    else:
        vtag, etag, triu = "VERTEX_SE3:QUAT", "EDGE_SE3:QUAT", _TRIU_SE3
        q = rot_to_quat(g.rotations)[:, [1, 2, 3, 0]]          # g2o: qx qy qz qw
        vert = np.column_stack([ids, g.translations, q])
        meas = np.column_stack([g.rel_translations, rot_to_quat(g.rel_rotations)[:, [1, 2, 3, 0]]])
    rows, cols = np.array(triu).T
    edges = np.column_stack([g.ids[g.i].astype(float), g.ids[g.j].astype(float), meas,
                             g.information[:, rows, cols]])
    with open(path, "w") as f:
        _write_rows(f, vtag + " %d" + num * (vert.shape[1] - 1) + "\n", vert)
        _write_rows(f, etag + " %d %d" + num * (edges.shape[1] - 2) + "\n", edges)


def _write_rows(f, row_format: str, table: np.ndarray, chunk: int = 20000) -> None:
    # one %-format of a block of rows at a time: C-level formatting, no Python loop per line
    for start in range(0, len(table), chunk):
        block = table[start:start + chunk]
        f.write((row_format * len(block)) % tuple(block.ravel().tolist()))
