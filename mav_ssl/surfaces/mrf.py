"""Binary MRF on the region graph: energy, exact minimiser (graph cut), annealed Gibbs sampler.

Energy (Low & Manzanera 2010 eqs. 4, 6, with every edge counted once):

    E(y) = - Σ_i h_i y_i  - Σ_(i,j) w_ij y_i y_j ,      y_i ∈ {-1 (obstacle), +1 (ground)}

with the field ``h_i = π_i λ_i`` (+ the motion term, see ``pipeline``) and ``w_ij = β ω_ij ≥ 0``.
The paper's double sum over ``j ∈ N(i)`` counts each edge twice; that factor 2 is absorbed in β.

Exact minimiser. With ``x_i = (1 + y_i)/2``, ``-w y_i y_j = -w + 2w [x_i ≠ x_j]`` is a Potts term,
submodular for w ≥ 0, so one s-t minimum cut gives the global minimum (Greig, Porteous & Seheult
1989). The cut is computed by scipy's Dinic max-flow, which needs int32 capacities: capacities are
scaled and rounded *down*, so the integer flow is a feasible flow for the true (float) capacities;
the remaining flow is then pushed along augmenting paths in the float residual graph until none is
left. The source side of the final residual graph is therefore a minimum cut of the float problem
(to the precision of float64), not of a rounded one.

Gibbs sampler (the paper's optimiser): sites are updated from their exact conditionals
``P(y_i = +1 | rest) = 1 / (1 + exp(-2 f_i / T))``, ``f_i = h_i + Σ_j w_ij y_j``; sites of one
colour of a greedy graph colouring are conditionally independent, so each colour is sampled at
once (a chromatic Gibbs sweep, vectorised). T is lowered geometrically (annealing); the lowest-energy
labelling visited is returned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

__all__ = ["MRFProblem", "energy", "solve_graphcut", "gibbs_anneal", "greedy_colouring", "local_field"]

_INT32_BUDGET = 2**30  # total of all scaled capacities stays below this: no int32 overflow in the flow


@dataclass(frozen=True, eq=False)
class MRFProblem:
    """A binary pairwise MRF ``E(y) = -Σ h_i y_i - Σ_e w_e y_i y_j``.

    Attributes
    ----------
    field : (n,) float64, h_i.
    edges : (m, 2) int, node pairs (each unordered pair once).
    weights : (m,) float64, w_e >= 0.
    """

    field: np.ndarray
    edges: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        h = np.asarray(self.field, dtype=np.float64).reshape(-1)
        e = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != e.shape[0]:
            raise ValueError(f"{e.shape[0]} edges but {w.shape[0]} weights")
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(w))):
            raise ValueError("field and weights must be finite")
        if np.any(w < 0):
            raise ValueError(f"weights must be >= 0 (submodular), min is {w.min()}")
        if e.size and (e.min() < 0 or e.max() >= h.size or np.any(e[:, 0] == e[:, 1])):
            raise ValueError("edges must join two distinct nodes in 0..n-1")
        object.__setattr__(self, "field", h)
        object.__setattr__(self, "edges", e)
        object.__setattr__(self, "weights", w)

    @property
    def n(self) -> int:
        return self.field.size

    def adjacency(self) -> sp.csr_array:
        """Symmetric (n, n) CSR matrix of the weights."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        w = self.weights
        return sp.csr_array((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(self.n, self.n))


def energy(problem: MRFProblem, y: np.ndarray) -> np.ndarray | float:
    """E(y) of one labelling (n,) or a batch (k, n) of labellings in {-1, +1}."""
    Y = np.asarray(y, dtype=np.float64)
    i, j = problem.edges[:, 0], problem.edges[:, 1]
    E = -(Y @ problem.field) - (Y[..., i] * Y[..., j]) @ problem.weights
    return float(E) if np.ndim(E) == 0 else E


def local_field(problem: MRFProblem, y: np.ndarray, A: sp.csr_array | None = None) -> np.ndarray:
    """(n,) f_i = h_i + Σ_j w_ij y_j; ``E`` falls by 2|f_i| when y_i takes sign(f_i) (others fixed)."""
    A = problem.adjacency() if A is None else A
    return problem.field + A @ np.asarray(y, dtype=np.float64)


def solve_graphcut(problem: MRFProblem) -> np.ndarray:
    """Global minimiser of the energy, (n,) int8 in {-1, +1}, by one s-t minimum cut.

    Ties (nodes with zero field and no preference) go to -1 (obstacle), the side the residual
    reachability leaves them on.
    """
    n = problem.n
    if n == 0:
        return np.zeros(0, np.int8)
    h = problem.field
    # node costs after removing constants: y=+1 (source side) costs 2·max(-h, 0), y=-1 costs 2·max(h, 0)
    cost_minus = 2.0 * np.maximum(h, 0.0)  # s→i, cut when i ends on the sink side (y = -1)
    cost_plus = 2.0 * np.maximum(-h, 0.0)  # i→t, cut when i ends on the source side (y = +1)
    s, t = n, n + 1
    ei, ej = problem.edges[:, 0], problem.edges[:, 1]
    pw = 2.0 * problem.weights  # [x_i != x_j] costs 2w, both directions
    nodes = np.arange(n)
    src = np.concatenate([np.full(n, s), nodes, ei, ej])
    dst = np.concatenate([nodes, np.full(n, t), ej, ei])
    cap = np.concatenate([cost_minus, cost_plus, pw, pw])
    nz = cap > 0
    if not nz.any():
        return -np.ones(n, np.int8)
    src, dst, cap = src[nz], dst[nz], cap[nz]
    N = n + 2
    # one CSR pattern holding every arc and its reverse (capacity 0 if absent), duplicates summed:
    # scipy's max-flow then returns the flow on exactly this pattern, and all the stages below
    # work on its data array
    key = np.concatenate([src * N + dst, dst * N + src])
    uniq, inv = np.unique(key, return_inverse=True)
    caps = np.bincount(inv, weights=np.concatenate([cap, np.zeros_like(cap)]), minlength=uniq.size)
    rows = uniq // N
    indices = (uniq % N).astype(np.int32)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=N))]).astype(np.int32)
    _, on_source = _augment_to_float_maxflow(caps, indices, indptr, N, s, t)
    return np.where(on_source[:n], 1, -1).astype(np.int8)


def _reachable(r: np.ndarray, indices: np.ndarray, indptr: np.ndarray, N: int, s: int) -> np.ndarray:
    """(N,) bool, nodes reachable from ``s`` over the arcs with ``r > 0`` (r on the CSR pattern)."""
    # copies: eliminate_zeros works in place on the arrays the matrix was built from
    G = sp.csr_array(((r > 0).astype(np.int8), indices.copy(), indptr.copy()), shape=(N, N))
    G.eliminate_zeros()
    out = np.zeros(N, bool)
    out[breadth_first_order(G, s, directed=True, return_predecessors=False)] = True
    return out


def _flow_on_pattern(F: sp.csr_array, indices: np.ndarray, indptr: np.ndarray, N: int) -> np.ndarray:
    """(nnz,) the flow matrix's values on the given CSR pattern."""
    if np.array_equal(F.indptr, indptr) and np.array_equal(F.indices, indices):
        return np.asarray(F.data, dtype=np.float64)
    rows = np.repeat(np.arange(N), np.diff(indptr))
    key = rows.astype(np.int64) * N + indices
    Fc = F.tocoo()
    fkey = Fc.row.astype(np.int64) * N + Fc.col
    out = np.zeros(key.size)
    pos = np.searchsorted(key, fkey)
    ok = (pos < key.size) & (key[np.minimum(pos, key.size - 1)] == fkey)
    out[pos[ok]] = Fc.data[ok]
    return out


def _augment_to_float_maxflow(caps: np.ndarray, indices: np.ndarray, indptr: np.ndarray, N: int, s: int, t: int,
                              max_stages: int = 12):
    """Maximum s-t flow of float capacities by int32 max-flow stages; returns (residuals, source side).

    ``caps`` (nnz,) float64 are the arc capacities on a CSR pattern that holds every arc's reverse.
    Each stage scales the current residual capacities into int32 (rounded down, so the integer
    flow is feasible for the float capacities) and subtracts the resulting flow. The max flow still
    missing after a stage is below ``b = nnz / scale`` (each arc of a minimum cut lost < 1/scale
    to the rounding), and residual capacities above b can be capped at b for the next stage
    without changing the remaining max flow (a cut through a capped arc is no smaller than b).
    A minimum cut of the residual network has capacity <= b, so none of its arcs has residual
    > b: S = the nodes reachable from s over arcs with residual > b excludes t, and the arcs
    leaving S have residual <= b each. Their total is the excess of cut S over the minimum (and
    another bound on the missing flow); when it is below 1e-13 of the total capacity, S is
    returned as the source side of the minimum cut.
    """
    R = np.asarray(caps, dtype=np.float64).copy()
    total = float(R.sum())
    stop = 1e-13 * max(total, 1e-300)
    bound = total
    row = np.repeat(np.arange(N), np.diff(indptr))
    for _ in range(max_stages):
        c = np.minimum(R, bound)
        scale = _INT32_BUDGET / max(c.sum(), 1e-300)
        icap = np.floor(c * scale).astype(np.int32)
        res = maximum_flow(sp.csr_array((icap, indices, indptr), shape=(N, N)), s, t, method="dinic")
        if res.flow_value > 0:
            R -= _flow_on_pattern(res.flow, indices, indptr, N) / scale  # forward arcs lose it, reverse gain
            np.maximum(R, 0.0, out=R)
        bound = R.size / scale
        S = _reachable(R - bound, indices, indptr, N, s)
        excess = float(R[S[row] & ~S[indices]].sum())
        bound = min(bound, excess)
        if excess <= stop:
            return R, S
    raise RuntimeError(f"max-flow did not converge in {max_stages} stages (cut excess {excess:g} of {total:g})")  # pragma: no cover


def greedy_colouring(n: int, edges: np.ndarray) -> np.ndarray:
    """(n,) int colour per node such that adjacent nodes differ (largest-degree-first greedy)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    nbrs = [[] for _ in range(n)]
    for a, b in e:
        nbrs[a].append(b)
        nbrs[b].append(a)
    colour = -np.ones(n, np.int64)
    for v in sorted(range(n), key=lambda k: -len(nbrs[k])):
        used = {colour[u] for u in nbrs[v] if colour[u] >= 0}
        c = 0
        while c in used:
            c += 1
        colour[v] = c
    return colour


def gibbs_anneal(
    problem: MRFProblem,
    y0: np.ndarray,
    rng=None,
    n_sweeps: int = 60,
    t_start: float = 2.0,
    t_end: float = 0.02,
) -> tuple[np.ndarray, float]:
    """Annealed chromatic Gibbs sampler; returns (lowest-energy labelling seen (n,) int8, its energy).

    Parameters
    ----------
    problem : the MRF.
    y0 : (n,) initial labelling in {-1, +1} (the paper starts from the world model's λ).
    rng : seed or Generator.
    n_sweeps : sweeps over all sites; the temperature falls geometrically from t_start to t_end.
    t_start, t_end : temperatures, in the units of the energy.
    """
    if n_sweeps < 1 or not (t_start > 0 and t_end > 0):
        raise ValueError(f"need n_sweeps >= 1 and positive temperatures, got {n_sweeps}, {t_start}, {t_end}")
    rng = np.random.default_rng(rng)
    y = np.where(np.asarray(y0) > 0, 1.0, -1.0)
    if y.size != problem.n:
        raise ValueError(f"y0 has {y.size} sites, the problem {problem.n}")
    A = problem.adjacency()
    colour = greedy_colouring(problem.n, problem.edges)
    classes = [np.flatnonzero(colour == c) for c in range(int(colour.max()) + 1)] if problem.n else []
    # each colour's rows of the adjacency and field, sliced once (slicing a sparse matrix is slow)
    classes = [(idx, A[idx], problem.field[idx]) for idx in classes]
    best = y.copy()
    best_e = energy(problem, y)
    temps = t_start * (t_end / t_start) ** (np.arange(n_sweeps) / max(n_sweeps - 1, 1))
    for T in temps:
        for idx, A_idx, h_idx in classes:
            f = h_idx + A_idx @ y
            p_plus = 0.5 * (1.0 + np.tanh(f / T))  # = 1 / (1 + exp(-2f/T)), overflow-free
            y[idx] = np.where(rng.random(idx.size) < p_plus, 1.0, -1.0)
        e = energy(problem, y)
        if e < best_e:
            best_e, best = e, y.copy()
    return best.astype(np.int8), float(best_e)
