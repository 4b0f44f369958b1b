"""Geodesic distances and paths inside a robot's known free space.

The paper (Sec. III-A, "Power Cell Optimization") replaces the Euclidean norm
of the power diagram by the geodesic distance ``d_E(a, b)``: the length of the
shortest path from ``a`` to ``b`` that stays inside the known free space
``E_known``, computed on the grid with Dijkstra's algorithm.

The grid model used here:

- Nodes are the cells whose state is ``FREE`` (``UNKNOWN`` and ``OCCUPIED`` are
  both impassable), ordered by flat index ``iy * nx + ix``.
- Each node links to its 8 neighbours. An axial edge is ``resolution_m`` long,
  a diagonal edge ``resolution_m * sqrt(2)``. A diagonal edge exists only when
  both axial cells it cuts past are free too, so no path cuts a corner of a
  wall or of unknown space: the straight segment between the centres of two
  adjacent nodes (or from any point of one node's cell to the other node's
  centre) lies in free cells.
- The distance between two points is the graph distance between the centres
  of the cells they are snapped to (see :meth:`FreeSpaceGraph.snap`); the
  offset between a point and its cell's centre is *not* added.

All lengths are in metres (names end in ``_m``). Everything is pure: no I/O,
no global state; a graph is immutable once built and is cheap enough to
rebuild every step as the known map grows (under 1 ms on 100 x 100).
A :class:`GraphCache` lets the robots of one process that know the same
free cells share one graph and its distance fields (a memo: what a robot
computes never depends on it).
"""

from __future__ import annotations

import hashlib
import math
import weakref
import zlib
from collections import OrderedDict

import numpy as np
from scipy.sparse import csr_array
from scipy.sparse.csgraph import dijkstra

from protocol.errors import ConfigError
from protocol.grid import FREE, GridGeometry

# (dy, dx) of the 8 neighbours, in increasing flat-offset order so that each
# CSR row comes out with sorted column indices.
_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))

#: The code of a node without a predecessor in a compact tree (the source, and unreachable nodes);
#: codes 0-7 name the neighbour of :data:`_OFFSETS` the node's predecessor lies toward.
NO_PREDECESSOR = 8


class FreeSpaceGraph:
    """The 8-neighbour, no-corner-cutting graph over the known free cells (of a window of the grid).

    With a ``window`` only the free cells inside it are nodes: the graph is
    the one over the whole grid restricted to the window. Where a search
    from a node stops within a distance ``L`` (:meth:`limited_fields`,
    :meth:`limited_tree`) and the window holds every cell whose centre is
    within ``L`` of the node's, the search is the same as on the whole grid,
    step for step: a path is no shorter than the straight line, Dijkstra
    puts no node past its limit on its heap, and the nodes keep their order,
    so distances and predecessors come out bit-identical. This is what lets a
    robot with a cell horizon build its graph over its neighbourhood, not
    over the building (:func:`window_around`).

    Attributes:
        geometry: the grid.
        window: ``(y0, y1, x0, x1)``, the cells ``[y0, y1) x [x0, x1)`` the
            nodes are taken from (the whole grid without a window).
        free: ``(ny, nx)`` bool, which cells are nodes (``states == FREE``
            inside the window); made when first asked for
            (:meth:`nodes_at` and :meth:`nodes_of_flat` look nodes up in
            the window's own table).
        flat_of_node: ``(n_nodes,)`` int64, flat cell index of each node
            (increasing).
        csr: ``(n_nodes, n_nodes)`` symmetric sparse matrix of edge lengths [m].
        node_toward: ``(n_nodes, 9)`` int32, the node a node's edge toward
            each direction of :data:`_OFFSETS` leads to, ``-1`` where there is
            no edge (column :data:`NO_PREDECESSOR` is all ``-1``): how a
            compact tree's codes are read (:meth:`adopt_tree`).
    """

    __slots__ = ("geometry", "window", "flat_of_node", "csr", "node_toward", "_padded", "_free",
                 "_centres_m", "_trees", "_limited", "_digest", "_users", "__weakref__")

    #: Most shortest-path trees kept per graph (see :meth:`trees`); ~85 KB each on 100 x 100. A graph
    #: that robots share (:class:`GraphCache`) keeps up to two per robot, if that is more.
    MAX_TREES = 64

    #: How the graph is built from the free mask (neighbours, corner rule, edge lengths); part of
    #: :attr:`digest`, so change it with any change to ``__init__`` that changes distances.
    GRAPH_FORMAT = 1

    def __init__(self, states: np.ndarray, geometry: GridGeometry, window: Window | None = None) -> None:
        states = np.asarray(states)
        if states.shape != geometry.shape:
            raise ConfigError(f"have shape {states.shape}, geometry says {geometry.shape}", "states")
        ny, nx = geometry.shape
        y0, y1, x0, x1 = self.window = _checked_window(window, geometry)
        inside = states[y0:y1, x0:x1] == FREE
        wy, wx = inside.shape
        self.geometry = geometry
        local = np.flatnonzero(inside)  # flat in the window; increasing in the grid's flat order too
        flat_of_node = local if (wy, wx) == (ny, nx) else (local // wx + y0) * nx + local % wx + x0
        n = flat_of_node.size
        flat_of_node.flags.writeable = False
        self.flat_of_node = flat_of_node

        # Node ids on the window padded by one non-free ring, so neighbours never wrap (nor leave the window);
        # everything here is the window's size, not the grid's.
        padded = np.full((wy + 2, wx + 2), -1, dtype=np.int32)
        padded[1:-1, 1:-1][inside] = np.arange(n, dtype=np.int32)  # (row-major: the order of local)
        # toward[node, d]: node id of the neighbour towards _OFFSETS[d], -1 if no edge (and for d = 8);
        # each direction's neighbours are the padded window shifted by (dy, dx), read at the nodes.
        toward = np.full((n, 9), -1, dtype=np.int32)
        for d, (dy, dx) in enumerate(_OFFSETS):
            if not (dy and dx):
                toward[:, d] = padded[1 + dy : 1 + dy + wy, 1 + dx : 1 + dx + wx][inside]
        for d, (dy, dx) in enumerate(_OFFSETS):
            if dy and dx:  # diagonal: both cut-past axial cells must be free
                cut_past = (toward[:, _OFFSETS.index((dy, 0))] >= 0) & (toward[:, _OFFSETS.index((0, dx))] >= 0)
                toward[:, d] = np.where(cut_past, padded[1 + dy : 1 + dy + wy, 1 + dx : 1 + dx + wx][inside], -1)
        # Row-major selection keeps rows grouped and columns increasing (np.compress: a fraction of the
        # time of a boolean index).
        edge = (toward >= 0).reshape(-1)
        indptr = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(edge.view(np.uint8).reshape(n, 9) @ np.ones(9, dtype=np.uint8), out=indptr[1:])
        data = np.compress(edge, np.tile(_code_lengths_m(geometry.resolution_m), n))
        self.csr = csr_array((data, np.compress(edge, toward.reshape(-1)), indptr), shape=(n, n))
        for arr in (toward, padded):
            arr.flags.writeable = False
        self.node_toward = toward
        self._padded = padded
        self._free: np.ndarray | None = None  # the whole grid's mask, made when first asked for
        self._centres_m: np.ndarray | None = None
        # source node -> (dist_m, pred); pred is None for a field adopted from a peer (see adopt_tree).
        self._trees: OrderedDict[int, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()
        self._limited: OrderedDict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._digest: int | None = None
        self._users = 1  # the robots that took it from a GraphCache

    @property
    def free(self) -> np.ndarray:
        """``(ny, nx)`` bool, read-only: which cells of the grid are nodes (``states == FREE`` inside the window)."""
        if self._free is None:
            y0, y1, x0, x1 = self.window
            free = np.zeros(self.geometry.shape, dtype=bool)
            free[y0:y1, x0:x1] = self._padded[1:-1, 1:-1] >= 0
            free.flags.writeable = False
            self._free = free
        return self._free

    def nodes_at(self, ixy: np.ndarray) -> np.ndarray:
        """``(k,)`` int64: the node of each cell ``[ix, iy]`` of ``ixy`` ``(k, 2)``, ``-1`` where the cell is no node
        (not free, outside the window or off the grid)."""
        ixy = np.asarray(ixy, dtype=np.int64).reshape(-1, 2)
        y0, y1, x0, x1 = self.window
        ix, iy = ixy[:, 0], ixy[:, 1]
        ok = (iy >= y0) & (iy < y1) & (ix >= x0) & (ix < x1)
        out = np.full(ixy.shape[0], -1, dtype=np.int64)
        out[ok] = self._padded[iy[ok] - y0 + 1, ix[ok] - x0 + 1]
        return out

    def nodes_of_flat(self, flat_cells: np.ndarray) -> np.ndarray:
        """``(k,)`` int64: the node of each flat cell index (valid ones, ``0 <= f < ny * nx``), ``-1`` where the
        cell is no node."""
        iy, ix = np.divmod(np.asarray(flat_cells, dtype=np.int64).reshape(-1), self.geometry.nx)
        return self.nodes_at(np.stack([ix, iy], axis=1))

    def box_free(self, iy0: int, iy1: int, ix0: int, ix1: int) -> bool:
        """Are all cells ``[iy0, iy1) x [ix0, ix1)`` (a non-empty box on the grid) nodes?"""
        y0, y1, x0, x1 = self.window
        if not (y0 <= iy0 and iy1 <= y1 and x0 <= ix0 and ix1 <= x1):
            return False
        return bool((self._padded[iy0 - y0 + 1 : iy1 - y0 + 1, ix0 - x0 + 1 : ix1 - x0 + 1] >= 0).all())

    def touches(self, flat_cells: np.ndarray) -> bool:
        """Does any of these flat cell indices lie in the window (where a change of state can change the graph)?"""
        iy, ix = np.divmod(np.asarray(flat_cells, dtype=np.int64), self.geometry.nx)
        y0, y1, x0, x1 = self.window
        return bool(np.any((iy >= y0) & (iy < y1) & (ix >= x0) & (ix < x1)))

    @property
    def n_nodes(self) -> int:
        return int(self.flat_of_node.size)

    @property
    def node_centres_m(self) -> np.ndarray:
        """``(n_nodes, 2)`` world coordinates [m] of the node cells' centres."""
        if self._centres_m is None:
            centres = self.geometry.cell_to_world(self.geometry.unflat(self.flat_of_node))
            centres.flags.writeable = False
            self._centres_m = centres
        return self._centres_m

    @property
    def digest(self) -> int:
        """A 63-bit fingerprint of the graph: BLAKE2b of :attr:`GRAPH_FORMAT`, the grid's shape and
        resolution, and the free mask.

        Two graphs with the same digest were built the same way from the same
        free cells at the same resolution (up to a 2**-63 chance of
        collision), so they are the same graph and Dijkstra gives them
        bit-identical trees. Robots use it to decide whether a peer's distance
        field is the one they would compute themselves (:meth:`adopt_tree`).
        """
        if self._digest is None:
            self._digest = _graph_digest(self.free, self.geometry.resolution_m)
        return self._digest

    def _compute(self, nodes: list[int]) -> None:
        dist, pred = dijkstra(self.csr, directed=True, indices=nodes, return_predecessors=True)
        for row, node in enumerate(nodes):
            d, p = dist[row].copy(), pred[row].copy()
            d.flags.writeable = False
            p.flags.writeable = False
            self._trees[node] = (d, p)

    def _trim(self, keep: int) -> None:
        while len(self._trees) > max(self.MAX_TREES, 2 * self._users, keep):
            self._trees.popitem(last=False)

    def has_field(self, node: int) -> bool:
        """Is a field from ``node`` kept (computed here or adopted)?"""
        return int(node) in self._trees

    def fields(self, sources: np.ndarray) -> np.ndarray:
        """Unlimited single-source distances ``(k, n_nodes)`` [m] from each node of ``sources`` ``(k,)``.

        ``inf`` at unreachable nodes. Kept trees and adopted fields are reused
        (see :meth:`trees`): a reused field is the very array computed before,
        here or, for an adopted one, rebuilt from a peer's tree (:meth:`adopt_tree`).
        """
        src = np.asarray(sources, dtype=np.int64).reshape(-1)
        missing = sorted({int(s) for s in src} - self._trees.keys())
        if missing:
            self._compute(missing)
        out = np.empty((src.size, self.n_nodes))
        for row, node in enumerate(src.tolist()):
            self._trees.move_to_end(node)
            out[row] = self._trees[node][0]
        self._trim(src.size)
        return out

    def limited_fields(self, sources: np.ndarray, limits_m: np.ndarray) -> np.ndarray:
        """Distances ``(k, n_nodes)`` [m] from each node of ``sources`` ``(k,)``, searched only to ``limits_m``
        ``(k,)``: exact at every node at most its limit away, ``inf`` beyond (Dijkstra stops there, so the
        cost follows the ball, not the graph). Not kept: limits change with the robots' radii.

        One search for all sources, to the largest limit, then ``inf`` past each source's own: the same
        distances (a node at most ``L`` away is reached by a path whose every node is at most ``L`` away,
        so a longer search adds only nodes past ``L``), without scipy's set-up once per source."""
        src = np.asarray(sources, dtype=np.int64).reshape(-1)
        limits = np.asarray(limits_m, dtype=float).reshape(-1)
        if src.size == 0:
            return np.empty((0, self.n_nodes))
        out = dijkstra(self.csr, directed=True, indices=src, limit=float(limits.max())).reshape(src.size, -1)
        out[out > limits[:, None]] = np.inf
        return out

    def limited_tree(self, node: int, limit_m: float) -> tuple[np.ndarray, np.ndarray]:
        """``(dist_m, pred)`` ``(n_nodes,)`` from ``node`` searched to ``limit_m`` (``inf`` and ``-9999``
        beyond it): the path tree of a robot with a cell horizon. Two per robot using the graph are kept
        (a robot that stays put reuses its own; whole-graph arrays, so no more)."""
        key = (int(node), float(limit_m))
        if key not in self._limited:
            d, p = dijkstra(self.csr, directed=True, indices=key[0], limit=key[1], return_predecessors=True)
            d.flags.writeable = False
            p.flags.writeable = False
            self._limited[key] = (d, p)
            while len(self._limited) > 2 * self._users:
                self._limited.popitem(last=False)
        self._limited.move_to_end(key)
        return self._limited[key]

    def trees(self, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unlimited single-source shortest paths from each node of ``sources`` ``(k,)``.

        Returns ``(dist_m, pred)``, both ``(k, n_nodes)``: the distance [m] of
        every node from the source (``inf`` if unreachable) and its predecessor
        on Dijkstra's shortest-path tree (``-9999`` at the source and at
        unreachable nodes, as scipy gives it). The graph is immutable, so a
        tree depends only on its source: the last :attr:`MAX_TREES` trees are
        kept and reused (a robot that stays on its cell, or a neighbour that
        does, costs no new Dijkstra). A reused tree is the very array computed
        before, so results never depend on what was cached. A source whose
        field was adopted (:meth:`adopt_tree`) has no predecessors: its tree is
        computed here.
        """
        src = np.asarray(sources, dtype=np.int64).reshape(-1)
        missing = sorted({int(s) for s in src if int(s) not in self._trees or self._trees[int(s)][1] is None})
        if missing:
            self._compute(missing)
        out_d = np.empty((src.size, self.n_nodes))
        out_p = np.empty((src.size, self.n_nodes), dtype=np.int32)
        for row, node in enumerate(src.tolist()):
            d, p = self._trees[node]
            self._trees.move_to_end(node)
            out_d[row], out_p[row] = d, p
        self._trim(src.size)
        return out_d, out_p

    def own_field(self, node: int) -> np.ndarray:
        """The read-only distance field ``(n_nodes,)`` [m] from node ``node``, computed on this graph.

        A kept tree is reused; a field adopted from a peer is not (it is
        recomputed), so what a robot sends on never rests on another robot's word.
        """
        return self._own_tree(node)[0]

    def _own_tree(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        """``(dist_m, pred)`` from ``node`` computed on this graph (kept, or computed now)."""
        node = int(node)
        if node not in self._trees or self._trees[node][1] is None:
            self._compute([node])
        self._trees.move_to_end(node)
        tree = self._trees[node]
        self._trim(1)
        return tree

    def adopt(self, node: int, dist_m: np.ndarray) -> bool:
        """Keep ``dist_m`` ``(n_nodes,)`` [m] as the distance field from ``node``, computed elsewhere.

        Meant for a field a peer computed on a graph with the same
        :attr:`digest` (it is then bit-identical to :meth:`fields`' own
        result). Checked: ``node`` is a node, the field has one finite-or-inf
        value ``>= 0`` per node (NaN rejected) and is 0 at ``node``. Returns
        False (and keeps nothing) when a check fails; True when the field is
        kept or that node's field already was.
        """
        node = int(node)
        if not 0 <= node < self.n_nodes:
            return False
        d = np.asarray(dist_m)
        if d.dtype != np.float64 or d.shape != (self.n_nodes,) or d[node] != 0.0 or not bool(np.all(d >= 0.0)):
            return False
        if node in self._trees:
            return True
        if d.flags.writeable:
            d = d.copy()
            d.flags.writeable = False
        self._trees[node] = (d, None)  # the newest entry: it is about to be used
        self._trim(1)
        return True

    def tree_code(self, node: int) -> bytes:
        """The shortest-path tree from ``node``, compact: what a peer needs to rebuild the exact field.

        One code per node (:data:`NO_PREDECESSOR` or the direction 0-7 of
        :data:`_OFFSETS` toward its predecessor on Dijkstra's tree), one byte
        each, zlib-compressed. Directions repeat along corridors and rooms, so
        on the paper map the 8532 codes take about 300 bytes, against 68 KB
        for the float64 field. :meth:`adopt_tree` rebuilds the field from it.
        """
        pred = self._own_tree(node)[1]
        code = np.full(self.n_nodes, NO_PREDECESSOR, dtype=np.uint8)
        has = pred >= 0
        vy, vx = np.divmod(self.flat_of_node[has], self.geometry.nx)
        py, px = np.divmod(self.flat_of_node[pred[has]], self.geometry.nx)
        k = (py - vy + 1) * 3 + (px - vx + 1)  # 0-8 over (dy, dx) in -1..1, 4 being (0, 0)
        code[has] = k - (k > 4)  # the index in _OFFSETS
        return zlib.compress(code.tobytes(), 6)

    def adopt_tree(self, node: int, tree: bytes) -> bool:
        """Rebuild and keep the distance field from ``node`` out of a peer's :meth:`tree_code`.

        The field is rebuilt along the tree, root first, as Dijkstra builds
        it: ``d[v] = d[pred[v]] + |edge|``, the same floating-point addition,
        so on a graph of the same :attr:`digest` it is bit-identical to
        :meth:`fields`' own. Checked: the codes decompress to one code per
        node (at most that many bytes are inflated), ``node`` has no
        predecessor, every other code names an edge of this graph, and the
        predecessors form a tree (no cycle). Returns False (and keeps
        nothing) when a check fails; True when the field is kept or that
        node's field already was.
        """
        node = int(node)
        n = self.n_nodes
        if not 0 <= node < n:
            return False
        if node in self._trees:
            return True
        try:
            inflate = zlib.decompressobj()
            raw = inflate.decompress(bytes(tree), n + 1)
        except (zlib.error, TypeError, ValueError):
            return False
        if len(raw) != n or inflate.unconsumed_tail or not inflate.eof:
            return False
        code = np.frombuffer(raw, dtype=np.uint8)
        if int(code.max()) > NO_PREDECESSOR or code[node] != NO_PREDECESSOR:
            return False
        dist = _rebuild_field(self, code, node)
        if dist is None:
            return False
        dist.flags.writeable = False
        self._trees[node] = (dist, None)  # the newest entry: it is about to be used
        self._trim(1)
        return True

    def snap(self, points_m: np.ndarray) -> np.ndarray:
        """Node index of each point ``(k, 2)`` [m]; ``-1`` only if the graph is empty.

        A point is snapped to the cell that contains it when that cell is known
        free. Otherwise (the cell is unknown, occupied or off the grid) it is
        snapped to the free cell whose centre is nearest in Euclidean distance,
        ties going to the lowest flat index. Points must be finite.
        """
        pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise ConfigError(f"must be finite, got {pts!r}", "points_m")
        out = np.full(pts.shape[0], -1, dtype=np.int64)
        if self.n_nodes == 0:
            return out
        g = self.geometry
        out = self.nodes_at(g.world_to_cell(pts))  # (the cell of each point, where it is a node)
        for i in np.flatnonzero(out < 0):
            d2 = np.sum((self.node_centres_m - pts[i]) ** 2, axis=1)
            out[i] = int(np.argmin(d2))  # first minimum = lowest flat index
        return out

    def in_free(self, points_m: np.ndarray) -> np.ndarray:
        """``(k,)`` bool: does each point ``(k, 2)`` [m] lie in a known free cell (on the grid)?"""
        return self.nodes_at(self.geometry.world_to_cell(np.asarray(points_m, dtype=float).reshape(-1, 2))) >= 0

    def to_field(self, node_values: np.ndarray, fill: float = np.inf) -> np.ndarray:
        """Scatter ``(..., n_nodes)`` per-node values into ``(..., ny, nx)`` grids."""
        node_values = np.asarray(node_values, dtype=float)
        lead = node_values.shape[:-1]
        out = np.full((*lead, self.geometry.size), fill, dtype=float)
        out[..., self.flat_of_node] = node_values
        return out.reshape(*lead, *self.geometry.shape)


#: ``(y0, y1, x0, x1)``: the cells ``[y0, y1) x [x0, x1)`` of a grid (rows, then columns; half-open).
Window = tuple[int, int, int, int]

#: A window is widened by this many cells on each side and its edges put on multiples of WINDOW_BLOCK
#: cells (:func:`widened`), so that a robot moving inside it keeps its graph for a while.
WINDOW_SLACK = 8
WINDOW_BLOCK = 16


def _checked_window(window: Window | None, geometry: GridGeometry) -> Window:
    ny, nx = geometry.shape
    if window is None:
        return (0, ny, 0, nx)
    y0, y1, x0, x1 = (int(v) for v in window)
    if not (0 <= y0 < y1 <= ny and 0 <= x0 < x1 <= nx):
        raise ConfigError(f"must be 0 <= y0 < y1 <= {ny} and 0 <= x0 < x1 <= {nx}, got {window!r}", "window")
    return (y0, y1, x0, x1)


def window_holds(outer: Window, inner: Window | None, geometry: GridGeometry) -> bool:
    """Does window ``outer`` hold ``inner`` (None: the whole grid)?"""
    y0, y1, x0, x1 = _checked_window(inner, geometry)
    return outer[0] <= y0 and y1 <= outer[1] and outer[2] <= x0 and x1 <= outer[3]


def window_around(centres_m: np.ndarray, reach_m: np.ndarray, geometry: GridGeometry) -> Window:
    """The least window that holds every cell whose centre is within ``reach_m[i]`` ``(k,)`` [m] of
    ``centres_m[i]`` ``(k, 2)`` [m] (a centre within ``r`` of a point is at most ``ceil(r / res)`` cells
    from the point's cell on each axis), within the grid."""
    pts = np.asarray(centres_m, dtype=float).reshape(-1, 2)
    reach = np.asarray(reach_m, dtype=float).reshape(-1)
    if pts.shape[0] == 0 or reach.shape != (pts.shape[0],) or not np.all(np.isfinite(reach) & (reach >= 0)):
        raise ConfigError(f"must be one finite reach >= 0 per centre, got {reach_m!r}", "reach_m")
    if not np.all(np.isfinite(pts)):
        raise ConfigError(f"must be finite, got {centres_m!r}", "centres_m")
    ixy = geometry.world_to_cell(pts)
    span = np.ceil(reach / geometry.resolution_m).astype(np.int64)[:, None]
    (x0, y0), (x1, y1) = np.min(ixy - span, axis=0), np.max(ixy + span, axis=0) + 1
    y0, x0 = min(max(int(y0), 0), geometry.ny - 1), min(max(int(x0), 0), geometry.nx - 1)
    return (y0, max(min(int(y1), geometry.ny), y0 + 1), x0, max(min(int(x1), geometry.nx), x0 + 1))


def nearest_free_within_m(states: np.ndarray, geometry: GridGeometry, point_m: np.ndarray) -> float:
    """A bound [m] on the distance from ``point_m`` to the centre of the known free cell nearest to it
    (inf: none is known): half a cell's diagonal in a free cell, else that of the least box of cells
    around its cell, of half-width 1, 2, 4, ..., that holds a free cell."""
    g = geometry
    ix, iy = (int(v) for v in g.world_to_cell(point_m))
    if 0 <= ix < g.nx and 0 <= iy < g.ny and states[iy, ix] == FREE:
        return g.resolution_m * math.sqrt(0.5)
    r = 1
    while True:
        box = states[max(iy - r, 0) : max(iy + r + 1, 0), max(ix - r, 0) : max(ix + r + 1, 0)]
        if (box == FREE).any():  # a free cell within r cells on each axis: its centre within (r + 1/2) cells
            return g.resolution_m * (r + 0.5) * math.sqrt(2.0)
        if r > max(g.nx, g.ny) + abs(ix) + abs(iy):
            return math.inf
        r *= 2


def snap_window(states: np.ndarray, geometry: GridGeometry, point_m: np.ndarray) -> Window | None:
    """The least window that holds every known free cell the finite point ``point_m`` [m] can snap to
    (:meth:`FreeSpaceGraph.snap`); None (the whole grid) when no cell is known free."""
    s = nearest_free_within_m(states, geometry, point_m)
    return None if math.isinf(s) else window_around(np.reshape(point_m, (1, 2)), np.array([s]), geometry)


def widened(window: Window | None, geometry: GridGeometry) -> Window | None:
    """``window`` widened by :data:`WINDOW_SLACK` cells on each side, its edges rounded out to multiples of
    :data:`WINDOW_BLOCK` cells, within the grid (None stays None): the window a graph is built over, so
    that a robot moving inside it keeps its graph for a while."""
    if window is None:
        return None
    y0, y1, x0, x1 = _checked_window(window, geometry)
    b, m = WINDOW_BLOCK, WINDOW_SLACK
    return (max((y0 - m) // b * b, 0), min(-(-(y1 + m) // b) * b, geometry.ny),
            max((x0 - m) // b * b, 0), min(-(-(x1 + m) // b) * b, geometry.nx))


def _graph_digest(free: np.ndarray, resolution_m: float) -> int:
    """:attr:`FreeSpaceGraph.digest` of the graph over the free mask ``free`` ``(ny, nx)``."""
    h = hashlib.blake2b(digest_size=8)
    h.update(np.asarray([FreeSpaceGraph.GRAPH_FORMAT, *free.shape], dtype="<i8").tobytes())
    h.update(np.asarray([resolution_m], dtype="<f8").tobytes())
    h.update(np.packbits(free).tobytes())
    return int.from_bytes(h.digest(), "little") >> 1


class GraphCache:
    """The free-space graphs of the robots of one process, shared by those that know the same free cells.

    Robots whose known free cells are the same have the same graph, so the
    distance fields one of them computes (or rebuilds from a peer's tree) are
    bit-identical to those another would compute: sharing the graph shares
    its fields, and a robot whose link's field is already kept neither
    rebuilds nor computes it. After exploration every robot knows the same
    map, and the robots of an in-memory run (or of a process that runs
    several) compute each field once. A robot alone in its process gains
    nothing and loses nothing. Graphs are held weakly: a graph lives while a
    robot uses it.
    """

    def __init__(self) -> None:
        self._graphs: weakref.WeakValueDictionary[int, FreeSpaceGraph] = weakref.WeakValueDictionary()

    def __reduce__(self):
        return GraphCache, ()  # a memo: a copy (pickled, deep-copied) starts empty

    def graph(self, states: np.ndarray, geometry: GridGeometry, window: Window | None = None) -> FreeSpaceGraph:
        """The graph over ``states == FREE`` (inside ``window``): the one another robot uses if its nodes are
        the same."""
        states = np.asarray(states)
        if states.shape != geometry.shape:
            raise ConfigError(f"have shape {states.shape}, geometry says {geometry.shape}", "states")
        y0, y1, x0, x1 = _checked_window(window, geometry)
        free = np.zeros(geometry.shape, dtype=bool)
        free[y0:y1, x0:x1] = states[y0:y1, x0:x1] == FREE
        key = _graph_digest(free, geometry.resolution_m)
        graph = self._graphs.get(key)
        if graph is not None and graph.geometry == geometry and np.array_equal(graph.free, free):
            graph._users += 1
            return graph
        graph = FreeSpaceGraph(states, geometry, window)
        free.flags.writeable = False
        graph._free, graph._digest = free, key
        self._graphs[key] = graph
        return graph




def _code_lengths_m(resolution_m: float) -> np.ndarray:
    """The edge length [m] toward each direction of :data:`_OFFSETS` (then 0, for :data:`NO_PREDECESSOR`):
    the graph's edges and the rebuilt fields add the very same values."""
    return np.array([resolution_m * math.sqrt(2.0) if dy and dx else resolution_m for dy, dx in _OFFSETS] + [0.0])


def _rebuild_field(graph: FreeSpaceGraph, code: np.ndarray, root: int) -> np.ndarray | None:
    """The distance field [m] of a compact tree (:meth:`FreeSpaceGraph.adopt_tree`), or None if it is
    not a tree of this graph.

    Each node's depth comes from pointer jumping (``log2`` of the deepest
    path rounds over all nodes), then the field is filled depth by depth:
    ``d[v] = d[pred[v]] + |edge|``, Dijkstra's own addition for ``v``.
    Nodes without a predecessor other than ``root`` are unreachable (inf).
    """
    n, g = graph.n_nodes, graph.geometry
    has = code != NO_PREDECESSOR
    me = np.arange(n, dtype=np.int64)
    toward = graph.node_toward.reshape(-1)[me * 9 + code]  # the node each code names (-1: no such edge)
    if bool(np.any(has & (toward < 0))):
        return None
    pred = np.where(has, toward, me)  # a node without predecessor: itself
    w = _code_lengths_m(g.resolution_m)[code]
    depth = has.astype(np.int64)
    anc = pred
    for _ in range(int(math.log2(max(n, 1))) + 2):
        nxt = anc[anc]
        if not bool((nxt != anc).any()):
            break
        depth += depth[anc]
        anc = nxt
    else:
        return None  # a cycle: pointers never settle
    if int(depth.max()) > n or not bool(np.all((anc == root) | ~has)):
        return None  # a cycle, or a branch whose root is not the source
    order = np.argsort(depth.astype(np.uint16) if n < 2**16 else depth, kind="stable")  # (radix sort)
    sorted_depth = depth[order]
    pred_o, w_o = pred[order], w[order]
    dist = np.full(n, np.inf)
    dist[root] = 0.0
    starts = (np.flatnonzero(sorted_depth[1:] != sorted_depth[:-1]) + 1).tolist()
    for a, b in zip(starts, starts[1:] + [n]):  # level by level from depth 1 (depth 0: the roots)
        dist[order[a:b]] = dist[pred_o[a:b]] + w_o[a:b]
    return dist


def distances_from(graph: FreeSpaceGraph, points_m: np.ndarray) -> np.ndarray:
    """Geodesic distance fields ``(k, ny, nx)`` [m] from each of ``k`` points ``(k, 2)`` [m].

    Field ``i`` holds, for every free cell, the shortest-path length from the
    centre of the cell ``points_m[i]`` snaps to (see :meth:`FreeSpaceGraph.snap`)
    to that cell's centre. It is ``inf`` at cells that are not free, not
    reachable. With an empty graph every field is all ``inf``.
    """
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    k = pts.shape[0]
    if k == 0 or graph.n_nodes == 0:
        return np.full((k, *graph.geometry.shape), np.inf)
    return graph.to_field(graph.fields(graph.snap(pts)))


def shortest_path_m(
    graph: FreeSpaceGraph,
    start_m: np.ndarray,
    goal_m: np.ndarray,
    dist_from_start_m: np.ndarray | None = None,
    limit_m: float = math.inf,
) -> np.ndarray | None:
    """The geodesic path from ``start_m`` to ``goal_m`` as an ``(m, 2)`` polyline [m], or None.

    The polyline is ``start_m``, then the centres of the path's cells after the
    start cell, then ``goal_m`` if its cell is free (otherwise the path ends at
    the centre of the free cell the goal snaps to). Consecutive cells are
    8-adjacent free cells with no cut corner, so every segment lies in free
    space, except the first one when ``start_m`` itself is not in a known free
    cell (it then leads to the centre of the free cell ``start_m`` snaps to).
    None when the goal is not reachable from the start or the graph is empty.

    ``dist_from_start_m``, if given, must be the ``(ny, nx)`` field
    :func:`distances_from` gave for ``start_m`` on this graph (it is checked,
    and kept for callers; the path comes from the start's shortest-path tree,
    :meth:`FreeSpaceGraph.trees`, which the field's computation kept).
    Among equally short paths the one Dijkstra's predecessor tree holds is
    taken (deterministic for a given graph). With ``limit_m`` the tree is
    searched only that far (:meth:`FreeSpaceGraph.limited_tree`): a goal
    farther away is unreachable.
    """
    start = np.asarray(start_m, dtype=float).reshape(2)
    goal = np.asarray(goal_m, dtype=float).reshape(2)
    if graph.n_nodes == 0:
        return None
    s, t = (int(v) for v in graph.snap(np.stack([start, goal])))
    start_free, goal_free = graph.in_free(np.stack([start, goal]))
    if s == t:
        nodes = [s]
    else:
        if dist_from_start_m is not None:
            field = np.asarray(dist_from_start_m, dtype=float)
            if field.shape != graph.geometry.shape:
                raise ConfigError(f"has shape {field.shape}, grid is {graph.geometry.shape}", "dist_from_start_m")
            if field.reshape(-1)[graph.flat_of_node[s]] != 0.0:
                raise ConfigError("is not the distance field of start_m on this graph", "dist_from_start_m")
        pred = graph.trees(np.array([s]))[1][0] if math.isinf(limit_m) else graph.limited_tree(s, limit_m)[1]
        # (the start's tree, usually already kept)
        if pred[t] < 0:
            return None
        nodes = [t]
        while nodes[-1] != s:
            nodes.append(int(pred[nodes[-1]]))
        nodes.reverse()
    centres = graph.node_centres_m[nodes]
    pieces = [start[None, :], centres[1:] if start_free else centres]
    if goal_free:
        pieces.append(goal[None, :])
    poly = np.concatenate(pieces, axis=0)
    # Drop zero-length segments (start or goal exactly at a cell centre).
    keep = np.ones(poly.shape[0], dtype=bool)
    keep[1:] = np.any(poly[1:] != poly[:-1], axis=1)
    return poly[keep]


def segment_box_free(graph: FreeSpaceGraph, a_m: np.ndarray, b_m: np.ndarray) -> bool:
    """Conservative line of sight: are all cells of the bounding box of segment a-b known free?

    The segment lies inside the axis-aligned box spanned by its end points,
    which is covered by the block of cells from the cell of the lower corner
    to the cell of the upper one; if all of those are free, so is every point
    of the segment. (May say False for a clear segment, never True for a
    blocked one.)
    """
    g = graph.geometry
    lo = g.world_to_cell(np.minimum(a_m, b_m))
    hi = g.world_to_cell(np.maximum(a_m, b_m))
    if not (g.inside(lo) and g.inside(hi)):
        return False
    return graph.box_free(int(lo[1]), int(hi[1]) + 1, int(lo[0]), int(hi[0]) + 1)


def next_waypoint(
    graph: FreeSpaceGraph,
    start_m: np.ndarray,
    goal_m: np.ndarray,
    max_step_m: float,
    dist_from_start_m: np.ndarray | None = None,
    limit_m: float = math.inf,
) -> np.ndarray:
    """Where to drive next ``(2,)`` [m]: along the geodesic path, in a straight wall-free line.

    If ``goal_m`` is at most ``max_step_m`` away in a straight line and that
    segment passes :func:`segment_box_free`, it is returned as is. Otherwise
    let ``p`` be the point ``max_step_m`` metres of path length along
    :func:`shortest_path_m` (its end, i.e. ``goal_m`` itself when the goal's
    cell is free, if the path is shorter). If ``p`` is on the path's first
    segment, or the straight segment ``start_m -> p`` passes
    :func:`segment_box_free`, ``p`` is returned; otherwise the farthest path
    vertex before ``p`` that passes the test, and at worst the first vertex
    (the centre of the next cell, always reachable in a straight line from a
    point in a free start cell). So the straight move to the returned point
    is at most ``max_step_m`` long and stays in known free space whenever
    ``start_m`` is in a known free cell. Returns a copy of ``start_m`` when the goal is
    unreachable (stay put). ``dist_from_start_m`` and ``limit_m`` are passed on to
    :func:`shortest_path_m`.
    """
    if not (np.isfinite(max_step_m) and max_step_m > 0):
        raise ConfigError(f"must be a positive finite number, got {max_step_m!r}", "max_step_m")
    start = np.asarray(start_m, dtype=float).reshape(2)
    goal = np.asarray(goal_m, dtype=float).reshape(2)
    if (
        np.all(np.isfinite(goal))
        and np.linalg.norm(goal - start) <= max_step_m
        and segment_box_free(graph, start, goal)
    ):
        return goal.copy()  # in plain sight and within reach
    poly = shortest_path_m(graph, start, goal, dist_from_start_m, limit_m)
    if poly is None or poly.shape[0] == 1:
        return start.copy()
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    reach = np.concatenate([[0.0], np.cumsum(seg)])  # path length at each vertex
    budget = float(max_step_m)
    if reach[-1] <= budget:
        i, target = len(seg) - 1, poly[-1].copy()
    else:
        i = int(np.searchsorted(reach, budget, side="right")) - 1  # reach[i] <= budget < reach[i + 1]
        target = poly[i] + (poly[i + 1] - poly[i]) * ((budget - reach[i]) / seg[i])
    if i == 0 or segment_box_free(graph, start, target):
        return target
    for j in range(i, 1, -1):
        if segment_box_free(graph, start, poly[j]):
            return poly[j].copy()
    return poly[1].copy()
