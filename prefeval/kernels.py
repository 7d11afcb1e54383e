"""Compiled CPU kernels for the two operations large IRL runs spend their time in: the soft
(log-sum-exp) backup and the forward propagation of state mass, for MDPs with the factored
executed-action form (grid and coin worlds).

Written as torch ops, a soft backup makes about ten passes over S·A numbers (gather, mix, max,
subtract, exp, sum, divide, log, mask), most with a temporary of their own. Here each block of
states is gathered, mixed, exponentiated and normalised while it sits in the L1 cache, so a
backup reads the successor indices and r + γV_{t+1} once and writes V_t. A finite horizon
keeps no policy arrays (they would be most of the traffic, and 1 GB at 10^6 states and
horizon 50): the propagation recomputes π_t from r + γV_{t+1} block by block, as the backup
computed it, only where there is mass. numba compiles them (on first use, then from its on-disk
cache); ``soft_value_iteration`` and ``expected_visitation`` call them on the CPU, outside
autograd, from ``prefeval.planning.KERNEL_MIN_WORK`` state-action pairs up.

exp and log are polynomials in the loop (Cody–Waite reduction, then Taylor and atanh series
cut below half a unit in the last place), because a call to libm's scalar exp stops the loop
from vectorising and costs more than the rest of the backup; the tests hold them to numpy's.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
import torch
from llvmlite import ir
from numba import types
from numba.extending import intrinsic, overload

_BLOCK = 256  # states per block: its [A, block] working set stays in the L1 cache
_FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract"}  # no reassociation: sums keep their order
_jit = numba.njit(cache=True, fastmath=_FASTMATH, boundscheck=False, nogil=True, error_model="numpy")
_inline_jit = numba.njit(  # a block helper, compiled into the kernel that calls it
    inline="always", cache=True, fastmath=_FASTMATH, boundscheck=False, nogil=True, error_model="numpy"
)
_exact_jit = numba.njit(cache=True, boundscheck=False, nogil=True, error_model="numpy")  # no fused multiply-adds


@intrinsic
def _bits_to_real(typingctx: Any, value: Any) -> Any:
    """The float with the bit pattern of an int32 (float32) or int64 (float64)."""
    real, ir_type = (types.float64, ir.DoubleType()) if value.bitwidth == 64 else (types.float32, ir.FloatType())

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.bitcast(args[0], ir_type)

    return real(value), codegen


@intrinsic
def _real_to_bits(typingctx: Any, value: Any) -> Any:
    width = 64 if value.bitwidth == 64 else 32
    bits = types.int64 if width == 64 else types.int32

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.bitcast(args[0], ir.IntType(width))

    return bits(value), codegen


# The intrinsics as numba calls them from compiled code (one argument, not the typing context).
bits_to_real: Any = _bits_to_real
real_to_bits: Any = _real_to_bits


def _constants(double: bool) -> dict[str, Any]:
    real = np.float64 if double else np.float32
    bits = np.int64 if double else np.int32
    return {
        "real": real,
        "bits": bits,
        "shift": bits(52 if double else 23),
        "bias": bits(1023 if double else 127),
        "lowest": real(-708.0 if double else -87.0),  # exp below this is ~0; clamped, not underflowed
        "log2e": real(1 / math.log(2.0)),
        # ln 2 in two parts, k·hi exact for the k that occur (Cody and Waite).
        "ln2_hi": real(0.693145751953125 if double else 0.693359375),
        "ln2_lo": real(1.4286068203094173e-06 if double else -2.12194440e-4),
        "ln2": real(math.log(2.0)),
        "sqrt2": real(math.sqrt(2.0)),
        # exp(r), |r| <= ln2/2: Taylor to r^13 (float64) or r^7; log f = 2 atanh((f−1)/(f+1)),
        # |s| <= 0.172: to s^23 or s^11. Both cut where the next term is below half an ulp.
        "exp_terms": tuple(real(1.0 / math.factorial(n)) for n in range(13 if double else 7, -1, -1)),
        "log_terms": tuple(real(1.0 / (2 * n + 1)) for n in range(11 if double else 5, -1, -1)),
    }


def exp_nonpositive(x: float) -> float:
    """exp(x) for x <= 0 (numba-compiled code only; the values above ``lowest`` are exact to an ulp)."""
    return math.exp(x)


def log_positive(x: float) -> float:
    """log(x) for a positive normal x (numba-compiled code only)."""
    return math.log(x)


@overload(exp_nonpositive, inline="always")  # inlined: compiled with the caller's fastmath
def _exp_nonpositive(x: Any) -> Any:
    c = _constants(x.bitwidth == 64)
    real, bits, shift, bias, lowest = c["real"], c["bits"], c["shift"], c["bias"], c["lowest"]
    log2e, ln2_hi, ln2_lo, terms = c["log2e"], c["ln2_hi"], c["ln2_lo"], c["exp_terms"]
    # Adding 1.5·2^52 (2^23) rounds x·log2(e) to the nearest integer k and leaves k in the sum's
    # low bits: 2^k is then integer adds and a shift. float64 to int64 has no vector instruction
    # before AVX-512, so np.floor and the cast scalarised the loop (1.72 against 1.23 ns an
    # element on AVX2); float32's conversion has one, and float32 gains nothing.
    magic = real(1.5 * 2.0 ** int(shift))
    magic_bits = bits(np.array(magic).view(bits).item())

    def impl(x: Any) -> Any:
        x = max(x, lowest)
        t = x * log2e + magic
        k = t - magic
        r = (x - k * ln2_hi) - k * ln2_lo
        p = terms[0]
        for term in terms[1:]:
            p = p * r + term
        # numba widens int32 sums: cast back
        return p * bits_to_real(bits((real_to_bits(t) - magic_bits + bias) << shift))

    return impl


@overload(log_positive, inline="always")
def _log_positive(x: Any) -> Any:
    c = _constants(x.bitwidth == 64)
    real, bits, shift, bias, ln2, sqrt2, terms = (
        c["real"], c["bits"], c["shift"], c["bias"], c["ln2"], c["sqrt2"], c["log_terms"]
    )
    mantissa = bits((1 << int(shift)) - 1)
    one_bits = bits(int(bias) << int(shift))
    one, half, two = real(1.0), real(0.5), real(2.0)

    def impl(x: Any) -> Any:
        pattern = real_to_bits(x)
        k = real((pattern >> shift) - bias)
        f = bits_to_real(bits((pattern & mantissa) | one_bits))  # x = 2^k · f, f in [1, 2)
        big = f > sqrt2
        f = f * half if big else f
        k = k + one if big else k
        s = (f - one) / (f + one)
        s2 = s * s
        p = terms[0]
        for term in terms[1:]:
            p = p * s2 + term
        return k * ln2 + two * s * p

    return impl


@_jit
def _soft_backup(
    target: Any, successors: Any, mix: Any, live: Any, any_terminal: bool, values: Any, policy: Any
) -> None:
    """target [B, S] = r + γV_{t+1}; successors [E, S] int32; mix [A, E]; live [S] bool.
    Writes values [B, S] = V_t: 0 in a terminal state, whose Q is 0 for every action (so its
    policy is uniform, as in the torch path), and, unless ``policy`` is empty, policy [A, B, S]
    = π(a | s). Column-major in the batch, so that every inner loop runs over contiguous states
    and vectorises. A finite horizon keeps no policies: the [A, B, S] array each step would
    write (and the propagation read back) is most of a backup's memory traffic at 10^6 states,
    and ``_propagate`` recomputes π from the same target where it needs it."""
    n_states = successors.shape[1]
    n_actions = mix.shape[0]
    keep_policy = policy.shape[0] > 0
    uniform = _uniform_mix(mix)
    zero, one = target.dtype.type(0), target.dtype.type(1)
    q = np.empty((n_actions, _BLOCK), dtype=target.dtype)
    g = np.empty(_BLOCK, dtype=target.dtype)
    peak = np.empty(_BLOCK, dtype=target.dtype)
    total = np.empty(_BLOCK, dtype=target.dtype)
    for b in range(target.shape[0]):
        source = target[b]
        value = values[b]
        for s0 in range(0, n_states, _BLOCK):
            n = min(_BLOCK, n_states - s0)
            _block_q(source, successors, mix, uniform, s0, n, g, q)
            _block_exp(q, live, any_terminal, s0, n, peak, total)
            for j in range(n):  # no branch in this loop: it would stop the log from vectorising
                value[s0 + j] = peak[j] + log_positive(total[j])
            if any_terminal:
                for j in range(n):
                    if not live[s0 + j]:
                        value[s0 + j] = zero
            if keep_policy:
                for j in range(n):
                    total[j] = one / total[j]
                for a in range(n_actions):
                    out = policy[a, b]
                    for j in range(n):
                        out[s0 + j] = q[a, j] * total[j]


@_jit
def _propagate(
    mass: Any, policy: Any, target: Any, successors: Any, mix: Any, live: Any, any_terminal: bool, out: Any
) -> None:
    """out [B, S] = Σ_{s, a} mass(s) π(a | s) T(s, a, ·) for mass [B, S]: π from ``policy``
    [A, B, S] or, when that is empty, recomputed from target = r + γV_{t+1} [B, S] exactly as
    ``_soft_backup`` computes it (the same operations in the same order: the same bits).
    Terminal states send nothing; blocks without mass are skipped (the early steps from a few
    start states)."""
    n_exec, n_states = successors.shape
    n_actions = mix.shape[0]
    from_values = policy.shape[0] == 0
    uniform = _uniform_mix(mix)
    zero, one = mass.dtype.type(0), mass.dtype.type(1)
    flow = np.empty((n_actions, _BLOCK), dtype=mass.dtype)
    g = np.empty(_BLOCK, dtype=mass.dtype)
    peak = np.empty(_BLOCK, dtype=mass.dtype)
    total = np.empty(_BLOCK, dtype=mass.dtype)
    sent = np.empty((n_exec, _BLOCK), dtype=mass.dtype)
    out[:] = zero
    for b in range(mass.shape[0]):
        source = mass[b]
        sink = out[b]
        for s0 in range(0, n_states, _BLOCK):
            n = min(_BLOCK, n_states - s0)
            largest = zero
            for j in range(n):
                largest = max(largest, abs(source[s0 + j]))
            if largest == zero:
                continue
            if from_values:
                _block_q(target[b], successors, mix, uniform, s0, n, g, flow)
                _block_exp(flow, live, any_terminal, s0, n, peak, total)
                for j in range(n):
                    total[j] = one / total[j]
                for a in range(n_actions):
                    for j in range(n):  # mass(s) π_t(a | s), π_t as the backup's policy
                        flow[a, j] = (flow[a, j] * total[j]) * source[s0 + j]
            else:
                for a in range(n_actions):
                    pa = policy[a, b]
                    for j in range(n):
                        flow[a, j] = pa[s0 + j] * source[s0 + j]
            for e in range(n_exec):
                for j in range(n):
                    sent[e, j] = zero
            for a in range(n_actions):
                for e in range(n_exec):
                    w = mix[a, e]
                    if w != zero:
                        for j in range(n):
                            sent[e, j] += w * flow[a, j]
            for e in range(n_exec):
                row = successors[e]
                for j in range(n):
                    if live[s0 + j] and source[s0 + j] != zero:
                        sink[row[s0 + j]] += sent[e, j]


@_inline_jit
def _block_exp(q: Any, live: Any, any_terminal: bool, s0: int, n: int, peak: Any, total: Any) -> None:
    """In place over the n states of a block: Q of terminal states to 0, then q = exp(Q − max_a Q)
    with peak = max_a Q and total = Σ_a q, so that V = peak + log total and π = q / total."""
    zero = q.dtype.type(0)
    n_actions = q.shape[0]
    if any_terminal:
        for j in range(n):
            if not live[s0 + j]:
                for a in range(n_actions):
                    q[a, j] = zero
    for j in range(n):
        peak[j] = q[0, j]
        total[j] = zero
    for a in range(1, n_actions):
        for j in range(n):
            peak[j] = max(peak[j], q[a, j])
    for a in range(n_actions):
        for j in range(n):
            y = exp_nonpositive(q[a, j] - peak[j])
            q[a, j] = y
            total[j] += y


@_inline_jit
def _block_q(target: Any, successors: Any, mix: Any, uniform: bool, s0: int, n: int, g: Any, q: Any) -> None:
    """q [A, :n] = Q(s, a) = Σ_e mix[a, e] target(succ_e(s)) for the n states from s0 (g: scratch).

    A uniform slip (every action its own row with one weight, every other row with another:
    mix = (stay − spread) I + spread 11ᵀ) is Q(s, a) = (stay − spread) t_a + spread Σ_e t_e, two
    operations an action instead of one per executed row (a tenth of a soft backup at 10^6
    states, 5 actions); the sums round differently from the general form's, within an ulp or two.
    ``uniform``: ``_uniform_mix(mix)``, found once per kernel call, not per block."""
    if uniform:
        _block_q_uniform(target, successors, mix[0, 0], mix[0, 1], s0, n, g, q)
        return
    zero = q.dtype.type(0)
    for a in range(mix.shape[0]):
        for j in range(n):
            q[a, j] = zero
    for e in range(successors.shape[0]):
        row = successors[e]
        for j in range(n):
            g[j] = target[row[s0 + j]]
        for a in range(mix.shape[0]):
            w = mix[a, e]
            if w != zero:
                for j in range(n):
                    q[a, j] += w * g[j]


@_inline_jit
def _uniform_mix(mix: Any) -> bool:
    """Square, with one weight on the diagonal and one off it (no slip, or a uniform slip)."""
    n_actions, n_exec = mix.shape
    if n_actions != n_exec or n_actions < 2:
        return False
    stay, spread = mix[0, 0], mix[0, 1]
    for a in range(n_actions):
        for e in range(n_exec):
            if mix[a, e] != (stay if a == e else spread):
                return False
    return True


@_inline_jit
def _block_q_uniform(target: Any, successors: Any, stay: Any, spread: Any, s0: int, n: int, g: Any, q: Any) -> None:
    """``_block_q`` for mix = (stay − spread) I + spread 11ᵀ: q [a] holds t_a, g their sum."""
    zero = q.dtype.type(0)
    own = stay - spread
    for j in range(n):
        g[j] = zero
    for e in range(successors.shape[0]):
        row = successors[e]
        qe = q[e]
        for j in range(n):
            x = target[row[s0 + j]]
            qe[j] = x
            g[j] += x
    for a in range(q.shape[0]):
        qa = q[a]
        for j in range(n):
            qa[j] = own * qa[j] + spread * g[j]


@_jit
def _max_backup(
    reward: Any, values_next: Any, discount: float, successors: Any, mix: Any, live: Any, restricted: bool,
    allowed: Any, sign: float, tie_tolerance: float, values: Any, actions: Any, best: Any,
) -> None:
    """One Bellman optimality backup. reward [S, A, B] expected reward (the MDP's own layout);
    values_next [B, S]; successors [S, E]; allowed [S, A] bool, read when ``restricted``.
    Writes values [B, S] = the best Q (sign = -1: the least), actions [B, S] int8 = the lowest
    best action and best [S, A, B] bool (the caller's layout) = every action within
    ``tie_tolerance`` of it. A terminal state's Q is its reward.

    State by state, all of a state's actions at once, and everything a state reads is
    state-major, so that its entries are adjacent: a loop over a block of states per action
    strode through best and allowed and did not vectorise (3.6 times as long at 10^6 states),
    and action-major rewards and successors were 2·A streams at once, more than the hardware
    prefetchers follow (a sixth slower at 1.18·10^6 states). The sums keep the torch path's
    order of operations, for the same ties."""
    n_states, n_exec = successors.shape
    n_actions = mix.shape[0]
    n_batch = values_next.shape[0]
    zero = values_next.dtype.type(0)
    g = np.empty(n_exec, dtype=values_next.dtype)
    q = np.empty(n_actions, dtype=values_next.dtype)
    for b in range(n_batch):
        source = values_next[b]
        for s in range(n_states):
            alive = live[s]
            if alive:
                for e in range(n_exec):
                    g[e] = source[successors[s, e]]
            for a in range(n_actions):
                acc = zero
                if alive:
                    for e in range(n_exec):
                        w = mix[a, e]
                        if w != zero:
                            acc += w * g[e]
                x = sign * (reward[s, a, b] + discount * acc)
                q[a] = x if not restricted or allowed[s, a] else -np.inf
            peak = q[0]
            for a in range(1, n_actions):
                peak = max(peak, q[a])
            values[b, s] = sign * peak
            chosen = n_actions
            for a in range(n_actions - 1, -1, -1):  # downwards: the lowest best action is kept
                on = q[a] >= peak - tie_tolerance
                best[s, a, b] = on
                if on:
                    chosen = a
            actions[b, s] = chosen


@_jit
def _max_backup_direct(
    reward: Any, values_next: Any, discount: float, successors: Any, live: Any, restricted: bool,
    allowed: Any, sign: float, tie_tolerance: float, values: Any, actions: Any, best: Any,
) -> None:
    """``_max_backup`` where action a executes row a alone (mix the identity: no slip), with the
    same result bit for bit (1·g + 0 is g): a state's Q is its successor's value, read directly.
    3 to 4 times faster than the general loop over the mix's weights. Its tail (the best value,
    actions and ties of a state's Q) is ``_max_backup``'s written out again: as an inlined
    helper it measured five times slower at 10^6 states."""
    n_states, n_actions = successors.shape
    n_batch = values_next.shape[0]
    zero = values_next.dtype.type(0)
    q = np.empty(n_actions, dtype=values_next.dtype)
    for b in range(n_batch):
        source = values_next[b]
        for s in range(n_states):
            alive = live[s]
            for a in range(n_actions):
                later = source[successors[s, a]] if alive else zero
                x = sign * (reward[s, a, b] + discount * later)
                q[a] = x if not restricted or allowed[s, a] else -np.inf
            peak = q[0]
            for a in range(1, n_actions):
                peak = max(peak, q[a])
            values[b, s] = sign * peak
            chosen = n_actions
            for a in range(n_actions - 1, -1, -1):
                on = q[a] >= peak - tie_tolerance
                best[s, a, b] = on
                if on:
                    chosen = a
            actions[b, s] = chosen


@_jit
def _follow_actions(
    mass: Any, actions: Any, reward: Any, successors: Any, mix: Any, live: Any, out: Any, earned: Any
) -> None:
    """One step of a deterministic policy: out [B, S] = the next state distribution from mass
    [B, S] under actions [B, S], earned [B] += Σ_s mass(s) reward(s, action(s)) for reward
    [A, B, S]. Terminal states and states without mass send nothing."""
    n_exec, n_states = successors.shape
    n_batch = mass.shape[0]
    zero = mass.dtype.type(0)
    out[:] = zero
    for b in range(n_batch):
        source = mass[b]
        sink = out[b]
        act = actions[b]
        total = zero
        for s in range(n_states):
            d = source[s]
            if d == zero or not live[s]:
                continue
            a = act[s]
            total += d * reward[a, b, s]
            for e in range(n_exec):
                w = mix[a, e]
                if w != zero:
                    sink[successors[e, s]] += d * w
        earned[b] += total


def is_identity(mix: torch.Tensor) -> bool:
    """Action a executes row a with weight 1 and nothing else (no slip)."""
    n_actions, n_exec = mix.shape
    return n_actions == n_exec and bool(torch.equal(mix, torch.eye(n_actions, dtype=mix.dtype)))


def max_backup(
    reward: torch.Tensor, values_next: torch.Tensor, discount: float, successors: torch.Tensor, mix: torch.Tensor,
    live: torch.Tensor, allowed: torch.Tensor | None, sign: float, tie_tolerance: float,
    best: torch.Tensor | None = None, values: torch.Tensor | None = None, actions: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(values [S, B] and actions [S, B] int8, views of batch-major arrays; best [S, A, B]
    bool, written into ``best`` when given) of one optimality backup; reward [S, A, B]
    contiguous, successors [S, E] int32 (``MDPTensors.executed_by_state``), allowed [S, A] or
    None. ``values`` and ``actions`` ([B, S], not ``values_next``'s memory): written into when
    given (a caller's buffers, reused over the steps: a fresh 10 MB array each step costs its
    page faults)."""
    n_states, n_batch = values_next.shape
    if values is None:
        values = torch.empty((n_batch, n_states), dtype=values_next.dtype)
    if actions is None:
        actions = torch.empty((n_batch, n_states), dtype=torch.int8)
    if best is None:
        best = torch.empty((n_states, mix.shape[0], n_batch), dtype=torch.bool)
    restricted = allowed is not None
    mask = (allowed if allowed is not None else live[:, None]).contiguous().numpy()
    if is_identity(mix):
        _max_backup_direct(
            reward.numpy(), values_next.T.contiguous().numpy(), discount, successors.numpy(), live.numpy(),
            restricted, mask, sign, tie_tolerance, values.numpy(), actions.numpy(), best.numpy(),
        )
    else:
        _max_backup(
            reward.numpy(), values_next.T.contiguous().numpy(), discount, successors.numpy(), mix.numpy(),
            live.numpy(), restricted, mask, sign, tie_tolerance, values.numpy(), actions.numpy(), best.numpy(),
        )
    return values.T, actions.T, best


def follow_actions(
    mass: torch.Tensor, actions: torch.Tensor, reward: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor,
    live: torch.Tensor, earned: torch.Tensor,
) -> torch.Tensor:
    """Next state distribution [S, B] of mass [S, B] under actions [S, B]; adds each column's
    expected reward (reward [A, B, S]) to ``earned`` [B] in place."""
    columns = mass.T.contiguous()
    out = torch.empty_like(columns)
    _follow_actions(
        columns.numpy(), actions.T.contiguous().numpy(), reward.numpy(), successors.numpy(), mix.numpy(),
        live.numpy(), out.numpy(), earned.numpy(),
    )
    return out.T


@_jit
def _tie_step(mass: Any, best: Any, distinct: Any, successors: Any, mix: Any, live: Any, out: Any, tied: Any) -> None:
    """One step of play uniform over the optimal choices: out [S] = next mass from mass [S];
    tied [S] = the state has mass and two or more distinct optimal actions (best, distinct
    [S, A] bool). Only states with mass are visited: optimal play reaches few."""
    n_exec, n_states = successors.shape
    n_actions = mix.shape[0]
    zero = mass.dtype.type(0)
    out[:] = zero
    tied[:] = False
    for s in range(n_states):
        d = mass[s]
        if d == zero or not live[s]:
            continue
        count = 0
        for a in range(n_actions):
            if best[s, a] and distinct[s, a]:
                count += 1
        tied[s] = count >= 2
        share = d / max(count, 1)
        for a in range(n_actions):
            if best[s, a] and distinct[s, a]:
                for e in range(n_exec):
                    w = mix[a, e]
                    if w != zero:
                        out[successors[e, s]] += share * w


def tie_step(
    mass: torch.Tensor, best: torch.Tensor, distinct: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor,
    live: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(next mass [S], tied [S] bool) of ``_tie_step``; best and distinct [S, A] bool."""
    out = torch.empty_like(mass)
    tied = torch.empty(mass.shape, dtype=torch.bool)
    _tie_step(
        mass.numpy(), best.contiguous().numpy(), distinct.numpy(), successors.numpy(), mix.numpy(), live.numpy(),
        out.numpy(), tied.numpy(),
    )
    return out, tied


@_exact_jit
def _distinct_actions(probabilities: Any, rewards: Any, first: Any) -> None:
    """first [S, A] = no lower action of the state has the same T(s, a, ·) and R(s, a, ·)
    (planning.distinct_actions), one pass over each state's [A, U] block."""
    n_states, n_actions, n_slots = probabilities.shape
    for s in range(n_states):
        for a in range(n_actions):
            unique = True
            for b in range(a):
                same = True
                for u in range(n_slots):
                    if probabilities[s, a, u] != probabilities[s, b, u] or rewards[s, a, u] != rewards[s, b, u]:
                        same = False
                        break
                if same:
                    unique = False
                    break
            first[s, a] = unique


def distinct_actions(probabilities: np.ndarray, rewards: np.ndarray) -> np.ndarray:
    first = np.empty(probabilities.shape[:2], dtype=bool)
    _distinct_actions(np.ascontiguousarray(probabilities), np.ascontiguousarray(rewards), first)
    return first


@_exact_jit
def _executed_slots(executed: Any, rewards: Any, mix: Any, terminal: Any) -> tuple[Any, Any, Any]:
    """TabularMDP.from_executed_actions' arrays, state by state: executed actions that reach the
    same state share a slot (in the order of the successors' indices), T(s, a, slot) sums
    mix[a, e] over them and R(s, a, slot) is their probability-weighted mean reward. The same
    additions in the same order as the numpy construction, so the same numbers."""
    n_states, n_exec = executed.shape
    n_actions = mix.shape[0]
    slot = np.empty((n_states, n_exec), dtype=np.int64)
    n_slots = 1
    for s in range(n_states):
        row = executed[s]
        for e in range(n_exec):  # the rank of row[e] among the distinct values of the row
            rank = 0
            for f in range(n_exec):
                if row[f] < row[e]:
                    first = True
                    for h in range(f):  # count each smaller value once
                        if row[h] == row[f]:
                            first = False
                            break
                    if first:
                        rank += 1
            slot[s, e] = rank
            n_slots = max(n_slots, rank + 1)
    successors = np.empty((n_states, n_slots), dtype=np.int64)
    probabilities = np.zeros((n_states, n_actions, n_slots))
    slot_rewards = np.zeros((n_states, n_actions, n_slots))
    for s in range(n_states):
        for u in range(n_slots):
            successors[s, u] = s  # unused slots: the state itself
        for e in range(n_exec):
            successors[s, slot[s, e]] = executed[s, e]
        if terminal[s]:
            continue
        for e in range(n_exec):
            u = slot[s, e]
            for a in range(n_actions):
                probabilities[s, a, u] += mix[a, e]
                slot_rewards[s, a, u] += mix[a, e] * rewards[s, e]
        for a in range(n_actions):
            for u in range(n_slots):
                if probabilities[s, a, u] > 0:
                    slot_rewards[s, a, u] /= probabilities[s, a, u]
    return successors, probabilities, slot_rewards


def soft_backup(
    target: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor, live: torch.Tensor, any_terminal: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(policy [S, A, B], a view of an [A, B, S] array; values [S, B]) of one soft backup of
    target = r + γV_{t+1} [S, B]; successors [E, S] int32. The stationary backup of an infinite
    horizon; a finite horizon keeps no policies (``soft_values``)."""
    n_states, n_batch = target.shape
    columns = target.detach().T.contiguous()
    policy = torch.empty((mix.shape[0], n_batch, n_states), dtype=target.dtype)
    values = torch.empty((n_batch, n_states), dtype=target.dtype)
    _soft_backup(
        columns.numpy(), successors.numpy(), mix.numpy(), live.numpy(), any_terminal, values.numpy(), policy.numpy()
    )
    return policy.permute(2, 0, 1), values.T


def propagate(
    mass: torch.Tensor, policy: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor, live: torch.Tensor
) -> torch.Tensor:
    """Next-step mass [S, B] from mass [S, B] under a policy [S, A, B] (any layout; the
    kernel's own, from ``soft_backup``, is read without a copy)."""
    columns = mass.detach().T.contiguous()
    by_action = policy.detach().permute(1, 2, 0).contiguous()
    out = torch.empty_like(columns)
    unused = np.empty((0, 0), dtype=out.numpy().dtype)
    _propagate(
        columns.numpy(), by_action.numpy(), unused, successors.numpy(), mix.numpy(), live.numpy(), False, out.numpy()
    )
    return out.T


def executed_slots(
    executed: np.ndarray, rewards: np.ndarray, mix: np.ndarray, terminal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(successors [S, U] int64, probabilities and rewards [S, A, U] float64) of the executed-
    action form ``executed`` [S, E], ``rewards`` [S, E], ``mix`` [A, E]; terminal rows are 0."""
    successors, probabilities, slot_rewards = _executed_slots(
        np.ascontiguousarray(executed, dtype=np.int64), np.ascontiguousarray(rewards, dtype=np.float64),
        np.ascontiguousarray(mix, dtype=np.float64), np.ascontiguousarray(terminal, dtype=np.bool_),
    )
    return successors, probabilities, slot_rewards


def soft_values(
    target: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor, live: torch.Tensor, any_terminal: bool,
    out: torch.Tensor, policy: torch.Tensor | None = None,
) -> None:
    """Writes V_t into ``out`` [B, S] from target = r + γV_{t+1} [B, S] (both contiguous, one
    dtype); successors [E, S] int32. With ``policy`` ([A, B, S], contiguous) π_t too; without,
    none is kept, and ``soft_propagate`` computes it again, with the same operations."""
    kept = np.empty((0, 0, 0), dtype=out.numpy().dtype) if policy is None else policy.numpy()
    _soft_backup(target.numpy(), successors.numpy(), mix.numpy(), live.numpy(), any_terminal, out.numpy(), kept)


def soft_propagate(
    mass: torch.Tensor, target: torch.Tensor, successors: torch.Tensor, mix: torch.Tensor, live: torch.Tensor,
    any_terminal: bool,
) -> torch.Tensor:
    """Next-step mass [S, B] from mass [S, B] under the soft policy of target = r + γV_{t+1}
    [B, S], recomputed block by block as ``soft_backup`` computes it."""
    columns = mass.detach().T.contiguous()
    out = torch.empty_like(columns)
    no_policy = np.empty((0, 0, 0), dtype=out.numpy().dtype)
    _propagate(
        columns.numpy(), no_policy, target.numpy(), successors.numpy(), mix.numpy(), live.numpy(), any_terminal,
        out.numpy(),
    )
    return out.T
