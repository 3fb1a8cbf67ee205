"""C source from this model's scalar programs: the CPU twin of the fused GPU kernel.

The fused step (`physics.tree` for the rigid-body tree, `contact.pair_contact` for the seat)
is written on scalars, with Python floats as trace-time constants. Run on `Expr` values
instead of JAX arrays, the same code writes itself down as straight-line C: every operation
becomes one `const double` statement, constants are folded by Python exactly as when JAX
traces it, and identical expressions are emitted once. So the native CPU backend
(`engines.native`) steps the very physics the GPU kernel runs, from one definition: a change
to the law or the tree changes the generated C with it.

C semantics are chosen to match NumPy's float64 results: `maximum`/`minimum` propagate NaN,
`where` is a select, `**` is `pow`; no -ffast-math (the backend is checked against MuJoCo C to
1e-9, tests/test_native.py).

Layer: physics (`simulate.physics`): imports `mjx_shm.model` and other physics modules only.
"""

from __future__ import annotations

import math

import numpy as np

from mjx_shm.simulate.physics import tree

# C helpers the generated statements call (NaN-propagating max/min like np.maximum/minimum).
PRELUDE = """\
#include <math.h>
static inline double shm_max(double a, double b) { return (a > b || a != a) ? a : b; }
static inline double shm_min(double a, double b) { return (a < b || a != a) ? a : b; }
"""


def literal(x) -> str:
    """A Python number as a C double literal that parses back to the same double."""
    if isinstance(x, (bool, np.bool_)):
        return "1" if x else "0"
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"codegen: non-finite constant {v!r} in a traced program")
    text = repr(v)
    if "e" not in text and "." not in text:
        text += ".0"
    return f"({text})" if v < 0 else text


class Program:
    """Collects the statements of one C function; `Expr`s are its values."""

    def __init__(self):
        self.lines: list[str] = []
        self._names: dict[str, str] = {}     # expression -> its variable (emitted once)

    def let(self, code: str, ctype: str = "double") -> "Expr":
        name = self._names.get(code)
        if name is None:
            name = f"t{len(self._names)}"
            self._names[code] = name
            self.lines.append(f"  const {ctype} {name} = {code};")
        return Expr(self, name, ctype)

    def value(self, x) -> str:
        if isinstance(x, Expr):
            if x.program is not self:
                raise ValueError("codegen: an expression of another program")
            return x.code
        return literal(x)


def _binary(op: str, swap: bool = False):
    """Expr's arithmetic operator `op` (swap: the reflected form, other op self)."""
    def method(self, other):
        return self._bin(op, other, swap)
    return method


def _comparison(op: str):
    def method(self, other):
        return self._cmp(op, other)
    return method


class Expr(tree.Traced):
    """A scalar of a traced program: the C expression (a variable or an input) that holds it."""

    __slots__ = ("program", "code", "ctype")
    __array_ufunc__ = None     # NumPy scalars defer to Expr's reflected operators

    def __init__(self, program: Program, code: str, ctype: str = "double"):
        self.program, self.code, self.ctype = program, code, ctype

    def _bin(self, op, other, swap=False):
        if not isinstance(other, (Expr, int, float, np.floating, np.integer)):
            return NotImplemented
        a, b = self.program.value(self), self.program.value(other)
        if swap:
            a, b = b, a
        return self.program.let(f"{a} {op} {b}")

    def _cmp(self, op, other):
        return self.program.let(f"{self.program.value(self)} {op} {self.program.value(other)}",
                                "int")

    __add__, __radd__ = _binary("+"), _binary("+", True)
    __sub__, __rsub__ = _binary("-"), _binary("-", True)
    __mul__, __rmul__ = _binary("*"), _binary("*", True)
    __truediv__, __rtruediv__ = _binary("/"), _binary("/", True)
    __gt__, __lt__ = _comparison(">"), _comparison("<")
    __ge__, __le__ = _comparison(">="), _comparison("<=")

    def __neg__(self):
        return self.program.let(f"-{self.code}")

    def __pos__(self):
        return self

    def __pow__(self, e):
        # x**2 and x**0.5 as XLA's simplifier writes them (a product, a square root: one
        # rounding each, like a correctly rounded pow); other constants call pow.
        if isinstance(e, (int, float)) and not isinstance(e, bool):
            if e == 2.0:
                return self.program.let(f"{self.code} * {self.code}")
            if e == 0.5:
                return self.program.let(f"sqrt({self.code})")
        return self.program.let(f"pow({self.code}, {self.program.value(e)})")

    def __rpow__(self, base):
        return self.program.let(f"pow({self.program.value(base)}, {self.code})")

    def __or__(self, other):
        return self.program.let(f"{self.code} || {self.program.value(other)}", "int")

    def __and__(self, other):
        return self.program.let(f"{self.code} && {self.program.value(other)}", "int")

    def __bool__(self):
        raise TypeError("codegen: a traced value decides Python control flow; the program "
                        "must branch with `where` to be written as C")

    __float__ = __bool__
    __hash__ = object.__hash__


class _Namespace:
    """The array functions the scalar programs call through `tree.xp_of`."""

    @staticmethod
    def _unary(fn, x):
        if isinstance(x, Expr):
            return x.program.let(f"{fn}({x.code})")
        return float(getattr(np, fn if fn != "fabs" else "abs")(x))

    def sqrt(self, x):
        return self._unary("sqrt", x)

    def sin(self, x):
        return self._unary("sin", x)

    def cos(self, x):
        return self._unary("cos", x)

    def exp2(self, x):
        return self._unary("exp2", x)

    def log2(self, x):
        return self._unary("log2", x)

    def floor(self, x):
        return self._unary("floor", x)

    def abs(self, x):
        return self._unary("fabs", x)

    @staticmethod
    def _program(*xs) -> Program:
        return next(x.program for x in xs if isinstance(x, Expr))

    def where(self, cond, a, b):
        if not isinstance(cond, Expr):
            return a if cond else b
        p = self._program(cond, a, b)
        return p.let(f"{p.value(cond)} ? {p.value(a)} : {p.value(b)}")

    def maximum(self, a, b):
        if not isinstance(a, Expr) and not isinstance(b, Expr):
            return float(np.maximum(a, b))
        p = self._program(a, b)
        return p.let(f"shm_max({p.value(a)}, {p.value(b)})")

    def minimum(self, a, b):
        if not isinstance(a, Expr) and not isinstance(b, Expr):
            return float(np.minimum(a, b))
        p = self._program(a, b)
        return p.let(f"shm_min({p.value(a)}, {p.value(b)})")

    def clip(self, x, lo, hi):
        return self.minimum(self.maximum(x, lo), hi)


Expr.namespace = _Namespace()


def _flat(x):
    if isinstance(x, (tuple, list)):
        for item in x:
            yield from _flat(item)
    else:
        yield x


def _shaped(program: Program, name: str, shape: tuple[int, ...]):
    """Input array `name` (C row-major) as nested tuples of Expr."""
    def build(prefix: int, dims):
        if not dims:
            return Expr(program, f"{name}[{prefix}]")
        stride = int(np.prod(dims[1:], dtype=int))
        return tuple(build(prefix + i * stride, dims[1:]) for i in range(dims[0]))
    return build(0, tuple(shape))


def c_function(name: str, inputs: dict[str, tuple[int, ...]], body, outputs: tuple[str, ...],
               ) -> str:
    """The C function `void name(const double *in..., double *out...)` computing `body`.

    inputs: input name -> shape (row-major arrays of doubles); body(**inputs as nested tuples
    of Expr) returns a dict output name -> nested tuples (flattened row-major into the
    output array). Outputs must not alias inputs (the arguments are `restrict`).
    """
    program = Program()
    args = {k: _shaped(program, k, shape) for k, shape in inputs.items()}
    result = body(**args)
    missing = set(outputs) - set(result)
    if missing:
        raise ValueError(f"codegen: {name} did not return {sorted(missing)}")
    stores = []
    for out in outputs:
        for i, v in enumerate(_flat(result[out])):
            stores.append(f"  {out}[{i}] = {program.value(v)};")
    params = ([f"const double *restrict {k}" for k in inputs]
              + [f"double *restrict {k}" for k in outputs])
    return "\n".join([f"void {name}({', '.join(params)}) {{", *program.lines, *stores, "}", ""])
