"""Exact distance from human capsule axes to robot triangle meshes: a compiled narrow phase.

A capsule is the set of points within ``r`` of its axis segment, so its distance to a mesh
is the segment-to-mesh distance minus ``r``. ``MeshTrees`` builds, once per robot model, a
bounding-volume tree over each mesh's triangles in the mesh's own frame;
``mesh_capsules_min`` then answers a whole cycle (every (mesh, capsule) pair) in one compiled
call: each segment is moved into each mesh's frame (two points, not the mesh), and all the
pairs' trees are walked together best first (one heap of (lower bound, node, pair)), so
only nodes whose bound is below the final distance are ever opened. That walk is also the
broad phase: a link whose root volume is too far is never looked at.

Each node's bounding volume is two at once, both enclosing every vertex below it: an oriented
box on the vertices' principal axes, and a line-swept sphere (a segment along the first axis
and a radius). A node's lower bound is the larger of the query segment's largest gap along
one box axis (cheap, tried first) and its distance to the swept sphere's segment minus the
radius. Median splits along the first axis; leaves hold up to
``LEAF_SIZE`` triangles; the segment-triangle distance is exact (closed form): zero if the
segment crosses the triangle, otherwise the smallest of its distances to the three edges
and of each end point's distance to the face when it projects inside.

This replaces fcl for mesh-capsule pairs (fcl's BVH traversal answered the same question
in about 25 us a query plus the Python around it); fcl remains for boxes, cylinders and
human cylinders. ``tests/test_mesh_distance.py`` checks it against fcl and trimesh.
"""

from __future__ import annotations

import math

import numpy as np

from cellguard.core.jit import HAVE_NUMBA, numba
from cellguard.core.geometry import segseg as _segseg

__all__ = ["LEAF_SIZE", "MeshTrees", "mesh_capsules_min", "mesh_capsules_table", "segment_mesh_distance"]

LEAF_SIZE = 4


class MeshTrees:
    """Bounding-volume trees of several meshes, in flat arrays (one set for all meshes).

    Args:
        meshes: sequence of (vertices (n, 3) metres, faces (m, 3) indices), each in its own
            frame.

    Attributes (N nodes over all meshes, T triangles):
        root: (n_meshes,) node index of each mesh's root.
        node_lss: (N, 7) the node's line-swept sphere: axis end points a, b and radius.
        node_axes: (N, 3, 3) the node's principal axes (rows); node_lo, node_hi: (N, 3) the
            interval its vertices cover along each (an oriented box).
        node_left, node_right: (N,) child node indices, -1 for a leaf.
        node_first, node_count: (N,) a leaf's triangles (rows of ``tris``).
        tris: (T, 3, 3) triangle corners, leaves' triangles contiguous.
    """

    def __init__(self, meshes) -> None:
        lss, axes, lo, hi, left, right, first, count = [], [], [], [], [], [], [], []
        tris, roots = [], []
        n_tris = 0
        for vertices, faces in meshes:
            corners = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]  # (m, 3, 3)
            if len(corners) == 0:
                raise ValueError("mesh has no triangles")
            roots.append(len(lss))
            todo = [(np.arange(len(corners)), len(lss))]  # (triangles, node to fill)
            for store in (lss, axes, lo, hi, left, right, first, count):
                store.append(None)
            while todo:
                idx, node = todo.pop()
                ax, l, h, a, b, r = _enclosing_volume(corners[idx].reshape(-1, 3))
                lss[node] = np.concatenate([a, b, [r]])
                axes[node], lo[node], hi[node] = ax, l, h
                left[node] = right[node] = -1
                first[node] = count[node] = 0
                if len(idx) <= LEAF_SIZE:
                    first[node], count[node] = n_tris, len(idx)
                    tris.append(corners[idx])
                    n_tris += len(idx)
                    continue
                key = corners[idx].mean(axis=1) @ ax[0]  # split at the median along the first axis
                half = len(idx) // 2
                part = np.argpartition(key, half)
                left[node], right[node] = len(lss), len(lss) + 1
                todo.append((idx[part[:half]], len(lss)))
                todo.append((idx[part[half:]], len(lss) + 1))
                for store in (lss, axes, lo, hi, left, right, first, count):
                    store.extend((None, None))
        if not tris:
            tris.append(np.zeros((0, 3, 3)))
        self.root = np.array(roots, dtype=np.int64)
        self.node_lss = np.array(lss, dtype=float).reshape(-1, 7)
        self.node_axes = np.array(axes, dtype=float).reshape(-1, 3, 3)
        self.node_lo = np.array(lo, dtype=float).reshape(-1, 3)
        self.node_hi = np.array(hi, dtype=float).reshape(-1, 3)
        self.node_left = np.array(left, dtype=np.int64)
        self.node_right = np.array(right, dtype=np.int64)
        self.node_first = np.array(first, dtype=np.int64)
        self.node_count = np.array(count, dtype=np.int64)
        self.tris = np.ascontiguousarray(np.concatenate(tris), dtype=float)
        self._heaps: dict[int, tuple] = {}

    def arrays(self) -> tuple:
        """The tree arrays in the order the kernels take them."""
        return (self.root, self.node_lss, self.node_axes, self.node_lo, self.node_hi, self.node_left,
                self.node_right, self.node_first, self.node_count, self.tris)

    def heap(self, n_segments: int) -> tuple:
        """Work space for a best-first walk of ``n_segments`` segments over all trees
        (bounds, nodes, pairs): each (node, segment) is pushed at most once, so nodes x
        segments entries always suffice. Made once per segment count; not thread-safe."""
        heap = self._heaps.get(n_segments)
        if heap is None:
            n = max(1, len(self.node_left) * max(1, n_segments))
            heap = self._heaps[n_segments] = (np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))
        return heap


def _enclosing_volume(points: np.ndarray):
    """The points' principal axes (rows, largest spread first) and, enclosing them all: the
    interval of each axis (an oriented box) and a segment along the first axis with a radius
    (a line-swept sphere)."""
    centre = points.mean(axis=0)
    centred = points - centre
    if len(points) > 1 and np.any(centred):
        _, vecs = np.linalg.eigh(centred.T @ centred)
        axes = vecs[:, ::-1].T.copy()
    else:
        axes = np.eye(3)
    proj = points @ axes.T  # (n, 3)
    pad = 1e-12 * (1.0 + np.abs(proj).max())  # a hair more absorbs rounding
    lo = proj.min(axis=0) - pad
    hi = proj.max(axis=0) + pad
    u = axes[0]
    t = centred @ u
    perp = centred - np.outer(t, u)
    # every point projects inside [t.min, t.max], so its distance to the segment is its
    # perpendicular distance
    r = float(np.sqrt((perp * perp).sum(axis=1).max()))
    return axes, lo, hi, centre + t.min() * u, centre + t.max() * u, r * (1.0 + 1e-12) + pad


# --------------------------------------------------------------------------- kernels
def _segment_triangle(px, py, pz, qx, qy, qz, tris, k, best2):
    """Squared distance from segment p-q to triangle tris[k] when below best2, else best2.

    Returns (d2, triangle point xyz, segment point xyz); the points are only meaningful
    when d2 < best2."""
    ax = tris[k, 0, 0]
    ay = tris[k, 0, 1]
    az = tris[k, 0, 2]
    e1x = tris[k, 1, 0] - ax
    e1y = tris[k, 1, 1] - ay
    e1z = tris[k, 1, 2] - az
    e2x = tris[k, 2, 0] - ax
    e2y = tris[k, 2, 1] - ay
    e2z = tris[k, 2, 2] - az
    nx = e1y * e2z - e1z * e2y
    ny = e1z * e2x - e1x * e2z
    nz = e1x * e2y - e1y * e2x
    n2 = nx * nx + ny * ny + nz * nz
    # signed plane distances (times |n|) of the end points
    hp = (px - ax) * nx + (py - ay) * ny + (pz - az) * nz
    hq = (qx - ax) * nx + (qy - ay) * ny + (qz - az) * nz
    same_side = (hp > 0.0 and hq > 0.0) or (hp < 0.0 and hq < 0.0)
    if same_side and min(hp * hp, hq * hq) >= best2 * n2:
        return best2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0  # the plane alone is too far
    bd = best2
    tx = ty = tz = sx = sy = sz = 0.0
    # the closest pair lies on an edge unless the segment crosses the face or an end point
    # projects inside it (below)
    for edge in range(3):
        if edge == 0:
            ux, uy, uz, vx, vy, vz = ax, ay, az, tris[k, 1, 0], tris[k, 1, 1], tris[k, 1, 2]
        elif edge == 1:
            ux, uy, uz, vx, vy, vz = tris[k, 1, 0], tris[k, 1, 1], tris[k, 1, 2], tris[k, 2, 0], tris[k, 2, 1], tris[k, 2, 2]
        else:
            ux, uy, uz, vx, vy, vz = tris[k, 2, 0], tris[k, 2, 1], tris[k, 2, 2], ax, ay, az
        d2, s, t = _segseg(px, py, pz, qx, qy, qz, ux, uy, uz, vx, vy, vz)
        if d2 < bd:
            bd = d2
            tx = ux + s * (vx - ux)
            ty = uy + s * (vy - uy)
            tz = uz + s * (vz - uz)
            sx = px + t * (qx - px)
            sy = py + t * (qy - py)
            sz = pz + t * (qz - pz)
    if n2 <= 1e-30:
        return bd, tx, ty, tz, sx, sy, sz  # degenerate triangle: its edges are all of it
    d00 = e1x * e1x + e1y * e1y + e1z * e1z
    d01 = e1x * e2x + e1y * e2y + e1z * e2z
    d11 = e2x * e2x + e2y * e2y + e2z * e2z
    den = d00 * d11 - d01 * d01
    for end in range(3):
        if end == 0:
            if hp * hp >= bd * n2:
                continue
            x, y, z, h = px, py, pz, hp
        elif end == 1:
            if hq * hq >= bd * n2:
                continue
            x, y, z, h = qx, qy, qz, hq
        else:
            if same_side or hp == hq:
                continue
            w = hp / (hp - hq)  # the segment meets the plane here
            x = px + w * (qx - px)
            y = py + w * (qy - py)
            z = pz + w * (qz - pz)
            h = 0.0
        # barycentric coordinates of the point's projection (the normal part drops out)
        vx = x - ax
        vy = y - ay
        vz = z - az
        d20 = vx * e1x + vy * e1y + vz * e1z
        d21 = vx * e2x + vy * e2y + vz * e2z
        v = (d11 * d20 - d01 * d21) / den
        w2 = (d00 * d21 - d01 * d20) / den
        if v < 0.0 or w2 < 0.0 or v + w2 > 1.0:
            continue
        d2 = h * h / n2
        if d2 < bd:
            bd = d2
            f = h / n2
            tx = x - f * nx
            ty = y - f * ny
            tz = z - f * nz
            sx = x
            sy = y
            sz = z
    return bd, tx, ty, tz, sx, sy, sz


def _node_bound(lss, axes, lo, hi, n, px, py, pz, qx, qy, qz, best):
    """A lower bound of the distance from segment p-q to anything inside node n: the largest
    gap along one of its box axes (cheap) and, unless that already reaches ``best``, the
    distance to its line-swept sphere, whichever is larger."""
    bound = -1.0
    for k in range(3):
        sp = axes[n, k, 0] * px + axes[n, k, 1] * py + axes[n, k, 2] * pz
        sq = axes[n, k, 0] * qx + axes[n, k, 1] * qy + axes[n, k, 2] * qz
        gap = max(lo[n, k] - max(sp, sq), min(sp, sq) - hi[n, k])
        if gap > bound:
            bound = gap
    if bound >= best:
        return bound
    d2, _, _ = _segseg(px, py, pz, qx, qy, qz, lss[n, 0], lss[n, 1], lss[n, 2], lss[n, 3], lss[n, 4], lss[n, 5])
    return max(bound, math.sqrt(d2) - lss[n, 6])


def _heap_push(keys, nodes, pairs, size, key, node, pair):
    """Push (key, node, pair) on the binary min-heap held in keys/nodes/pairs[:size];
    returns the new size."""
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        nodes[i] = nodes[parent]
        pairs[i] = pairs[parent]
        i = parent
    keys[i] = key
    nodes[i] = node
    pairs[i] = pair
    return size + 1


def _heap_pop(keys, nodes, pairs, size):
    """Remove the smallest entry (read it at index 0 first); returns the new size."""
    size -= 1
    key = keys[size]
    node = nodes[size]
    pair = pairs[size]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and keys[c + 1] < keys[c]:
            c += 1
        if keys[c] >= key:
            break
        keys[i] = keys[c]
        nodes[i] = nodes[c]
        pairs[i] = pairs[c]
        i = c
    keys[i] = key
    nodes[i] = node
    pairs[i] = pair
    return size


def _segment_tree(root, lss, axes, lo, hi, left, right, first, count, tris,
                  px, py, pz, qx, qy, qz, best, out, heap_bounds, heap_nodes, heap_pairs):
    """Distance from segment p-q to the mesh under ``root`` if below ``best`` (then the
    closest points go to out[0:6]: mesh point, segment point); returns min(best, distance).

    Best first: the node with the smallest lower bound is opened next, so only nodes whose
    bound is below the final distance are ever opened."""
    best2 = best * best
    size = _heap_push(heap_bounds, heap_nodes, heap_pairs, 0, 0.0, root, 0)
    while size > 0:
        if heap_bounds[0] >= best:
            break  # nothing left can be nearer
        node = heap_nodes[0]
        size = _heap_pop(heap_bounds, heap_nodes, heap_pairs, size)
        if left[node] < 0:
            for k in range(first[node], first[node] + count[node]):
                d2, tx, ty, tz, sx, sy, sz = _segment_triangle(px, py, pz, qx, qy, qz, tris, k, best2)
                if d2 < best2:
                    best2 = d2
                    out[0] = tx
                    out[1] = ty
                    out[2] = tz
                    out[3] = sx
                    out[4] = sy
                    out[5] = sz
            best = math.sqrt(best2)
            continue
        for child in (left[node], right[node]):
            bound = _node_bound(lss, axes, lo, hi, child, px, py, pz, qx, qy, qz, best)
            if bound < best:  # each node is pushed at most once: the heap has room for all
                size = _heap_push(heap_bounds, heap_nodes, heap_pairs, size, bound, child, 0)
    return best


def _place_segments(poses, mesh_link, mesh_lfg, ha, hb, seg_ids, rot, tr, local):
    """Each mesh's pose (rot (M, 3, 3), tr (M, 3): base_from_geometry) and each capsule axis
    in each mesh's frame (local (M, C, 6): a then b), from the link poses."""
    for m in range(len(mesh_link)):
        li = mesh_link[m]
        for i in range(3):
            for j in range(3):
                rot[m, i, j] = (poses[li, i, 0] * mesh_lfg[m, 0, j] + poses[li, i, 1] * mesh_lfg[m, 1, j]
                                + poses[li, i, 2] * mesh_lfg[m, 2, j])
            tr[m, i] = (poses[li, i, 0] * mesh_lfg[m, 0, 3] + poses[li, i, 1] * mesh_lfg[m, 1, 3]
                        + poses[li, i, 2] * mesh_lfg[m, 2, 3] + poses[li, i, 3])
        for c in range(len(seg_ids)):
            s = seg_ids[c]
            for i in range(3):  # R^T (x - t)
                local[m, c, i] = (rot[m, 0, i] * (ha[s, 0] - tr[m, 0]) + rot[m, 1, i] * (ha[s, 1] - tr[m, 1])
                                  + rot[m, 2, i] * (ha[s, 2] - tr[m, 2]))
                local[m, c, 3 + i] = (rot[m, 0, i] * (hb[s, 0] - tr[m, 0]) + rot[m, 1, i] * (hb[s, 1] - tr[m, 1])
                                      + rot[m, 2, i] * (hb[s, 2] - tr[m, 2]))


def _to_base(rot, tr, m, local_pts, radius_m, axis_m, out):
    """out[1:4] robot point, out[4:7] human point (moved from the axis to the capsule's
    surface), base frame, from the mesh-frame points local_pts (mesh point, axis point)."""
    for i in range(3):
        out[1 + i] = rot[m, i, 0] * local_pts[0] + rot[m, i, 1] * local_pts[1] + rot[m, i, 2] * local_pts[2] + tr[m, i]
        out[4 + i] = rot[m, i, 0] * local_pts[3] + rot[m, i, 1] * local_pts[4] + rot[m, i, 2] * local_pts[5] + tr[m, i]
    f = min(radius_m / axis_m, 1.0) if axis_m > 1e-12 else 1.0
    for i in range(3):
        out[4 + i] += (out[1 + i] - out[4 + i]) * f


def _mesh_capsules_min_py(poses, mesh_link, mesh_lfg, deviation, tolerance,
                          root, lss, axes, lo, hi, left, right, first, count, tris,
                          heap_bounds, heap_nodes, heap_pairs, ha, hb, hr, seg_ids, best_in, out):
    """Minimum distance over every (robot mesh, human capsule) pair, or None better than
    ``best_in``: one best-first walk over all pairs' trees at once.

    Args:
        poses: (L, 4, 4) base_from_link. mesh_link: (M,) link of each mesh (mesh m is tree
            m); mesh_lfg: (M, 4, 4) link_from_geometry; deviation: (M,) metres subtracted
            (simplified meshes); tolerance: metres subtracted from every distance.
        root .. tris: ``MeshTrees.arrays()``.
        heap_bounds, heap_nodes, heap_pairs: work space, at least (nodes x C) entries
            (``MeshTrees.heap(C)``).
        ha, hb, hr: (S, 3), (S, 3), (S,) human segments (base frame) and radii;
            seg_ids: (C,) the capsules among them.
        best_in: best distance already known (a pair must beat it).
        out: (7,) output: [distance, robot point xyz, human point xyz] (base frame) when a
            pair beat ``best_in``. A distance at or below zero (contact within the bounds)
            is written as -1.

    Returns:
        (mesh index, capsule index into seg_ids) of the best pair, (-1, -1) if none beat
        best_in; and the number of (mesh, capsule) pairs whose tree was opened.
    """
    n_mesh = len(mesh_link)
    n_cap = len(seg_ids)
    rot = np.empty((n_mesh, 3, 3))
    tr = np.empty((n_mesh, 3))
    local = np.empty((n_mesh, n_cap, 6))
    _place_segments(poses, mesh_link, mesh_lfg, ha, hb, seg_ids, rot, tr, local)
    shift = np.empty((n_mesh, n_cap))  # axis distance - shift = reported distance
    opened = np.zeros(n_mesh * n_cap, dtype=np.bool_)
    best = best_in
    best_pair = -1
    best_axis = 0.0
    best_pts = np.empty(6)
    size = 0
    for m in range(n_mesh):
        for c in range(n_cap):
            sh = hr[seg_ids[c]] + tolerance + deviation[m]
            shift[m, c] = sh
            bound = _node_bound(lss, axes, lo, hi, root[m], local[m, c, 0], local[m, c, 1], local[m, c, 2],
                                local[m, c, 3], local[m, c, 4], local[m, c, 5], best + sh) - sh
            if bound < best:
                size = _heap_push(heap_bounds, heap_nodes, heap_pairs, size, bound, root[m], m * n_cap + c)
    while size > 0 and heap_bounds[0] < best and best > 0.0:
        node = heap_nodes[0]
        pair = heap_pairs[0]
        size = _heap_pop(heap_bounds, heap_nodes, heap_pairs, size)
        m = pair // n_cap
        c = pair - m * n_cap
        opened[pair] = True
        sh = shift[m, c]
        px = local[m, c, 0]
        py = local[m, c, 1]
        pz = local[m, c, 2]
        qx = local[m, c, 3]
        qy = local[m, c, 4]
        qz = local[m, c, 5]
        if left[node] < 0:
            limit = best + sh  # an axis distance must be below this to win
            limit2 = limit * limit
            for k in range(first[node], first[node] + count[node]):
                d2, tx, ty, tz, sx, sy, sz = _segment_triangle(px, py, pz, qx, qy, qz, tris, k, limit2)
                if d2 < limit2:
                    limit2 = d2
                    axis_m = math.sqrt(d2)
                    best = axis_m - sh if axis_m > hr[seg_ids[c]] else -1.0
                    best_pair = pair
                    best_axis = axis_m
                    best_pts[0] = tx
                    best_pts[1] = ty
                    best_pts[2] = tz
                    best_pts[3] = sx
                    best_pts[4] = sy
                    best_pts[5] = sz
            continue
        for child in (left[node], right[node]):
            bound = _node_bound(lss, axes, lo, hi, child, px, py, pz, qx, qy, qz, best + sh) - sh
            if bound < best:  # a (node, pair) is pushed at most once: the heap has room
                size = _heap_push(heap_bounds, heap_nodes, heap_pairs, size, bound, child, pair)
    n_opened = 0
    for i in range(n_mesh * n_cap):
        if opened[i]:
            n_opened += 1
    if best_pair < 0:
        return -1, -1, n_opened
    m = best_pair // n_cap
    c = best_pair - m * n_cap
    out[0] = best
    _to_base(rot, tr, m, best_pts, hr[seg_ids[c]], best_axis, out)
    return m, c, n_opened


def _mesh_capsules_table_py(poses, mesh_link, mesh_lfg, deviation, tolerance,
                            root, lss, axes, lo, hi, left, right, first, count, tris,
                            heap_bounds, heap_nodes, heap_pairs, ha, hb, hr, seg_ids, table):
    """Every (robot mesh, human capsule) pair's distance, no culling: table (M, C, 7) gets
    [distance (-1 at contact), robot point, human point] per pair (base frame)."""
    n_mesh = len(mesh_link)
    n_cap = len(seg_ids)
    rot = np.empty((n_mesh, 3, 3))
    tr = np.empty((n_mesh, 3))
    local = np.empty((n_mesh, n_cap, 6))
    _place_segments(poses, mesh_link, mesh_lfg, ha, hb, seg_ids, rot, tr, local)
    pts = np.empty(6)
    for m in range(n_mesh):
        for c in range(n_cap):
            axis_m = _segment_tree(root[m], lss, axes, lo, hi, left, right, first, count, tris,
                                   local[m, c, 0], local[m, c, 1], local[m, c, 2],
                                   local[m, c, 3], local[m, c, 4], local[m, c, 5], np.inf, pts,
                                   heap_bounds, heap_nodes, heap_pairs)
            r = hr[seg_ids[c]]
            table[m, c, 0] = axis_m - r - tolerance - deviation[m] if axis_m > r else -1.0
            _to_base(rot, tr, m, pts, r, axis_m, table[m, c])


def _segment_mesh_distance_py(root, lss, axes, lo, hi, left, right, first, count, tris,
                               heap_bounds, heap_nodes, heap_pairs, tree, a, b, out):
    """Distance from segment a-b to tree ``tree`` (both in the mesh frame); closest points
    into out[0:6] (mesh point, segment point)."""
    return _segment_tree(root[tree], lss, axes, lo, hi, left, right, first, count, tris,
                         a[0], a[1], a[2], b[0], b[1], b[2], np.inf, out, heap_bounds, heap_nodes, heap_pairs)


if HAVE_NUMBA:
    _jit = numba.njit(cache=True, nogil=True)
    _inline = numba.njit(cache=True, nogil=True, inline="always")  # small helpers: no call overhead
    _segment_triangle = _inline(_segment_triangle)
    _node_bound = _inline(_node_bound)
    _heap_push = _inline(_heap_push)
    _heap_pop = _inline(_heap_pop)
    _place_segments = _inline(_place_segments)
    _to_base = _inline(_to_base)
    _segment_tree = _jit(_segment_tree)
    mesh_capsules_min = _jit(_mesh_capsules_min_py)
    mesh_capsules_table = _jit(_mesh_capsules_table_py)
    segment_mesh_distance = _jit(_segment_mesh_distance_py)
else:  # pragma: no cover - exercised with CELLGUARD_NO_NUMBA=1
    mesh_capsules_min = _mesh_capsules_min_py
    mesh_capsules_table = _mesh_capsules_table_py
    segment_mesh_distance = _segment_mesh_distance_py
