"""Communication graphs over agents, kappa-hop neighbourhoods and Metropolis weights (16).

Pure numpy + stdlib. Agents are 0..n-1; graphs are undirected without self loops.
Edge-list *files* are read elsewhere (no I/O here); `parse_edge_list` parses their text.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

GRAPH_KINDS = ("ring", "line", "grid", "complete", "random_geometric", "edges")


def _as_int(x, what: str) -> int:
    # Accept numpy integers too, but never floats or bools (a float node id is almost surely a bug).
    if isinstance(x, bool) or not isinstance(x, int | np.integer):
        raise ValueError(f"{what} must be an integer, got {x!r} ({type(x).__name__})")
    return int(x)


@dataclass(frozen=True)
class Graph:
    """Undirected simple graph on nodes 0..n-1.

    `edges` is normalized on construction to sorted unique pairs (i, j) with i < j; duplicates
    (in either orientation) are merged, self loops and out-of-range nodes raise ValueError.
    """

    n: int
    edges: tuple[tuple[int, int], ...] = ()
    _adj: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        n = _as_int(self.n, "Graph.n")
        if n < 1:
            raise ValueError(f"Graph.n must be >= 1, got {n}")
        norm = set()
        for k, e in enumerate(self.edges):
            try:
                a, b = e
            except (TypeError, ValueError):
                raise ValueError(f"edge #{k} must be a pair (i, j), got {e!r}") from None
            a = _as_int(a, f"edge #{k} endpoint")
            b = _as_int(b, f"edge #{k} endpoint")
            if not (0 <= a < n and 0 <= b < n):
                raise ValueError(f"edge #{k} ({a}, {b}) has a node outside 0..{n - 1}")
            if a == b:
                raise ValueError(f"edge #{k} ({a}, {b}) is a self loop; self loops are not allowed")
            norm.add((a, b) if a < b else (b, a))
        edges = tuple(sorted(norm))
        nbrs: list[list[int]] = [[] for _ in range(n)]
        for a, b in edges:
            nbrs[a].append(b)
            nbrs[b].append(a)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "_adj", tuple(tuple(sorted(x)) for x in nbrs))

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Sorted 1-hop neighbours of i (i excluded)."""
        return self._adj[i]

    def degree(self, i: int) -> int:
        return len(self._adj[i])

    @property
    def max_degree(self) -> int:
        return max((len(a) for a in self._adj), default=0)

    def is_connected(self) -> bool:
        return len(hop_distances(self, 0, None)) == self.n


# ----------------------------------------------------------------------------------------- builders


def _check_n(n, what: str) -> int:
    n = _as_int(n, f"{what}: n")
    if n < 1:
        raise ValueError(f"{what}: n must be >= 1, got {n}")
    return n


def ring(n: int) -> Graph:
    """Cycle i ~ i+1 mod n. n=1: no edges; n=2: the single edge (0, 1)."""
    n = _check_n(n, "ring")
    if n == 1:
        return Graph(1, ())
    return Graph(n, tuple((i, (i + 1) % n) for i in range(n)))


def line(n: int) -> Graph:
    """Path 0 - 1 - ... - n-1."""
    n = _check_n(n, "line")
    return Graph(n, tuple((i, i + 1) for i in range(n - 1)))


def grid(n: int, cols: int | None = None) -> Graph:
    """4-neighbour grid with `cols` columns, filled row-major; the last row may be partial.

    Node k sits at (row, col) = divmod(k, cols). When cols is None, cols = ceil(sqrt(n)) (near
    square). Row-major filling keeps every n valid and the grid always connected.
    """
    n = _check_n(n, "grid")
    if cols is None:
        cols = math.isqrt(n - 1) + 1 if n > 1 else 1
    cols = _as_int(cols, "grid: cols")
    if not 1 <= cols <= n:
        raise ValueError(f"grid: cols must be in 1..n={n}, got {cols}")
    edges = []
    for k in range(n):
        r, c = divmod(k, cols)
        if c + 1 < cols and k + 1 < n:
            edges.append((k, k + 1))
        if k + cols < n:
            edges.append((k, k + cols))
    return Graph(n, tuple(edges))


def complete(n: int) -> Graph:
    n = _check_n(n, "complete")
    return Graph(n, tuple((i, j) for i in range(n) for j in range(i + 1, n)))


def random_geometric(n: int, radius: float, seed: int = 0) -> Graph:
    """Points uniform in [0,1)^2 from np.random.default_rng(seed).random((n, 2)); edge iff dist <= radius.

    Raises ValueError if the result is not connected (use a larger radius or another seed).
    """
    n = _check_n(n, "random_geometric")
    if radius is None or not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"random_geometric: radius must be a finite number > 0, got {radius!r}")
    pts = np.random.default_rng(seed).random((n, 2))
    # Sweep over points sorted by x: only pairs with |dx| <= radius can be edges, so n = 10000 never
    # materializes an n x n distance matrix. The slack on the window is harmless: the exact distance
    # test below decides.
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    hi = np.searchsorted(xs, xs + radius * (1 + 1e-9) + 1e-12, side="right")
    counts = np.maximum(hi - np.arange(n) - 1, 0)
    edges: list[tuple[int, int]] = []
    budget = 4_000_000
    a = 0
    while a < n:
        # Largest block [a, b) whose candidate pairs fit in the budget (at least one row).
        csum = np.cumsum(counts[a:])
        b = a + max(1, int(np.searchsorted(csum, budget, side="right")))
        cnt = counts[a:b]
        tot = int(cnt.sum())
        if tot:
            ii = np.repeat(np.arange(a, b), cnt)
            starts = np.repeat(np.cumsum(cnt) - cnt, cnt)
            jj = ii + 1 + (np.arange(tot) - starts)
            pi, pj = order[ii], order[jj]
            dx = pts[pi, 0] - pts[pj, 0]
            dy = pts[pi, 1] - pts[pj, 1]
            ok = np.sqrt(dx * dx + dy * dy) <= radius
            edges.extend(zip(pi[ok].tolist(), pj[ok].tolist(), strict=True))
        a = b
    g = Graph(n, tuple(edges))
    if not g.is_connected():
        n_reached = len(hop_distances(g, 0, None))
        raise ValueError(
            f"random_geometric(n={n}, radius={radius}, seed={seed}) is not connected "
            f"(node 0 reaches {n_reached} of {n} nodes); increase radius "
            f"(~sqrt(log(n)/(pi*n)) = {math.sqrt(math.log(max(n, 2)) / (math.pi * n)):.3f} is the "
            f"connectivity threshold) or try another seed"
        )
    return g


def from_edges(n: int, edges: Iterable[tuple[int, int]]) -> Graph:
    """Graph from any iterable of pairs (either orientation, duplicates merged)."""
    n = _check_n(n, "from_edges")
    if edges is None:
        raise ValueError("from_edges: edges must be an iterable of pairs, got None")
    return Graph(n, tuple(edges))


def build_graph(
    kind: str,
    n: int,
    *,
    radius: float | None = None,
    seed: int = 0,
    edges: Iterable[tuple[int, int]] | None = None,
    cols: int | None = None,
) -> Graph:
    """Build a graph of `kind` (one of GRAPH_KINDS).

    `radius`/`seed` are for random_geometric, `edges` for "edges", `cols` for grid.
    """
    if kind == "ring":
        return ring(n)
    if kind == "line":
        return line(n)
    if kind == "grid":
        return grid(n, cols)
    if kind == "complete":
        return complete(n)
    if kind == "random_geometric":
        if radius is None:
            raise ValueError("build_graph('random_geometric', ...) needs radius=")
        return random_geometric(n, radius, seed)
    if kind == "edges":
        if edges is None:
            raise ValueError("build_graph('edges', ...) needs edges=")
        return from_edges(n, edges)
    raise ValueError(f"unknown graph kind {kind!r}; valid kinds: {', '.join(GRAPH_KINDS)}")


def parse_edge_list(text: str) -> list[tuple[int, int]]:
    """Parse lines "i j" (whitespace separated non-negative ints); '#' starts a comment; blanks skipped."""
    out = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        parts = body.split()
        if len(parts) != 2:
            raise ValueError(f"edge list line {lineno}: expected 'i j', got {raw.strip()!r}")
        try:
            a, b = int(parts[0]), int(parts[1])
        except ValueError:
            msg = f"edge list line {lineno}: node ids must be integers, got {raw.strip()!r}"
            raise ValueError(msg) from None
        if a < 0 or b < 0:
            raise ValueError(f"edge list line {lineno}: node ids must be >= 0, got {raw.strip()!r}")
        out.append((a, b))
    return out


# ------------------------------------------------------------------------------------ neighbourhoods


def hop_distances(graph: Graph, i: int, max_hops: int | None) -> dict[int, int]:
    """BFS hop distance from i to every node within max_hops (None: unlimited); includes i -> 0."""
    i = _as_int(i, "node")
    if not 0 <= i < graph.n:
        raise ValueError(f"node {i} outside 0..{graph.n - 1}")
    if max_hops is not None and max_hops < 0:
        raise ValueError(f"max_hops must be >= 0 or None, got {max_hops}")
    dist = {i: 0}
    q = deque([i])
    while q:
        u = q.popleft()
        du = dist[u]
        if max_hops is not None and du >= max_hops:
            continue
        for v in graph.neighbours(u):
            if v not in dist:
                dist[v] = du + 1
                q.append(v)
    return dist


def khop(graph: Graph, i: int, kappa: int) -> tuple[int, ...]:
    """N_i^kappa INCLUDING i, sorted. kappa = 0 gives (i,)."""
    kappa = _as_int(kappa, "kappa")
    if kappa < 0:
        raise ValueError(f"kappa must be >= 0, got {kappa}")
    return tuple(sorted(hop_distances(graph, i, kappa)))


def khop_all(graph: Graph, kappa: int) -> list[tuple[int, ...]]:
    return [khop(graph, i, kappa) for i in range(graph.n)]


def eccentricity(graph: Graph, i: int) -> int:
    """Largest hop distance from i to a node it can reach: the smallest kappa with N_i^kappa = i's component."""
    return max(hop_distances(graph, i, None).values())


def diameter(graph: Graph) -> int:
    """Largest eccentricity (of a connected graph: the smallest kappa with N_i^kappa = every agent, for every i)."""
    return max(eccentricity(graph, i) for i in range(graph.n))


# -------------------------------------------------------------------------------- Metropolis weights


def metropolis_row(graph: Graph, i: int) -> dict[int, float]:
    """Row i of W in (16): w_ij = 1/(1+max(|N_i|,|N_j|)) for neighbours j, w_ii = 1 - sum of those.

    Keys: i and its neighbours (ascending). This is the only implementation of the formula.
    """
    di = graph.degree(i)
    row = {j: 1.0 / (1.0 + max(di, graph.degree(j))) for j in graph.neighbours(i)}
    # fsum: exact-rounded sum, so w_ii does not depend on summation order.
    row[i] = 1.0 - math.fsum(row.values())
    return dict(sorted(row.items()))


def metropolis_matrix(graph: Graph) -> np.ndarray:
    """Dense (n, n) W of (16), assembled from metropolis_row (symmetric, doubly stochastic)."""
    w = np.zeros((graph.n, graph.n))
    for i in range(graph.n):
        for j, v in metropolis_row(graph, i).items():
            w[i, j] = v
    return w


# Name used in docs/DESIGN.md.
metropolis_weights = metropolis_matrix


def padded_neighbours(graph: Graph) -> np.ndarray:
    """(n, max(1, max_degree)) int64 array of neighbours per row, padded with -1 (for vectorized code)."""
    out = np.full((graph.n, max(1, graph.max_degree)), -1, dtype=np.int64)
    for i in range(graph.n):
        nb = graph.neighbours(i)
        out[i, : len(nb)] = nb
    return out
