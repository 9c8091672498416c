"""A QP whose vectors are affine in a parameter and whose matrices are fixed.

Every controller of the package solves such a QP at each step: the one-step
QP stages (parameter ``p = [x; vec(u_past); y_ref]`` or the stage-1 input
``u*``) and both MPC formulations (parameter ``theta``). In OSQP's form
``min 1/2 z'Pz + q'z, l <= Az <= u``,

.. math::  [q; l; u] = [q_0; l_0; u_0] + T \\theta

with ``(q_0, l_0, u_0)`` the vectors of the QP at ``theta = 0``. Only the
entries of ``[q; l; u]`` that depend on ``theta`` are kept, with their rows of
``T`` (:attr:`ParametricQP.rows`, :attr:`ParametricQP.row_map`).

A step's work is planned once, at construction:

- a vector none of whose entries depends on ``theta`` is not computed
  (:meth:`ParametricQP.updates` gives ``None`` for it, so a solver keeps it);
- one matrix-vector product gives every entry that changes;
- a vector that changes in every entry and is zero at ``theta = 0`` is a
  slice of that product, with no copy and no addition;
- the vectors of which only some entries change are slices of one buffer
  per step: one copy of their values at ``theta = 0``, to which their
  entries of the product are added (adjacent blocks in one addition);
- an upper-bound row whose map equals that of its lower-bound row takes the
  lower row's product instead of its own row of it. ``l <= u`` then holds
  exactly wherever ``l_0 <= u_0`` (rounding is monotone) and an equality row
  (``l_0 = u_0``) stays one: computed as two rows of a product, ``l`` and
  ``u`` may round apart by one ulp, which OSQP refuses as ``l > u``, keeping
  the old vectors;
- when every row is an equality row, ``u`` is ``l`` itself (one array),
  which also tells the solver's checks that nothing but equalities changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .._validation import read_only
from ..errors import DimensionError
from ..solvers.contract import QPProblem

__all__ = ["ParametricQP"]




def _as_index(idx: np.ndarray) -> slice | np.ndarray:
    """A contiguous ascending index as a slice (a view, not a gather), else the index array itself."""
    if idx.size and idx[-1] - idx[0] == idx.size - 1 and (idx.size == 1 or (np.diff(idx) == 1).all()):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def _direct(offset: np.ndarray, adds: list, width: int):
    """``w, v -> vector`` for a vector that changes in every entry: ``w``, a slice of it, or that plus the offset.

    ``adds`` are pairs ``(entries of the vector, entries of w)``; ``width`` is
    the length of ``w``. ``None`` when only some entries change (the vector
    is then scattered into the step's buffer).
    """
    (entries, source), *more = adds
    if more or not isinstance(entries, slice) or entries != slice(0, offset.size):
        return None
    if offset.any():
        offset = read_only(offset)  # a copy: the problem's vectors may change
        return lambda w, v: w[source] + offset
    if source == slice(0, width):
        return _product
    return lambda w, v: w[source]


def _product(w: np.ndarray, v: np.ndarray | None) -> np.ndarray:
    return w


def _in_buffer(start: int, stop: int):
    """``w, v -> v[start:stop]``: a vector scattered into the step's buffer ``v``."""
    return lambda w, v: v[start:stop]


def _shifted(entries: slice | np.ndarray, by: int) -> slice | np.ndarray:
    return slice(entries.start + by, entries.stop + by) if isinstance(entries, slice) else entries + by


def _merged(adds: list) -> list:
    """Adjacent slice pairs ``(v[a:b], w[c:d])``, ``(v[b:e], w[d:f])`` as one ``(v[a:e], w[c:f])``."""
    out: list = []
    for entries, source in adds:
        if out and all(isinstance(x, slice) for x in (*out[-1], entries, source)):
            e0, s0 = out[-1]
            if e0.stop == entries.start and s0.stop == source.start:
                out[-1] = (slice(e0.start, entries.stop), slice(s0.start, source.stop))
                continue
        out.append((entries, source))
    return out


def _plan(problem: QPProblem, rows: np.ndarray, row_map: np.ndarray):
    """The product matrix ``K`` of a step, and where each of ``q``, ``l``, ``u`` takes its part of ``w = K theta``.

    Returns ``(K, (q_adds, l_adds, u_adds), same_lu)``: each ``*_adds`` is a
    list of pairs ``(entries of the vector, entries of w)``; ``same_lu`` says
    that ``u`` is ``l`` (every row an equality, with one map).
    """
    nz, m = problem.n_variables, problem.n_constraints
    in_q, in_l, in_u = rows < nz, (rows >= nz) & (rows < nz + m), rows >= nz + m
    rq, rl, ru = rows[in_q], rows[in_l] - nz, rows[in_u] - nz - m
    Mq, Ml, Mu = row_map[in_q], row_map[in_l], row_map[in_u]
    # Upper rows with the lower row's map share its product (see the module docstring).
    at = np.searchsorted(rl, ru)
    paired = np.zeros(ru.size, dtype=bool)
    has_l = at < rl.size
    has_l[has_l] = rl[at[has_l]] == ru[has_l]
    paired[has_l] = (Mu[has_l] == Ml[at[has_l]]).all(axis=1)
    own = ~paired
    K = np.vstack([Mq, Ml, Mu[own]]) if rows.size else np.zeros((0, row_map.shape[1]))
    a, b = rq.size, rq.size + rl.size
    q_adds = [(_as_index(rq), slice(0, a))] if rq.size else []
    l_adds = [(_as_index(rl), slice(a, b))] if rl.size else []
    u_adds = []
    if paired.any():
        u_adds.append((_as_index(ru[paired]), _as_index(a + at[paired])))
    if own.any():
        u_adds.append((_as_index(ru[own]), slice(b, b + int(own.sum()))))
    same_lu = bool(rl.size) and not own.any() and paired.sum() == rl.size and np.array_equal(problem.l, problem.u)
    return read_only(K), (q_adds, l_adds, u_adds), same_lu


def _parts(problem: QPProblem, adds: tuple, width: int):
    """``(parts, buffer, buffer_adds)``: for each of ``q``, ``l``, ``u`` a function ``(w, v) -> vector`` (``None``
    when it never changes), and the buffer ``v`` of the vectors of which only some entries change.

    Such a vector is a slice of one buffer that starts as their offsets and
    gets its entries of ``w`` added; every other vector is ``w``, a slice of
    it, or that plus its offset.
    """
    parts, offsets, buffer_adds, start = [], [], [], 0
    for offset, vector_adds in zip((problem.q, problem.l, problem.u), adds):
        if not vector_adds:
            parts.append(None)
            continue
        direct = _direct(offset, vector_adds, width)
        if direct is not None:
            parts.append(direct)
            continue
        offsets.append(offset)
        buffer_adds += [(_shifted(entries, start), source) for entries, source in vector_adds]
        parts.append(_in_buffer(start, start + offset.size))
        start += offset.size
    buffer = read_only(np.concatenate(offsets)) if offsets else None  # a copy: the problem's vectors may change
    return tuple(parts), buffer, tuple(_merged(buffer_adds))


@dataclass(frozen=True, eq=False)
class ParametricQP:
    """A QP with fixed ``P``, ``A`` whose ``q``, ``l``, ``u`` are affine in a parameter ``theta``.

    Attributes
    ----------
    problem:
        The QP at ``theta = 0``; its ``P`` and ``A`` are the matrices of every step.
    rows:
        The entries of ``[q; l; u]`` that depend on ``theta``, ascending.
    row_map:
        Their rows of the map: ``[q; l; u][rows] = base[rows] + row_map @ theta``.
    parameter:
        What ``theta`` is, in words.

    Build one from dense maps with :meth:`from_maps`.

    Copies and pickles carry ``(problem, rows, row_map, parameter)`` and plan
    the step again (:meth:`__reduce__`): the plan's functions are closures,
    which :mod:`pickle` cannot store, and the plan is a pure function of those
    four, so the copy computes the same vectors to the last bit.
    """

    problem: QPProblem
    rows: np.ndarray
    row_map: np.ndarray
    parameter: str = "theta"
    _product: np.ndarray = field(init=False, repr=False)
    _parts: tuple = field(init=False, repr=False)
    _buffer: np.ndarray | None = field(init=False, repr=False)
    _buffer_adds: tuple = field(init=False, repr=False)
    _same_lu: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pr = self.problem
        nz, m = pr.n_variables, pr.n_constraints
        rows = np.asarray(self.rows, dtype=np.intp).reshape(-1)
        row_map = np.asarray(self.row_map, dtype=np.float64)
        if row_map.ndim != 2 or row_map.shape[0] != rows.size:
            raise DimensionError(f"row_map must have one row per entry of rows ({rows.size}), got {row_map.shape}.")
        if rows.size and (rows[0] < 0 or rows[-1] >= nz + 2 * m or (np.diff(rows) <= 0).any()):
            raise DimensionError(f"rows must be ascending distinct entries of [q; l; u] (length {nz + 2 * m}).")
        rows.setflags(write=False)
        setattr_ = object.__setattr__
        setattr_(self, "rows", rows)
        setattr_(self, "row_map", read_only(row_map))

        product, adds, same_lu = _plan(pr, rows, row_map)
        parts, buffer, buffer_adds = _parts(pr, adds, product.shape[0])
        setattr_(self, "_product", product)
        setattr_(self, "_parts", parts)
        setattr_(self, "_buffer", buffer)
        setattr_(self, "_buffer_adds", buffer_adds)
        setattr_(self, "_same_lu", same_lu)

    def __reduce__(self):
        return type(self), (self.problem, self.rows, self.row_map, self.parameter)

    @classmethod
    def from_maps(
        cls, problem: QPProblem, q_map: np.ndarray, l_map: np.ndarray, u_map: np.ndarray, parameter: str = "theta"
    ) -> ParametricQP:
        """From dense maps: ``q = q_0 + q_map @ theta``, ``l = l_0 + l_map @ theta``, ``u = u_0 + u_map @ theta``."""
        full = np.vstack([np.asarray(q_map, dtype=np.float64), np.asarray(l_map), np.asarray(u_map)])
        rows = np.flatnonzero((full != 0).any(axis=1))
        return cls(problem=problem, rows=rows, row_map=full[rows], parameter=parameter)

    # ------------------------------------------------------------ the data
    @property
    def n_parameters(self) -> int:
        """Length of ``theta``."""
        return self.row_map.shape[1]

    @cached_property
    def base(self) -> np.ndarray:
        """``[q; l; u]`` at ``theta = 0``."""
        pr = self.problem
        return read_only(np.concatenate([pr.q, pr.l, pr.u]))

    def _dense(self, start: int, size: int) -> np.ndarray:
        out = np.zeros((size, self.n_parameters))
        sel = (self.rows >= start) & (self.rows < start + size)
        out[self.rows[sel] - start] = self.row_map[sel]
        return read_only(out)

    @cached_property
    def q_map(self) -> np.ndarray:
        """``dq/dtheta``, dense."""
        return self._dense(0, self.problem.n_variables)

    @cached_property
    def l_map(self) -> np.ndarray:
        """``dl/dtheta``, dense."""
        return self._dense(self.problem.n_variables, self.problem.n_constraints)

    @cached_property
    def u_map(self) -> np.ndarray:
        """``du/dtheta``, dense."""
        pr = self.problem
        return self._dense(pr.n_variables + pr.n_constraints, pr.n_constraints)

    @property
    def changing(self) -> tuple[bool, bool, bool]:
        """Whether ``q``, ``l``, ``u`` depend on ``theta`` at all."""
        return tuple(f is not None for f in self._parts)

    # ------------------------------------------------------------ per step
    def updates(self, theta: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """``(q, l, u)`` at ``theta`` for a solver's update: ``None`` for a vector that never changes.

        ``u`` is ``l`` itself when every constraint row is an equality. The
        arrays are new at every call (or slices of new arrays); no
        validation: ``theta`` has length :attr:`n_parameters`.
        """
        w = self._product.dot(theta)
        v = self._scatter(w)
        fq, fl, fu = self._parts
        l = None if fl is None else fl(w, v)
        if self._same_lu:
            return (None if fq is None else fq(w, v)), l, l
        return (None if fq is None else fq(w, v)), l, (None if fu is None else fu(w, v))

    def vectors(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, l, u)`` at ``theta``: three distinct new arrays, free to change in place (no validation)."""
        w = self._product.dot(theta)
        v = self._scatter(w)
        fq, fl, fu = self._parts
        pr = self.problem
        q = pr.q.copy() if fq is None else fq(w, v)
        l = pr.l.copy() if fl is None else fl(w, v)
        if self._same_lu:
            return q, l, l.copy()
        return q, l, (pr.u.copy() if fu is None else fu(w, v))

    def _scatter(self, w: np.ndarray) -> np.ndarray | None:
        """The buffer of the vectors of which only some entries change: their offsets plus ``w``."""
        if self._buffer is None:
            return None
        v = self._buffer.copy()
        for entries, source in self._buffer_adds:
            v[entries] += w[source]
        return v

    def at(self, theta: np.ndarray) -> QPProblem:
        """The full QP at ``theta``, for one-off solves and inspection."""
        q, l, u = self.vectors(np.asarray(theta, dtype=np.float64))
        return QPProblem(P=self.problem.P, q=q, A=self.problem.A, l=l, u=u)

    def __repr__(self) -> str:
        p = self.problem
        changing = "".join(name for name, c in zip("qlu", self.changing) if c) or "nothing"
        return (
            f"ParametricQP({p.n_variables} variables, {p.n_constraints} constraints, {self.n_parameters} parameters "
            f"({self.parameter}); {changing} change)"
        )
