"""The martensite fraction's hysteresis memory: return-point memory with wiping out.

The Liang-Rogers major curves depend on temperature and stress only through the effective
temperatures tau_A = T - sigma / C_A (heating, reverse transformation) and tau_M = T - sigma / C_M
(cooling, forward transformation):

    F(tau_A) = (cos(a_A (tau_A - A_s)) + 1) / 2     1 below A_s, 0 above A_f
    G(tau_M) = (cos(a_M (tau_M - M_f)) + 1) / 2     1 below M_f, 0 above M_s

The memory is a stack of turning points (tau_A, tau_M, xi), alternating maxima (heating stopped)
and minima (cooling stopped). The active :class:`Branch` runs from the top turning point to its
target: the turning point below it, or the end of the major curve (heating: (A_f, 0), cooling:
(M_f, 1)), scaled so that it connects the two:

    heating: xi = xi_t + (xi_r - xi_t) (F(tau) - F(tau_t)) / (F(tau_r) - F(tau_t))

(cooling alike with G and tau_M). When tau passes the target both points are popped and the
enclosing branch continues from exactly that point (wiping out), so a temperature that dithers
inside a band draws small closed loops and xi does not drift. With no turning point the branch
is the major curve itself. A turning point that lies on both major curves (xi 1 below M_f, or
0 above A_f, with an empty stack) is not pushed. The stack holds at most :data:`MAX_TURNS`
points; on overflow the innermost pair below the new point is dropped and counted.

Everything here is a pure function of a :class:`Memory` (immutable) and the model's
parameters (:class:`sma_hil.plant.model.Params`); temperatures in degC.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from .model import Params

#: The most turning points the stack holds.
MAX_TURNS = 32


class Turn(NamedTuple):
    """A turning point: both effective temperatures (degC) and the martensite fraction there."""

    tau_A_C: float
    tau_M_C: float
    xi: float


class Branch(NamedTuple):
    """The active branch: xi = offset + scale * curve(tau), ``curve`` F of tau_A heating
    (``direction`` +1) or G of tau_M cooling (-1), valid until tau passes ``end_C`` (degC;
    +-inf: never). ``direction`` 0 is the state before the temperature first moved: xi held."""

    direction: int
    offset: float
    scale: float
    end_C: float


class Memory(NamedTuple):
    """The hysteresis memory: the process direction (+1 heating, -1 cooling, 0 not yet moved),
    the turning points (innermost last), the active branch and the pairs dropped on overflow."""

    direction: int
    turns: tuple[Turn, ...]
    branch: Branch
    dropped: int


def initial_memory(xi: float) -> Memory:
    """No turning point and no direction yet: the rig at rest in its initial state, its
    martensite fraction ``xi`` held until the effective temperature first moves."""
    return Memory(0, (), Branch(0, xi, 0.0, math.nan), 0)


def _half_cosine(a_per_C: float, start_C: float, tau_C: float) -> tuple[float, float]:
    """(cos(a (tau - start)) + 1) / 2 held at 1 before start and 0 past start + pi / a, and
    its slope (1/degC)."""
    arg = a_per_C * (tau_C - start_C)
    if arg <= 0.0:
        return 1.0, 0.0
    if arg >= math.pi:
        return 0.0, 0.0
    return 0.5 * (math.cos(arg) + 1.0), -0.5 * a_per_C * math.sin(arg)


def curve_A(p: Params, tau_A_C: float) -> tuple[float, float]:
    """F(tau_A) and dF/dtau_A (1/degC): the heating major curve."""
    return _half_cosine(p.a_A_per_C, p.A_s_C, tau_A_C)


def curve_M(p: Params, tau_M_C: float) -> tuple[float, float]:
    """G(tau_M) and dG/dtau_M (1/degC): the cooling major curve."""
    return _half_cosine(p.a_M_per_C, p.M_f_C, tau_M_C)


def tau(p: Params, direction: int, temp_C: float, sigma_Pa: float) -> float:
    """The effective temperature a branch of ``direction`` reads (tau_M when cooling)."""
    return temp_C - sigma_Pa / (p.C_M_Pa_per_C if direction < 0 else p.C_A_Pa_per_C)


def branch_value(p: Params, b: Branch, tau_C: float) -> tuple[float, float]:
    """xi on branch ``b`` at effective temperature ``tau_C`` (held at its end beyond it) and
    dxi/dtau (1/degC, <= 0 on both branches); unclamped."""
    d = b.direction
    if d > 0:
        c, dc = _half_cosine(p.a_A_per_C, p.A_s_C, tau_C if tau_C < b.end_C else b.end_C)
    elif d < 0:
        c, dc = _half_cosine(p.a_M_per_C, p.M_f_C, tau_C if tau_C > b.end_C else b.end_C)
    else:
        return b.offset, 0.0
    return b.offset + b.scale * c, b.scale * dc


def branch_for(p: Params, direction: int, turns: tuple[Turn, ...]) -> Branch:
    """The branch from the top turning point to its target, for ``direction`` (+1 or -1)."""
    if not turns:
        return Branch(direction, 0.0, 1.0, math.inf if direction > 0 else -math.inf)
    r = turns[-1]
    if direction > 0:
        t_tau, t_xi = (turns[-2].tau_A_C, turns[-2].xi) if len(turns) > 1 else (p.A_f_C, 0.0)
        c_r, c_t = curve_A(p, r.tau_A_C)[0], curve_A(p, t_tau)[0]
    else:
        t_tau, t_xi = (turns[-2].tau_M_C, turns[-2].xi) if len(turns) > 1 else (p.M_f_C, 1.0)
        c_r, c_t = curve_M(p, r.tau_M_C)[0], curve_M(p, t_tau)[0]
    if c_r == c_t:
        return Branch(direction, r.xi, 0.0, t_tau)
    scale = (r.xi - t_xi) / (c_r - c_t)
    return Branch(direction, t_xi - scale * c_t, scale, t_tau)


def _on_both_major_curves(p: Params, tau_A_C: float, tau_M_C: float, xi: float) -> bool:
    return curve_A(p, tau_A_C)[0] == xi == curve_M(p, tau_M_C)[0]


def start(p: Params, mem: Memory, direction: int) -> Memory:
    """The first move from the initial state: the major curve of ``direction``, no push."""
    return Memory(direction, mem.turns, branch_for(p, direction, mem.turns), mem.dropped)


def reverse(p: Params, mem: Memory, tau_A_C: float, tau_M_C: float, xi: float) -> Memory:
    """The process reverses at (tau_A, tau_M, xi): push the point, turn the direction.

    ``xi`` is the value on the branch being left. On overflow the innermost pair below the new
    point is dropped (the nesting of the rest is kept) and counted in ``dropped``.
    """
    direction = -mem.direction
    turns, dropped = mem.turns, mem.dropped
    if turns or not _on_both_major_curves(p, tau_A_C, tau_M_C, xi):
        if len(turns) >= MAX_TURNS:
            turns, dropped = turns[:-2], dropped + 1
        turns = (*turns, Turn(tau_A_C, tau_M_C, xi))
    return Memory(direction, turns, branch_for(p, direction, turns), dropped)


def advance(p: Params, mem: Memory, xi: float, tau_A0_C: float, tau_M0_C: float,
            tau_A1_C: float, tau_M1_C: float) -> Memory:
    """The memory for a move of the effective temperatures from (tau_A0, tau_M0), where the
    branch value is ``xi``, toward (tau_A1, tau_M1): a move against the direction is a
    reversal (the point is pushed); the first move sets the direction."""
    d = mem.direction
    if d > 0:
        if tau_A1_C < tau_A0_C:
            return reverse(p, mem, tau_A0_C, tau_M0_C, xi)
    elif d < 0:
        if tau_M1_C > tau_M0_C:
            return reverse(p, mem, tau_A0_C, tau_M0_C, xi)
    elif tau_A1_C > tau_A0_C:
        return start(p, mem, 1)
    elif tau_M1_C < tau_M0_C:
        return start(p, mem, -1)
    return mem


def passed_end(b: Branch, tau_C: float) -> bool:
    """True when ``tau_C`` reached or passed the end of branch ``b`` in its direction."""
    if b.direction > 0:
        return tau_C >= b.end_C
    if b.direction < 0:
        return tau_C <= b.end_C
    return False


def wipe_out(p: Params, mem: Memory) -> Memory:
    """The branch's target was reached: pop the top turning point and its target (only the top
    when no turning point lies below it); the enclosing branch continues."""
    turns = mem.turns[:-2] if len(mem.turns) > 1 else ()
    return Memory(mem.direction, turns, branch_for(p, mem.direction, turns), mem.dropped)


def slide(p: Params, mem: Memory, tau_A_C: float, tau_M_C: float) -> Memory:
    """The memory of an estimate corrected to (tau_A, tau_M), not moved there by the process.

    A correction is not a reversal: the estimate slides along its branch, either way. Forward
    past the branch's end it wipes out as the process would; back past the branch's start (the
    top turning point) that reversal is taken to have happened further out: the point is popped
    and the estimate lies on the branch before it. So a filter whose corrections dither its
    temperature neither ratchets nor fills the stack.
    """
    while True:
        d, turns = mem.direction, mem.turns
        t = tau_A_C if d > 0 else tau_M_C
        if d == 0:
            return mem
        if turns and (t < turns[-1].tau_A_C if d > 0 else t > turns[-1].tau_M_C):
            turns = turns[:-1]
            mem = Memory(-d, turns, branch_for(p, -d, turns), mem.dropped)
        elif passed_end(mem.branch, t) and turns:
            mem = wipe_out(p, mem)
        else:
            return mem
