"""Dr.Jit building blocks of the scanner's per-hit kernels (:mod:`scape_sim.scanner.drjit_hits`):
the variant's array types, the counter-based random draws of :mod:`scape_sim.scanner.noise`
in UInt64 arithmetic (bit for bit numpy's uniforms), small vector helpers, and the scene's
face table on the Dr.Jit side.
"""

from __future__ import annotations

import importlib
import math

import numpy as np

from scape_sim.scanner.hits import face_table

_MASK64 = (1 << 64) - 1
_C_CELL = 0x100000001B3
_C_HEAD = 0x9E3779B1
_C_STREAM = 0x632BE59BD9B4E019
_GOLD = 0x9E3779B97F4A7C15
_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB


class DrTypes:
    """The array types of the Mitsuba variant that is set (``mi.Float``'s Dr.Jit module)."""

    def __init__(self, mi):
        import drjit as dr

        self.dr, self.mi = dr, mi
        mod = importlib.import_module(mi.Float.__module__)
        self.mod = mod
        self.F32, self.F64, self.U32, self.U64, self.I64 = mod.Float32, mod.Float64, mod.UInt32, mod.UInt64, mod.Int64
        self.U8, self.I32, self.B = mod.UInt8, mod.Int32, mod.Bool
        self.V3d, self.V3f = mod.Array3f64, mod.Array3f


def dr_cell_uniforms(T: DrTypes, key, head, cell, stream: int):
    """:func:`scape_sim.scanner.noise.cell_uniforms` in Dr.Jit: Float64 uniforms in [0, 1),
    bit for bit those of numpy. ``key`` a UInt64 (opaque) or int, head/cell UInt32 arrays,
    ``stream`` the effect's number."""
    U64 = T.U64
    x = U64(cell) * _C_CELL + U64(head) * _C_HEAD + ((stream * _C_STREAM) & _MASK64)
    x = x ^ key
    x = x + _GOLD
    x = (x ^ (x >> 30)) * _M1
    x = (x ^ (x >> 27)) * _M2
    x = x ^ (x >> 31)
    return T.F64(x >> 11) * (1.0 / 9007199254740992.0)


def dr_cell_normals(T: DrTypes, key, head, cell, stream: int):
    """:func:`scape_sim.scanner.noise.cell_normals` in Dr.Jit (Box-Muller on the same two
    uniforms; ``log(1 - u)`` for numpy's ``log1p(-u)``, ``1 - u`` being exact)."""
    dr = T.dr
    u1 = dr_cell_uniforms(T, key, head, cell, 2 * stream + 1000)
    u2 = dr_cell_uniforms(T, key, head, cell, 2 * stream + 1001)
    return dr.sqrt(-2.0 * dr.log(1.0 - u1)) * dr.cos((2.0 * math.pi) * u2)


def dot(a, b):
    """a . b of two Dr.Jit 3-vectors."""
    return a.x * b.x + a.y * b.y + a.z * b.z


def power(dr, x, e: float):
    """``x ** e`` as numpy evaluates it for the exponents the rigs use."""
    if e == 0.0:
        return dr.ones(type(x), dr.width(x))
    if e == 1.0:
        return x
    if e == 2.0:
        return x * x
    if e == 0.5:
        return dr.sqrt(x)
    return dr.power(x, e)


def scene_face_tables(backend, SV: np.ndarray, SF: np.ndarray):
    """The scene's :func:`~scape_sim.scanner.hits.face_table` on the Dr.Jit side: v0, dual
    u, dual v (flat (m, 9)), unit normal (flat (m, 3)), plane offset (m,), all Float64. Kept
    on the backend with its scene (like the BVH), reused while (SV, SF) is its scene."""
    cached = backend.derived.get("drjit_face_tables")
    if cached is not None and cached[0].shape == SV.shape and cached[1].shape == SF.shape \
            and np.array_equal(cached[0], SV) and np.array_equal(cached[1], SF):
        return cached[2]
    F64 = DrTypes(backend.mi).F64
    tab = face_table(SV, SF)
    arrays = (F64(np.ascontiguousarray(tab[:, 0:9]).reshape(-1)), F64(np.ascontiguousarray(tab[:, 9:12]).reshape(-1)),
              F64(np.ascontiguousarray(tab[:, 12])))
    backend.derived["drjit_face_tables"] = (np.array(SV, np.float64), np.array(SF, np.int64), arrays)
    return arrays


SELECT_MAX_HEADS = 8
"""Up to this many heads a per-head constant is a chain of selects on opaque scalars (ALU
work); beyond, a gather from a per-head table (a gather costs about as much as a large
one whatever the table's size on the CPU)."""


class HeadSelect:
    """Which head each lane is in: ``h`` (UInt32) and/or ``masks[k - 1]`` = head >= k."""

    def __init__(self, h, masks):
        self.h, self.masks = h, masks


class HeadConstant:
    """A per-head constant (H,) or (H, 3) on the Dr.Jit side (opaque scalars or a table)."""

    def __init__(self, pl, values, dtype):
        """``pl``: the pipeline (its ``dr``, array types ``T`` and head count ``H``); ``values``
        (H,) or (H, 3); ``dtype`` one of ``T.F64``, ``T.F32``, ``T.U32``."""
        dr, T = pl.dr, pl.T
        self.dr, self.pl = dr, pl
        v = np.asarray(values)
        self.vec = v.ndim == 2
        self.dtype = dtype
        H = pl.H
        if H <= SELECT_MAX_HEADS:
            def op(x):
                return dr.opaque(dtype, x.item() if hasattr(x, "item") else x)
            self.scalars = [tuple(op(x) for x in v[h]) if self.vec else op(v[h]) for h in range(H)]
            self.table = None
        else:
            self.scalars = None
            npt = {T.F64: np.float64, T.F32: np.float32, T.U32: np.uint32}[dtype]
            self.table = dtype(np.ascontiguousarray(v.astype(npt).reshape(-1)))

    def at(self, hs: HeadSelect, width: int):
        dr, T = self.dr, self.pl.T
        if self.table is not None:
            if self.vec:
                vt = T.V3d if self.dtype is T.F64 else T.V3f
                return dr.gather(vt, self.table, hs.h)
            return dr.gather(self.dtype, self.table, hs.h)

        def chain(vals):
            out = vals[0] + dr.zeros(self.dtype, width)  # a lane width even with one head
            for k in range(1, len(vals)):
                out = dr.select(hs.masks[k - 1], vals[k], out)
            return out

        if self.vec:
            vt = T.V3d if self.dtype is T.F64 else T.V3f
            return vt(*(chain([s[c] for s in self.scalars]) for c in range(3)))
        return chain(self.scalars)
