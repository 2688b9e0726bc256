"""Mesh simplification with a guaranteed, measured deviation bound (Lasota et al. §IV).

The paper reduced the robot CAD by allowing 0.75 mm more deviation, which halved the
polygon count and sped up the distance queries. Here the deviation is *measured* and
*accounted for*, so the speed-up never costs safety:

- ``forward_m``: an upper bound on max over the ORIGINAL surface of the distance to the
  SIMPLIFIED surface. For any point h of a human, d(h, simplified) <= d(h, original) +
  forward_m, so ``d(h, simplified) - forward_m <= d(h, original)``: subtracting it makes
  the reported distance never larger than the distance to the original CAD.
- ``backward_m``: an upper bound on max over the SIMPLIFIED surface of the distance to the
  ORIGINAL. Together: ``d_original - (forward_m + backward_m) <= reported <= d_original``.

``reduce_mesh(..., max_deviation_m=B)`` returns the coarsest quadric-decimated mesh it
finds (fast-simplification, bisection on the reduction ratio) with ``forward_m <= B`` and
``forward_m + backward_m <= B + 0.25 mm``: the corrected distance is never above the true
one and at most B + 0.25 mm below it.

Bounds (not estimates): for a source triangle T and any destination triangle c, the
distance to c is convex, so over T it is largest at a vertex of T; hence
max_{x in T} d(x, mesh) <= min_c max_i d(v_i, c), with c ranging over the nearest
destination triangles of T's vertices. Triangles whose bound is not within ``tol_m`` of
the largest exactly evaluated distance are bisected along their longest edge until it is,
so the forward bound is at most ``tol_m`` above the true directed Hausdorff distance.
Exact point-to-mesh distances come from fcl (triangle-triangle distance against the
mesh's BVH).

Results are cached on disk under ``$CELLGUARD_CACHE`` (default ``~/.cache/cellguard``)
in ``reduced/<sha256>.npz``, keyed by the source mesh bytes, the bound and the algorithm
version.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import fcl
import numpy as np

from cellguard.core.geometry import InvalidInput, readonly

__all__ = [
    "ALGORITHM_VERSION",
    "DEFAULT_MAX_DEVIATION_M",
    "ReducedMesh",
    "PointToMesh",
    "directed_deviation_bound",
    "reduce_mesh",
    "reduce_primitive",
    "default_cache_dir",
]

ALGORITHM_VERSION = "cellguard-reduce-2"
DEFAULT_MAX_DEVIATION_M = 0.00075
_SQRT3 = math.sqrt(3.0)


def default_cache_dir() -> Path:
    """``$CELLGUARD_CACHE`` if set, else ``~/.cache/cellguard``."""
    env = os.environ.get("CELLGUARD_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cellguard"


@dataclass(frozen=True, eq=False)
class ReducedMesh:
    """A simplified mesh and its deviation bounds.

    Attributes:
        vertices_m: shape (n, 3), metres, same frame as the input.
        faces: shape (m, 3), int64.
        forward_m: upper bound, original surface -> simplified surface (subtract this).
        backward_m: upper bound, simplified surface -> original surface.
        faces_before, faces_after: triangle counts.
        max_deviation_m: the requested bound on forward_m + backward_m.
        source_sha256: hash of the input mesh (vertices and faces bytes).
        from_cache: True if read from the disk cache.
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    forward_m: float
    backward_m: float
    faces_before: int
    faces_after: int
    max_deviation_m: float
    source_sha256: str
    from_cache: bool = False

    @property
    def error_bound_m(self) -> float:
        """Worst case by which a reported (deviation-corrected) distance is too small."""
        return self.forward_m + self.backward_m


class PointToMesh:
    """Exact distances from points to a triangle mesh (fcl BVH, triangle-triangle)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._fcl = fcl
        bvh = fcl.BVHModel()
        bvh.beginModel(len(vertices), len(faces))
        bvh.addSubModel(np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int32))
        bvh.endModel()
        self._mesh = fcl.CollisionObject(bvh, fcl.Transform())
        self.triangles = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]
        probe = fcl.BVHModel()
        probe.beginModel(3, 1)
        probe.addSubModel(np.zeros((3, 3)), np.array([[0, 1, 2]], dtype=np.int32))
        probe.endModel()
        self._probe = fcl.CollisionObject(probe, fcl.Transform())
        self._request = fcl.DistanceRequest()
        self._eye = np.eye(3)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Distances, shape (n,), metres, from points shape (n, 3)."""
        return self.query(points)[0]

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distances shape (n,), index of the nearest triangle shape (n,))."""
        fcl = self._fcl
        out = np.empty(len(points))
        tri = np.empty(len(points), dtype=np.int64)
        probe = self._probe
        mesh = self._mesh
        req = self._request
        for i, p in enumerate(np.asarray(points, dtype=float)):
            probe.setTranslation(p)
            res = fcl.DistanceResult()
            d = fcl.distance(mesh, probe, req, res)
            out[i] = d if d > 0.0 else 0.0
            tri[i] = res.b1
        return out, tri


def _point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance from points (n, 3) to triangles (n, 3, 3), pairwise. Shape (n,)."""
    from trimesh.triangles import closest_point   # local: trimesh costs 0.45 s at import; only a cache miss needs it

    if len(points) == 0:
        return np.zeros(0)
    return np.linalg.norm(closest_point(triangles, points) - points, axis=1)


def directed_deviation_bound(
    src_vertices: np.ndarray,
    src_faces: np.ndarray,
    dst: PointToMesh,
    *,
    tol_m: float = 5e-5,
    accept_below_m: float = 0.0,
    give_up_above_m: float = math.inf,
    max_points: int = 150_000,
) -> tuple[float, float]:
    """Bounds on the directed Hausdorff distance max_{x in src} d(x, dst).

    Bound per source triangle T: for any single destination triangle c, d(x, dst) <=
    d(x, c), and d(., c) is convex (distance to a convex set), so its maximum over T is
    at a vertex of T: ``max_{x in T} d(x, dst) <= min_c max_i d(v_i, c)``. The candidates
    c are the nearest destination triangles of T's vertices. Triangles whose bound is not
    within ``tol_m`` of the largest exact vertex distance (and above ``accept_below_m``)
    are bisected along their longest edge and re-bounded.

    Returns:
        (lower_m, upper_m): lower is the largest exactly evaluated distance, upper a proven
        bound. If the lower bound exceeds ``give_up_above_m`` (or the work exceeds
        ``max_points``) the search stops and upper is +inf.
    """
    v = np.asarray(src_vertices, dtype=float)
    f = np.asarray(src_faces, dtype=np.int64)
    dv, nv = dst.query(v)
    tri = v[f]  # (T, 3, 3)
    tri_n = nv[f]  # (T, 3) nearest dst triangle of each vertex
    tri_d = dv[f]
    lower = float(dv.max()) if len(dv) else 0.0
    upper_done = 0.0
    evaluated = len(v)
    dst_tri = dst.triangles
    while len(tri):
        # bound = min over the 3 candidate triangles of the max over the 3 vertices
        n_t = len(tri)
        pts = np.repeat(tri, 3, axis=0).reshape(n_t, 3, 3, 3)  # [t, cand, vertex, xyz]
        cand = dst_tri[tri_n]  # (T, 3 cand, 3, 3)
        cand_rep = np.repeat(cand[:, :, None], 3, axis=2)  # [t, cand, vertex, 3, 3]
        d = _point_triangle_distance(pts.reshape(-1, 3), cand_rep.reshape(-1, 3, 3)).reshape(n_t, 3, 3)
        bound = d.max(axis=2).min(axis=1)
        # Also the 1-Lipschitz bound: every point of T is within L/sqrt(3) of a vertex.
        longest = np.maximum(
            np.maximum(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1), np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1)),
            np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1),
        )
        bound = np.minimum(bound, tri_d.max(axis=1) + longest / _SQRT3)
        bound = np.maximum(bound, tri_d.max(axis=1))  # never below the exact vertex values
        done = bound <= max(lower + tol_m, accept_below_m)
        if done.any():
            upper_done = max(upper_done, float(bound[done].max()))
        keep = ~done
        tri, tri_n, tri_d = tri[keep], tri_n[keep], tri_d[keep]
        if not len(tri):
            break
        if lower > give_up_above_m or evaluated > max_points:
            return lower, math.inf
        e = np.stack(
            [
                np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1),
                np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1),
                np.linalg.norm(tri[:, 0] - tri[:, 2], axis=1),
            ],
            axis=1,
        )
        k = e.argmax(axis=1)  # edge k joins vertex k and k + 1
        rows = np.arange(len(tri))
        i0, i1, i2 = k, (k + 1) % 3, (k + 2) % 3
        p0, p1, p2 = tri[rows, i0], tri[rows, i1], tri[rows, i2]
        mid = 0.5 * (p0 + p1)
        dm, nm = dst.query(mid)
        evaluated += len(mid)
        lower = max(lower, float(dm.max()))
        n0, n1, n2 = tri_n[rows, i0], tri_n[rows, i1], tri_n[rows, i2]
        d0, d1, d2 = tri_d[rows, i0], tri_d[rows, i1], tri_d[rows, i2]
        tri = np.concatenate([np.stack([p0, mid, p2], axis=1), np.stack([mid, p1, p2], axis=1)])
        tri_n = np.concatenate([np.stack([n0, nm, n2], axis=1), np.stack([nm, n1, n2], axis=1)])
        tri_d = np.concatenate([np.stack([d0, dm, d2], axis=1), np.stack([dm, d1, d2], axis=1)])
    return lower, max(lower, upper_done)


def _mesh_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _cache_key(source_sha: str, max_deviation_m: float) -> str:
    return hashlib.sha256(f"{ALGORITHM_VERSION}|{source_sha}|{max_deviation_m:.9e}".encode()).hexdigest()[:32]


def _simplify(vertices, faces, reduction: float, agg: float):
    import fast_simplification   # local: fast_simplification costs 0.03 s at import; only a cache miss needs it

    if reduction <= 0.0:
        return np.array(vertices), np.array(faces)
    pts, tris = fast_simplification.simplify(
        np.array(vertices, dtype=np.float64, order="C"),  # writeable copies (nanobind)
        np.array(faces, dtype=np.int64, order="C"),
        target_reduction=float(reduction),
        agg=float(agg),
    )
    # Drop unreferenced vertices and degenerate faces.
    tris = np.asarray(tris, dtype=np.int64)
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    tris = tris[keep]
    used, inverse = np.unique(tris.reshape(-1), return_inverse=True)
    return np.asarray(pts, dtype=float)[used], inverse.reshape(-1, 3)


def reduce_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    max_deviation_m: float = DEFAULT_MAX_DEVIATION_M,
    cache_dir: str | Path | None = None,
    use_cache: bool = True,
    tol_m: float = 5e-5,
    steps: int = 5,
    aggressiveness: tuple[float, ...] = (2.0,),
    slack_m: float = 0.00025,
) -> ReducedMesh:
    """Simplify a mesh with proven deviation bounds.

    Accepts the coarsest candidate with ``forward_m <= max_deviation_m`` and
    ``forward_m + backward_m <= max_deviation_m + slack_m``: corrected distances are
    never above the true ones and at most ``max_deviation_m + slack_m`` below.

    Args:
        vertices: shape (n, 3), metres. faces: shape (m, 3) indices.
        max_deviation_m: bound on the total error of corrected distances, metres (> 0).
        cache_dir: cache folder (default ``default_cache_dir()``).
        use_cache: read/write the disk cache.
        tol_m: slack of the bound computation above the true deviation.
        steps: bisection steps on the reduction ratio (per aggressiveness).
        slack_m: extra allowance for the backward deviation (default 0.25 mm).
        aggressiveness: fast-simplification ``agg`` values tried.

    Returns:
        ReducedMesh; if no reduction meets the bound, the original mesh with zero bounds.
    """
    if not (math.isfinite(max_deviation_m) and max_deviation_m > 0):
        raise InvalidInput("max_deviation_m", f"must be finite and > 0 metres, got {max_deviation_m}")
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    sha = _mesh_hash(vertices, faces)
    cache_file = None
    if use_cache:
        cache_file = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        cache_file = cache_file / "reduced" / f"{_cache_key(sha, max_deviation_m)}.npz"
        if cache_file.is_file():
            try:
                z = np.load(cache_file)
                return ReducedMesh(
                    vertices_m=readonly(z["vertices"]),
                    faces=readonly(z["faces"], dtype=np.int64),
                    forward_m=float(z["forward_m"]),
                    backward_m=float(z["backward_m"]),
                    faces_before=int(z["faces_before"]),
                    faces_after=int(len(z["faces"])),
                    max_deviation_m=float(max_deviation_m),
                    source_sha256=sha,
                    from_cache=True,
                )
            except (OSError, KeyError, ValueError):
                pass  # unreadable cache entry: recompute and overwrite

    original = PointToMesh(vertices, faces)
    best = (vertices, faces, 0.0, 0.0)

    total_budget_m = max_deviation_m + slack_m

    def check(cand_v, cand_f):
        """(forward, backward) bounds if the candidate meets the budget, else None."""
        if len(cand_f) < 4:
            return None
        simplified = PointToMesh(cand_v, cand_f)
        # Cheap rejection first: exact distances at vertices are lower bounds.
        back_lo = float(original(cand_v).max())
        fwd_lo = float(simplified(vertices).max())
        if fwd_lo > max_deviation_m or back_lo + fwd_lo > total_budget_m:
            return None
        _, fwd = directed_deviation_bound(
            vertices, faces, simplified, tol_m=tol_m, give_up_above_m=min(max_deviation_m, total_budget_m - back_lo)
        )
        if fwd > max_deviation_m or fwd + back_lo > total_budget_m:
            return None
        _, back = directed_deviation_bound(
            cand_v, cand_f, original, tol_m=tol_m, accept_below_m=total_budget_m - fwd, give_up_above_m=total_budget_m - fwd
        )
        if fwd + back > total_budget_m:
            return None
        return fwd, back

    # Quadric decimation's aggressiveness changes the quality a lot on CAD meshes: try a
    # gentle and a medium setting, bisecting the reduction ratio for each.
    for agg in aggressiveness:
        lo, hi = 0.0, 0.995
        for _ in range(steps):
            ratio = 0.5 * (lo + hi)
            cand_v, cand_f = _simplify(vertices, faces, ratio, agg)
            if len(cand_f) >= len(best[1]):
                lo = ratio  # no smaller than what we have: only more reduction can help
                continue
            bounds = check(cand_v, cand_f)
            if bounds is None:
                hi = ratio
            else:
                lo = ratio
                best = (cand_v, cand_f, bounds[0], bounds[1])
    out_v, out_f, fwd, back = best
    result = ReducedMesh(
        vertices_m=readonly(out_v),
        faces=readonly(out_f, dtype=np.int64),
        forward_m=float(fwd),
        backward_m=float(back),
        faces_before=int(len(faces)),
        faces_after=int(len(out_f)),
        max_deviation_m=float(max_deviation_m),
        source_sha256=sha,
    )
    if cache_file is not None:
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache_file.with_suffix(f".tmp{os.getpid()}.npz")
            np.savez(
                tmp,
                vertices=np.asarray(out_v),
                faces=np.asarray(out_f),
                forward_m=fwd,
                backward_m=back,
                faces_before=len(faces),
            )
            os.replace(tmp, cache_file)
        except OSError:
            pass  # a read-only cache is not an error
    return result


def reduce_primitive(prim, *, max_deviation_m: float = DEFAULT_MAX_DEVIATION_M, cache_dir=None):
    """A mesh ``Primitive`` simplified by ``reduce_mesh``, with ``deviation_m`` = forward bound."""
    red = reduce_mesh(prim.vertices_m, prim.faces, max_deviation_m=max_deviation_m, cache_dir=cache_dir)
    return replace(
        prim,
        vertices_m=red.vertices_m,
        faces=red.faces,
        deviation_m=prim.deviation_m + red.forward_m,
        faces_original=prim.faces_original or len(prim.faces),
        error_bound_m=prim.error_bound_m + red.error_bound_m,
    )
