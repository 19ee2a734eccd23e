import itertools

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from momarl.coordinator_free.graph import (
    GRAPH_KINDS,
    Graph,
    build_graph,
    complete,
    diameter,
    eccentricity,
    from_edges,
    grid,
    hop_distances,
    khop,
    khop_all,
    line,
    metropolis_matrix,
    metropolis_row,
    metropolis_weights,
    padded_neighbours,
    parse_edge_list,
    random_geometric,
    ring,
)

EDGE_TEXT = """# a small tree plus a cycle
0 1
1 2   # inline comment

2 0
2 3
3 4
4 5
3 6
"""


def all_graph_options() -> list[Graph]:
    gs = []
    for n in (1, 2, 3, 4, 7, 10):
        gs += [ring(n), line(n), grid(n), complete(n)]
    gs += [grid(12, cols=3), grid(12, cols=12), grid(12, cols=1), grid(10, cols=4)]
    gs += [random_geometric(30, 0.35, seed=s) for s in range(3)]
    gs += [random_geometric(200, 0.18, seed=1)]
    gs += [from_edges(7, parse_edge_list(EDGE_TEXT))]
    gs += [build_graph(k, 9, radius=0.7, seed=2, edges=[(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7),
                                                      (7, 8)]) for k in GRAPH_KINDS]
    return gs


def dist_matrix(g: Graph) -> np.ndarray:
    a = np.zeros((g.n, g.n))
    for i, j in g.edges:
        a[i, j] = a[j, i] = 1
    return shortest_path(csr_matrix(a), unweighted=True, directed=False)


# ------------------------------------------------------------------------------------------ builders


def test_ring():
    assert ring(1).edges == ()
    assert ring(2).edges == ((0, 1),)
    assert ring(3).edges == ((0, 1), (0, 2), (1, 2))
    g = ring(10)
    assert len(g.edges) == 10
    assert g.neighbours(0) == (1, 9)
    assert g.neighbours(5) == (4, 6)
    assert all(g.degree(i) == 2 for i in range(10))
    assert g.max_degree == 2 and g.is_connected()


def test_line():
    g = line(5)
    assert g.edges == ((0, 1), (1, 2), (2, 3), (3, 4))
    assert g.neighbours(0) == (1,) and g.neighbours(2) == (1, 3)
    assert line(1).edges == () and line(1).is_connected()


def test_grid():
    g = grid(6, cols=3)  # 0 1 2 / 3 4 5
    assert g.edges == ((0, 1), (0, 3), (1, 2), (1, 4), (2, 5), (3, 4), (4, 5))
    g = grid(9)  # 3 x 3
    assert g.neighbours(4) == (1, 3, 5, 7) and g.degree(0) == 2
    g = grid(7)  # cols = 3: 0 1 2 / 3 4 5 / 6 (partial last row, row-major)
    assert g.edges == ((0, 1), (0, 3), (1, 2), (1, 4), (2, 5), (3, 4), (3, 6), (4, 5))
    assert g.is_connected()
    for n in range(1, 40):
        assert grid(n).is_connected()
    assert grid(5, cols=1).edges == line(5).edges
    assert grid(5, cols=5).edges == line(5).edges
    with pytest.raises(ValueError, match="cols"):
        grid(5, cols=6)
    with pytest.raises(ValueError, match="cols"):
        grid(5, cols=0)


def test_complete():
    g = complete(5)
    assert len(g.edges) == 10 and g.max_degree == 4
    assert g.neighbours(2) == (0, 1, 3, 4)
    assert complete(1).edges == ()


def test_random_geometric_matches_definition():
    n, r, seed = 60, 0.3, 4
    g = random_geometric(n, r, seed)
    pts = np.random.default_rng(seed).random((n, 2))
    d = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    expected = {(i, j) for i in range(n) for j in range(i + 1, n) if d[i, j] <= r}
    assert set(g.edges) == expected
    assert g.is_connected()
    assert random_geometric(n, r, seed) == g  # deterministic in the seed


def test_random_geometric_disconnected_raises():
    with pytest.raises(ValueError, match="not connected"):
        random_geometric(50, 0.01, seed=0)
    with pytest.raises(ValueError, match="radius"):
        random_geometric(5, -1.0, seed=0)


def test_random_geometric_large_is_fast():
    g = random_geometric(3000, 0.05, seed=0)
    assert g.n == 3000 and g.is_connected()
    nb = g.neighbours(17)
    assert nb == tuple(sorted(nb)) and 17 not in nb


def test_from_edges_normalizes():
    g = from_edges(4, [(3, 1), (1, 3), (0, 1), [2, 0]])
    assert g.edges == ((0, 1), (0, 2), (1, 3))
    assert g == Graph(4, ((0, 1), (0, 2), (1, 3)))
    assert g.neighbours(1) == (0, 3) and g.degree(3) == 1
    assert g.is_connected()
    assert Graph(3, ((0, 1),)).is_connected() is False


def test_build_graph_dispatch():
    assert build_graph("ring", 5) == ring(5)
    assert build_graph("line", 5) == line(5)
    assert build_graph("grid", 6) == grid(6)
    assert build_graph("grid", 6, cols=2) == grid(6, cols=2)
    assert build_graph("complete", 5) == complete(5)
    assert build_graph("random_geometric", 20, radius=0.5, seed=3) == random_geometric(20, 0.5, 3)
    assert build_graph("edges", 3, edges=[(0, 1), (1, 2)]) == line(3)
    with pytest.raises(ValueError, match="valid kinds: ring, line, grid, complete, random_geometric, edges"):
        build_graph("star", 5)
    with pytest.raises(ValueError, match="radius"):
        build_graph("random_geometric", 5)
    with pytest.raises(ValueError, match="edges"):
        build_graph("edges", 5)


def test_bad_graph_input():
    with pytest.raises(ValueError, match="self loop"):
        Graph(3, ((1, 1),))
    with pytest.raises(ValueError, match="outside"):
        Graph(3, ((0, 3),))
    with pytest.raises(ValueError, match="outside"):
        Graph(3, ((-1, 0),))
    with pytest.raises(ValueError, match=">= 1"):
        Graph(0, ())
    with pytest.raises(ValueError, match="integer"):
        Graph(3, ((0.0, 1),))
    with pytest.raises(ValueError, match="pair"):
        Graph(3, ((0, 1, 2),))
    with pytest.raises(ValueError, match=">= 1"):
        ring(0)
    with pytest.raises(ValueError, match="integer"):
        line(2.5)


def test_parse_edge_list():
    assert parse_edge_list(EDGE_TEXT) == [(0, 1), (1, 2), (2, 0), (2, 3), (3, 4), (4, 5), (3, 6)]
    assert parse_edge_list("") == []
    with pytest.raises(ValueError, match="line 3"):
        parse_edge_list("0 1\n# c\n1 2 3\n")
    with pytest.raises(ValueError, match="line 2"):
        parse_edge_list("0 1\n1 x\n")
    with pytest.raises(ValueError, match="line 1"):
        parse_edge_list("-1 2")
    with pytest.raises(ValueError, match="line 1"):
        parse_edge_list("7\n")


# ------------------------------------------------------------------------------------ neighbourhoods


@pytest.mark.parametrize("kappa", [0, 1, 2, 3])
def test_khop_against_shortest_path(kappa):
    graphs = [ring(9), line(6), grid(12, cols=4), complete(5), random_geometric(40, 0.3, 1),
              from_edges(7, parse_edge_list(EDGE_TEXT)), Graph(5, ((0, 1), (3, 4)))]
    for g in graphs:
        d = dist_matrix(g)
        ks = khop_all(g, kappa)
        for i in range(g.n):
            expected = tuple(int(j) for j in np.nonzero(d[i] <= kappa)[0])
            assert khop(g, i, kappa) == expected == ks[i]
            assert i in expected
            hd = hop_distances(g, i, kappa)
            assert hd == {j: int(d[i, j]) for j in expected}


def test_khop_basics():
    g = ring(10)
    assert khop(g, 0, 0) == (0,)
    assert khop(g, 0, 1) == (0, 1, 9)
    assert khop(g, 0, 2) == (0, 1, 2, 8, 9)
    assert khop(g, 3, 100) == tuple(range(10))
    assert hop_distances(g, 0, None)[5] == 5
    with pytest.raises(ValueError):
        khop(g, 0, -1)
    with pytest.raises(ValueError):
        khop(g, 10, 1)


def test_eccentricity_and_diameter_against_shortest_path():
    graphs = [ring(9), ring(4), line(6), grid(12, cols=4), complete(5), random_geometric(40, 0.3, 1),
              from_edges(7, parse_edge_list(EDGE_TEXT))]
    for g in graphs:
        d = dist_matrix(g)
        ecc = [eccentricity(g, i) for i in range(g.n)]
        assert ecc == [int(d[i].max()) for i in range(g.n)]
        assert diameter(g) == int(d.max())
        for i in range(g.n):  # the smallest kappa whose neighbourhood is every agent
            assert len(khop(g, i, ecc[i])) == g.n
            assert len(khop(g, i, ecc[i] - 1)) < g.n
    assert (diameter(line(4)), diameter(ring(4)), diameter(ring(10)), diameter(line(1))) == (3, 2, 5, 0)


def test_neighbours_fast_on_large_graph():
    g = ring(10000)
    assert g.neighbours(0) == (1, 9999) and g.degree(5000) == 2
    assert len(khop(g, 0, 3)) == 7


# ------------------------------------------------------------------------------------- Metropolis


def test_metropolis_hand_example():
    g = line(3)  # degrees 1, 2, 1
    w = metropolis_matrix(g)
    expected = np.array([[2 / 3, 1 / 3, 0], [1 / 3, 1 / 3, 1 / 3], [0, 1 / 3, 2 / 3]])
    np.testing.assert_allclose(w, expected, atol=1e-15)
    assert metropolis_row(g, 1) == pytest.approx({0: 1 / 3, 1: 1 / 3, 2: 1 / 3})
    assert list(metropolis_row(g, 0)) == [0, 1]
    assert metropolis_row(ring(1), 0) == {0: 1.0}
    assert metropolis_weights is metropolis_matrix


@pytest.mark.parametrize("g", all_graph_options(), ids=lambda g: f"n{g.n}e{len(g.edges)}")
def test_metropolis_symmetric_doubly_stochastic(g):
    w = metropolis_matrix(g)
    assert w.shape == (g.n, g.n)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w, w.T, atol=0)
    np.testing.assert_allclose(w.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # Support is exactly the graph plus the diagonal (off-diagonal weights are strictly positive).
    adj = np.zeros((g.n, g.n), dtype=bool)
    for i, j in g.edges:
        adj[i, j] = adj[j, i] = True
    off = ~np.eye(g.n, dtype=bool)
    assert np.array_equal(w[off] > 0, adj[off])
    for i, j in itertools.islice(g.edges, 20):
        assert w[i, j] == 1.0 / (1 + max(g.degree(i), g.degree(j)))


def test_padded_neighbours():
    g = from_edges(4, [(0, 1), (0, 2), (0, 3)])
    p = padded_neighbours(g)
    assert p.dtype == np.int64
    np.testing.assert_array_equal(p, [[1, 2, 3], [0, -1, -1], [0, -1, -1], [0, -1, -1]])
    p1 = padded_neighbours(ring(1))
    assert p1.shape == (1, 1) and p1[0, 0] == -1
