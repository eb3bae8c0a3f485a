"""The certified floor's convex problem, its solver and its certificate (docs/BOUNDS.md).

A point starts at rest at ``p_0`` and moves by increments ``d_j``, so that its position at
sample ``k`` is ``p_k = p_0 + sum_{j<k} d_j``; the distance it has covered by sample ``k``
is at most the plant's budget ``C_k`` (:func:`jaxtrack.floor.distance_budget`). The
problem ``min f(d) = sum_k |p_k - r_k|^2`` subject to ``sum_{j<k} |d_j| <= C_k`` is
convex. It is solved for a batch of robots at once (one reference, one budget, one start
per robot) by a log-barrier Newton method whose Newton systems are block-tridiagonal
(variables: positions and cumulative distance per sample), and certified by the
Frank-Wolfe duality gap ``g = <grad f, d> + sum_k dC_k max_{i>=k} |grad_i f|``, which
bounds ``f(d) - f*`` from ANY feasible ``d``. So the floor ``sqrt(max(f(d) - g, 0)/N)``
is a lower bound whatever the solver's accuracy, and the solver may take shortcuts:

* **A shorter horizon first.** Where the reference is within the plant's reach, the
  optimal point catches up within seconds and then follows it at no cost. The barrier
  method runs on the first ``horizon`` samples only; the increments after them follow
  the reference as fast as the remaining budget allows (:func:`_pursuit`, feasible by
  construction), and ``f`` and ``g`` are evaluated over the WHOLE horizon. Robots whose
  relative gap is above ``tolerance`` are solved again on the whole horizon
  (:func:`solve`).
* **The robots on the fast axis.** The Newton systems of all robots are solved together
  with the robot axis last, so each 3 x 3 block operation of the block-tridiagonal
  elimination is one vector operation over the robots.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

#: Where the barrier method's outer parameter ``t`` starts and how far it may grow.
_T_START, _T_GROWTH, _T_MAX = 1.0, 6.0, 1e12
#: Robots per compiled call of :func:`relaxed_increments` (:func:`solve`).
CHUNK = 512
#: Signature of the second-order cone ``dS^2 - |dp|^2 > 0`` over ``(dp_x, dp_y, dS)``.
_CONE = (-1.0, -1.0, 1.0)


def positions(p0: Array, d: Array) -> Array:
    """``p_k = p_0 + sum_{j<k} d_j`` for ``k = 0..N-1`` (``d`` has ``N-1`` rows)."""
    return p0 + jnp.concatenate([jnp.zeros((1, 2), d.dtype), jnp.cumsum(d, 0)])


def objective(p0: Array, d: Array, r: Array) -> Array:
    """``f(d) = sum_k |p_k - r_k|^2``."""
    return jnp.sum((positions(p0, d) - r) ** 2)


def objective_grad(p0: Array, d: Array, r: Array) -> Array:
    """``df/dd_j = 2 sum_{k>j} (p_k - r_k)``."""
    e = positions(p0, d) - r
    return 2 * jnp.cumsum(e[::-1], 0)[::-1][1:]


def duality_gap(p0: Array, d: Array, r: Array, budget: Array) -> Array:
    """Frank-Wolfe gap ``max_{s in K} <grad f(d), d - s> >= f(d) - f*`` over
    ``K = {s : sum_{j<k} |s_j| <= C_k}``. The linear minimum over ``K`` spends each
    budget increment ``C_{k+1} - C_k`` on the later sample with the largest gradient:
    ``min_K <G, s> = -sum_k (C_{k+1} - C_k) max_{i>=k} |G_i|``."""
    g = objective_grad(p0, d, r)
    norm = jnp.linalg.norm(g, axis=-1)
    suffix_max = jax.lax.cummax(norm[::-1])[::-1]
    return jnp.sum(g * d) + jnp.sum(jnp.diff(budget) * suffix_max)


def _pursuit(p0: Array, r: Array, limits: Array) -> Array:
    """Increments of a point at ``p0`` that steps towards each next reference sample of
    ``r`` (``r[0]`` is where it stands now), at most ``limits`` per sample."""

    def body(p, x):
        target, limit = x
        step = target - p
        norm = jnp.linalg.norm(step)
        step = step * jnp.minimum(1.0, limit / jnp.maximum(norm, 1e-30))
        return p + step, step

    return jax.lax.scan(body, p0, (r[1:], limits))[1]


def _barrier(x: Array, x0: Array, r: Array, budget: Array, t: Array) -> Array:
    """``t f + barrier``; nodes ``x_k = (p_k, S_k)`` for ``k = 1..n`` with ``S`` the
    cumulative distance: ``-log(dS^2 - |dp|^2)`` per sample, ``-log(C_k - S_k)`` per node;
    ``inf`` outside the domain."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    q = jnp.sum(cone * u * u, -1)
    slack = budget[1:] - x[:, 2]
    inside = jnp.all(q > 0) & jnp.all(u[:, 2] > 0) & jnp.all(slack > 0)
    value = (
        t * jnp.sum((x[:, :2] - r[1:]) ** 2)
        - jnp.sum(jnp.log(jnp.where(q > 0, q, 1.0)))
        - jnp.sum(jnp.log(jnp.where(slack > 0, slack, 1.0)))
    )
    return jnp.where(inside, value, jnp.inf)


def _newton_system(x: Array, x0: Array, r: Array, budget: Array, t: Array) -> tuple:
    """Gradient and Hessian of :func:`_barrier` for one robot, as the blocks of a
    block-tridiagonal system: ``(diagonal (n, 3, 3), block (k-1, k), block (k, k+1),
    gradient (n, 3))``."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    q = jnp.sum(cone * u * u, -1)
    ju = cone * u
    grad_edge = -2 * ju / q[:, None]
    hess_edge = -2 * jnp.diag(cone)[None] / q[:, None, None] + 4 * (
        ju[:, :, None] * ju[:, None, :]
    ) / (q[:, None, None] ** 2)
    slack = budget[1:] - x[:, 2]
    zero3 = jnp.zeros((1, 3), x.dtype)
    zero33 = jnp.zeros((1, 3, 3), x.dtype)
    g = jnp.concatenate([2 * t * (x[:, :2] - r[1:]), 1.0 / slack[:, None]], 1)
    g = g + grad_edge - jnp.concatenate([grad_edge[1:], zero3])
    diag = hess_edge + jnp.concatenate([hess_edge[1:], zero33])
    diag = diag.at[:, 0, 0].add(2 * t).at[:, 1, 1].add(2 * t).at[:, 2, 2].add(1.0 / slack**2)
    coupling_prev = jnp.concatenate([zero33, -hess_edge[1:]])
    coupling_next = jnp.concatenate([-hess_edge[1:], zero33])
    return diag, coupling_prev, coupling_next, g


def _inv3(m: Array) -> Array:
    """Inverse of 3 x 3 matrices ``m (3, 3, robots)`` by cofactors."""
    c = jnp.stack(
        [
            jnp.cross(m[1], m[2], axis=0),
            jnp.cross(m[2], m[0], axis=0),
            jnp.cross(m[0], m[1], axis=0),
        ],
        1,
    )
    return c / jnp.sum(m[0] * c[:, 0], axis=0)


def _mat(a: Array, b: Array) -> Array:
    """``a @ b`` for 3 x 3 matrices with the robots last: ``(3, 3, robots)``."""
    return jnp.sum(a[:, :, None] * b[None], axis=1)


def _vec(a: Array, b: Array) -> Array:
    """``a @ b`` for 3 x 3 matrices ``(3, 3, robots)`` and vectors ``(3, robots)``."""
    return jnp.sum(a * b[None], axis=1)


def block_tridiagonal_solve(diag: Array, prev: Array, nxt: Array, rhs: Array) -> Array:
    """Solve ``A dx = -rhs`` for block-tridiagonal ``A`` (block Thomas elimination), the
    robots on the LAST axis: ``diag``, ``prev`` (block ``(k-1, k)``) and ``nxt`` (block
    ``(k, k+1)``) are ``(n, 3, 3, robots)``, ``rhs`` is ``(n, 3, robots)``."""

    def forward(carry, inputs):
        w_prev, z_prev = carry
        h, b_prev, b_next, gk = inputs
        s_inv = _inv3(h - _mat(b_prev, w_prev))
        w, z = _mat(s_inv, b_next), _vec(s_inv, -gk - _vec(b_prev, z_prev))
        return (w, z), (w, z)

    robots = diag.shape[-1]
    init = (jnp.zeros((3, 3, robots), diag.dtype), jnp.zeros((3, robots), diag.dtype))
    _, (w, z) = jax.lax.scan(forward, init, (diag, prev, nxt, rhs))

    def backward(dx_next, inputs):
        wk, zk = inputs
        dx = zk - _vec(wk, dx_next)
        return dx, dx

    return jax.lax.scan(backward, jnp.zeros_like(rhs[0]), (w, z), reverse=True)[1]


def _max_step(x: Array, dx: Array, x0: Array, budget: Array) -> Array:
    """The largest step ``alpha <= 1`` along ``dx`` that stays strictly inside the
    domain (99 % of the way to the nearest boundary)."""
    cone = jnp.asarray(_CONE, x.dtype)
    u = jnp.diff(jnp.concatenate([x0[None], x]), axis=0)
    du = jnp.diff(jnp.concatenate([jnp.zeros_like(x0)[None], dx]), axis=0)
    big = jnp.asarray(1e30, x.dtype)
    slack, rise = budget[1:] - x[:, 2], dx[:, 2]
    node = jnp.min(jnp.where(rise > 0, slack / jnp.where(rise > 0, rise, 1.0), big))
    # q(alpha) = q0 + 2 b alpha + c alpha^2 must stay positive: its smallest positive root
    q0 = jnp.sum(cone * u * u, -1)
    b = jnp.sum(cone * u * du, -1)
    c = jnp.sum(cone * du * du, -1)
    disc = b * b - c * q0
    root_disc = jnp.sqrt(jnp.maximum(disc, 0.0))
    safe_c = jnp.where(c == 0, 1.0, c)
    roots = jnp.stack([(-b - root_disc) / safe_c, (-b + root_disc) / safe_c])
    roots = jnp.where((roots > 0) & (disc >= 0) & (c != 0), roots, big)
    linear = jnp.where((c == 0) & (b < 0), -q0 / (2 * jnp.where(b < 0, b, -1.0)), big)
    edge = jnp.minimum(jnp.min(roots), jnp.min(linear))
    return jnp.minimum(1.0, 0.99 * jnp.minimum(node, edge))


def _damped_step(x, dx, g, x0, r, budget, t):
    """One robot's Newton update: from the largest step inside the domain, halve until
    the Armijo condition holds; grow ``t`` 6x once the Newton decrement falls below 1."""
    decrement = jnp.sum(g * dx)
    current = _barrier(x, x0, r, budget, t)

    def shorter(state):
        alpha, _ = state
        return alpha / 2, _barrier(x + alpha / 2 * dx, x0, r, budget, t)

    def too_long(state):
        alpha, value = state
        return (value > current + 0.25 * alpha * decrement) & (alpha > 1e-12)

    alpha = _max_step(x, dx, x0, budget)
    alpha, value = jax.lax.while_loop(
        too_long, shorter, (alpha, _barrier(x + alpha * dx, x0, r, budget, t))
    )
    alpha = jnp.where(value <= current, alpha, 0.0)
    t = jnp.where(-decrement < 1.0, jnp.minimum(_T_GROWTH * t, _T_MAX), t)
    return x + alpha * dx, t


@partial(jax.jit, static_argnames=("iterations", "horizon"))
def relaxed_increments(p0: Array, r: Array, budget: Array, iterations: int, horizon: int) -> Array:
    """Feasible increments ``d`` ``(robots, N-1, 2)`` for the reference ``r`` ``(N, 2)``,
    the budget ``(N,)`` and the starts ``p0`` ``(robots, 2)``: ``iterations``
    barrier-Newton steps on the first ``horizon`` samples, then the pursuit of the
    reference with the budget left (see the module docstring)."""
    steps = r.shape[0]
    r_head, c_head = r[:horizon], budget[:horizon]
    limits = jnp.diff(c_head)
    x0 = jnp.concatenate([p0, jnp.zeros((p0.shape[0], 1), p0.dtype)], 1)

    def start(p):
        d = _pursuit(p, r_head, 0.98 * limits)
        return jnp.concatenate([positions(p, d)[1:], jnp.cumsum(0.99 * limits)[:, None]], 1)

    x = jax.vmap(start)(p0)
    t = jnp.full(p0.shape[0], _T_START, p0.dtype)
    system = jax.vmap(_newton_system, in_axes=(0, 0, None, None, 0), out_axes=-1)
    update = jax.vmap(_damped_step, in_axes=(0, 0, 0, 0, None, None, 0))

    def newton(carry, _):
        x, t = carry
        diag, prev, nxt, g = system(x, x0, r_head, c_head, t)
        dx = jnp.moveaxis(block_tridiagonal_solve(diag, prev, nxt, g), -1, 0)
        return update(x, dx, jnp.moveaxis(g, -1, 0), x0, r_head, c_head, t), None

    (x, _), _ = jax.lax.scan(newton, (x, t), None, length=iterations)

    def unroll(p, xk):
        d = jnp.diff(jnp.concatenate([p[None], xk[:, :2]]), axis=0)
        if horizon == steps:
            return d
        tail = _pursuit(xk[-1, :2], r[horizon - 1 :], jnp.diff(budget[horizon - 1 :]))
        return jnp.concatenate([d, tail])

    return jax.vmap(unroll)(p0, x)


@jax.jit
def certificate(p0: Array, d: Array, r: Array, budget: Array) -> tuple[Array, Array]:
    """``(f(d), g(d))`` per robot over the whole horizon: the relaxed objective and the
    duality gap that bounds ``f(d) - f*`` (``p0`` ``(robots, 2)``, ``d``
    ``(robots, N-1, 2)``)."""
    return jax.vmap(lambda p, dk: (objective(p, dk, r), duality_gap(p, dk, r, budget)))(p0, d)


def solve(
    p0: np.ndarray,
    r: np.ndarray,
    budget: np.ndarray,
    iterations: int,
    tolerance: float,
    first_horizon: int,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """``(f(d), gap)`` per robot (float64): :func:`relaxed_increments` on ``first_horizon``
    samples, then again on the whole horizon for the robots whose relative gap
    ``gap / f`` is above ``tolerance``. The robots go in calls of at most ``chunk``, each
    padded to a power of two (repeating its last robot), so few shapes compile and the
    memory stays bounded (docs/BOUNDS.md, "Numbers": 1.15 GB peak for a process
    solving 512 robots on a 1000-sample first horizon)."""
    steps = r.shape[0]
    horizon = min(max(int(first_horizon), 2), steps)
    f, gap = np.zeros(p0.shape[0]), np.zeros(p0.shape[0])
    todo = np.arange(p0.shape[0])
    with jax.enable_x64(True):
        r64, c64 = jnp.asarray(r, jnp.float64), jnp.asarray(budget, jnp.float64)
        while todo.size:
            for first in range(0, todo.size, chunk):
                part = todo[first : first + chunk]
                size = 1 << int(np.ceil(np.log2(part.size)))
                padded = np.concatenate([part, np.full(size - part.size, part[-1])])
                starts = jnp.asarray(p0[padded], jnp.float64)
                d = relaxed_increments(starts, r64, c64, iterations, horizon)
                fi, gi = certificate(starts, d, r64, c64)
                f[part], gap[part] = np.asarray(fi)[: part.size], np.asarray(gi)[: part.size]
            if horizon == steps:
                break
            todo = todo[gap[todo] > tolerance * np.maximum(f[todo], 1e-300)]
            horizon = steps
    return f, gap
