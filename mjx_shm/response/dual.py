"""Forward-mode dual numbers for this model's scalar programs: exact Jacobians of the step.

The fused step (`simulate.physics.tree` for the body, `contact.pair_contact` for the seat) is written
on scalars and calls its few array functions through `tree.xp_of`, so it runs on whatever
scalar type it is given: JAX arrays (the GPU kernel), `codegen.Expr` (the native C step) and,
here, `Dual`: a value with a tangent, d(value)/d(seeds), carried through every operation by
the chain rule. A batch of B parameter sets runs at once: a value is a (B,) NumPy array, a
tangent an (N, B) array over the N seed directions (None where it is identically zero).

Why dual numbers and not `jax.jacfwd` of the same step: jitting the Jacobian of the
~14,000-operation unrolled step did not finish compiling within 10 minutes with XLA:CPU on
the 2-core development machine (2026-12-22), and eager JAX dispatches each of its ~30,000
primitives separately. The dual numbers need no compilation: one pass over the program costs
~0.17 s of Python whatever B, ~6 ms per parameter set at B = 64 (docs/linear.md). The
derivative rules are the textbook ones (the JVP rules JAX uses for these primitives);
tests/test_linear.py checks them against `jax.jacfwd` of the contact law and against central
differences of the generated C step.

Non-smooth points take one branch, as JAX's `where` does: `maximum(a, b)` differentiates a
where a >= b, `minimum(a, b)` a where a <= b. At a contact's Coulomb cap, min(1, cap / |F|)
is differentiated as 1 (sticking) only when the trial force is strictly inside the cap.
"""

from __future__ import annotations

import numpy as np

from mjx_shm.simulate.physics import tree


def _value(x):
    return x.v if isinstance(x, Dual) else x


def _tangent(x):
    return x.d if isinstance(x, Dual) else None


def _sum(a, b):
    """Sum of two tangents, None standing for zero."""
    if a is None:
        return b
    return a if b is None else a + b


def _times(d, s):
    return None if d is None else d * s


def _module(x):
    """The array module of x's value (NumPy, or JAX for JAX arrays)."""
    return tree.xp_of(_value(x))


def _dual(v, d):
    """A Dual, or the plain value where the tangent is zero."""
    return v if d is None else Dual(v, d)


class Dual(tree.Traced):
    """A value `v` (B,) with its tangent `d` (N, B) = d v / d seeds (see module docstring).

    Arithmetic with Python numbers and (B,) arrays (per-set constants such as a row's
    stiffness) is supported; comparisons return the values' boolean arrays.
    """

    __slots__ = ("v", "d")
    __array_ufunc__ = None     # NumPy arrays defer to Dual's reflected operators

    def __init__(self, v, d):
        self.v, self.d = v, d

    def __add__(self, other):
        return Dual(self.v + _value(other), _sum(self.d, _tangent(other)))

    __radd__ = __add__

    def __sub__(self, other):
        return Dual(self.v - _value(other), _sum(self.d, _times(_tangent(other), -1.0)))

    def __rsub__(self, other):
        return Dual(_value(other) - self.v, _sum(_tangent(other), -self.d))

    def __mul__(self, other):
        w = _value(other)
        return Dual(self.v * w, _sum(self.d * w, _times(_tangent(other), self.v)))

    __rmul__ = __mul__

    def __truediv__(self, other):
        w = _value(other)
        v = self.v / w
        return Dual(v, _sum(self.d / w, _times(_tangent(other), -v / w)))

    def __rtruediv__(self, other):
        v = other / self.v
        return Dual(v, self.d * (-v / self.v))

    def __neg__(self):
        return Dual(-self.v, -self.d)

    def __pos__(self):
        return self

    def __pow__(self, e):
        if isinstance(e, Dual):
            return Namespace.exp2(e * Namespace.log2(self))
        if e == 2.0:
            return Dual(self.v * self.v, self.d * (2.0 * self.v))
        if e == 0.5:
            return Namespace.sqrt(self)
        return Dual(self.v ** e, self.d * (e * self.v ** (e - 1.0)))

    def __rpow__(self, base):
        v = base ** self.v
        return Dual(v, self.d * (v * np.log(base)))

    def __gt__(self, other):
        return self.v > _value(other)

    def __lt__(self, other):
        return self.v < _value(other)

    def __ge__(self, other):
        return self.v >= _value(other)

    def __le__(self, other):
        return self.v <= _value(other)

    def __bool__(self):
        raise TypeError("dual: a traced value decides Python control flow; the program must "
                        "branch with `where`")

    __hash__ = object.__hash__


class Namespace:
    """The array functions the scalar programs call through `tree.xp_of`, on Duals."""

    @staticmethod
    def sqrt(x):
        v = _module(x).sqrt(_value(x))
        return _dual(v, _times(_tangent(x), 0.5 / v))

    @staticmethod
    def sin(x):
        xp = _module(x)
        return _dual(xp.sin(_value(x)), _times(_tangent(x), xp.cos(_value(x))))

    @staticmethod
    def cos(x):
        xp = _module(x)
        return _dual(xp.cos(_value(x)), _times(_tangent(x), -xp.sin(_value(x))))

    @staticmethod
    def exp2(x):
        v = _module(x).exp2(_value(x))
        return _dual(v, _times(_tangent(x), v * np.log(2.0)))

    @staticmethod
    def log2(x):
        v = _value(x)
        return _dual(_module(x).log2(v), _times(_tangent(x), 1.0 / (v * np.log(2.0))))

    @staticmethod
    def floor(x):
        return _module(x).floor(_value(x))             # derivative 0 almost everywhere

    @staticmethod
    def abs(x):
        xp = _module(x)
        return _dual(xp.abs(_value(x)), _times(_tangent(x), xp.sign(_value(x))))

    @staticmethod
    def where(cond, a, b):
        if isinstance(cond, (bool, np.bool_)):
            return a if cond else b
        xp = tree.xp_of(cond, _value(a), _value(b))
        v = xp.where(cond, _value(a), _value(b))
        da, db = _tangent(a), _tangent(b)
        if da is None and db is None:
            return v
        return Dual(v, xp.where(cond, 0.0 if da is None else da, 0.0 if db is None else db))

    @staticmethod
    def maximum(a, b):
        return Namespace.where(_value(a) >= _value(b), a, b)

    @staticmethod
    def minimum(a, b):
        return Namespace.where(_value(a) <= _value(b), a, b)

    @staticmethod
    def clip(x, lo, hi):
        return Namespace.minimum(Namespace.maximum(x, lo), hi)


Dual.namespace = Namespace


def seeds(values: np.ndarray, n_seeds: int, first: int = 0) -> tuple[Dual, ...]:
    """Independent variables: column j of `values` (B, n) as a Dual whose tangent is seed
    direction `first + j` of `n_seeds` (a one-hot row)."""
    values = np.asarray(values, dtype=np.float64)
    b, n = values.shape
    if first + n > n_seeds:
        raise ValueError(f"dual.seeds: {n} variables from seed {first} exceed {n_seeds} seeds")
    out = []
    for j in range(n):
        d = np.zeros((n_seeds, b))
        d[first + j] = 1.0
        out.append(Dual(values[:, j].copy(), d))
    return tuple(out)


def values_and_jacobian(outputs, n_seeds: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """(values (B, M), Jacobian (B, M, N)) of M outputs (Duals, arrays or Python numbers:
    constants have zero derivative)."""
    vals = np.zeros((batch, len(outputs)))
    jac = np.zeros((batch, len(outputs), n_seeds))
    for i, y in enumerate(outputs):
        vals[:, i] = _value(y)
        d = _tangent(y)
        if d is not None:
            jac[:, i, :] = d.T
    return vals, jac
